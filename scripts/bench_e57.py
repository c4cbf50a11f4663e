"""Benchmark: reading an E57 file with lvlgpu (a child process parses it, the parent applies poses)
against pye57's own in-process ``read_scan`` on the same file, in the same run; also the chunked
reader and writing. Medians over repeats after one warm-up; JSON out.

    .venv/bin/python scripts/bench_e57.py --json bench_e57.json [--points 3000000] [--repeats 3]

The file: the simulator's room cloud (``--points``), written by ``lvlgpu.io.e57.write_e57`` as two
stations, the second stored in its own frame with a pose (yaw 30 deg, tilt 2 deg, 1.5 m away).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def median_time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default="bench_e57.json")
    ap.add_argument("--points", type=int, default=3_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    import pye57

    from lvlgpu.io.clouds import read_cloud
    from lvlgpu.io.e57 import E57Scan, iter_e57_chunks, write_e57
    from lvlgpu.sim.cloud import sample_room_cloud

    points, colors, _ = sample_room_cloud(args.points, seed=0)
    points = np.asarray(points, np.float64)
    a, b = np.radians(30.0), np.radians(2.0)
    pose = np.eye(4)
    pose[:3, :3] = (np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
                    @ np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]]))
    pose[:3, 3] = [1.5, 0.0, 0.0]
    half = len(points) // 2
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "stations.e57"
        scans = [E57Scan(points[:half], colors[:half]), E57Scan(points[half:], colors[half:], None, pose)]
        write_s = median_time(lambda: write_e57(path, scans), args.repeats)

        def ours():
            return read_cloud(path)

        def theirs():
            e = pye57.E57(str(path))
            out = [e.read_scan(i, colors=True) for i in range(e.scan_count)]
            e.close()
            return out

        def chunked():
            return sum(len(c) for c in iter_e57_chunks(path, chunk_points=1 << 20))

        got = ours()
        ref = theirs()
        ref_xyz = np.concatenate([np.stack([d["cartesianX"], d["cartesianY"], d["cartesianZ"]], axis=1)
                                  for d in ref])
        report = {
            "points": int(len(points)), "file_mib": round(path.stat().st_size / 2**20, 1),
            "repeats": args.repeats,
            "read_cloud_s": median_time(ours, args.repeats),
            "pye57_read_scan_s": median_time(theirs, args.repeats),
            "iter_e57_chunks_s": median_time(chunked, args.repeats),
            "write_e57_s": write_s,
            "max_abs_diff_vs_pye57_m": float(np.abs(got.points - ref_xyz).max()),
        }
    report["ratio_read_vs_pye57"] = report["read_cloud_s"] / report["pye57_read_scan_s"]
    report["ratio_chunks_vs_pye57"] = report["iter_e57_chunks_s"] / report["pye57_read_scan_s"]
    with open(args.json, "w") as fh:
        json.dump(report, fh, indent=2)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
