"""Floor plan of the simulated building against its truth, at a campaign size of your choice.

Simulates a campaign (`lvlgpu simulate --building`'s), merges every position at its TRUE pose, finds
the planes and cuts the floor plan; prints JSON (or --json FILE): per true wall the offset (m, the
largest distance of its ends from the found line) and angle (deg) of the matching wall, per room the
area error (%), per door the width error (m), the largest distance of a found wall from every true
wall, and the seconds of each stage (one run each: these are figures of accuracy, not a benchmark).

    .venv/bin/python scripts/floorplan_accuracy.py --positions 30 --steps 720 --rows 125 --json fp.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np


def _line_distance(p, a, b) -> float:
    d = np.subtract(b, a) / math.dist(a, b)
    r = np.subtract(p, a)
    return float(abs(r[0] * d[1] - r[1] * d[0]))


def _seg_distance(p, a, b) -> float:
    a, b, p = (np.asarray(v, np.float64) for v in (a, b, p))
    t = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * (b - a))))


def _angle_deg(a0, a1, b0, b1) -> float:
    da, db = np.subtract(a1, a0), np.subtract(b1, b0)
    return math.degrees(math.acos(min(1.0, abs(da @ db) / np.linalg.norm(da) / np.linalg.norm(db))))


def compare(doc: dict, truth: dict) -> dict:
    """Errors of a floor-plan.json document against the building's truth (truth.json "building")."""
    from shapely.geometry import Point, Polygon

    walls = []
    for tw in truth["plan_walls"]:
        cands = [w for w in doc["walls"] if w["faces"] == tw["faces"]]
        best = min(cands, key=lambda w: _angle_deg(w["p0"], w["p1"], tw["p0"], tw["p1"])
                   + 10 * max(_line_distance(tw["p0"], w["p0"], w["p1"]), _line_distance(tw["p1"], w["p0"], w["p1"])),
                   default=None)
        walls.append({"wall": tw["name"], "found": best is not None,
                      "offset_m": None if best is None else max(_line_distance(tw["p0"], best["p0"], best["p1"]),
                                                                _line_distance(tw["p1"], best["p0"], best["p1"])),
                      "angle_deg": None if best is None else _angle_deg(best["p0"], best["p1"], tw["p0"], tw["p1"]),
                      "thickness_error_m": None if best is None or tw["faces"] == 1
                      else best["thickness_m"] - tw["thickness_m"]})
    stray = 0.0
    for w in doc["walls"]:
        for f in np.linspace(0.0, 1.0, 41):
            p = (1 - f) * np.asarray(w["p0"]) + f * np.asarray(w["p1"])
            stray = max(stray, min(_seg_distance(p, t["p0"], t["p1"]) for t in truth["plan_walls"]))
    rooms = []
    found = [Polygon(r["polygon"]) for r in doc["rooms"]]
    for room in truth["rooms"]:
        c = Point(Polygon(room["polygon"]).representative_point())
        hold = [k for k, f in enumerate(found) if f.contains(c)]
        area = doc["rooms"][hold[0]]["area_m2"] if len(hold) == 1 else None
        rooms.append({"room": room["name"], "true_m2": room["area_m2"], "found_m2": area,
                      "error_pct": None if area is None else 100 * (area - room["area_m2"]) / room["area_m2"]})
    doors = []
    for d in truth["doors"]:
        mid = (np.asarray(d["p0"]) + np.asarray(d["p1"])) / 2
        near = [o for o in doc["openings"] if math.dist(mid, (np.asarray(o["p0"]) + np.asarray(o["p1"])) / 2) < 0.2]
        doors.append({"door": d["name"], "true_m": d["width_m"], "found_m": near[0]["width_m"] if near else None,
                      "error_m": near[0]["width_m"] - d["width_m"] if near else None})
    return {"walls": walls, "rooms": rooms, "doors": doors, "stray_max_m": stray,
            "counts": {"walls": len(doc["walls"]), "true_walls": len(truth["plan_walls"]),
                       "openings": len(doc["openings"]), "true_doors": len(truth["doors"]),
                       "rooms": len(doc["rooms"]), "true_rooms": len(truth["rooms"])}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--positions", type=int, default=30)
    p.add_argument("--steps", type=int, default=720)
    p.add_argument("--rows", type=int, default=125)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)

    from lvlgpu.planes import extract_planes
    from lvlgpu.planes.floorplan import floor_plan
    from lvlgpu.sim.building import merged_true_cloud, simulate_campaign

    t = time.perf_counter()
    campaign = simulate_campaign(args.positions, seed=args.seed, steps=args.steps, rows=args.rows)
    pts, cols = merged_true_cloud(campaign)
    t_sim = time.perf_counter() - t
    t = time.perf_counter()
    planes = extract_planes(pts, cols)
    t_planes = time.perf_counter() - t
    t = time.perf_counter()
    plan = floor_plan(pts, planes, positions=[q.true_position_m for q in campaign.positions])
    t_plan = time.perf_counter() - t
    out = {"positions": args.positions, "steps": args.steps, "rows": args.rows, "seed": args.seed,
           "points": int(len(pts)), "seconds": {"simulate": t_sim, "planes": t_planes, "floor_plan": t_plan},
           **compare(plan.to_json(), campaign.building.to_json())}
    text = json.dumps(out, indent=1)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            f.write(text + "\n")
    else:
        sys.stdout.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
