"""The realistic device's cloud three ways: with its true calibration, with the nominal scan.toml
only, and with Horus's shortcut (calibrated, but the laser pixels not undistorted); and the
planes of the calibrated cloud. Writes JSON; the figures of docs/rangefinder.md ("Calibrated
devices") and the README come from it.

    python scripts/calibrated_figures.py [--steps 90] [--seed 0] [--json calibrated_figures.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from lvlgpu.sim.scan import cloud_error


def accuracy(cloud, truth, room, cx) -> dict:
    """Point-to-surface distance of the true laser points, rows giving a point, colour error."""
    dist, rows, colour = cloud_error(cloud, truth, room, cx)
    return {"median_m": float(np.median(dist)), "p95_m": float(np.percentile(dist, 95)),
            "rows_giving_a_point": rows,
            "colour_median": float(np.median(colour)), "colour_mean": float(colour.mean()),
            "points": int(len(cloud.points))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=90)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=Path("calibrated_figures.json"))
    args = ap.parse_args()
    from lvlgpu.config import CloudSettings, LevelSettings
    from lvlgpu.planes import extract_planes
    from lvlgpu.rangefinder import scan_to_cloud
    from lvlgpu.sim.scan import realistic_config, simulate_scanset

    with tempfile.TemporaryDirectory() as tmp:
        res = simulate_scanset(Path(tmp) / "realistic", config=realistic_config(steps=args.steps),
                               seed=args.seed)
        cal, scan = res.calibration, res.scanset()
        horus = dataclasses.replace(cal, distortion=(0.0,) * len(cal.distortion))
        clouds = {"calibrated": scan_to_cloud(scan, CloudSettings(calibration=cal)),
                  "nominal": scan_to_cloud(scan),
                  "horus": scan_to_cloud(scan, CloudSettings(calibration=horus))}
        cx = {"calibrated": cal.cx, "nominal": res.config.camera.cx, "horus": cal.cx}
        report = {"steps": args.steps, "seed": args.seed,
                  "clouds": {k: accuracy(c, res.truth, res.room, cx[k]) for k, c in clouds.items()},
                  "planes": {}}
        for name, thickness in (("auto", None), ("thickness_0.04", 0.04)):
            for which in ("calibrated", "nominal"):
                c = clouds[which]
                planes = extract_planes(c.points, c.colors, settings=LevelSettings(thickness_m=thickness))
                report["planes"][f"{which}_{name}"] = [
                    {"normal": [round(float(v), 4) for v in p.record["normal"]],
                     "offset_m": round(float(p.record["offset_m"]), 4),
                     "rms_m": round(float(p.record["rms_m"]), 4),
                     "area_m2": round(float(p.record["area_m2"]), 2)} for p in planes.planes]
    args.json.write_text(json.dumps(report, indent=2))
    for k, v in report["clouds"].items():
        print(f"{k}: median {1e3 * v['median_m']:.1f} mm, p95 {1e3 * v['p95_m']:.1f} mm, rows "
              f"{100 * v['rows_giving_a_point']:.1f} %, colour median {v['colour_median']:.0f}")
    for k, ps in report["planes"].items():
        print(k, [(p["offset_m"], p["rms_m"]) for p in ps])
    return 0


if __name__ == "__main__":
    sys.exit(main())
