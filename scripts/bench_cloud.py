"""Benchmark ``lvlgpu cloud`` against decoding alone and a plain per-frame numpy + OpenCV loop.

Each measurement runs in a fresh Python process (so peak memory is its own), the three kinds
interleaved, repeated; the median wall time is reported with the first (warm-up) round excluded.
The bytecode of lvlgpu (and of --before's tree) is compiled once before timing, as an install
would have it (compile time apart). Writes JSON.

    python scripts/bench_cloud.py [--scanset DIR] [--repeats 3] [--json bench_cloud.json] [--paper]
                                  [--compare REV | --before OLD/src] [--walls-only]
                                  [--backends numpy,torch,jax]
    python scripts/bench_cloud.py --calibrated [--scanset REALISTIC_DIR] [--json FILE]
    python scripts/bench_cloud.py --turntable [--scanset TURNTABLE_DIR] [--json FILE]

--turntable: the simulated hobby turntable (presets/turntable-scanner.toml, 640x480, 320 steps)
through `lvlgpu cloud` as a turntable and, on the very same frames, as a head (the table's axis
passed as a head axis: the workaround before the turntable mount), fresh processes interleaved;
plus lvlgpu.bench.turntable's in-process figures (frames from disk and in memory).

--compare REV times `lvlgpu cloud` of another revision in the same run: REV is checked out with
`git worktree add` under the temporary folder and run by the same interpreter and environment
(only PYTHONPATH differs), interleaved with ours; the JSON gets the per-round ratios
ours / REV (median and range), both trees' start-up (`lvlgpu --version`) and the lvlgpu modules
each imports. --walls-only skips the plain loop, the engine, compute and shift figures and the
90-step scan (decode, cloud and the compared cloud only: the quick regression check).

Without --scanset the simulator's default scan (648x486, 180 steps) is rendered to a temporary
folder, plus a 90-step one to show that memory does not grow with K. --paper adds a 12-frame scan
at the paper's resolution (presets/paper-scanner.toml with steps = 12, 2590x1942).

Besides the three wall times, each scan gets (in its own processes, medians of the rounds after
the first): the engine's own figures ("engine": decoding seconds summed over the decode threads,
the main thread's wait for frames, the share of decoding hidden behind compute), the compute
per frame beyond decoding ("compute": scan_to_cloud on frames already decoded into memory,
wall / K) and the shift per pair ("shift": estimate_shifts on the grey match crops of the
pairs vs OpenCV's windowed matchTemplate + minMaxLoc per pair, the same pairs in the same
process; the grey images of both are made beforehand, the crop's time is given apart).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHILD = r"""
import json, os, resource, sys, time
mode, root, out = sys.argv[1], sys.argv[2], sys.argv[3]
t0 = time.perf_counter()
if mode == "decode":
    from lvlgpu.io.scanset import ScanSet
    scan = ScanSet(root)
    for k in range(len(scan)):
        scan.read_frame(k)
elif mode == "cloud":
    from lvlgpu.cli.main import main
    rc = main(["-q", "cloud", root, "-o", out])
    assert rc == 0, rc
elif mode == "cloud_calibrated":
    from lvlgpu.cli.main import main
    rc = main(["-q", "cloud", root, "-o", out, "--calibration", root + ".truth/calibration.toml"])
    assert rc == 0, rc
elif mode == "modules":  # what `lvlgpu cloud` imports, in a process of its own
    from lvlgpu.cli.main import main
    rc = main(["-q", "cloud", root, "-o", out])
    assert rc == 0, rc
elif mode == "cloud_head_twin":  # the turntable's frames as a head scan (bench_cloud --turntable)
    from lvlgpu.cli.main import main
    rc = main(["-q", "cloud", root + "-head", "-o", out])
    assert rc == 0, rc
elif mode == "loop":
    sys.path.insert(0, sys.argv[4])
    from bench_cloud import plain_loop
    plain_loop(root, out)
extra = {}
if mode in ("engine", "compute", "shift", "compute_calibrated"):
    sys.path.insert(0, sys.argv[4])
    import bench_cloud
    extra = getattr(bench_cloud, mode + "_figures")(root)
