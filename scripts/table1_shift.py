"""The paper's Table I on the simulator: NCC (eq. 13) vs SAD (eq. 11) vs plain correlation (eq. 12).

For every consecutive pair of the scan (the last with the first) each method estimates the shift;
the table gives, per method, the pairs it trusts, its error against the simulator's true centre
shift on those pairs, how often it agrees with NCC within 0.5 px, and its time per pair (median
of repeats, warm-up excluded), numpy backend.

    python scripts/table1_shift.py [--scanset DIR] [--repeats 5] [--json table1.json] [--coarse N]

``--coarse 1`` searches at full resolution only (the paper's search); the default is the
coarse-to-fine search of ``estimate_shifts`` (``coarse_factor``: 2 at 648x486).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scanset", type=Path, default=None, help="a simulated scan set (default: render one)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", type=Path, default=Path("table1_shift.json"))
    ap.add_argument("--coarse", type=int, default=None, metavar="N",
                    help="decimation of the coarse search (1: full resolution only; default auto)")
    args = ap.parse_args()

    from lvlgpu.io.scanset import ScanSet
    from lvlgpu.rangefinder.shift import estimate_shifts, shift_grey, standard_shift
    from lvlgpu.sim import load_truth, simulate_scanset

    with tempfile.TemporaryDirectory() as tmp:
        root = args.scanset or simulate_scanset(Path(tmp) / "default", seed=0).root
        scan = ScanSet(root)
        truth = load_truth(root)
        grey = shift_grey(np.stack(list(scan.frames())), laser_color=scan.config.laser.color)
    f_px = scan.config.camera.f_px
    expected = standard_shift(f_px, len(scan))
    true = truth["shift_px"]
    plain = truth["plain_wall_pair"]
    rows, results = [], {}
    for method in ("ncc", "sad", "corr"):
        times = []
        for _ in range(args.repeats + 1):
            t0 = time.perf_counter()
            res = estimate_shifts(grey, expected_dx=expected, method=method, f_px=f_px, coarse=args.coarse)
            times.append(time.perf_counter() - t0)
        results[method] = res
        per_pair_ms = 1000 * statistics.median(times[1:]) / len(res)
        rel = res.reliable
        err = np.abs(res.measured_dx - true)
        rows.append({"method": method, "reliable_pairs": int(rel.sum()), "pairs": len(res),
                     "plain_wall_pairs_trusted": int((rel & plain).sum()),
                     "median_abs_err_px": float(np.median(err[rel])) if rel.any() else None,
                     "p95_abs_err_px": float(np.percentile(err[rel], 95)) if rel.any() else None,
                     "max_abs_err_px": float(err[rel].max()) if rel.any() else None,
                     "median_abs_err_all_px": float(np.median(np.abs(res.dx - true))),
                     "ms_per_pair": per_pair_ms})
    ncc = results["ncc"].measured_dx
    for r in rows:
        other = results[r["method"]].measured_dx
        both = results["ncc"].reliable & results[r["method"]].reliable
        r["agrees_with_ncc_within_0.5px"] = float(np.mean(np.abs(other[both] - ncc[both]) <= 0.5)) if both.any() else None
    table = ["| method | reliable pairs | plain-wall pairs trusted | median / p95 / max error (px, reliable) "
             "| agrees with NCC (<= 0.5 px) | ms per pair |", "|---|---|---|---|---|---|"]
    for r in rows:
        table.append(f"| {r['method']} | {r['reliable_pairs']}/{r['pairs']} | {r['plain_wall_pairs_trusted']} | "
                     f"{r['median_abs_err_px']:.3f} / {r['p95_abs_err_px']:.3f} / {r['max_abs_err_px']:.3f} | "
                     f"{100 * r['agrees_with_ncc_within_0.5px']:.0f} % | {r['ms_per_pair']:.2f} |")
    print("\n".join(table))
    report = {"scan": {"frames": len(scan), "size_px": list(scan.shape[::-1]), "standard_shift_px": expected},
              "coarse": args.coarse,
              "rows": rows, "markdown": "\n".join(table)}
    args.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
