"""Batch throughput: N simulated scan sets through `lvlgpu batch` with 1 and 2 (or more) workers.

Writes JSON (stdout, or --json FILE): scan sets/hour and frames/s per worker count, the median of
--repeats timed runs, each against the 1-worker baseline measured in the same run. A warm-up scan
set runs first and is left out; each timed run includes starting its worker processes.

    .venv/bin/python scripts/bench_batch.py --scansets 4 --workers 1 2 --json batch-bench.json
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scansets", type=int, default=4, metavar="N", help="scan sets (default 4)")
    p.add_argument("--steps", type=int, default=36, help="frames per scan set (default 36)")
    p.add_argument("--width", type=int, default=216)
    p.add_argument("--height", type=int, default=162)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts, baseline first")
    p.add_argument("--repeats", type=int, default=1, help="timed runs per worker count (median)")
    p.add_argument("--backend", choices=("numpy", "torch", "jax"), default="numpy")
    p.add_argument("--json", metavar="FILE", help="write the result here (default: stdout)")
    args = p.parse_args(argv)

    from lvlgpu.config import CloudSettings
    from lvlgpu.engine.batch import batch_throughput
    from lvlgpu.sim import simulate_scanset

    with tempfile.TemporaryDirectory(prefix="lvlgpu-bench-batch-") as tmp:
        camp = Path(tmp) / "campaign"
        for i in range(args.scansets):
            simulate_scanset(camp / f"scan-{i:03d}", steps=args.steps, width=args.width,
                             height=args.height, seed=i)
        result = batch_throughput([camp], workers=args.workers, repeats=args.repeats,
                                  root=Path(tmp) / "runs",
                                  cloud_settings=CloudSettings(backend=args.backend))
    result = {"bench": "batch", "frame_size_px": [args.width, args.height], "steps": args.steps,
              "python": platform.python_version(), "platform": platform.platform(), **result}
    from lvlgpu.bench.report import emit_json

    emit_json(result, args.json, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
