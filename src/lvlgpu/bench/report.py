"""The bench's report: machine and versions, the printed table, the JSON document."""

from __future__ import annotations

import datetime
import os
import platform


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _ram_bytes() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def _version(module: str) -> str | None:
    import importlib
    import importlib.util

    if importlib.util.find_spec(module) is None:
        return None
    try:
        return str(importlib.import_module(module).__version__)
    except Exception:  # noqa: BLE001 - a broken optional install is reported, not fatal
        return "import failed"


def machine_info(device: str = "cpu") -> dict:
    """CPU model, cores, RAM, platform, and the GPU's name when the run used one."""
    info = {"cpu": _cpu_model(), "cores": os.cpu_count(), "ram_bytes": _ram_bytes(),
            "platform": platform.platform(), "gpu": None}
    if device.startswith("cuda"):
        try:
            import torch

            if torch.cuda.is_available():
                idx = int(device.split(":")[1]) if ":" in device else 0
                info["gpu"] = torch.cuda.get_device_name(idx)
        except ImportError:
            pass
        if info["gpu"] is None:
            try:
                import jax

                info["gpu"] = str(jax.devices("gpu")[0].device_kind)
            except Exception:  # noqa: BLE001 - no GPU seen by jax either
                pass
    return info


def versions() -> dict:
    import sys

    import cv2
    import numpy as np

    from lvlgpu import __version__

    return {"lvlgpu": __version__, "python": sys.version.split()[0], "numpy": np.__version__,
            "opencv": cv2.__version__, "torch": _version("torch"), "jax": _version("jax"),
            "open3d": _version("open3d")}


def now_iso() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _fmt_rate(x) -> str:
    if x is None:
        return "-"
    for div, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if x >= div:
            return f"{x / div:.2f}{suffix}"
    return f"{x:.2f}"


def _fmt_mib(b) -> str:
    return "-" if b is None else f"{b / 2**20:.0f}"


def format_table(rows: list[dict]) -> str:
    """Plain-text table: one line per stage, size and backend, our rate beside the baseline's."""
    head = ("stage", "size", "backend", "unit/s", "ours", "ms/item", "baseline", "ms/item", "x base",
            "MiB", "compile s")
    lines = []
    for r in rows:
        o, b = r["ours"], r["baseline"] or {}
        lines.append((r["stage"], r["size"], f"{r['backend']}:{r['device']}", r["unit"],
                      _fmt_rate(o.get("rate_per_s")), f"{o['per_item_ms']:.3g}",
                      _fmt_rate(b.get("rate_per_s")),
                      "-" if b.get("per_item_ms") is None else f"{b['per_item_ms']:.3g}",
                      "-" if r.get("ratio") is None else f"{r['ratio']:.2f}",
                      _fmt_mib(o.get("peak_bytes")), f"{o['compile_s']:.2f}"))
    widths = [max(len(str(x)) for x in col) for col in zip(head, *lines)]
    out = ["  ".join(str(x).ljust(w) for x, w in zip(head, widths))]
    out.append("  ".join("-" * w for w in widths))
    out += ["  ".join(str(x).ljust(w) for x, w in zip(line, widths)) for line in lines]
    notes = sorted({f"{r['stage']}: {r['note']}" for r in rows if r.get("note")})
    out += [f"note: {n}" for n in notes]
    out.append("x base = baseline time / our time (> 1: ours is faster); MiB: peak memory of the "
               "first call (tracemalloc on numpy, see docs/bench.md)")
    return "\n".join(out)


def format_must_show(ms: dict) -> str:
    lines = []
    if "shift_per_pair_ms" in ms:
        s = ms["shift_per_pair_ms"]
        lines.append(f"2590x1942 shift per pair: ours {s['ours']:.1f} ms vs OpenCV matchTemplate "
                     f"{s['opencv_matchtemplate']:.1f} ms -> {'PASS' if s['pass'] else 'MISS'}")
    if "compute_per_frame_ms" in ms:
        c = ms["compute_per_frame_ms"]
        lines.append(f"2590x1942 compute per frame beyond decoding: {c['ours']:.1f} ms "
                     f"(target <= {c['target']:.0f} ms) -> {'PASS' if c['pass'] else 'MISS'}")
    return "\n".join(lines)


def format_batch(batch: dict | None) -> str:
    """One line per worker count of the batch throughput (the first count is the baseline)."""
    if not batch:
        return ""
    lines = [f"batch: {batch['scansets']} scan sets, {batch['frames']} frames, "
             f"{batch['cpu_count']} CPUs"]
    for r in batch["runs"]:
        lines.append(f"  workers {r['workers']}: {r['wall_s']:.2f} s, {r['scansets_per_hour']:.0f} "
                     f"scan sets/h, {r['frames_per_s']:.1f} frames/s, x{r['speedup']:.2f} vs "
                     f"{batch['runs'][0]['workers']} worker(s)")
    return "\n".join(lines)


def emit_json(doc: dict, path=None, *, indent: int = 1) -> None:
    """A benchmark script's result: written to ``path`` (atomically, so a killed run leaves an
    earlier file intact), or printed where no path is given."""
    import json

    text = json.dumps(doc, indent=indent)
    if path:
        from lvlgpu.io.atomic import write_text_atomic

        write_text_atomic(path, text + "\n")
    else:
        print(text)
