"""Benchmark: `lvlgpu planes` on the simulator's 1 M-point rotated room vs Open3D's
estimate_normals + detect_planar_patches on the same cloud, in the same run; also the edges vs
strips polygon methods, and the frame search's own time. Medians over repeats after one warm-up;
JSON out.

    .venv/bin/python scripts/bench_planes.py --json bench_planes.json [--repeats 3] [--points 1000000]
        [--room atlanta|default|box]
    .venv/bin/python scripts/bench_planes.py --cli [--compare REV] --room box [--repeats 4]

--room atlanta (default): the non-orthogonal room (walls at 90, 135, 101.5 degrees, a 30-degree
wing, a slanted panel) moved by a generic rigid transform (37 degrees about a skew axis, 12 m away);
--room default: the box room at yaw 23.5, tilt 3.2 degrees (the earlier figure);
--room box: the furnished box room as `lvlgpu simulate --cloud FILE --points N --yaw 23 --tilt 4`
writes it (no noise).

--cli times the whole `lvlgpu planes CLOUD -o DIR` (a fresh process: start-up, read, frame search,
levels, elements, writes, report.html) against Open3D's estimate_normals + detect_planar_patches
on the same cloud (a fresh process too, warmed up on a small cloud first; reading the file is not
timed), interleaved in ABBA order, the first round a warm-up; the stage timings of each run's
summary.json are kept (their medians in the JSON). --compare REV (implies --cli) also runs the
CLI of another revision (a temporary `git worktree add`, the same environment, only PYTHONPATH
differs) in the same rounds: the JSON gets the per-round ratios ours / REV (median, range) and
both trees' start-up (`lvlgpu --version`).

    .venv/bin/python scripts/bench_planes.py --turntable [--repeats 5] [--json bench_planes_turntable.json]

--turntable: the planes of the simulated turntable's scan (sim.turntable.turntable_lines: the
turntable preset's 320 steps, a box on the table, the table frame, in metres) at the object
defaults `lvlgpu run` takes there (planes.scale.object_defaults: qD 1 mm, 1 cm^2), in this
process: the median of --repeats after a warm-up, with the cores this process may use, the
machine's load, and what was found (the table top's tilt and area, the planes).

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
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

OPEN3D_CHILD = r"""
import json, sys, time
import numpy as np
import open3d as o3d
from lvlgpu.io.clouds import read_cloud

def patches(pts):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
    return pc.detect_planar_patches()

