"""Acquisition: turn the head through K equal steps, capture a frame at each, write a scan set.

For k in 0..K-1 (only the missing ones when resuming): move to phi_k = start + 360 k / K,
wait until the controller reports Idle, wait the settle time, make sure the laser is on,
capture, write frame k atomically (lossless PNG unless scan.frames says JPEG) and append one
line to ``acquisition.jsonl``. ``scan.toml`` is written first, so an interrupted scan set says
what it was meant to be and ``resume`` can finish it; the laser is switched off at the end (and
by :class:`~lvlgpu.hardware.grbl.GrblHead` on every failure).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Iterable

from lvlgpu.config import ScanSetConfig, load_scanset_config
from lvlgpu.errors import InputError
from lvlgpu.io.scanset import SCAN_TOML, write_frame, write_scan_toml

log = logging.getLogger(__name__)

LOG_NAME = "acquisition.jsonl"


@dataclass(frozen=True)
class AcquisitionResult:
    """What one acquisition run did.

    Attributes:
        root: the scan set folder.
        captured: frame indices captured by this run, in order.
        skipped: frames already present (resume) and not captured again.
    """

    root: Path
    captured: tuple[int, ...]
    skipped: int


def with_steps(config: ScanSetConfig, steps: int | None) -> ScanSetConfig:
    """``config`` with scan.steps replaced (the ``--steps`` override); unchanged for None."""
    if steps is None:
        return config
    return dataclasses.replace(config, scan=dataclasses.replace(config.scan, steps=steps))


def missing_frames(root: str | Path, config: ScanSetConfig) -> list[int]:
    """Indices k whose frame file is not in the scan set yet, ascending."""
    root = Path(root)
    return [k for k in range(config.scan.steps) if not (root / config.scan.frames.format(k=k)).is_file()]


def resolve_config(root: str | Path, config: ScanSetConfig | None, *, resume: bool,
                   steps: int | None = None) -> ScanSetConfig:
    """Check the output folder and return the settings to acquire with (writes nothing).

    A new scan needs ``config`` and an absent or empty folder. A resumed one keeps the scan
    set's own ``scan.toml``; a ``config`` (or ``steps``) given as well must agree with it.

    Raises:
        InputError: the folder holds something else, or the settings disagree (naming the key).
    """
    root = Path(root)
    toml = root / SCAN_TOML
    if config is not None:
        config = with_steps(config, steps)
    if resume:
        if not toml.is_file():
            raise InputError(f"nothing to resume (no {SCAN_TOML}); run without --resume", path=root,
                             key="--resume")
        existing = load_scanset_config(toml)
        wanted = config if config is not None else with_steps(existing, steps)
        if wanted != existing:
            ours, theirs = wanted.to_dict(), existing.to_dict()
            diff = [f"{s}.{k}" for s in ours for k in ours[s] if ours[s].get(k) != theirs[s].get(k)]
            raise InputError(f"differs from the scan set being resumed ({', '.join(diff)}); drop "
                             "--config/--steps or start a new scan set", path=toml, key="--config")
        return existing
    if config is None:
        raise InputError("a new scan needs --config (or --resume to finish one)", key="--config")
    if root.exists():
        if not root.is_dir():
            raise InputError("exists and is not a folder", path=root, key="-o")
        if any(root.iterdir()):
            raise InputError("folder is not empty; use --resume to finish a scan set there, or "
                             "another -o", path=root, key="-o")
    return config


def start_scanset(root: str | Path, config: ScanSetConfig) -> None:
    """Write ``scan.toml`` of a new scan set (atomically) unless it is already there."""
    if not (Path(root) / SCAN_TOML).is_file():
        write_scan_toml(root, config)


def _append_log(path: Path, record: dict) -> None:
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(json.dumps(record) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def read_log(root: str | Path) -> list[dict]:
    """The acquisition log's records (one dict per captured frame), in order."""
    path = Path(root) / LOG_NAME
    if not path.is_file():
        return []
    records = []
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if line:
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:  # the last line of a killed run may be cut short
                log.warning("%s: skipping a damaged line", path)
    return records


