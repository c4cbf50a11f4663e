"""The PCL room pair (../shared/data/real/pcl/room_scan1.pcd, room_scan2.pcd) as bare clouds.

Prints, as JSON: `lvlgpu register`'s matrix (scan2 into scan1's frame), RMSE and overlap; how far it
is from the Open3D FPFH-RANSAC reference in tests/test_register.py; and where a plain ICP started
from PCL's tutorial guess (0.6931 rad about z, t = (1.79387, 0.720047, 0)) ends up, for our
point-to-plane ICP and, where installed, Open3D's point-to-point ICP.

    .venv/bin/python scripts/pcl_room_pair.py [--json pcl_room_pair.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "pcl"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default=None)
    ap.add_argument("--data", default=str(REAL))
    args = ap.parse_args()

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_register import PCL_REFERENCE

    from lvlgpu.io.clouds import read_cloud
    from lvlgpu.register import make_pose, pose_error, register_clouds
    from lvlgpu.register.geometry import rotation_from_vector, voxel_downsample
    from lvlgpu.register.icp import Target, evaluate, icp_numpy

    a = read_cloud(Path(args.data) / "room_scan1.pcd").points.astype(np.float64)
    b = read_cloud(Path(args.data) / "room_scan2.pcd").points.astype(np.float64)
    t = time.perf_counter()
    reg = register_clouds([a, b])
    wall = time.perf_counter() - t
    m = reg.poses[1]
    rot, shift = pose_error(m, PCL_REFERENCE)
    report = {"matrix": np.round(m, 6).tolist(), "rmse_m": reg.rmse_m[1], "overlap": reg.overlap[1],
              "wall_s": wall, "vs_reference": {"rot_deg": rot, "shift_m": shift},
              "yaw_deg": math.degrees(math.atan2(m[1, 0], m[0, 0]))}
    guess = make_pose(rotation_from_vector([0.0, 0.0, 0.6931]), [1.79387, 0.720047, 0.0])
    pa, pb = voxel_downsample(a, 0.1), voxel_downsample(b, 0.1)
    target = Target.build(pa, normal_voxel_m=0.3)
    plain = icp_numpy(pb, target, guess, max_dist_m=[1.0], inlier_m=0.2, iterations=100)
    report["plain_icp_from_tutorial_guess"] = {
        "ours_point_to_plane": {"rot_from_reference_deg": pose_error(plain.pose, PCL_REFERENCE)[0],
                                "shift_from_reference_m": pose_error(plain.pose, PCL_REFERENCE)[1]}}
    try:
        import open3d as o3d
    except ImportError:
        pass
    else:
        def cloud(x):
            p = o3d.geometry.PointCloud()
            p.points = o3d.utility.Vector3dVector(x)
            return p

        res = o3d.pipelines.registration.registration_icp(
            cloud(pb), cloud(pa), 1.0, guess, o3d.pipelines.registration.TransformationEstimationPointToPoint(),
            o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=100))
        pose = np.asarray(res.transformation)
        report["plain_icp_from_tutorial_guess"]["open3d_point_to_point"] = {
            "rot_from_reference_deg": pose_error(pose, PCL_REFERENCE)[0],
            "shift_from_reference_m": pose_error(pose, PCL_REFERENCE)[1]}
    ref_eval = evaluate(voxel_downsample(b, 0.05), Target.build(voxel_downsample(a, 0.05), normal_voxel_m=0.3),
                        PCL_REFERENCE, 0.2, 0.1)
    ours_eval = evaluate(voxel_downsample(b, 0.05), Target.build(voxel_downsample(a, 0.05), normal_voxel_m=0.3),
                         m, 0.2, 0.1)
    report["same_measure_5cm"] = {"ours": {"rmse_m": ours_eval.rmse_m, "overlap": ours_eval.overlap},
                                  "reference": {"rmse_m": ref_eval.rmse_m, "overlap": ref_eval.overlap}}
    text = json.dumps(report, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")


if __name__ == "__main__":
    main()