pts = read_cloud(sys.argv[1]).points.astype(np.float64)
patches(pts[:: max(1, len(pts) // 20000)])  # warm-up: Open3D's first call sets up its pools
t0 = time.perf_counter()
found = patches(pts)
print(json.dumps({"wall_s": time.perf_counter() - t0, "patches": len(found)}))
"""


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


def turntable_main(args) -> int:
    """--turntable: see the module's docstring."""
    import math

    from bench_compare import load

    from lvlgpu.config import LevelSettings
    from lvlgpu.planes.extract import extract_planes
    from lvlgpu.planes.scale import level_settings, object_defaults
    from lvlgpu.sim.turntable import TurntableScene, turntable_config, turntable_lines

    config = turntable_config()
    radius = config.scan.working_radius_m or config.calibration.working_radius_m
    qd, area = object_defaults(radius_m=radius)
    scene = TurntableScene(objects=("box",), box_xy_m=(0.02, -0.01), box_size_m=(0.07, 0.05, 0.04), box_yaw_deg=20.0)
    lines = turntable_lines(config, scene, seed=0)
    # what `lvlgpu run` takes there (up z, the cloud's floor under qD, the bending test), and the
    # same qD and least area alone (the frame searched, no floor, no bending), timed alternately
    settings = level_settings(radius_m=radius)
    plain = LevelSettings(qd_m=qd, min_area_m2=area)
    run = lambda: extract_planes(lines.points, settings=settings, scan=(lines.frame, lines.row))  # noqa: E731
    run_plain = lambda: extract_planes(lines.points, settings=plain, scan=(lines.frame, lines.row))  # noqa: E731
    machine = load()
    median_plain, times_plain, _ = _median_time(run_plain, args.repeats)
    median, times, result = _median_time(run, args.repeats)
    median_plain2, times_plain2, _ = _median_time(run_plain, args.repeats)
    times_plain = times_plain + times_plain2
    median_plain = statistics.median(times_plain)
    top = [r for r in result.records if abs(r["normal"][2]) > math.cos(math.radians(0.2)) and abs(r["offset_m"]) < qd]
    disc = math.pi * scene.table_radius_m ** 2 - scene.box_size_m[0] * scene.box_size_m[1]
    report = {"points": int(len(lines.points)), "qd_m": qd, "min_area_m2": area, "median_s": median,
              "times_s": [round(t, 4) for t in times], "cores": len(os.sched_getaffinity(0)),
              "given_qd_median_s": median_plain, "given_qd_times_s": [round(t, 4) for t in times_plain],
              "ratio_to_given_qd": median / median_plain, "scale": result.scale,
              "machine_start": machine, "machine_end": load(), "planes": len(result.records),
              "table_top_m2": [r["area_m2"] for r in top], "visible_disc_m2": disc,
              "stages_s": {k: round(v, 4) for k, v in result.timings_s.items()},
              "when": time.strftime("%Y-%m-%d %H:%M:%S")}
    print(f"turntable planes: {len(lines.points)} points, qD {qd * 1e3:.2g} mm, {len(result.records)} planes, "
          f"median {median:.3f} s ({', '.join(f'{t:.3f}' for t in times)}; the given qD alone {median_plain:.3f} s, "
          f"ratio {median / median_plain:.3f}) on {report['cores']} cores; table top "
          f"{[round(a * 1e4, 1) for a in report['table_top_m2']]} cm^2 of a visible {disc * 1e4:.1f}")
    with open(args.json, "w") as fh:
        json.dump(report, fh, indent=2)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--room", choices=("atlanta", "default", "box"), default="atlanta")
    ap.add_argument("--cli", action="store_true",
                    help="time the whole `lvlgpu planes` CLI against Open3D, in fresh processes")
    ap.add_argument("--compare", default=None, metavar="REV",
                    help="with --cli: also the CLI of this git revision, interleaved; ratios in the JSON")
    ap.add_argument("--turntable", action="store_true", help="the turntable's planes at the object defaults")
    ap.add_argument("--huge", action="store_true", help="out of core: 1 M, 10 M and --huge-points from PLY files")
    ap.add_argument("--huge-points", type=int, default=100_000_000)
    ap.add_argument("--dask-workers", type=int, default=0)
    ap.add_argument("--huge-ply", help="the largest cloud already written (by _write_room_ply; kept)")
    args = ap.parse_args()
    if args.turntable:
        args.json = args.json or "bench_planes_turntable.json"
        return turntable_main(args)
    if args.huge:
        args.json = args.json or "bench_planes_huge.json"
        huge(args)
        return 0
    args.json = args.json or "bench_planes.json"
    if args.cli or args.compare:
        return cli_main(args)

    from lvlgpu.config import LevelSettings
    from lvlgpu.io.planes import write_planes_outputs
    from lvlgpu.planes.extract import extract_planes
    from lvlgpu.sim import sample_room_cloud

    if args.room == "atlanta":
        from lvlgpu.sim.atlanta import rigid_move

        move = rigid_move((0.3, -0.5, 0.8), 37.0, (12.0, -3.0, 1.5))
        pts, cols, truth = sample_room_cloud(args.points, room="atlanta", noise_m=0.003, seed=3, move=move)
    elif args.room == "box":
        pts, cols, truth = box_room(args.points)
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
    return 0


def box_room(n: int):
    """The furnished box room as `lvlgpu simulate --cloud F --points N --yaw 23 --tilt 4` writes it."""
    from lvlgpu.sim import sample_room_cloud

    return sample_room_cloud(n, yaw_deg=23.0, tilt_deg=4.0, noise_m=0.0, seed=0)


def _planes_cli(src, cloud: Path, out: Path) -> dict:
    """One `lvlgpu planes` in a fresh process of the tree ``src`` (None: ours): its wall time as
    seen from here (start-up included) and its summary.json's stage timings."""
    import resource

    from bench_compare import child_env

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "lvlgpu.cli.main", "-q", "planes", str(cloud), "-o", str(out)],
                   check=True, capture_output=True, env=child_env(src))
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    summary = json.loads((out / "summary.json").read_text())
    return {"wall_s": wall, "cpu_s": cpu, "stages": summary.get("timings_s", {}),
            "planes": summary.get("planes")}


def _open3d(cloud: Path) -> dict:
    from bench_compare import child_env

    res = subprocess.run([sys.executable, "-c", OPEN3D_CHILD, str(cloud)], check=True,
                         capture_output=True, text=True, env=child_env(None))
    return json.loads(res.stdout.strip().splitlines()[-1])


def _summarise(runs: list) -> dict:
    walls = [r["wall_s"] for r in runs]
    out = {"median_s": statistics.median(walls), "walls_s": [round(w, 3) for w in walls]}
    if "cpu_s" in runs[0]:
        out["cpu_median_s"] = statistics.median(r["cpu_s"] for r in runs)
    if "stages" in runs[0]:
        keys = sorted({k for r in runs for k, v in r["stages"].items() if isinstance(v, (int, float))})
        out["stages_median_s"] = {k: round(statistics.median(r["stages"].get(k, 0.0) for r in runs), 4)
                                  for k in keys}
        out["planes"] = runs[0]["planes"]
    else:
        out["patches"] = runs[0].get("patches")
    return out


def cli_main(args) -> int:
    """--cli / --compare: see the module's docstring."""
    from bench_compare import compare_tree, head_commit, load, our_src, ratios, startup

    from lvlgpu.io.clouds import write_cloud

    report = {"points": args.points, "room": args.room, "repeats": args.repeats, "machine_start": load(),
              "trees": {"ours": {"commit": head_commit(), "src": str(our_src())}}}
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as stack:
        tmp = Path(tmp)
        trees = {"ours": None}
        if args.compare:
            src, commit = stack.enter_context(compare_tree(args.compare, tmp))
            trees["compare"] = src
            report["trees"]["compare"] = {"rev": args.compare, "commit": commit}
        import compileall  # bytecode written once, as an install has it (see bench_cloud.compile_bytecode)

        for src in [our_src() / "lvlgpu"] + [s for s in trees.values() if s is not None]:
            compileall.compile_dir(str(src), quiet=1)
        if args.room == "box":
            pts, cols, _ = box_room(args.points)
        elif args.room == "atlanta":
            from lvlgpu.sim import sample_room_cloud
            from lvlgpu.sim.atlanta import rigid_move

            move = rigid_move((0.3, -0.5, 0.8), 37.0, (12.0, -3.0, 1.5))
            pts, cols, _ = sample_room_cloud(args.points, room="atlanta", noise_m=0.003, seed=3, move=move)
        else:
            from lvlgpu.sim import sample_room_cloud

            pts, cols, _ = sample_room_cloud(args.points, yaw_deg=23.5, tilt_deg=3.2, noise_m=0.003, seed=7)
        cloud = tmp / "room.ply"
        write_cloud(cloud, pts, cols)
        del pts, cols
        report["startup_version"] = startup(trees, max(args.repeats, 4))
        kinds = list(trees) + ["open3d"]
        runs = {k: [] for k in kinds}
        n = 0
        for r in range(args.repeats + 1):
            for kind in (kinds if r % 2 == 0 else kinds[::-1]):
                n += 1
                res = _open3d(cloud) if kind == "open3d" else _planes_cli(trees[kind], cloud, tmp / f"out-{n}")
                runs[kind].append(res)
                print(f"round {r} {kind}: {res['wall_s']:.2f} s", flush=True)
    timed = {k: v[1:] for k, v in runs.items()}  # the first round warms the page cache
    for kind in kinds:
        report[kind] = {**_summarise(timed[kind]), "warmup_wall_s": runs[kind][0]["wall_s"]}
    ours = [r["wall_s"] for r in timed["ours"]]
    o3d_walls = [r["wall_s"] for r in timed["open3d"]]
    report["ours_over_open3d"] = ratios(ours, o3d_walls)
    stages = report["ours"].get("stages_median_s", {})
    if "report_s" in stages:
        report["report_share_of_ours"] = stages["report_s"] / report["ours"]["median_s"]
    line = (f"lvlgpu planes {report['ours']['median_s']:.2f} s, Open3D normals + patches "
            f"{report['open3d']['median_s']:.2f} s: {report['ours_over_open3d']['median']:.3f}x per round "
            f"({report['ours_over_open3d']['min']:.3f}-{report['ours_over_open3d']['max']:.3f})")
    if args.compare:
        report["ours_over_compare"] = ratios(ours, [r["wall_s"] for r in timed["compare"]])
        # CPU seconds of the whole process (all threads): the work, steadier on a busy machine
        report["ours_over_compare_cpu"] = ratios([r["cpu_s"] for r in timed["ours"]],
                                                 [r["cpu_s"] for r in timed["compare"]])
        rc = report["ours_over_compare"]
        line += (f"; {args.compare} {report['compare']['median_s']:.2f} s: ours / theirs {rc['median']:.3f} "
                 f"per round ({rc['min']:.3f}-{rc['max']:.3f})")
    print(line)
    if args.compare:
        rc = report["ours_over_compare_cpu"]
        print(f"CPU seconds ours / theirs {rc['median']:.3f} per round ({rc['min']:.3f}-{rc['max']:.3f})")
    print("stages (ours, medians): " + ", ".join(f"{k} {v:.3f}" for k, v in stages.items()))
    report["machine_end"] = load()
    report["when"] = time.strftime("%Y-%m-%d %H:%M:%S")
    with open(args.json, "w") as fh:
        json.dump(report, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
