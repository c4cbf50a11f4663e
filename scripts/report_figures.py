"""report.html's figures: its size and writing time against the demo's run time, and a screenshot.

Runs `lvlgpu demo` --repeats times (each a fresh process, timed wall-clock), reads each run's
summary.json (``timings.report_s``: writing report.html; ``timings.total_s``: the run after the
simulation) and report.html's size, and reports medians and the ratios. With --big it also runs
`lvlgpu planes` on the simulator's room as a 1 M-point cloud, so the page holds the full
300 k-point budget. With --screenshot PNG it loads the last demo's report.html in headless
Chromium (lvlgpu.report.browser, as tests/test_report.py does) and saves the viewport.

    .venv/bin/python scripts/report_figures.py --repeats 3 --big --json docs/report-figures.json \
        --screenshot docs/img/demo-report.png
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _timed(cmd: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t


def _lvlgpu() -> list[str]:
    return [sys.executable, "-c", "import sys; from lvlgpu.cli.main import main; sys.exit(main())"]


def demo_runs(tmp: Path, repeats: int) -> tuple[dict, Path]:
    runs = []
    out = tmp / "demo"
    for _ in range(repeats):
        wall = _timed([*_lvlgpu(), "-q", "demo", "--out", str(out)])
        timings = json.loads((out / "summary.json").read_text())["timings"]
        runs.append({"demo_wall_s": round(wall, 3), "run_total_s": timings["total_s"],
                     "report_s": timings["report_s"], "report_bytes": (out / "report.html").stat().st_size})
    med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    return {"runs": runs, "median": med,
            "report_share_of_demo_wall": round(med["report_s"] / med["demo_wall_s"], 4),
            "report_share_of_run_total": round(med["report_s"] / med["run_total_s"], 4)}, out


def big_cloud(tmp: Path) -> dict:
    from lvlgpu.io.clouds import write_cloud
    from lvlgpu.sim import sample_room_cloud

    pts, cols, _ = sample_room_cloud(1_000_000, yaw_deg=23.5, tilt_deg=3.2, noise_m=0.003, seed=7)
    write_cloud(tmp / "room.ply", pts, cols)
    wall = _timed([*_lvlgpu(), "-q", "planes", str(tmp / "room.ply"), "-o", str(tmp / "planes")])
    summary = json.loads((tmp / "planes" / "summary.json").read_text())
    t = summary["timings_s"]
    return {"points": summary["points"], "planes": summary["planes"], "wall_s": round(wall, 3),
            "report_s": round(t["report_s"], 4), "report_bytes": (tmp / "planes" / "report.html").stat().st_size}


def screenshot(page: Path, png: Path) -> dict:
    from lvlgpu.io.atomic import write_bytes_atomic
    from lvlgpu.report.browser import load_page

    res = load_page(page, ready="window.lvlgpuReport && (window.lvlgpuReport.ready || window.lvlgpuReport.error)",
                    size=(1280, 1000))
    if res.errors or not res.ready:
        raise SystemExit(f"the report did not render cleanly: ready={res.ready}, errors={res.errors}")
    write_bytes_atomic(png, res.screenshot_png)
    return {"screenshot": str(png), "console_errors": len(res.errors)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3, help="demo runs (median)")
    p.add_argument("--big", action="store_true", help="also a 1 M-point cloud through lvlgpu planes")
    p.add_argument("--json", metavar="FILE", default="report-figures.json",
                   help="write the result here (default report-figures.json)")
    p.add_argument("--screenshot", metavar="PNG", help="save a headless-Chromium screenshot of the demo's report")
    args = p.parse_args(argv)

    from lvlgpu.io.atomic import write_text_atomic

    with tempfile.TemporaryDirectory(prefix="lvlgpu-report-figures-") as tmp:
        tmp = Path(tmp)
        demo, out = demo_runs(tmp, args.repeats)
        result = {"bench": "report", "python": platform.python_version(), "platform": platform.platform(),
                  "demo": demo}
        if args.big:
            result["planes_1M"] = big_cloud(tmp)
        if args.screenshot:
            result.update(screenshot(out / "report.html", Path(args.screenshot)))
    write_text_atomic(args.json, json.dumps(result, indent=2) + "\n")
    print(args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
