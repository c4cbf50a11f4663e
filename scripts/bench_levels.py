"""Benchmark the level-image kernels against plain np.bincount baselines, in the same run.

1. scatter-mean of depth + RGB on N points (default 10 M) into ~200 k cells: lvlgpu.levels.scatter_mean
   (numpy, and torch/jax where installed) vs five plain np.bincount calls.
2. ``lvlgpu levels`` on an N-point binary PLY whose one slab holds every point (qD 5 cm) vs the
   plain script a user would write: np.fromfile with a structured dtype, slab mask, np.floor
   indices, np.bincount mean depth and mean colour per cell, the TIFF and the PNG written. Both
   run as subprocesses of a small launcher, interleaved; wall time and peak RSS (os.wait4) of each, and a check that
   the two outputs are identical.

Medians over --repeats after one warm-up run; JSON to --json (and stdout).
    .venv/bin/python scripts/bench_levels.py --cli-only --json bench_levels.json
    (--before-src DIR also times another source tree's ``lvlgpu levels`` in the same rounds)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def timed(fn, repeats):
    fn()  # warm-up (jit compile, caches)
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def plain_scatter_mean(idx, depth, colors, size):
    cnt = np.bincount(idx, minlength=size)
    d = np.bincount(idx, weights=depth, minlength=size) / cnt
    rgb = [np.bincount(idx, weights=colors[:, c], minlength=size) / cnt for c in range(3)]
    return cnt, d, rgb


PLAIN_SCRIPT = r"""
import json, sys
import cv2, numpy as np
src, out = sys.argv[1], sys.argv[2]
at, thickness, qd = (float(v) for v in sys.argv[3:6])
with open(src, "rb") as fh:
    head = fh.read(4096)
body = head.index(b"end_header\n") + len(b"end_header\n")
n = int(head.split(b"element vertex ")[1].split(b"\n")[0])
dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
rec = np.fromfile(src, dtype=dt, count=n, offset=body)
z = rec["z"].astype(np.float64)
sel = (z >= at - thickness / 2) & (z < at + thickness / 2)
if not sel.all():
    rec, z = rec[sel], z[sel]
a, b = rec["y"].astype(np.float64), rec["x"].astype(np.float64)   # axis z: image axes (y, x)
ox, oy = a.min(), b.min()
w, h = int(np.floor((a.max() - ox) / qd)) + 1, int(np.floor((b.max() - oy) / qd)) + 1
idx = np.floor((b - oy) / qd).astype(np.int64) * w + np.floor((a - ox) / qd).astype(np.int64)
cnt = np.bincount(idx, minlength=w * h)
with np.errstate(invalid="ignore", divide="ignore"):
    depth = (np.bincount(idx, z, w * h) / cnt).astype(np.float32).reshape(h, w)
    rgb = [np.rint(np.bincount(idx, rec[k], w * h) / cnt) for k in ("red", "green", "blue")]
img = np.zeros((h, w, 4), np.uint8)
for i, ch in enumerate(rgb):
    img[..., i] = np.nan_to_num(ch).reshape(h, w)
img[..., 3] = np.where(cnt.reshape(h, w) > 0, 255, 0)
import os
os.makedirs(out, exist_ok=True)
cv2.imwrite(out + "/level.tiff", depth)
cv2.imwrite(out + "/color.png", cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA))
json.dump({"origin_m": [ox, oy], "width_px": w, "height_px": h, "points": int(len(z))},
          open(out + "/level.json", "w"))
"""


LAUNCHER = r"""
import json, os, subprocess, sys, time
t = time.perf_counter()
proc = subprocess.Popen(sys.argv[1:])
_, status, usage = os.wait4(proc.pid, 0)
print(json.dumps({"wall_s": time.perf_counter() - t, "status": os.waitstatus_to_exitcode(status),
                  "peak_mib": usage.ru_maxrss / 1024.0}))
"""


def run_measured(cmd, env=None) -> tuple[float, float]:
    """(wall seconds, peak RSS MiB) of one command, started from a small launcher process: a
    child's ru_maxrss counts the memory of the process it was forked from, so forking from this
    one (hundreds of MiB of test data) would hide the command's own peak."""
    out = subprocess.run([sys.executable, "-S", "-c", LAUNCHER, *cmd], check=True, capture_output=True,
                         text=True, env=env)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    if got["status"] != 0:
        raise SystemExit(f"{cmd[:4]} failed with status {got['status']}")
    return got["wall_s"], got["peak_mib"]