wall = time.perf_counter() - t0
try:  # VmHWM starts afresh at exec; ru_maxrss would inherit the (large) parent's peak
    with open("/proc/self/status") as fh:
        peak = next(int(ln.split()[1]) for ln in fh if ln.startswith("VmHWM:")) / 1024
except (OSError, StopIteration):
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
mods = sorted(m for m in sys.modules if m == "lvlgpu" or m.startswith("lvlgpu."))
extra["lvlgpu_modules"] = len(mods)
extra["modules"] = len(sys.modules)
extra["cpu_s"] = sum(os.times()[:2])  # user + system of all threads: the work, whatever the load
print(json.dumps({"wall_s": wall, "peak_rss_mib": peak, **extra}))
"""


def backend_figures(root: str, names: list[str], runs: int = 3) -> dict:
    """scan_to_cloud on each backend in this process: first run (jax compiles there), later runs,
    and the agreement with numpy (same frame/row of every point, max point and colour difference)."""
    import numpy as np

    from lvlgpu.config import CloudSettings
    from lvlgpu.io.scanset import ScanSet
    from lvlgpu.rangefinder import scan_to_cloud

    scan = ScanSet(root)
    ref = scan_to_cloud(scan)
    out = {}
    for name in names:
        walls = []
        for _ in range(runs):
            t0 = time.perf_counter()
            res = scan_to_cloud(scan, CloudSettings(backend=name))
            walls.append(time.perf_counter() - t0)
        same = bool(np.array_equal(res.extra["frame"], ref.extra["frame"])
                    and np.array_equal(res.extra["row"], ref.extra["row"]))
        out[name] = {"first_s": walls[0], "later_s": walls[1:], "points": int(len(res.points)),
                     "same_rows_as_numpy": same,
                     "max_point_diff_m": float(np.abs(res.points - ref.points).max()) if same else None,
                     "max_colour_diff": int(np.abs(res.colors.astype(int) - ref.colors).max()) if same else None,
                     "reliable_pairs": int(res.shifts.reliable.sum()),
                     "timings": {k: round(float(v), 3) for k, v in res.stats["timings"].items()}}
        print(f"backend {name}: first {walls[0]:.2f} s, later {', '.join(f'{w:.2f}' for w in walls[1:])} s, "
              f"same rows {same}")
    return out


def engine_figures(root: str) -> dict:
    """scan_to_cloud's own stage timings: decode (thread seconds), decode_wait, overlap."""
    from lvlgpu.io.scanset import ScanSet
    from lvlgpu.rangefinder import scan_to_cloud

    t = scan_to_cloud(ScanSet(root)).stats["timings"]
    return {k: round(float(v), 4) for k, v in t.items()}


def compute_calibrated_figures(root: str) -> dict:
    """compute_figures through the scan set's true calibration (the truth folder's
    calibration.toml of a simulated realistic device)."""
    from lvlgpu.config import CloudSettings, load_calibration

    cal = load_calibration(root + ".truth/calibration.toml")
    return compute_figures(root, CloudSettings(calibration=cal))


def in_memory_scanset(root: str):
    """The scan set with every frame decoded once, up front: timed runs then measure compute,
    not PNG decoding."""
    from lvlgpu.io.scanset import ScanSet

    scan = ScanSet(root)
    frames = [scan.read_frame(k) for k in range(len(scan))]

    class InMemory(ScanSet):
        def read_frame(self, k):
            return frames[k]

    return InMemory(root)


def compute_figures(root: str, settings=None) -> dict:
    """Per-frame compute beyond decoding: scan_to_cloud on frames decoded into memory first."""
    import numpy as np

    from lvlgpu.rangefinder import scan_to_cloud

    mem = in_memory_scanset(root)
    walls = []
    for _ in range(3):
        t0 = time.perf_counter()
        res = scan_to_cloud(mem, settings)
        walls.append(time.perf_counter() - t0)
    return {"compute_per_frame_ms": 1e3 * float(np.median(walls)) / len(mem),
            "compute_walls_s": [round(w, 3) for w in walls], "points": int(len(res.points))}


