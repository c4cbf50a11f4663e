"""Benchmark ``lvlgpu cloud`` against decoding alone and a plain per-frame numpy + OpenCV loop.

Each measurement runs in a fresh Python process (so peak memory is its own), the three kinds
interleaved, repeated; the median wall time is reported with the first (warm-up) round excluded.
Writes JSON.

    python scripts/bench_cloud.py [--scanset DIR] [--repeats 3] [--json bench_cloud.json] [--paper]

Without --scanset the simulator's default scan (648x486, 180 steps) is rendered to a temporary
folder, plus a 90-step one to show that memory does not grow with K. --paper adds a short scan
at the paper's resolution (2590x1942).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHILD = r"""
import json, resource, sys, time
mode, root, out = sys.argv[1], sys.argv[2], sys.argv[3]
t0 = time.perf_counter()
if mode == "decode":
    from lvlgpu.io.scanset import ScanSet
    scan = ScanSet(root)
    for k in range(len(scan)):
        scan.read_frame(k)
elif mode == "cloud":
    from lvlgpu.cli.main import main
    rc = main(["-q", "cloud", root, "-o", out])
    assert rc == 0, rc
elif mode == "loop":
    sys.path.insert(0, sys.argv[4])
    from bench_cloud import plain_loop
    plain_loop(root, out)
wall = time.perf_counter() - t0
print(json.dumps({"wall_s": wall, "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def plain_loop(root: str, out: str) -> None:
    """The baseline: one frame at a time, the same algorithm without batching or prefetch.

    Per frame: decode the next frame (each frame is decoded once), find the laser, match the pair with
    cv2.matchTemplate(TM_CCOEFF_NORMED), triangulate, colour by reprojection, then write.
    """
    import math

    import cv2
    import numpy as np

    from lvlgpu.io.clouds import write_cloud
    from lvlgpu.io.scanset import ScanSet
    from lvlgpu.rangefinder.colour import colour_by_reprojection
    from lvlgpu.rangefinder.laser import detect_laser
    from lvlgpu.rangefinder.shift import match_geometry, shift_grey, standard_shift
    from lvlgpu.rangefinder.triangulate import triangulate

    scan = ScanSet(root)
    cfg = scan.config
    k_total = len(scan)
    f_px, cx, cy = cfg.camera.f_px, cfg.camera.cx, cfg.camera.cy
    expected = standard_shift(f_px, k_total)
    angles = scan.angles_rad()
    g = match_geometry(scan.shape, expected_dx=expected)
    wy, wx, wh, ww = g.window
    pts_all, col_all = [], []
    first = nxt = scan.read_frame(0)
    for k in range(k_total):
        frame = nxt
        nxt = first if k + 1 == k_total else scan.read_frame(k + 1)
        line = detect_laser(frame[None], color=cfg.laser.color)
        ga, gb = shift_grey(np.stack([frame, nxt]), laser_color=cfg.laser.color)
        surf = cv2.matchTemplate(gb[wy:wy + wh, wx:wx + ww], ga[g.ty:g.ty + g.th, g.tx:g.tx + g.tw],
                                 cv2.TM_CCOEFF_NORMED)
        _, peak, _, (ox, oy) = cv2.minMaxLoc(surf)
        dx = g.ex - g.sx + ox if peak > 0.5 else expected
        pts = triangulate(line.u, angles_rad=angles[k:k + 1], f_px=f_px, cx=cx, cy=cy,
                          baseline_m=cfg.laser.baseline_m, position_m=cfg.scan.position_m)[0]
        ok = np.isfinite(pts).all(axis=1)
        pts = pts[ok].astype(np.float32)
        cols = colour_by_reprojection(nxt[None], np.zeros(len(pts), np.int32), pts,
                                      next_angles_rad=np.array([angles[k] + math.atan(dx / f_px)]),
                                      f_px=f_px, cx=cx, cy=cy, position_m=cfg.scan.position_m)
        pts_all.append(pts)
        col_all.append(cols)
    write_cloud(out, np.concatenate(pts_all), np.concatenate(col_all))


def _run(mode: str, root: Path, out: Path) -> dict:
    res = subprocess.run([sys.executable, "-c", CHILD, mode, str(root), str(out), str(Path(__file__).parent)],
                         check=True, capture_output=True, text=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def measure_all(modes, root: Path, out: Path, repeats: int) -> dict:
    """Runs the modes interleaved (a, b, c, a, b, c, ...) so a busy machine slows all alike."""
    runs = {m: [] for m in modes}
    for _ in range(repeats + 1):
        for m in modes:
            runs[m].append(_run(m, root, out))
    report = {}
    for m, rs in runs.items():
        timed = rs[1:]  # the first round warms the page cache and imports
        report[m] = {"median_wall_s": statistics.median(r["wall_s"] for r in timed),
                     "walls_s": [round(r["wall_s"], 3) for r in timed],
                     "peak_rss_mib": max(r["peak_rss_mib"] for r in timed),
                     "warmup_wall_s": rs[0]["wall_s"]}
    return report


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scanset", type=Path, default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=Path("bench_cloud.json"))
    ap.add_argument("--paper", action="store_true", help="also a 12-frame scan at 2590x1942")
    args = ap.parse_args()
    from lvlgpu.sim import sim_config, simulate_scanset

    report = {"machine": {"python": sys.version.split()[0]}, "scans": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scans = {}
        if args.scanset is not None:
            scans["given"] = args.scanset
        else:
            scans["default_648x486_K180"] = simulate_scanset(tmp / "default", seed=0).root
            scans["default_648x486_K90"] = simulate_scanset(tmp / "k90", steps=90, seed=0).root
        if args.paper:
            cfg = sim_config(steps=12, width=2590, height=1942)
            scans["paper_2590x1942_K12"] = simulate_scanset(tmp / "paper", config=cfg, seed=0).root
        for name, root in scans.items():
            out = tmp / f"{name}.ply"
            entry = measure_all(("decode", "cloud", "loop"), root, out, args.repeats)
            d, c, lp = (entry[m]["median_wall_s"] for m in ("decode", "cloud", "loop"))
            entry["cloud_over_decode"] = c / d
            entry["cloud_over_loop"] = c / lp
            report["scans"][name] = entry
            print(f"{name}: decode {d:.2f} s, cloud {c:.2f} s ({c / d:.2f}x decode), plain loop "
                  f"{lp:.2f} s ({c / lp:.2f}x); cloud peak RSS {entry['cloud']['peak_rss_mib']:.0f} MiB")
    report["when"] = time.strftime("%Y-%m-%d %H:%M:%S")
    report["load_average"] = list(os.getloadavg())
    args.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
