"""Benchmark: `lvlgpu register` (the numpy ICP) on two 1 M-point clouds of the simulated room (partly overlapping: one sees x < 3.8 m, the other y > 1 m;
the second turned 30 deg and moved, no initial pose) vs Open3D's FPFH + RANSAC + point-to-plane
ICP pipeline on the same pair, in the same run; and our numpy ICP vs small_gicp on the same
prepared pair. Medians over repeats after one warm-up; errors against the known pose; JSON out.

    .venv/bin/python scripts/bench_register.py --json bench_register.json [--repeats 3] [--points 1000000]

``--building`` times whole campaigns instead (lvlgpu.sim.building: 4 rooms, a corridor, doors, a
slanted wall and a loop; positions along the route, ~90 k points each, scan.toml off by up to 15 cm
/ 8 deg / 5 cm): seconds, candidate pairs per position, errors against the truth with the loop and
without its links, the share of positions within 2 sigma, the scaling exponent of time against
positions, and on the smallest campaign our ICP against small_gicp and against itself without the
oriented-normal check (``oriented_normals=False``: the time ratio and the errors). ``--graph``
times the pose graph alone: ours against GTSAM on synthetic grids of 30 and 120 positions (same
factors), with their agreement.

    .venv/bin/python scripts/bench_register.py --building --json bench_building.json [--sizes 12,30,40]
    .venv/bin/python scripts/bench_register.py --building --scanner test --sizes 16,30 --repeats 1 --json office.json
    .venv/bin/python scripts/bench_register.py --graph --json bench_graph.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import replace

import numpy as np


def _median_time(fn, repeats: int):
    fn()  # warm-up
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), times, out


def make_pair(n: int):
    """Two n-point clouds of the room: a sees x < 3.8 m, b sees y > 1.0 m and is moved by truth^-1."""
    from lvlgpu.register import invert_pose, make_pose
    from lvlgpu.register.geometry import apply_pose, rotation_from_vector
    from lvlgpu.sim import sample_room_cloud

    pts_a, _, _ = sample_room_cloud(int(n * 1.6), noise_m=0.003, seed=11)
    pts_b, _, _ = sample_room_cloud(int(n * 1.6), noise_m=0.003, seed=12)
    a = pts_a[pts_a[:, 0] < 3.8][:n]
    b = pts_b[pts_b[:, 1] > 1.0][:n]
    truth = make_pose(rotation_from_vector([0.0, 0.0, np.radians(30.0)]), [0.5, -0.4, 0.05])
    return a, apply_pose(invert_pose(truth), b), truth  # truth takes b into a's frame


def open3d_pipeline(a, b, *, voxel: float = 0.05, fine_voxel: float = 0.02, seed: int = 0):
    """Open3D 0.20: voxel sampling, normals, FPFH, RANSAC on features, point-to-plane ICP."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)

    def cloud(x):
        p = o3d.geometry.PointCloud()
        p.points = o3d.utility.Vector3dVector(x)
        return p

    src, tgt = cloud(b), cloud(a)

    def prep(p):
        d = p.voxel_down_sample(voxel)
        d.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        f = reg.compute_fpfh_feature(d, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
        return d, f

    sd, sf = prep(src)
    td, tf = prep(tgt)
    ransac = reg.registration_ransac_based_on_feature_matching(
        sd, td, sf, tf, True, 1.5 * voxel, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    sfine, tfine = src.voxel_down_sample(fine_voxel), tgt.voxel_down_sample(fine_voxel)
    tfine.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * fine_voxel, max_nn=30))
    icp = reg.registration_icp(sfine, tfine, 3 * fine_voxel, ransac.transformation,
                               reg.TransformationEstimationPointToPlane(), reg.ICPConvergenceCriteria(max_iteration=30))
    return np.asarray(icp.transformation)


def building_campaign(n: int, seed: int = 0, scanner: str = "dense", row_step: int = 1):
    """The building of lvlgpu.sim.building (4 rooms, a corridor, doors, a slanted wall, loops):
    n positions along its route, ~90 k points each; or (``scanner`` "test" / "paper") issue 29's
    office from surveyor stations, scanned by that scanner's lines (every ``row_step``-th row);
    (clouds, priors, truth matrices, campaign)."""
    from lvlgpu.sim.building import simulate_campaign

    camp = simulate_campaign(n, seed=seed, scanner=scanner, row_step=row_step)
    return ([p.points for p in camp.positions], camp.priors(),
            [p.matrix for p in camp.positions], camp)