def shift_figures(root: str) -> dict:
    """estimate_shifts per pair (grey match crops, as the pipeline) vs matchTemplate per pair."""
    import cv2
    import numpy as np

    from lvlgpu.io.scanset import ScanSet
    from lvlgpu.rangefinder.shift import (estimate_shifts, match_crop, match_geometry, shift_grey,
                                          standard_shift)

    scan = ScanSet(root)
    n = min(len(scan), 12)
    frames = np.stack([scan.read_frame(k) for k in range(n)])
    cfg = scan.config
    h, w = scan.shape
    ex = standard_shift(cfg.camera.f_px, len(scan))
    g = match_geometry((h, w), expected_dx=ex)
    crop = match_crop(g, (h, w))
    color = cfg.laser.color
    full = shift_grey(frames, laser_color=color)
    wy, wx, wh, ww = g.window

    grey = shift_grey(frames, laser_color=color, crop=crop)  # both sides get their grey ready

    def ours():
        return estimate_shifts(grey, expected_dx=ex, cyclic=False, frame_shape=(h, w), f_px=cfg.camera.f_px)

    def opencv():
        out = []
        for k in range(n - 1):
            surf = cv2.matchTemplate(full[k + 1, wy:wy + wh, wx:wx + ww],
                                     full[k, g.ty:g.ty + g.th, g.tx:g.tx + g.tw], cv2.TM_CCOEFF_NORMED)
            out.append(cv2.minMaxLoc(surf)[3][0] + g.ex - g.sx)
        return np.array(out, float)

    t_ours, t_cv = [], []
    for _ in range(4):  # interleaved; the first is a warm-up
        t0 = time.perf_counter()
        sh = ours()
        t1 = time.perf_counter()
        base = opencv()
        t2 = time.perf_counter()
        t_ours.append(t1 - t0)
        t_cv.append(t2 - t1)
    t_grey = []
    for _ in range(3):
        t0 = time.perf_counter()
        shift_grey(frames, laser_color=color, crop=crop)
        t_grey.append(time.perf_counter() - t0)
    pairs = n - 1
    return {"grey_crop_ms_per_frame": 1e3 * float(np.median(t_grey)) / n,"shift_ms_per_pair": 1e3 * float(np.median(t_ours[1:])) / pairs,
            "matchtemplate_ms_per_pair": 1e3 * float(np.median(t_cv[1:])) / pairs,
            "pairs": pairs, "reliable": int(sh.reliable.sum()),
            "max_abs_dx_diff_px": float(np.max(np.abs(np.round(sh.measured_dx) - base)))}


def plain_loop(root: str, out: str) -> None:
    """The baseline: one frame at a time, the same algorithm without batching or prefetch.

    Per frame: decode the next frame (each frame is decoded once), find the laser, match the pair with
    cv2.matchTemplate(TM_CCOEFF_NORMED), triangulate, colour by reprojection, then write.
    """
    import math

    import cv2
    import numpy as np

    from lvlgpu.io.clouds import write_cloud
    from lvlgpu.io.scanset import ScanSet
    from lvlgpu.rangefinder.colour import colour_by_reprojection
    from lvlgpu.rangefinder.laser import detect_laser
    from lvlgpu.rangefinder.shift import match_geometry, shift_grey, standard_shift
    from lvlgpu.rangefinder.triangulate import triangulate

    scan = ScanSet(root)
    cfg = scan.config
    k_total = len(scan)
    f_px, cx, cy = cfg.camera.f_px, cfg.camera.cx, cfg.camera.cy
    expected = standard_shift(f_px, k_total)
    angles = scan.angles_rad()
    g = match_geometry(scan.shape, expected_dx=expected)
    wy, wx, wh, ww = g.window
    pts_all, col_all = [], []
    first = nxt = scan.read_frame(0)
    for k in range(k_total):
        frame = nxt
        nxt = first if k + 1 == k_total else scan.read_frame(k + 1)
        line = detect_laser(frame[None], color=cfg.laser.color)
        ga, gb = shift_grey(np.stack([frame, nxt]), laser_color=cfg.laser.color)
        surf = cv2.matchTemplate(gb[wy:wy + wh, wx:wx + ww], ga[g.ty:g.ty + g.th, g.tx:g.tx + g.tw],
                                 cv2.TM_CCOEFF_NORMED)
        _, peak, _, (ox, oy) = cv2.minMaxLoc(surf)
        dx = g.ex - g.sx + ox if peak > 0.5 else expected
        pts = triangulate(line.u, angles_rad=angles[k:k + 1], f_px=f_px, cx=cx, cy=cy,
                          baseline_m=cfg.laser.baseline_m, position_m=cfg.scan.position_m)[0]
        ok = np.isfinite(pts).all(axis=1)
        pts = pts[ok].astype(np.float32)
        cols = colour_by_reprojection(nxt[None], np.zeros(len(pts), np.int32), pts,
                                      next_angles_rad=np.array([angles[k] + math.atan(dx / f_px)]),
                                      f_px=f_px, cx=cx, cy=cy, position_m=cfg.scan.position_m)
        pts_all.append(pts)
        col_all.append(cols)
    write_cloud(out, np.concatenate(pts_all), np.concatenate(col_all))


