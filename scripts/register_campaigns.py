"""Accuracy sweep: building campaigns (lvlgpu.sim.building) registered with and without the
oriented-normal check, each against its truth. docs/registration.md's sparse-campaign table.

    .venv/bin/python scripts/register_campaigns.py --json sweep.json --runs 12:0:on 12:0:off 30:0:on
        [--steps 480 --rows 100]
    .venv/bin/python scripts/register_campaigns.py --scanner test --runs 16:0:on 30:0:on [--row-step 4]

A run is POSITIONS:SEED:on|off. Each row: seconds (one run, not a benchmark), candidate pairs, edges,
the edges the graph dropped with their true error, the largest rotation and head-position error,
the share of positions within 2 sigma.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def run(n: int, seed: int, check: bool, *, steps: int, rows: int, workers: int, scanner: str = "dense",
        row_step: int = 1) -> dict:
    from lvlgpu.register import RegisterSettings, pose_error, register_clouds
    from lvlgpu.register.posegraph import Prior
    from lvlgpu.sim.building import simulate_campaign

    if scanner == "dense":
        camp = simulate_campaign(n, seed=seed, steps=steps, rows=rows)
    else:  # issue 29's office at a line scanner's own geometry (its own steps and rows)
        camp = simulate_campaign(n, seed=seed, scanner=scanner, row_step=row_step)
    clouds = [p.points for p in camp.positions]
    priors = camp.priors()
    truth = [p.matrix for p in camp.positions]
    t = time.perf_counter()
    reg = register_clouds(clouds, priors=priors, workers=workers, settings=RegisterSettings(oriented_normals=check))
    seconds = time.perf_counter() - t

    def head_error(pose, true, k):
        head = np.r_[priors[k].position_m, 1.0]
        return (pose @ head - true @ head)[:3]

    rot, dist, inside = [], [], []
    for k in range(n):
        if reg.poses[k] is None:
            continue
        err = head_error(reg.poses[k], truth[k], k)
        rot.append(pose_error(reg.poses[k], truth[k])[0])
        dist.append(float(np.linalg.norm(err)))
        if k:
            inside.append(bool(np.all(np.abs(err) <= 2 * np.asarray(reg.sigma_m[k], float) + 1e-4)))
    dropped = []
    for link in reg.links:
        edge = link.get("edge")
        if edge is not None and not link["kept"]:
            i, j = link["inputs"]
            rel = np.linalg.inv(truth[i]) @ truth[j]
            dropped.append({"inputs": [i, j], "true_error_m": head_error(edge.pose, rel, j).tolist(),
                            "true_error_deg": pose_error(edge.pose, rel)[0]})
    from lvlgpu.sim.building import campaign_errors

    site = campaign_errors(camp, reg.poses, reg.sigma_m)
    return {"positions": n, "seed": seed, "normal_check": check, "scanner": scanner,
            "points_per_position": float(np.mean([len(c) for c in clouds])),
            "site_max_rot_err_deg": float(np.nanmax(site["rot_deg"])), "site_max_err_m": float(np.nanmax(site["head_m"])),
            "seconds": seconds, "pairs_tried": reg.candidates, "edges": len(reg.edges), "dropped": dropped,
            "parts": len(reg.parts), "failed": reg.failed, "max_rot_err_deg": max(rot), "max_err_m": max(dist),
            "within_2_sigma": float(np.mean(inside)) if inside else None}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default="register_campaigns.json")
    ap.add_argument("--runs", nargs="+", default=["12:0:on", "12:0:off"], help="POSITIONS:SEED:on|off")
    ap.add_argument("--steps", type=int, default=480)
    ap.add_argument("--rows", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scanner", choices=("dense", "test", "paper"), default="dense",
                    help="dense: the +-45 deg campaigns (--steps, --rows); test / paper: issue 29's office")
    ap.add_argument("--row-step", type=int, default=1, help="a line scanner: every N-th row")
    args = ap.parse_args()
    rows = []
    for spec in args.runs:
        n, seed, check = spec.split(":")
        rows.append(run(int(n), int(seed), check == "on", steps=args.steps, rows=args.rows, workers=args.workers,
                        scanner=args.scanner, row_step=args.row_step))
        print(json.dumps({k: v for k, v in rows[-1].items() if k != "dropped"}), flush=True)
    with open(args.json, "w") as fh:
        json.dump({"runs": rows}, fh, indent=2)


if __name__ == "__main__":
    main()
