"""Measure the throughput of every stage on every installed backend against plain baselines.

Per stage and end to end: frames/s, points/s or pairs/s, peak memory and compile time, each
beside its baseline measured in the same run (OpenCV's windowed matchTemplate, np.bincount, the
plain per-frame loop, frame decoding alone, Open3D's plane detection), at the paper's 2590x1942
and the test size 648x486. Prints a table; --json writes the whole report with the machine and
versions. See docs/bench.md.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", metavar="FILE", help="write the report as JSON here")
    parser.add_argument("--size", choices=("test", "paper", "both"), default=None,
                        help="frame sizes: test 648x486, paper 2590x1942 (default both; test with --quick)")
    parser.add_argument("--backends", default="numpy,torch,jax", metavar="LIST",
                        help="comma-separated backends (default numpy,torch,jax; missing ones are skipped)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N for torch and jax (default cpu)")
    parser.add_argument("--repeat", type=int, default=None, metavar="N",
                        help="timed runs per figure after the warm-up (default 3; 2 with --quick)")
    parser.add_argument("--quick", action="store_true",
                        help="about a minute on 2 cores: fewer frames and points, test size only")


def run(args) -> int:
    import json
    import logging

    from lvlgpu.bench import bench_config, run_bench
    from lvlgpu.bench.report import format_batch, format_must_show, format_table
    from lvlgpu.errors import InputError
    from lvlgpu.io.atomic import check_writable_dir, write_text_atomic

    if args.repeat is not None and args.repeat < 1:
        raise InputError(f"must be >= 1, got {args.repeat}", key="--repeat")
    size = args.size or ("test" if args.quick else "both")
    config = bench_config(size=size, backends=args.backends, device=args.device, repeat=args.repeat,
                          quick=args.quick)
    if args.json:
        check_writable_dir(args.json, flag="--json")
    doc = run_bench(config)
    log = logging.getLogger("lvlgpu")
    for name, why in doc["skipped_backends"].items():
        log.warning("bench: backend %s skipped (%s)", name, why)
    print(format_table(doc["rows"]))
    from lvlgpu.bench.turntable import format_turntable

    for text in (format_batch(doc.get("batch")), format_turntable(doc.get("turntable")),
                 format_must_show(doc["must_show"])):
        if text:
            print(text)
    for err in doc["errors"]:
        log.error("bench: %s (%s, %s) failed: %s", err["stage"], err["size"], err["backend"], err["error"])
    if args.json:
        write_text_atomic(args.json, json.dumps(doc, indent=2) + "\n")
    return 1 if doc["errors"] else 0