def without_loop(clouds, priors, truth, reg) -> dict:
    """The same graph less the links that close the route (its end back to its start): the drift."""
    from lvlgpu.register import RegisterSettings, pose_error
    from lvlgpu.register.pipeline import solve_parts

    n = len(clouds)
    chain = [e for e in reg.edges if abs(e.i - e.j) <= n / 2]
    g = solve_parts(n, chain, priors, [str(k) for k in range(n)], settings=RegisterSettings(), voxel_m=0.02,
                    links=[dict(lk) for lk in reg.links])
    rot, dist = [], []
    for k, pose in g["poses"].items():
        head = np.r_[priors[k].position_m, 1.0]
        rot.append(pose_error(pose, truth[k])[0])
        dist.append(float(np.linalg.norm((pose @ head - truth[k] @ head)[:3])))
    return {"loop_links": len(reg.edges) - len(chain),
            "max_rot_err_deg": max(rot), "max_err_m": max(dist)}


def building_figures(clouds, priors, truth, reg) -> dict:
    from lvlgpu.register import pose_error

    rot, xy, z, inside = [], [], [], 0
    for k in range(len(clouds)):
        if reg.poses[k] is None:
            continue
        head = np.r_[priors[k].position_m, 1.0]
        err = (reg.poses[k] @ head - truth[k] @ head)[:3]
        rot.append(pose_error(reg.poses[k], truth[k])[0])
        xy.append(float(np.hypot(err[0], err[1])))
        z.append(float(abs(err[2])))
        if k:
            inside += bool(np.all(np.abs(err) <= 2 * np.asarray(reg.sigma_m[k], float) + 1e-3))
    return {"positions": len(clouds), "merged": len(rot), "parts": len(reg.parts), "pairs_tried": reg.candidates,
            "without_loop": without_loop(clouds, priors, truth, reg),
            "pairs_per_position": reg.candidates / len(clouds), "edges": len(reg.edges),
            "max_rot_err_deg": max(rot), "max_xy_err_m": max(xy), "max_z_err_m": max(z),
            "within_2_sigma": inside / max(1, len(clouds) - 1), "timings_s": reg.timings_s}


def site_figures(camp, reg) -> dict:
    """Errors after the site's one rigid motion (sim.building.campaign_errors) and the merged
    cloud's median distance to the surfaces (sim.building.surface_distance)."""
    from lvlgpu.sim.building import campaign_errors, surface_distance

    e = campaign_errors(camp, reg.poses, reg.sigma_m)
    ref = camp.positions[0].world_from_scan @ np.linalg.inv(camp.positions[0].matrix)
    d = []
    for k, p in enumerate(camp.positions):
        if reg.poses[k] is not None:
            m = ref @ e["motion"] @ reg.poses[k]
            d.append(surface_distance(camp.building, p.points @ m[:3, :3].T + m[:3, 3], p.surface))
    return {"site_max_rot_err_deg": float(np.nanmax(e["rot_deg"])), "site_max_err_m": float(np.nanmax(e["head_m"])),
            "site_within_2_sigma": e["within_2_sigma"],
            "merged_median_surface_distance_m": float(np.nanmedian(np.concatenate(d)))}