def compare_cli(n: int, repeats: int, rng, before_src: str | None = None) -> dict:
    """``lvlgpu levels`` vs the plain script on an n-point binary PLY whose one slab (z 1.5 +- 1.6 m,
    qD 5 cm) holds every point: medians of wall time and of peak RSS, runs interleaved after one
    warm-up each; the two outputs must be identical."""
    import cv2

    from lvlgpu.io.clouds import write_cloud

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        pts = (rng.random((n, 3)) * [10, 8, 3]).astype(np.float32)  # a 10 x 8 x 3 m room
        write_cloud(tmp / "cloud.ply", pts, rng.integers(0, 256, (n, 3), dtype=np.uint8))
        del pts
        at, thickness, qd = "1.5", "3.2", "0.05"
        cli = [sys.executable, "-m", "lvlgpu.cli.main", "-q", "levels", str(tmp / "cloud.ply"), "-o",
               str(tmp / "a"), "--axis", "z", "--at", at, "--thickness", thickness, "--qd", qd]
        plain = [sys.executable, "-c", PLAIN_SCRIPT, str(tmp / "cloud.ply"), str(tmp / "b"), at,
                 thickness, qd]
        commands = [("lvlgpu", cli, None), ("plain", plain, None)]
        if before_src:  # another lvlgpu source tree (e.g. main's), timed in the same rounds
            env = dict(os.environ, PYTHONPATH=str(Path(before_src).resolve()))
            commands.append(("lvlgpu_before", [*cli[:7], str(tmp / "c"), *cli[8:]], env))
        runs = {name: [] for name, _, _ in commands}
        for name, cmd, env in commands:
            run_measured(cmd, env)  # warm-up: page cache, bytecode
        for _ in range(repeats):
            for name, cmd, env in commands:
                runs[name].append(run_measured(cmd, env))
        a = json.loads((tmp / "a" / "level.json").read_text())
        b = json.loads((tmp / "b" / "level.json").read_text())
        same = (a["width_px"], a["height_px"], a["points"], a["origin_m"]) == \
            (b["width_px"], b["height_px"], b["points"], b["origin_m"])
        for name in ("level.tiff", "color.png"):
            ia = cv2.imread(str(tmp / "a" / name), cv2.IMREAD_UNCHANGED)
            ib = cv2.imread(str(tmp / "b" / name), cv2.IMREAD_UNCHANGED)
            same = same and ia.shape == ib.shape and np.array_equal(ia, ib, equal_nan=ia.dtype.kind == "f")
    t_cli = statistics.median(r[0] for r in runs["lvlgpu"])
    t_plain = statistics.median(r[0] for r in runs["plain"])
    m_cli = statistics.median(r[1] for r in runs["lvlgpu"])
    m_plain = statistics.median(r[1] for r in runs["plain"])
    out = {"points": n, "slab": f"z {at} +- {float(thickness) / 2} m (every point)", "qd_m": float(qd),
           "lvlgpu_levels_s": t_cli, "plain_script_s": t_plain, "time_ratio": t_cli / t_plain,
           "lvlgpu_peak_mib": m_cli, "plain_peak_mib": m_plain, "memory_ratio": m_cli / m_plain,
           "identical_outputs": bool(same), "runs": runs}
    if before_src:
        t_b = statistics.median(r[0] for r in runs["lvlgpu_before"])
        m_b = statistics.median(r[1] for r in runs["lvlgpu_before"])
        out["before"] = {"src": str(before_src), "lvlgpu_levels_s": t_b, "time_ratio": t_b / t_plain,
                         "lvlgpu_peak_mib": m_b, "memory_ratio": m_b / m_plain}
    return out


def scatter_part(args, rng, result) -> None:
    """scatter_mean of depth + RGB (numpy, and torch / jax where installed) vs plain bincounts."""
    from lvlgpu.backend import available_backends, get_backend
    from lvlgpu.levels import scatter_mean

    n, size = args.points, 200_000
    idx = rng.integers(0, size, n)
    depth = rng.random(n) * 0.1 + 1.2
    colors = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    result["scatter_mean"] = {"points": n, "cells": size}
    base = timed(lambda: plain_scatter_mean(idx, depth, colors, size), args.repeats)
    result["scatter_mean"]["plain_bincount_s"] = base
    for be in args.backends.split(","):
        if be not in available_backends():
            continue
        bk = get_backend(be)
        i_b, d_b, c_b = bk.asarray(idx), bk.asarray(depth), bk.asarray(colors)  # transfer not timed
        t = timed(lambda: scatter_mean(i_b, d_b, c_b, size=size, backend=be), args.repeats)
        result["scatter_mean"][f"{be}_s"] = t
        result["scatter_mean"][f"{be}_speedup"] = base / t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=10_000_000)
    ap.add_argument("--cli-points", type=int, default=None, help="points of the PLY (default --points)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--backends", default="numpy,torch,jax")
    ap.add_argument("--cli-only", action="store_true", help="only lvlgpu levels vs the plain script")
    ap.add_argument("--before-src", default=None, metavar="DIR",
                    help="also time lvlgpu levels from this source tree (PYTHONPATH), in the same rounds")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    import platform

    rng = np.random.default_rng(0)
    result = {"repeats": args.repeats, "machine": {"python": platform.python_version(),
              "numpy": np.__version__, "cpus": len(os.sched_getaffinity(0)),
              "load_average": os.getloadavg()}}
    if not args.cli_only:
        scatter_part(args, rng, result)
    result["levels_cli"] = compare_cli(args.cli_points or args.points, args.repeats, rng, args.before_src)
    text = json.dumps(result, indent=2)
    if args.json:
        Path(args.json).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