COMPARE_SRC: Path | None = None  # --compare / --before: another lvlgpu source tree, "cloud_compare"


def compile_bytecode(folders) -> None:
    """Write the bytecode of the timed source trees once, before any timing.

    A pip install compiles it; an editable tree is compiled on first import, except where
    PYTHONDONTWRITEBYTECODE is set (as on this project's machines), where every timed process
    would compile every module of ours again (about 0.1 s of start-up). compileall writes the
    cache files whatever that variable says, and imports read them.
    """
    import compileall

    for folder in folders:
        compileall.compile_dir(str(folder), quiet=1)


def _run(mode: str, root: Path, out: Path) -> dict:
    from bench_compare import child_env

    env = child_env(None)  # our tree, explicitly: the same way as the compared one
    if mode == "cloud_compare":
        env = child_env(COMPARE_SRC)
        mode = "cloud"
    res = subprocess.run([sys.executable, "-c", CHILD, mode, str(root), str(out), str(Path(__file__).parent)],
                         check=True, capture_output=True, text=True, env=env)
    return json.loads(res.stdout.strip().splitlines()[-1])


def measure_all(modes, root: Path, out: Path, repeats: int) -> dict:
    """Runs the modes interleaved, in ABBA order (a, b, c, c, b, a, a, b, c, ...), so a busy
    machine slows all alike and a drift in its load favours none."""
    runs = {m: [] for m in modes}
    for r in range(repeats + 1):
        for m in (modes if r % 2 == 0 else modes[::-1]):
            runs[m].append(_run(m, root, out))
    report = {}
    for m, rs in runs.items():
        timed = rs[1:]  # the first round warms the page cache and imports
        report[m] = {"median_wall_s": statistics.median(r["wall_s"] for r in timed),
                     "walls_s": [round(r["wall_s"], 3) for r in timed],
                     "peak_rss_mib": max(r["peak_rss_mib"] for r in timed),
                     "warmup_wall_s": rs[0]["wall_s"]}
        for key in timed[0]:
            if key not in ("wall_s", "peak_rss_mib") and isinstance(timed[0][key], (int, float)):
                report[m][key] = statistics.median(r[key] for r in timed)
        report[m]["_walls"] = [r["wall_s"] for r in timed]  # per round, for the ratios
        report[m]["_cpu"] = [r["cpu_s"] for r in timed]
    return report


