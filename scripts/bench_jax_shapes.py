"""Planes on jax across scans of different sizes: seconds and XLA compilations per scan.

jax compiles a program per array shape. Each scan of a set of rotary scans (the box room and the
furnished room, from random head positions: tests/test_scan_positions.py's clouds) has its own
number of points, and each of its slabs and level images its own size. This runs the scans in
order, one process per source tree (ours, and a baseline checkout's ``src`` given with
``--baseline``), and reports for each scan the seconds of ``extract_planes`` and the number and
seconds of compilations (jax's compile-event listener). The first scan pays for jax's start and
the programs every scan shares; the later ones show what a new shape costs.

    PYTHONPATH=src python scripts/bench_jax_shapes.py --baseline /work/main/src --json out.json

Writes JSON: {"runs": {"ours": [...], "baseline": [...]}, "ratios": {...}}; per scan: room,
points, seconds, compiles, compile_s, walls found.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _positions(room, n: int, seed: int):
    """n random head positions 0.7 m from the walls, 1.0-1.5 m high, outside the furniture, and
    start angles (tests/test_scan_positions.py's draw, lvlgpu.sim.lines.random_heads). A copy on
    purpose: the baseline tree this script times may predate random_heads."""
    import numpy as np

    rng = np.random.default_rng(seed)
    (x0, x1), (y0, y1), _ = room.extent_m
    out = []
    while len(out) < n:
        pos = (float(rng.uniform(x0 + 0.7, x1 - 0.7)), float(rng.uniform(y0 + 0.7, y1 - 0.7)),
               float(rng.uniform(1.0, 1.5)))
        angle = float(rng.uniform(0.0, 360.0))
        try:
            room.check_inside(pos)
        except Exception:
            continue
        out.append((pos, angle))
    return out


def _at(config, pos, angle):
    import dataclasses

    return dataclasses.replace(config, scan=dataclasses.replace(config.scan, position_m=pos, start_angle_deg=angle))


def _one_tree(boxes: int, furnished: int) -> list[dict]:
    """The scans in this process (the lvlgpu on sys.path): one dict per scan."""
    import time

    import jax
    import jax.monitoring

    from lvlgpu.config import LevelSettings
    from lvlgpu.planes.extract import extract_planes
    from lvlgpu.sim.lines import scan_lines
    from lvlgpu.sim.room import box_room, default_room
    from lvlgpu.sim.scan import sim_config

    compiles: list[float] = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, secs, **kw: compiles.append(secs) if "backend_compile" in event else None)
    settings = LevelSettings(backend="jax")
    out = []
    for name, room, n in (("box", box_room(), boxes), ("furnished", default_room(), furnished)):
        for k, (pos, angle) in enumerate(_positions(room, n, seed=21)):
            lines = scan_lines(room, _at(sim_config(), pos, angle), seed=k)
            before = len(compiles)
            t = time.perf_counter()
            result = extract_planes(lines.points, settings=settings, scan=(lines.frame, lines.row))
            seconds = time.perf_counter() - t
            out.append({"room": name, "points": int(len(lines.points)), "seconds": seconds,
                        "compiles": len(compiles) - before, "compile_s": float(sum(compiles[before:])),
                        "planes": len(result.records)})
            print(json.dumps(out[-1]), file=sys.stderr, flush=True)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", help="another checkout's src directory to time in the same run")
    parser.add_argument("--boxes", type=int, default=3, help="box-room scans (default 3)")
    parser.add_argument("--furnished", type=int, default=3, help="furnished-room scans (default 3)")
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(_one_tree(args.boxes, args.furnished)))
        return 0
    trees = {"ours": str(ROOT / "src")}
    if args.baseline:
        trees["baseline"] = args.baseline
    runs = {}
    for label, src in trees.items():
        env = dict(os.environ, PYTHONPATH=src)
        done = subprocess.run([sys.executable, __file__, "--child", "--boxes", str(args.boxes), "--furnished",
                               str(args.furnished)], env=env, capture_output=True, text=True, check=True)
        runs[label] = json.loads(done.stdout.strip().splitlines()[-1])
    doc = {"runs": runs}
    if "baseline" in runs:
        ours, base = runs["ours"], runs["baseline"]
        doc["ratios"] = {
            "first_scan": ours[0]["seconds"] / base[0]["seconds"],
            "later_scans": sum(r["seconds"] for r in ours[1:]) / sum(r["seconds"] for r in base[1:]),
            "all_scans": sum(r["seconds"] for r in ours) / sum(r["seconds"] for r in base),
            "compiles": sum(r["compiles"] for r in ours) / max(1, sum(r["compiles"] for r in base)),
        }
    text = json.dumps(doc, indent=1)
    if args.json:
        Path(args.json).write_text(text + "\n")
    print(json.dumps(doc.get("ratios", {}), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
