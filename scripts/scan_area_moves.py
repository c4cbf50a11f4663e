"""How much a rotary scan's wall areas move when the head moves 1 cm or turns 0.5 degrees (issue 21).

Random head positions in the box room (6 x 4 x 2.7 m; 1.5-4.5 m along x, 1.2-2.8 m along y, 1.2 m
high), or the given ones; at each, the test scanner's scan-line cloud (`lvlgpu.sim.lines.scan_lines`,
start angle 0) and four moved ones (x + 1 cm, y + 1 cm, turned +0.5 and -0.5 degrees); per wall the
found area (the planes on it) and the truth's band: what the lines span between the room's corners
(each line's height, interpolated between lines and held to the corners). Prints JSON (or --json
FILE): per position and wall the areas, the largest change of each over the four moves, and the
found area's bias against the band; then the median and largest change. Figures of accuracy, not
a benchmark (one run each).

    .venv/bin/python scripts/scan_area_moves.py --positions 10 --seed 1 --json moves.json
    .venv/bin/python scripts/scan_area_moves.py --at 3.0,2.0,1.2 --at 2.5,1.8,1.2
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

MOVES = ((0.01, 0.0, 0.0), (0.0, 0.01, 0.0), (0.0, 0.0, 0.5), (0.0, 0.0, -0.5))  # dx m, dy m, turn deg


def wall_areas(room, config, pos, angle: float) -> dict:
    """{wall: (found m^2, band m^2)} of one scan."""
    from lvlgpu.config import LevelSettings
    from lvlgpu.planes.extract import extract_planes
    from lvlgpu.sim.lines import at_head, corner_band_m2, on_surface, scan_lines

    lines = scan_lines(room, at_head(config, pos, angle), seed=0)
    records = extract_planes(lines.points, settings=LevelSettings(), scan=(lines.frame, lines.row)).records
    return {s.name: (sum(r["area_m2"] for r in records if on_surface(r, s)), corner_band_m2(lines, room, s))
            for s in room.surfaces if s.kind == "wall"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--positions", type=int, default=10, help="random head positions (default 10)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--at", action="append", default=[], metavar="X,Y,Z", help="a head position (repeatable)")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    from lvlgpu.sim.room import box_room
    from lvlgpu.sim.scan import sim_config

    room, config = box_room(), sim_config()
    if args.at:
        heads = [tuple(float(v) for v in a.split(",")) for a in args.at]
    else:
        rng = np.random.default_rng(args.seed)
        heads = [(float(rng.uniform(1.5, 4.5)), float(rng.uniform(1.2, 2.8)), 1.2) for _ in range(args.positions)]
    out, worst = [], []
    for pos in heads:
        ref = wall_areas(room, config, pos, 0.0)
        change = {name: [0.0, 0.0] for name in ref}
        for dx, dy, turn in MOVES:
            got = wall_areas(room, config, (pos[0] + dx, pos[1] + dy, pos[2]), turn)
            for name, (area, band) in got.items():
                change[name][0] = max(change[name][0], abs(area / ref[name][0] - 1.0) if ref[name][0] else 1.0)
                change[name][1] = max(change[name][1], abs(band / ref[name][1] - 1.0))
        walls = {name: {"area_m2": round(a, 4), "band_m2": round(b, 4), "bias": round(a / b - 1.0, 4),
                        "area_change": round(change[name][0], 4), "band_change": round(change[name][1], 4)}
                 for name, (a, b) in ref.items()}
        worst.append(max(w["area_change"] for w in walls.values()))
        out.append({"head_m": list(pos), "walls": walls, "worst_change": worst[-1]})
    doc = {"moves": [list(m) for m in MOVES], "positions": out,
           "median_worst_change": float(np.median(worst)), "max_change": float(max(worst))}
    text = json.dumps(doc, indent=1)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    else:
        sys.stdout.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
