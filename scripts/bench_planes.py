"""Benchmark: `lvlgpu planes` on the simulator's 1 M-point rotated room vs Open3D's
estimate_normals + detect_planar_patches on the same cloud, in the same run; also the edges vs
strips polygon methods, and the frame search's own time. Medians over repeats after one warm-up;
JSON out.

    .venv/bin/python scripts/bench_planes.py --json bench_planes.json [--repeats 3] [--points 1000000]
        [--room atlanta|default]

--room atlanta (default): the non-orthogonal room (walls at 90, 135, 101.5 degrees, a 30-degree
wing, a slanted panel) moved by a generic rigid transform (37 degrees about a skew axis, 12 m away);
--room default: the box room at yaw 23.5, tilt 3.2 degrees (the earlier figure).

    .venv/bin/python scripts/bench_planes.py --huge [--huge-points 100000000] [--dask-workers 2]
        [--json bench_planes_huge.json]

--huge: out of core. The box room (yaw 23.5, tilt 3.2, then moved 37 degrees about a skew axis and
12 m away) is written as binary PLY files to /tmp at 1 M, 10 M and --huge-points points (piece by
piece, never whole in memory), and `lvlgpu planes FILE -o OUT --no-report` runs on each in a fresh
process: its wall time, time per point, peak RSS (the child's ru_maxrss) and the true planes it
found (the simulator's truth: normal within 1 degree, offset within 2 cm) are printed and written as
JSON, with the time per point at the largest size over that at 10 M. --dask-workers K runs the largest
once more with --scheduler on a K-worker LocalCluster (worker processes; the peak RSS is the client's)
and compares the two planes.json byte for byte. The PLY files and outputs are deleted afterwards.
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


HUGE_MOVE = ((0.3, -0.5, 0.8), 37.0, (12.0, -3.0, 1.5))


def _write_room_ply(path: str, n: int, *, piece: int = 4_000_000) -> dict:
    """The moved box room as a binary PLY of n points, written piece by piece (independent samples
    of the same surfaces); returns the simulator's truth."""
    import numpy as np

    from lvlgpu.sim import sample_room_cloud
    from lvlgpu.sim.atlanta import rigid_move

    move = rigid_move(*HUGE_MOVE)
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    header = ("ply\nformat binary_little_endian 1.0\ncomment lvlgpu bench_planes --huge\n"
              f"element vertex {n}\n" + "".join(f"property float {c}\n" for c in "xyz")
              + "".join(f"property uchar {c}\n" for c in ("red", "green", "blue")) + "end_header\n")
    truth = None
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        for i, at in enumerate(range(0, n, piece)):
            m = min(piece, n - at)
            pts, cols, truth = sample_room_cloud(m, yaw_deg=23.5, tilt_deg=3.2, noise_m=0.003, seed=1000 + i,
                                                 move=move)
            rec = np.empty(m, dt)
            for k, c in enumerate("xyz"):
                rec[c] = pts[:, k]
            for k, c in enumerate(("red", "green", "blue")):
                rec[c] = cols[:, k]
            rec.tofile(fh)
            del pts, cols, rec
    return truth


# the child's own peak: VmHWM (ru_maxrss would carry the parent's peak across fork + exec)
_CHILD = """
import json, os, sys, time
from lvlgpu.cli.main import main
t, c = time.perf_counter(), os.times()
rc = main(sys.argv[1:])
c2 = os.times()
hwm = [ln for ln in open("/proc/self/status") if ln.startswith("VmHWM")][0].split()[1]
print(json.dumps({"rc": rc, "wall_s": time.perf_counter() - t,
                  "cpu_s": (c2.user - c.user) + (c2.system - c.system), "peak_rss_mb": int(hwm) / 1024}))
"""


def _planes_child(argv: list[str]) -> dict:
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _CHILD, *argv], capture_output=True, text=True, check=False)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
    if not lines:
        raise SystemExit(f"lvlgpu {' '.join(argv)} failed:\n{out.stderr[-2000:]}")
    return json.loads(lines[-1])