def round_ratios(entry: dict, a: str, b: str, key: str = "_walls") -> dict:
    """Per-round ratios a / b of two interleaved modes' wall (or "_cpu": CPU) seconds (see
    bench_compare.ratios)."""
    from bench_compare import ratios

    return ratios(entry[a][key], entry[b][key])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scanset", type=Path, default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=Path("bench_cloud.json"))
    ap.add_argument("--paper", action="store_true", help="also a 12-frame scan at 2590x1942")
    ap.add_argument("--no-default", action="store_true",
                    help="without --scanset: skip the two 648x486 scans (with --paper)")
    ap.add_argument("--compare", default=None, metavar="REV",
                    help="also time `lvlgpu cloud` of this git revision (checked out in a temporary "
                         "worktree, same environment), interleaved; ratios in the JSON")
    ap.add_argument("--before", type=Path, default=None, metavar="SRC",
                    help="as --compare, from a source tree (its src/ folder), e.g. "
                         "`git archive COMMIT src | tar -x -C DIR`")
    ap.add_argument("--walls-only", action="store_true",
                    help="decode, cloud (and the compared cloud) only, on the 180-step scan")
    ap.add_argument("--backends", default=None, metavar="B,B",
                    help="also run scan_to_cloud on these backends (one process, 3 runs each) on "
                         "the first scan and compare with numpy, e.g. numpy,torch,jax")
    ap.add_argument("--calibrated", action="store_true",
                    help="only the calibrated pipeline vs the ideal one: a scan of the realistic "
                         "device (648x486, 180 steps) processed with its true calibration "
                         "(--calibration) and without (the ideal model), interleaved")
    ap.add_argument("--turntable", action="store_true",
                    help="only the turntable vs the head path on the same frames (see above)")
    args = ap.parse_args()
    if args.calibrated:
        return calibrated_main(args)
    if args.turntable:
        return turntable_main(args)
    if args.compare and args.before:
        ap.error("--compare and --before: give one")
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as stack:
        return cloud_main(args, Path(tmp), stack)


def cloud_main(args, tmp: Path, stack) -> int:
    """The default benchmark (see the module's docstring), in ``tmp``; ``stack`` holds the
    compared worktree until the end."""
    global COMPARE_SRC
    from bench_compare import compare_tree, head_commit, load, our_src, startup

    report = {"machine": {"python": sys.version.split()[0]}, "scans": {},
              "load_average_start": list(os.getloadavg()),
              "ours": {"commit": head_commit(), "src": str(our_src())}}
    if args.compare:
        COMPARE_SRC, commit = stack.enter_context(compare_tree(args.compare, tmp))
        report["compare"] = {"rev": args.compare, "commit": commit}
    elif args.before:
        COMPARE_SRC = args.before
        report["compare"] = {"src": str(args.before)}
    compile_bytecode([our_src() / "lvlgpu"] + ([COMPARE_SRC] if COMPARE_SRC else []))
    from lvlgpu.config import load_scanset_config, preset_path
    from lvlgpu.sim import simulate_scanset

    trees = {"ours": None, **({"compare": COMPARE_SRC} if COMPARE_SRC else {})}
    report["startup_version"] = startup(trees, max(args.repeats, 4))
    scans = {}
    if args.scanset is not None:
        scans["given"] = args.scanset
    elif not args.no_default:
        scans["default_648x486_K180"] = simulate_scanset(tmp / "default", seed=0).root
        if not args.walls_only:
            scans["default_648x486_K90"] = simulate_scanset(tmp / "k90", steps=90, seed=0).root
    if args.paper:
        base = load_scanset_config(preset_path("paper-scanner"))
        cfg = dataclasses.replace(base, scan=dataclasses.replace(base.scan, steps=12))
        scans["paper_2590x1942_K12"] = simulate_scanset(tmp / "paper", config=cfg, seed=0).root
    for name, root in scans.items():
        out = tmp / f"{name}.ply"
        modes = ("decode", "cloud") + (("cloud_compare",) if COMPARE_SRC else ()) \
            + (() if args.walls_only else ("loop", "engine", "compute", "shift"))
        entry = measure_all(modes, root, out, args.repeats)
        d, c = (entry[m]["median_wall_s"] for m in ("decode", "cloud"))
        entry["cloud_over_decode"] = c / d
        entry["cloud_over_decode_per_round"] = round_ratios(entry, "cloud", "decode")
        report["scans"][name] = entry
        if COMPARE_SRC:
            cc = entry["cloud_compare"]["median_wall_s"]
            entry["cloud_compare_over_decode"] = cc / d
            entry["cloud_over_compare"] = round_ratios(entry, "cloud", "cloud_compare")
            # CPU seconds (all threads): the work done, steadier than wall time on a busy machine
            entry["cloud_over_compare_cpu"] = round_ratios(entry, "cloud", "cloud_compare", "_cpu")
            r = entry["cloud_over_compare"]
            print(f"{name}: cloud {c:.2f} s, {report.get('compare', {}).get('rev', 'compared tree')} "
                  f"{cc:.2f} s: ours / theirs {r['median']:.3f} per round (range {r['min']:.3f}-"
                  f"{r['max']:.3f}); decode {d:.2f} s: {c / d:.2f}x and {cc / d:.2f}x decode")
            rc = entry["cloud_over_compare_cpu"]
            print(f"{name}: CPU seconds ours / theirs {rc['median']:.3f} per round (range "
                  f"{rc['min']:.3f}-{rc['max']:.3f})")
        for m in modes:
            entry[m].pop("_walls")
            entry[m].pop("_cpu")
        if args.walls_only:
            print(f"{name}: decode {d:.2f} s, cloud {c:.2f} s ({c / d:.2f}x decode)")
            continue
        lp = entry["loop"]["median_wall_s"]
        entry["cloud_over_loop"] = c / lp
        e, cp, sh = entry["engine"], entry["compute"], entry["shift"]
        print(f"{name}: decode {d:.2f} s, cloud {c:.2f} s ({c / d:.2f}x decode), plain loop "
              f"{lp:.2f} s ({c / lp:.2f}x); cloud peak RSS {entry['cloud']['peak_rss_mib']:.0f} MiB; "
              f"decode hidden {100 * e['overlap']:.0f} % ({e['decode']:.2f} s on the decode threads, "
              f"{e['decode_wait']:.2f} s waited); compute {cp['compute_per_frame_ms']:.1f} ms/frame; "
              f"shift {sh['shift_ms_per_pair']:.1f} ms/pair vs matchTemplate "
              f"{sh['matchtemplate_ms_per_pair']:.1f}")
    if args.backends:
        first = next(iter(scans.values()))
        report["backends"] = backend_figures(str(first), args.backends.split(","))
    su = report["startup_version"]
    print("start-up (lvlgpu --version): " + ", ".join(
        f"{k} {v['median_s']:.3f} s" for k, v in su.items() if k != "ratio")
        + (f"; ours / theirs {su['ratio']['median']:.3f}" if "ratio" in su else ""))
    report["when"] = time.strftime("%Y-%m-%d %H:%M:%S")
    report["machine"]["cpus"] = os.cpu_count()
    report["load_average"] = list(os.getloadavg())
    report["machine_load_end"] = load()
    args.json.write_text(json.dumps(report, indent=2))
    return 0


