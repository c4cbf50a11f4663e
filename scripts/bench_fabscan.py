"""Time ``lvlgpu cloud`` on a FabScan Pi scan: 101 frames of 1640 x 1232 JPEG, turned as mounted.

    python scripts/bench_fabscan.py ../shared/data/real/fabscan --calibration CAL.toml -o bench.json

The scan set is FabScan's 1_2/ with all its 101 frames (frame 100 repeats frame 0: the timing is of
the 101 frames, the geometry of a 101-step turn is beside the point here), sorted by links as
scripts/fabscan_captures.py does, on 2 threads (``--cpus``). The baseline, timed in the same run on
the same frames: decoding and turning the 101 JPEGs alone with plain OpenCV (cv2.imdecode on the
same threads), and lvlgpu's own decode (read_image_rgb: libjpeg-turbo where imagecodecs is
installed). Medians of ``--repeat`` runs after one warm-up; wall and process CPU
seconds (CPU / cpus bounds what idle cores would take when the machine is shared).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _cpu_s() -> float:
    """User + system seconds of this process, every thread (ended ones too)."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _timed(fn, repeat: int) -> dict:
    fn()  # warm-up
    walls, cpus = [], []
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), _cpu_s()
        fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(_cpu_s() - c0)
    return {"wall_s": statistics.median(walls), "cpu_s": statistics.median(cpus), "walls_s": walls}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("fabscan", type=Path)
    ap.add_argument("--calibration", required=True, type=Path)
    ap.add_argument("-o", "--out", type=Path, default=Path("bench-fabscan.json"))
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cpus", type=int, default=2)
    args = ap.parse_args(argv)

    import cv2
    import numpy as np

    from fabscan_captures import sort_scan
    from lvlgpu.config import CloudSettings, load_calibration
    from lvlgpu.engine.cloud import scan_to_cloud
    from lvlgpu.engine.frames import set_thread_budget
    from lvlgpu.io.images import read_image_rgb
    from lvlgpu.io.scanset import ScanSet

    set_thread_budget(args.cpus)
    with tempfile.TemporaryDirectory() as tmp:
        root = sort_scan(args.fabscan, Path(tmp), "1_2", index=1, lag=0, steps=101)
        scan = ScanSet(root)
        settings = CloudSettings(calibration=load_calibration(args.calibration),
                                 calibration_source=str(args.calibration))
        paths = [scan.frame_path(k) for k in range(len(scan))]

        def opencv_decode(p):
            img = cv2.imdecode(np.frombuffer(p.read_bytes(), np.uint8), cv2.IMREAD_COLOR)
            return cv2.rotate(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), cv2.ROTATE_90_CLOCKWISE)

        def decode_only():  # plain OpenCV, on the same threads
            with concurrent.futures.ThreadPoolExecutor(args.cpus) as pool:
                list(pool.map(opencv_decode, paths))

        def lvlgpu_decode():  # read_image_rgb: libjpeg-turbo where imagecodecs is installed
            with concurrent.futures.ThreadPoolExecutor(args.cpus) as pool:
                list(pool.map(lambda p: read_image_rgb(p, rotate=90), paths))

        cv2.setNumThreads(1)
        base = _timed(decode_only, args.repeat)
        ours = _timed(lvlgpu_decode, args.repeat)
        points = []

        def cloud():
            points.append(len(scan_to_cloud(scan, settings).points))

        run = _timed(cloud, args.repeat)
    out = {"frames": len(paths), "frame_px": [1640, 1232], "cpus": args.cpus, "repeat": args.repeat,
           "baseline_decode": base, "lvlgpu_decode": ours, "cloud": run, "points": points[-1],
           "cloud_over_decode": run["wall_s"] / base["wall_s"],
           "decode_over_opencv_cpu": ours["cpu_s"] / base["cpu_s"]}
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"{len(paths)} frames: cloud {run['wall_s']:.2f} s wall ({run['cpu_s']:.2f} s CPU); OpenCV's decode "
          f"alone {base['wall_s']:.2f} s ({base['cpu_s']:.2f} s CPU): {out['cloud_over_decode']:.2f}x; lvlgpu's "
          f"decode {ours['wall_s']:.2f} s ({ours['cpu_s']:.2f} s CPU, {out['decode_over_opencv_cpu']:.2f}x OpenCV's)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
