"""Benchmark: `lvlgpu planes` on the simulator's 1 M-point rotated room vs Open3D's
estimate_normals + detect_planar_patches on the same cloud, in the same run; also the edges vs
strips polygon methods, and the frame search's own time. Medians over repeats after one warm-up;
JSON out.

    .venv/bin/python scripts/bench_planes.py --json bench_planes.json [--repeats 3] [--points 1000000]
        [--room atlanta|default]

--room atlanta (default): the non-orthogonal room (walls at 90, 135, 101.5 degrees, a 30-degree
wing, a slanted panel) moved by a generic rigid transform (37 degrees about a skew axis, 12 m away);
--room default: the box room at yaw 23.5, tilt 3.2 degrees (the earlier figure).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time


def _median_time(fn, repeats: int):
    fn()  # warm-up
    times = []
    out = None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), times, out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default="bench_planes.json")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--room", choices=("atlanta", "default"), default="atlanta")
    args = ap.parse_args()

    from lvlgpu.config import LevelSettings
    from lvlgpu.io.planes import write_planes_outputs
    from lvlgpu.planes.extract import extract_planes
    from lvlgpu.sim import sample_room_cloud

    if args.room == "atlanta":
        from lvlgpu.sim.atlanta import rigid_move

        move = rigid_move((0.3, -0.5, 0.8), 37.0, (12.0, -3.0, 1.5))
        pts, cols, truth = sample_room_cloud(args.points, room="atlanta", noise_m=0.003, seed=3, move=move)
    else:
        pts, cols, truth = sample_room_cloud(args.points, yaw_deg=23.5, tilt_deg=3.2, noise_m=0.003, seed=7)
    report = {"points": len(pts), "repeats": args.repeats, "room": args.room,
              "true_planes": sum(1 for p in truth["planes"] if p["area_m2"] > 1.0)}
    root = tempfile.mkdtemp()
    runs = iter(range(1_000_000))

    def ours(polygons="edges"):
        res = extract_planes(pts, cols, settings=LevelSettings(polygons=polygons))
        # a new folder per run: an output folder is replaced whole, never written into twice
        write_planes_outputs(f"{root}/run-{next(runs)}", res, cloud_points=pts, cloud_colors=cols)
        return res

    med, times, res = _median_time(ours, args.repeats)
    report["lvlgpu_planes_s"] = {"median": med, "all": times, "stages": res.timings_s,
                                 "planes": len(res.planes)}
    from lvlgpu.levels.frame import find_frame

    med_f, times_f, frame = _median_time(lambda: find_frame(pts), args.repeats)
    report["frame_search_s"] = {"median": med_f, "all": times_f, "steps": frame.timings_s,
                                "families": len(frame.families)}
    for method in ("edges", "strips"):
        t = time.perf_counter()
        r = extract_planes(pts, cols, settings=LevelSettings(polygons=method))
        dt = time.perf_counter() - t
        report[f"polygons_{method}"] = {
            "vertices": int(sum(len(p.vertices_m) for p in r.planes)),
            "triangles": int(sum(len(p.triangles) for p in r.planes)),
            "mesh_area_over_element_area": sum(p.mesh_area_m2 for p in r.planes)
            / sum(p.record["area_m2"] for p in r.planes),
            "polygons_s": r.timings_s["polygons_s"], "extract_s": dt}
    try:
        import open3d as o3d
    except Exception as exc:  # noqa: BLE001 - any import failure (libusb) skips the baseline
        report["open3d"] = f"skipped: open3d does not import ({exc})"
    else:
        def baseline():
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
            return pc.detect_planar_patches()

        med_o3d, times_o3d, patches = _median_time(baseline, args.repeats)
        report["open3d_s"] = {"median": med_o3d, "all": times_o3d, "patches": len(patches)}
        report["ratio_lvlgpu_over_open3d"] = med / med_o3d
    with open(args.json, "w") as fh:
        json.dump(report, fh, indent=2)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
