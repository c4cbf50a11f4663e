"""The turntable's speed (issue 22): a turntable scan beside the head path on the same frames.

The simulated hobby turntable scanner (presets/turntable-scanner.toml: 640x480, 320 steps) is
processed twice, interleaved, medians over the repeats after a warm-up: as the turntable it is
(``[scan] mount = "turntable"``) and as the workaround owners used before there was one, the
table's axis passed as a head axis (``mount = "head"``: the head path, its shift search and all,
on the very same frames). The targets: the turntable within 1.1x the head path, and 320 frames
of 640x480 from disk in at most 2 s on 2 cores.
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import time
from pathlib import Path

TARGET_RATIO = 1.1
TARGET_S = 2.0  # 320 frames of 640x480 on 2 cores


def head_twin_config(config):
    """The same scan set seen as a head: the table's axis as the head axis (the workaround)."""
    cal = dataclasses.replace(config.calibration, mount="head", working_radius_m=None)
    scan = dataclasses.replace(config.scan, mount="head", working_radius_m=None, working_height_m=None)
    return dataclasses.replace(config, scan=scan, calibration=cal)


def write_head_twin(root: Path, out: Path) -> Path:
    """A scan set folder ``out`` with the head twin's scan.toml and ``root``'s frames (hard links
    where the file system allows, copies elsewhere; a scan set refuses links out of it)."""
    import shutil

    from lvlgpu.io.scanset import ScanSet, write_scan_toml

    scan = ScanSet(root)
    for k in range(len(scan)):
        src = scan.frame_path(k)
        dst = Path(out) / src.relative_to(Path(root))
        dst.parent.mkdir(parents=True, exist_ok=True)
        if not dst.exists():
            try:
                os.link(src, dst)
            except OSError:
                shutil.copyfile(src, dst)
    write_scan_toml(out, head_twin_config(scan.config))
    return out


def _in_memory(root: Path, config=None):
    from lvlgpu.io.scanset import ScanSet

    scan = ScanSet(root)
    frames = [scan.read_frame(k) for k in range(len(scan))]

    class InMemory(ScanSet):
        def read_frame(self, k):
            return frames[k]

    mem = InMemory(root)
    if config is not None:
        mem.config = config
    return mem


def bench_turntable(folder: Path, *, steps: int = 320, width: int = 640, height: int = 480,
                    repeat: int = 3, seed: int = 0, root: Path | None = None) -> dict:
    """Time the turntable path against the head path on the same frames.

    Args:
        folder: where the simulated scan set is written (unless ``root`` is given).
        steps, width, height: the scan rendered (the preset's by default).
        repeat: timed runs of each after the warm-up.
        root: an existing turntable scan set to use instead.

    Returns:
        {"scan", "compute": {"turntable_s", "head_s", "ratio"} (frames decoded into memory
        first), "disk": {"turntable_s", "head_s", "ratio"} (decoding as it goes), "points",
        "targets", "cpus"}: medians, seconds.
    """
    from lvlgpu.config import CloudSettings
    from lvlgpu.engine.cloud import scan_to_cloud
    from lvlgpu.io.scanset import ScanSet
    from lvlgpu.sim.turntable import simulate_turntable, turntable_config

    folder = Path(folder)
    if root is None:
        cfg = turntable_config(steps=steps, width=width, height=height)
        root = simulate_turntable(folder / "table", config=cfg, seed=seed).root
    table = ScanSet(root)
    head = ScanSet(write_head_twin(Path(root), folder / "head-twin"))
    kinds = {"compute": {"turntable": _in_memory(Path(root)),
                         "head": _in_memory(Path(root), head.config)},
             "disk": {"turntable": table, "head": head}}
    out: dict = {"scan": {"steps": len(table), "width_px": table.shape[1], "height_px": table.shape[0]},
                 "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
                 "repeat": repeat}
    points = {}
    for kind, scans in kinds.items():
        walls = {name: [] for name in scans}
        for i in range(repeat + 1):
            for name, scan in scans.items():
                t0 = time.perf_counter()
                res = scan_to_cloud(scan, CloudSettings())
                if i:  # the first round warms up
                    walls[name].append(time.perf_counter() - t0)
                points[name] = int(len(res.points))
        med = {name: statistics.median(w) for name, w in walls.items()}
        out[kind] = {"turntable_s": med["turntable"], "head_s": med["head"],
                     "ratio": med["turntable"] / med["head"]}
    out["points"] = points
    out["targets"] = {"ratio_at_most": TARGET_RATIO, "disk_turntable_s_at_most": TARGET_S,
                      "ratio_met": out["disk"]["ratio"] <= TARGET_RATIO,
                      "time_met": out["disk"]["turntable_s"] <= TARGET_S}
    return out


def format_turntable(doc: dict | None) -> str:
    if not doc:
        return ""
    d, c = doc["disk"], doc["compute"]
    s = doc["scan"]
    return (f"turntable {s['width_px']}x{s['height_px']}, {s['steps']} frames: {d['turntable_s']:.2f} s from "
            f"disk vs the head path {d['head_s']:.2f} s on the same frames ({d['ratio']:.2f}x; target <= "
            f"{TARGET_RATIO}x, <= {TARGET_S:g} s); in memory {c['turntable_s']:.2f} vs {c['head_s']:.2f} s "
            f"({c['ratio']:.2f}x)")