def bench_building(args) -> dict:
    from lvlgpu.register import RegisterSettings, register_clouds

    sizes = [int(v) for v in args.sizes.split(",")]
    report: dict = {"cores": args.workers, "repeats": args.repeats, "scanner": args.scanner,
                    "row_step": args.row_step, "runs": []}
    for n in sizes:
        clouds, priors, truth, camp = building_campaign(n, scanner=args.scanner, row_step=args.row_step)
        times, reg = [], None
        for _ in range(args.repeats):
            t = time.perf_counter()
            reg = register_clouds(clouds, priors=priors, workers=args.workers)
            times.append(time.perf_counter() - t)
        row = {"median_s": statistics.median(times), "all_s": times,
               "points_per_position": float(np.mean([len(c) for c in clouds])), **building_figures(clouds, priors,
                                                                                                    truth, reg),
               **site_figures(camp, reg)}
        if args.scanner != "dense" and not args.defaults_only:
            # what each of issue 29's defaults brings, one left out at a time on the same campaign
            # (one run each): the flat-cell normals (0.3: before), the measured range weights, the
            # taped heights; and the judge that was tried and is not the default
            untaped = [replace(p, height_sigma_m=None) for p in priors]
            for name, settings, these in (
                    ("blended_normals", RegisterSettings(min_planarity=0.3), priors),
                    ("no_range_weight", RegisterSettings(range_weight=False), priors),
                    ("untaped_height", RegisterSettings(), untaped),
                    ("before_issue_29", RegisterSettings(min_planarity=0.3, range_weight=False), untaped),
                    ("judge_others", RegisterSettings(judge="others", weak_constraint=0.05,
                                                      min_overlap_posed=0.05), priors)):
                t = time.perf_counter()
                other = register_clouds(clouds, priors=these, workers=args.workers, settings=settings)
                row[name] = {"wall_s": time.perf_counter() - t, **site_figures(camp, other)}
        report["runs"].append(row)
        print(json.dumps(row), flush=True)
    if len(sizes) > 1:
        n = np.log([r["positions"] for r in report["runs"]])
        t = np.log([r["median_s"] for r in report["runs"]])
        report["scaling_exponent"] = float(np.polyfit(n, t, 1)[0])
    from lvlgpu.register.icp import small_gicp_available

    # the ICP kernels at building scale, and ours without the oriented-normal check (what the check
    # costs or saves, and the sparse campaign's failure it removes): the same campaign, one run each
    if args.scanner != "dense":
        return report
    clouds, priors, truth, _ = building_campaign(sizes[0])
    variants = {"numpy": RegisterSettings(icp="numpy"),
                "numpy_without_normal_check": RegisterSettings(icp="numpy", oriented_normals=False)}
    if small_gicp_available():
        variants["small_gicp"] = RegisterSettings(icp="small_gicp")
    rows: dict = {}
    for name, settings in variants.items():
        t = time.perf_counter()
        reg = register_clouds(clouds, priors=priors, workers=args.workers, settings=settings)
        rows[name] = {"wall_s": time.perf_counter() - t, **building_figures(clouds, priors, truth, reg)}
    rows["normal_check_time_ratio"] = rows["numpy"]["wall_s"] / rows["numpy_without_normal_check"]["wall_s"]
    report["icp_at_building_scale"] = rows
    return report