def one_thread_figures(root: str, repeats: int) -> dict:
    """In this process, frames in memory, one decode and one compute thread, the two models
    interleaved: the camera model's own cost (the stage timings of triangulate and colour)."""
    import numpy as np

    from lvlgpu.config import CloudSettings, load_calibration
    from lvlgpu.rangefinder import scan_to_cloud

    mem = in_memory_scanset(root)
    kinds = {"ideal": CloudSettings(),
             "calibrated": CloudSettings(calibration=load_calibration(root + ".truth/calibration.toml"))}
    runs = {k: [] for k in kinds}
    for _ in range(repeats + 1):
        for name, settings in kinds.items():
            t0 = time.perf_counter()
            res = scan_to_cloud(mem, settings, decode_threads=1, compute_threads=1)
            t = res.stats["timings"]
            runs[name].append((time.perf_counter() - t0, t["triangulate"], t["colour"]))
    out = {}
    for name, rs in runs.items():
        med = np.median(np.array(rs[1:]), axis=0)
        out[name] = {"wall_s": float(med[0]), "triangulate_s": float(med[1]), "colour_s": float(med[2])}
    out["ratio"] = out["calibrated"]["wall_s"] / out["ideal"]["wall_s"]
    return out


def calibrated_main(args) -> int:
    """--calibrated: the camera model's cost. The same frames of the realistic device, processed
    by `lvlgpu cloud` with --calibration (lens undistortion, plane cut, off-axis pose, colour
    through the lens) and without (the ideal model), in fresh processes, interleaved; and the
    compute beyond decoding of both (frames in memory)."""
    compile_bytecode([Path(__import__("lvlgpu").__file__).parent])
    from lvlgpu.sim.scan import realistic_config, simulate_scanset

    report = {"machine": {"python": sys.version.split()[0], "cpus": os.cpu_count()},
              "load_average_start": list(os.getloadavg())}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        root = args.scanset or simulate_scanset(tmp / "realistic", config=realistic_config(),
                                                seed=0).root
        modes = ("cloud", "cloud_calibrated", "compute", "compute_calibrated")
        entry = measure_all(modes, Path(root), tmp / "out.ply", args.repeats)
        one = one_thread_figures(str(root), args.repeats)
    wall = entry["cloud_calibrated"]["median_wall_s"] / entry["cloud"]["median_wall_s"]
    comp = entry["compute_calibrated"]["compute_per_frame_ms"] / entry["compute"]["compute_per_frame_ms"]
    per_round = {"wall": round_ratios(entry, "cloud_calibrated", "cloud"),
                 "cpu": round_ratios(entry, "cloud_calibrated", "cloud", "_cpu")}
    for m in modes:
        entry[m].pop("_walls")
        entry[m].pop("_cpu")
    report.update(entry=entry, one_thread=one, calibrated_over_ideal_wall=wall,
                  calibrated_over_ideal_compute=comp, calibrated_over_ideal_per_round=per_round,
                  when=time.strftime("%Y-%m-%d %H:%M:%S"), load_average=list(os.getloadavg()))
    print(f"calibrated / ideal: cloud wall {wall:.3f}x ({entry['cloud_calibrated']['median_wall_s']:.2f} "
          f"vs {entry['cloud']['median_wall_s']:.2f} s), compute per frame {comp:.3f}x "
          f"({entry['compute_calibrated']['compute_per_frame_ms']:.1f} vs "
          f"{entry['compute']['compute_per_frame_ms']:.1f} ms); one thread, in memory: "
          f"{one['ratio']:.3f}x ({one['calibrated']['wall_s']:.3f} vs {one['ideal']['wall_s']:.3f} s; "
          f"triangulate {one['calibrated']['triangulate_s']:.3f} vs {one['ideal']['triangulate_s']:.3f} s, "
          f"colour {one['calibrated']['colour_s']:.3f} vs {one['ideal']['colour_s']:.3f} s); per round: "
          f"wall {per_round['wall']['median']:.3f} ({per_round['wall']['min']:.3f}-{per_round['wall']['max']:.3f}), "
          f"CPU {per_round['cpu']['median']:.3f} ({per_round['cpu']['min']:.3f}-{per_round['cpu']['max']:.3f})")
    args.json.write_text(json.dumps(report, indent=2))
    return 0


