"""Benchmark: binary PLY read/write speed of lvlgpu.io.clouds against np.fromfile/tofile and Open3D.

Median of repeats, one warm-up run excluded. Writes JSON.

    python scripts/bench_io.py [--points 1000000] [--repeats 5] [--json bench_io.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from lvlgpu.io.clouds import read_cloud, write_cloud

PLY_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                      ("red", "u1"), ("green", "u1"), ("blue", "u1")])


def _median_s(fn, repeats: int) -> float:
    fn()  # warm-up (page cache, imports)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", type=Path, default=Path("bench_io.json"))
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(args.points, 3)).astype(np.float32)
    cols = rng.integers(0, 256, (args.points, 3), dtype=np.uint8)
    result = {"points": args.points, "repeats": args.repeats, "seconds": {}}
    sec = result["seconds"]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "cloud.ply"
        sec["write_cloud"] = _median_s(lambda: write_cloud(path, pts, cols), args.repeats)
        header_len = path.read_bytes()[:1000].index(b"end_header\n") + len(b"end_header\n")
        sec["read_cloud"] = _median_s(lambda: read_cloud(path), args.repeats)

        def raw_read():
            with open(path, "rb") as fh:
                fh.seek(header_len)
                return np.fromfile(fh, PLY_DTYPE, count=args.points)

        sec["np_fromfile_baseline"] = _median_s(raw_read, args.repeats)
        records = raw_read()
        sec["np_tofile_baseline"] = _median_s(lambda: records.tofile(Path(tmp) / "raw.bin"),
                                              args.repeats)
        try:
            import open3d as o3d
        except Exception:  # noqa: BLE001 - optional baseline
            o3d = None
        if o3d is not None:
            sec["open3d_read"] = _median_s(lambda: o3d.io.read_point_cloud(str(path)), args.repeats)
            pc = o3d.io.read_point_cloud(str(path))
            sec["open3d_write"] = _median_s(
                lambda: o3d.io.write_point_cloud(str(Path(tmp) / "o3d.ply"), pc), args.repeats)
    result["read_vs_fromfile"] = sec["read_cloud"] / sec["np_fromfile_baseline"]
    result["write_vs_tofile"] = sec["write_cloud"] / sec["np_tofile_baseline"]
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
