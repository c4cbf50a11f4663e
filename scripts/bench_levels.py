"""Benchmark the level-image kernels against plain np.bincount baselines, in the same run.

1. scatter-mean of depth + RGB on N points (default 10 M) into ~200 k cells: lvlgpu.levels.scatter_mean
   (numpy, and torch/jax where installed) vs five plain np.bincount calls.
2. ``lvlgpu levels`` on an N-point binary PLY vs a plain script: np.fromfile of the PLY body, slab
   mask, np.floor indices, np.bincount means, the same three files written.

Medians over --repeats after one warm-up run; JSON to --json (default stdout).
    .venv/bin/python scripts/bench_levels.py --points 10000000 --json bench_levels.json
"""

from __future__ import annotations

import argparse
import json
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


PLAIN_SCRIPT = r'''
import sys, json, math, numpy as np, cv2
src, out = sys.argv[1], sys.argv[2]
data = open(src, "rb").read()
body = data.index(b"end_header\n") + len(b"end_header\n")
n = int(data[:body].split(b"element vertex ")[1].split(b"\n")[0])
rec = np.frombuffer(data, dtype=[("x","<f4"),("y","<f4"),("z","<f4"),("r","u1"),("g","u1"),("b","u1")], count=n, offset=body)
c = rec["z"].astype(np.float64); sel = (c >= 1.2) & (c < 1.8)
a = rec["y"][sel].astype(np.float64); b = rec["x"][sel].astype(np.float64); c = c[sel]
ox, oy = a.min(), b.min(); w = int((a.max()-ox)//0.02)+1; h = int((b.max()-oy)//0.02)+1
idx = np.floor((b-oy)/0.02).astype(np.int64)*w + np.floor((a-ox)/0.02).astype(np.int64)
cnt = np.bincount(idx, minlength=w*h)
with np.errstate(invalid="ignore"):
    depth = (np.bincount(idx, c, w*h)/cnt).astype(np.float32).reshape(h, w)
    rgb = [np.rint(np.bincount(idx, rec[k][sel], w*h)/cnt) for k in "rgb"]
img = np.zeros((h, w, 4), np.uint8)
for i, ch in enumerate(rgb): img[..., i] = np.nan_to_num(ch).reshape(h, w)
img[..., 3] = np.where(cnt.reshape(h, w) > 0, 255, 0)
import os; os.makedirs(out, exist_ok=True)
cv2.imwrite(out + "/level.tiff", depth); cv2.imwrite(out + "/color.png", cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA))
json.dump({"width_px": w, "height_px": h, "points": int(sel.sum())}, open(out + "/level.json", "w"))
'''


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=10_000_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--backends", default="numpy,torch,jax")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    from lvlgpu.backend import available_backends
    from lvlgpu.levels import scatter_mean

    rng = np.random.default_rng(0)
    n, size = args.points, 200_000
    idx = rng.integers(0, size, n)
    depth = rng.random(n) * 0.1 + 1.2
    colors = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    result = {"points": n, "cells": size, "repeats": args.repeats, "scatter_mean": {}}
    base = timed(lambda: plain_scatter_mean(idx, depth, colors, size), args.repeats)
    result["scatter_mean"]["plain_bincount_s"] = base
    for be in args.backends.split(","):
        if be not in available_backends():
            continue
        from lvlgpu.backend import get_backend

        bk = get_backend(be)
        i_b, d_b, c_b = bk.asarray(idx), bk.asarray(depth), bk.asarray(colors)  # transfer not timed
        t = timed(lambda: scatter_mean(i_b, d_b, c_b, size=size, backend=be), args.repeats)
        result["scatter_mean"][f"{be}_s"] = t
        result["scatter_mean"][f"{be}_speedup"] = base / t

    # end to end on a binary PLY: a 10 x 8 x 3 m room
    from lvlgpu.io.clouds import write_cloud

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        pts = (rng.random((n, 3)) * [10, 8, 3]).astype(np.float32)
        write_cloud(tmp / "cloud.ply", pts, colors)
        del pts
        exe = [sys.executable, "-m", "lvlgpu.cli.main"]
        cli = [*exe, "-q", "levels", str(tmp / "cloud.ply"), "-o", str(tmp / "a"), "--axis", "z", "--at", "1.5",
               "--thickness", "0.6", "--qd", "0.02"]
        plain = [sys.executable, "-c", PLAIN_SCRIPT, str(tmp / "cloud.ply"), str(tmp / "b")]
        t_cli = timed(lambda: subprocess.run(cli, check=True), args.repeats)
        t_plain = timed(lambda: subprocess.run(plain, check=True), args.repeats)
        a = json.loads((tmp / "a" / "level.json").read_text())
        b = json.loads((tmp / "b" / "level.json").read_text())
        same = (a["width_px"], a["height_px"], a["points"]) == (b["width_px"], b["height_px"], b["points"])
    result["levels_cli"] = {"lvlgpu_levels_s": t_cli, "plain_script_s": t_plain, "ratio_plain_over_cli": t_plain / t_cli,
                            "same_image_size_and_points": same}
    text = json.dumps(result, indent=2)
    if args.json:
        Path(args.json).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