def acquire(head, camera, root: str | Path, config: ScanSetConfig, *, feed: float,
            settle_s: float = 0.0, indices: Iterable[int] | None = None,
            progress: Callable | None = None, sleep: Callable[[float], None] = time.sleep
            ) -> AcquisitionResult:
    """Capture the frames of a scan set whose ``scan.toml`` is already written.

    Args:
        head: an open GrblHead (or anything with ``move_to``, ``laser``, ``laser_is_on``,
            ``position_deg``).
        camera: a Camera (``capture(k, angle_deg)`` -> (H, W, 3) uint8 RGB).
        root: the scan set folder.
        config: its settings (frame count, angles, frame pattern, image size).
        feed: head speed, degrees per minute.
        settle_s: seconds to wait after each move before capturing (vibration).
        indices: frames to capture (default: the missing ones), ascending.
        progress: wraps the iterable of frame indices (a progress bar); identity when None.

    Returns:
        AcquisitionResult. The laser is off when it returns; on an exception the caller's
        ``with GrblHead(...)`` block switches it off.
    """
    if not (isinstance(settle_s, (int, float)) and math.isfinite(settle_s) and settle_s >= 0):
        raise InputError(f"must be >= 0 seconds, got {settle_s!r}", key="--settle")
    root = Path(root)
    todo = missing_frames(root, config) if indices is None else list(indices)
    skipped = config.scan.steps - len(todo)
    if skipped and indices is None:
        log.info("%d of %d frames already present; capturing %d", skipped, config.scan.steps, len(todo))
    angles = config.scan.angles_deg()
    log_path = root / LOG_NAME
    t0 = time.monotonic()
    captured = []
    steps = todo if progress is None else progress(todo)
    for k in steps:
        phi = angles[k]
        status = head.move_to(phi, feed=feed)
        if settle_s:
            sleep(settle_s)
        if not head.laser_is_on:
            head.laser(True)
        rgb = camera.capture(k, phi)
        path = write_frame(root, config, k, rgb)
        reported = head.position_deg(status)
        if reported is not None and abs(reported - phi) > 0.1:
            log.warning("frame %d: head reports %.3f deg, commanded %.3f deg", k, reported, phi)
        _append_log(log_path, {
            "k": k, "commanded_deg": phi, "reported_deg": reported,
            "time": datetime.now(timezone.utc).isoformat(timespec="milliseconds"),
            "elapsed_s": round(time.monotonic() - t0, 4),
            "frame": path.relative_to(root).as_posix()})
        captured.append(k)
    head.laser(False)
    return AcquisitionResult(root=root, captured=tuple(captured), skipped=skipped)


# ----------------------------------------------------------------------------------------------
# Calibration captures (CONVENTIONS.md, "Calibration captures and `lvlgpu calibrate`")

CALIBRATION_MODES = ("camera", "laser", "axis")
DEFAULT_VIEWS = {"camera": 12, "laser": 6, "axis": 7}


def captures_folder(out: str | Path, mode: str) -> Path:
    """The folder a ``--calibrate MODE`` run writes: OUT/MODE, or OUT itself where it is named
    after the mode already (``-o captures/laser``)."""
    out = Path(out)
    return out if out.name == mode else out / mode


def check_captures_folder(folder: str | Path) -> Path:
    """Refuse a capture folder that already holds files (a calibration mixes no two sessions)."""
    folder = Path(folder)
    if folder.exists():
        if not folder.is_dir():
            raise InputError("exists and is not a folder", path=folder, key="-o")
        if any(folder.iterdir()):
            raise InputError("folder is not empty; captures of one session go in a new folder",
                             path=folder, key="-o")
    return folder


def acquire_calibration(head, camera, folder: str | Path, mode: str, *, views: int, feed: float,
                        step_deg: float = 3.0, settle_s: float = 0.0,
                        wait: Callable[[int], None] | None = None, progress: Callable | None = None,
                        sleep: Callable[[float], None] = time.sleep, mount: str = "head") -> list[Path]:
    """Take the images of one calibration step.

    - ``camera``: ``views`` board views, laser off, the head still; NN.png.
    - ``laser``: per pose NN-off.png (laser off) then NN.png (laser on), the head still.
    - ``axis``: the head (or the turntable, ``mount``) at phi_i = i step_deg, laser off, NN.png;
      axis.toml (step_deg, and mount where it is a turntable) first.

    Args:
        head: an open GrblHead (``move_to``, ``laser``, ``laser_is_on``).
        camera: a Camera.
        folder: the step's folder (new or empty).
        views: images (camera, axis) or poses (laser) to take.
        wait: called with the view index before a camera or laser view (the user places the
            board; the CLI waits for Enter); None: no wait.

    Returns:
        The files written, in order. The laser is off when it returns.
    """
    from lvlgpu.io.images import write_image

    if mode not in CALIBRATION_MODES:
        raise InputError(f"must be one of {', '.join(CALIBRATION_MODES)}, got {mode!r}", key="--calibrate")
    if not (isinstance(views, int) and views >= 1):
        raise InputError(f"must be >= 1, got {views!r}", key="--views")
    if not (math.isfinite(step_deg) and step_deg != 0):
        raise InputError(f"must be a non-zero number of degrees, got {step_deg!r}", key="--step-deg")
    folder = Path(folder)
    written = []
    if mode == "axis":
        from lvlgpu.io.atomic import write_text_atomic

        text = f"step_deg = {float(step_deg)!r}\n" + ("" if mount == "head" else f'mount = "{mount}"\n')
        write_text_atomic(folder / "axis.toml", text)
        written.append(folder / "axis.toml")
    head.laser(False)
    steps = range(views) if progress is None else progress(range(views))
    for i in steps:
        phi = i * float(step_deg) if mode == "axis" else 0.0
        if mode == "axis":  # the head turns, the board stays
            head.move_to(phi, feed=feed)
            if settle_s:
                sleep(settle_s)
        elif wait is not None:  # the head stays, the user moves the board
            wait(i)
        shots = [(f"{i:02d}-off.png", False), (f"{i:02d}.png", True)] if mode == "laser" else \
            [(f"{i:02d}.png", False)]
        for name, laser_on in shots:
            if head.laser_is_on != laser_on:
                head.laser(laser_on)
            path = folder / name
            write_image(path, camera.capture(i, phi))
            written.append(path)
    head.laser(False)
    return written