def _true_planes_found(planes: list[dict], truth: dict) -> tuple[int, int]:
    import math

    import numpy as np

    big = [t for t in truth["planes"] if t["area_m2"] > 1.0]
    found = 0
    for t in big:
        n_t = np.asarray(t["normal"])
        for p in planes:
            n = np.asarray(p["normal"])
            ang = math.degrees(math.acos(min(1.0, abs(float(n @ n_t)))))
            if ang <= 1.0 and abs(float(np.sign(n @ n_t)) * p["offset_m"] - t["offset_m"]) <= 0.02:
                found += 1
                break
    return found, len(big)


def huge(args) -> None:
    import os
    import shutil

    root = tempfile.mkdtemp(prefix="lvlgpu-huge-", dir="/tmp")
    report = {"room": "box, yaw 23.5, tilt 3.2, moved 37 deg about (0.3, -0.5, 0.8) and by (12, -3, 1.5) m",
              "load_average_start": os.getloadavg(), "runs": {}}
    try:
        sizes = [1_000_000, 10_000_000, args.huge_points]
        for n in sizes:
            ply = f"{root}/room-{n}.ply"
            t = time.perf_counter()
            if n == sizes[-1] and args.huge_ply:  # written beforehand by _write_room_ply (same room)
                ply, truth = args.huge_ply, _write_room_ply(f"{root}/truth.ply", 1000)
            else:
                truth = _write_room_ply(ply, n)
            made = time.perf_counter() - t
            out = f"{root}/out-{n}"
            run = _planes_child(["planes", ply, "-o", out, "--no-report"])
            planes = json.loads(open(f"{out}/planes.json").read())["planes"]
            found, true = _true_planes_found(planes, truth)
            run.update(points=n, file_mb=os.path.getsize(ply) / 1e6, write_ply_s=made, planes=len(planes),
                       true_planes_found=found, true_planes=true, us_per_point=run["wall_s"] / n * 1e6,
                       cpu_us_per_point=run["cpu_s"] / n * 1e6, load_average=os.getloadavg())
            if n == sizes[-1] and args.dask_workers:
                run["dask"] = _dask_run(ply, f"{root}/dask-{n}", args.dask_workers, f"{out}/planes.json")
            report["runs"][str(n)] = run
            print(json.dumps({str(n): run}), flush=True)
            if n != sizes[-1] and os.path.exists(ply):
                os.remove(ply)
            shutil.rmtree(out, ignore_errors=True)
        big, ten = report["runs"][str(sizes[-1])], report["runs"][str(sizes[1])]
        report["time_per_point_ratio_largest_over_10M"] = big["us_per_point"] / ten["us_per_point"]
        report["cpu_per_point_ratio_largest_over_10M"] = big["cpu_us_per_point"] / ten["cpu_us_per_point"]
    finally:
        shutil.rmtree(root, ignore_errors=True)  # the PLY files and outputs (not a --huge-ply)
    with open(args.json, "w") as fh:
        json.dump(report, fh, indent=2)
    print(json.dumps(report, indent=2))


def _dask_run(ply: str, out: str, workers: int, local_json: str) -> dict:
    from distributed import LocalCluster

    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        run = _planes_child(["planes", ply, "-o", out, "--no-report", "--scheduler", cluster.scheduler_address])
    run["planes_json_identical"] = open(f"{out}/planes.json", "rb").read() == open(local_json, "rb").read()
    run["workers"] = workers
    return run


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--room", choices=("atlanta", "default"), default="atlanta")
    ap.add_argument("--huge", action="store_true", help="out of core: 1 M, 10 M and --huge-points from PLY files")
    ap.add_argument("--huge-points", type=int, default=100_000_000)
    ap.add_argument("--dask-workers", type=int, default=0)
    ap.add_argument("--huge-ply", help="the largest cloud already written (by _write_room_ply; kept)")
    args = ap.parse_args()
    if args.huge:
        args.json = args.json or "bench_planes_huge.json"
        huge(args)
        return
    args.json = args.json or "bench_planes.json"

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