def bench_graph(args) -> dict:
    import pathlib
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "tests"))
    from test_register_graph import _loop_graph

    from lvlgpu.register import pose_error
    from lvlgpu.register.gtsam_graph import gtsam_available, solve_graph_gtsam
    from lvlgpu.register.posegraph import solve_graph

    report: dict = {"repeats": args.repeats, "runs": []}
    for n in (30, 120):
        heads, truth, edges, priors = _loop_graph(0, n)
        init = {k: np.eye(4) for k in truth}
        row: dict = {"positions": n, "edges": len(edges)}
        solvers = {"numpy": solve_graph}
        if gtsam_available():
            solvers["gtsam"] = solve_graph_gtsam
        sols = {}
        for name, fn in solvers.items():
            med, times, sols[name] = _median_time(lambda: fn(init, edges, priors, fixed=0), args.repeats)
            err = max(pose_error(sols[name].poses[k], truth[k])[0] for k in truth)
            row[name] = {"median_s": med, "all_s": times, "max_rot_err_deg": err}
        if "gtsam" in sols:
            row["max_pose_difference_m"] = max(pose_error(sols["numpy"].poses[k], sols["gtsam"].poses[k])[1]
                                               for k in truth)
        report["runs"].append(row)
        print(json.dumps(row), flush=True)
    return report


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default="bench_register.json")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--building", action="store_true", help="time whole campaigns (see the docstring)")
    ap.add_argument("--sizes", default="12,30,40", help="--building: positions per campaign (12..40)")
    ap.add_argument("--workers", type=int, default=2, help="--building: threads (the 2 cores)")
    ap.add_argument("--scanner", choices=("dense", "test", "paper"), default="dense",
                    help="--building: dense (today's +-45 deg campaigns) or issue 29's office scanned by the test "
                         "or the paper scanner's lines (then --sizes 16,30)")
    ap.add_argument("--defaults-only", action="store_true",
                    help="--building with a line scanner: skip the runs that leave one default out")
    ap.add_argument("--row-step", type=int, default=1, help="--building with a line scanner: every N-th row")
    ap.add_argument("--graph", action="store_true", help="time the pose graph alone: ours vs GTSAM")
    args = ap.parse_args()
    if args.building or args.graph:
        report = bench_building(args) if args.building else bench_graph(args)
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=2)
        print(json.dumps({k: v for k, v in report.items() if k != "runs"}, indent=2))
        return

    from lvlgpu.register import RegisterSettings, pose_error, register_clouds
    from lvlgpu.register.geometry import cloud_diagonal
    from lvlgpu.register.icp import icp_numpy, icp_small_gicp, small_gicp_available
    from lvlgpu.register.pipeline import prepare

    a, b, truth = make_pair(args.points)
    report: dict = {"points": [len(a), len(b)], "repeats": args.repeats,
                    "truth": {"yaw_deg": 30.0, "translation_m": [0.5, -0.4, 0.05]}}
    # ours and Open3D alternate within each round, so the machine's load falls on both alike
    try:
        import open3d  # noqa: F401
        have_o3d = True
    except ImportError:
        have_o3d = False
        report["open3d"] = "skipped: open3d is not installed"
    fns = {"lvlgpu": lambda: register_clouds([a, b], settings=RegisterSettings(icp="numpy")).poses[1]}
    if have_o3d:
        fns["open3d"] = lambda: open3d_pipeline(a, b)
    times: dict = {k: [] for k in fns}
    poses: dict = {}
    for round_ in range(args.repeats + 1):  # round 0 is the warm-up
        for name, fn in fns.items():
            t = time.perf_counter()
            poses[name] = fn()
            if round_:
                times[name].append(time.perf_counter() - t)
    for name in fns:
        rot, shift = pose_error(poses[name], truth)
        report[name] = {"median_s": statistics.median(times[name]), "all_s": times[name], "rot_err_deg": rot,
                        "shift_err_m": shift}
    if have_o3d:
        report["open3d"]["pipeline"] = "voxel 5 cm, FPFH r 25 cm, RANSAC 100k, point-to-plane ICP at 2 cm"
        report["ratio_lvlgpu_vs_open3d"] = report["lvlgpu"]["median_s"] / report["open3d"]["median_s"]
        report["ratio_per_round"] = [x / y for x, y in zip(times["lvlgpu"], times["open3d"])]

    # the ICP step alone, on one prepared pair from the truth perturbed by 1 deg / 3 cm
    from lvlgpu.register import make_pose
    from lvlgpu.register.geometry import rotation_from_vector

    diag = cloud_diagonal(a)
    voxel, cell = diag / 350.0, diag / 70.0
    pa = prepare(a, has_pose=False, voxel_m=voxel, cell_m=cell, sample=3000, seed=0)
    pb = prepare(b, has_pose=False, voxel_m=voxel, cell_m=cell, sample=3000, seed=1)
    start = make_pose(rotation_from_vector([0.0, 0.01, np.radians(1.0)]), [0.03, -0.02, 0.01]) @ truth
    icp_rows = {"numpy": icp_numpy}
    if small_gicp_available():
        icp_rows["small_gicp"] = icp_small_gicp
    report["icp_only"] = {"source_points": len(pb.points), "target_points": len(pa.points)}
    for name, fn in icp_rows.items():
        med, times, res = _median_time(lambda: fn(pb.points, pa.target, start, max_dist_m=[cell, cell / 2],
                                                  inlier_m=2 * voxel), args.repeats)
        rot, shift = pose_error(res.pose, truth)
        report["icp_only"][name] = {"median_s": med, "all_s": times, "rot_err_deg": rot, "shift_err_m": shift,
                                    "rmse_m": res.rmse_m, "iterations": res.iterations}
    with open(args.json, "w") as fh:
        json.dump(report, fh, indent=2)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