def turntable_main(args) -> int:
    """--turntable: `lvlgpu cloud` on a turntable scan and on its head twin, interleaved."""
    compile_bytecode([Path(__import__("lvlgpu").__file__).parent])
    from lvlgpu.bench.turntable import TARGET_RATIO, TARGET_S, bench_turntable, write_head_twin
    from lvlgpu.sim.turntable import simulate_turntable

    report = {"machine": {"python": sys.version.split()[0], "cpus": os.cpu_count()},
              "load_average_start": list(os.getloadavg())}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        root = args.scanset or simulate_turntable(tmp / "table", seed=0).root
        write_head_twin(Path(root), Path(str(root) + "-head"))
        entry = measure_all(("decode", "cloud", "cloud_head_twin"), Path(root), tmp / "out.ply", args.repeats)
        inproc = bench_turntable(tmp / "inproc", root=Path(root), repeat=args.repeats)
    t, h = entry["cloud"]["median_wall_s"], entry["cloud_head_twin"]["median_wall_s"]
    d = entry["decode"]["median_wall_s"]
    report.update(entry=entry, in_process=inproc, turntable_over_head_wall=t / h, turntable_over_decode=t / d,
                  targets={"ratio_at_most": TARGET_RATIO, "turntable_s_at_most": TARGET_S},
                  when=time.strftime("%Y-%m-%d %H:%M:%S"), load_average=list(os.getloadavg()))
    print(f"turntable / head on the same frames: `lvlgpu cloud` {t:.2f} vs {h:.2f} s ({t / h:.3f}x, "
          f"target <= {TARGET_RATIO}x); decoding the frames alone {d:.2f} s ({t / d:.2f}x); in process from disk {inproc['disk']['turntable_s']:.2f} s "
          f"(target <= {TARGET_S:g} s), {inproc['disk']['ratio']:.3f}x; in memory "
          f"{inproc['compute']['ratio']:.3f}x; load average {os.getloadavg()[0]:.1f}")
    args.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
