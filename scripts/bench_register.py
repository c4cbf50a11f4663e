"""Benchmark: `lvlgpu register` (the numpy ICP) on two 1 M-point clouds of the simulated room (partly overlapping: one sees x < 3.8 m, the other y > 1 m;
the second turned 30 deg and moved, no initial pose) vs Open3D's FPFH + RANSAC + point-to-plane
ICP pipeline on the same pair, in the same run; and our numpy ICP vs small_gicp on the same
prepared pair. Medians over repeats after one warm-up; errors against the known pose; JSON out.

    .venv/bin/python scripts/bench_register.py --json bench_register.json [--repeats 3] [--points 1000000]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default="bench_register.json")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--points", type=int, default=1_000_000)
    args = ap.parse_args()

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
