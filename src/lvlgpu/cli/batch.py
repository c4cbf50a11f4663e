"""Run many scan sets: each SCANSET (a scan set, a folder of scan sets, or a glob) becomes
ROOT/<name>/ in the `lvlgpu run` layout; ROOT/batch.json and batch.csv summarise the batch.
ROOT/report.html is the batch's index page, linking to each scan set's report.html.
Finished scan sets are skipped on a rerun while their inputs and settings are unchanged.
Exit status 0 when every scan set finished, 1 when some failed (the others still finish).
With --groups each SCANSET is a place (a folder of several scan sets of one place): its scan sets
are registered and merged into ROOT/<place>/ in the `lvlgpu run A B ...` layout."""

from __future__ import annotations

from lvlgpu.cli.common import (add_calibration_argument, add_cloud_arguments, add_level_arguments,
                               add_report_argument,
                               cloud_settings_from_args, level_options_from_args, progress)


def add_arguments(parser):
    parser.add_argument("scansets", nargs="+", metavar="SCANSET",
                        help="scan set folder, folder of scan sets, or glob (quote it)")
    parser.add_argument("-o", "--out", required=True, metavar="ROOT", help="output folder")
    parser.add_argument("--workers", type=int, default=1, metavar="N",
                        help="local worker processes (default 1: in this process)")
    parser.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                        help="submit the scan sets to this Dask scheduler instead (its workers "
                             "need lvlgpu installed and must see the same paths)")
    parser.add_argument("--force", action="store_true", help="redo finished scan sets too")
    parser.add_argument("--groups", action="store_true",
                        help="each argument is a place holding several scan sets: register and merge them")
    parser.add_argument("--hash-frames", action="store_true",
                        help="decide what is finished by frame contents (SHA-256), not size + mtime")
    add_cloud_arguments(parser)
    add_calibration_argument(parser)
    add_level_arguments(parser)
    add_report_argument(parser)


def run(args) -> int:
    import logging
    from pathlib import Path

    from lvlgpu.engine.batch import SUMMARY_JSON, run_batch

    log = logging.getLogger("lvlgpu")

    def report(res: dict) -> None:
        if res["status"] == "failed":
            log.error("%s: FAILED: %s", res["name"], res["error"])
        elif res["status"] == "skipped":
            log.info("%s: skipped (finished earlier, inputs and settings unchanged)", res["name"])
        else:
            log.info("%s: %s frames -> %s points, %s planes in %.1f s", res["name"], res["frames"],
                     res["points"], res["planes"], res["wall_s"])

    summary = run_batch(args.scansets, args.out, cloud_settings=cloud_settings_from_args(args),
                        level_options=level_options_from_args(args), workers=args.workers,
                        scheduler=args.scheduler, force=args.force, hash_frames=args.hash_frames,
                        progress=progress, on_result=report, report=not args.no_report,
                        groups=args.groups)
    t = summary["totals"]
    log.info("batch: %d ok, %d skipped, %d failed of %d in %.1f s (%s scan sets/h, %s frames/s) -> %s",
             t["ok"], t["skipped"], t["failed"], t["scansets"], t["wall_s"], t["scansets_per_hour"],
             t["frames_per_s"], Path(args.out) / SUMMARY_JSON)
    failed = [r["name"] for r in summary["scansets"] if r["status"] == "failed"]
    if failed:
        log.error("batch: %d scan set(s) failed: %s", len(failed), ", ".join(failed))
        return 1
    return 0
