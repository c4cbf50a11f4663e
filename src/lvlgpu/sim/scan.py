"""Simulated scan sets on disk, with their ground truth beside them (``<scan set>.truth/``)."""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from lvlgpu.config import (CalibrationConfig, CameraConfig, ScanSetConfig, load_scanset_config,
                           preset_path)
from lvlgpu.errors import InputError
from lvlgpu.io.atomic import atomic_dir, write_bytes_atomic, write_text_atomic
from lvlgpu.io.scanset import ScanSet, write_frame, write_scan_toml
from lvlgpu.sim.calibrated import prepare_calibrated, render_calibrated
from lvlgpu.sim.render import ambient_frame, compose, frame_labels, laser_rows
from lvlgpu.sim.room import Room, default_room

TRUTH_SUFFIX = ".truth"
TRUTH_CALIBRATION = "calibration.toml"  # a calibrated device's true [calibration], in the truth folder
PLAIN_PAIR_FRACTION = 0.5  # share of the central window that must be the plain wall, both frames


def truth_dir_for(scanset_dir: str | Path) -> Path:
    """``<scanset_dir>.truth``: the truth lives beside the scan set, never inside it."""
    p = Path(scanset_dir)
    return p.with_name(p.name + TRUTH_SUFFIX)


def sim_config(*, steps: int = 180, width: int = 648, height: int = 486) -> ScanSetConfig:
    """The test scanner preset at another size and step count, with the same horizontal field of view.

    The focal length (mm) is scaled with the width; the pixel pitch stays the preset's.
    """
    base = load_scanset_config(preset_path("test-scanner"))
    for name, value in (("--steps", steps), ("--width", width), ("--height", height)):
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"must be a whole number, got {value!r}", key=name)
    cam = base.camera
    camera = CameraConfig(width_px=width, height_px=height,
                          focal_length_mm=cam.focal_length_mm * width / cam.width_px,
                          pixel_size_mm=cam.pixel_size_mm)
    scan = dataclasses.replace(base.scan, steps=steps)
    return ScanSetConfig(camera=camera, laser=base.laser, scan=scan)


@dataclass(frozen=True)
class SimResult:
    """What :func:`simulate_scanset` wrote.

    Attributes:
        config: the scan set's configuration (as in its scan.toml).
        root: the scan set folder.
        truth_dir: ``<root>.truth`` holding truth.npz and planes.json.
        truth: the truth arrays (see :func:`load_truth`), plus "planes".
        room: the scene.
    """

    config: ScanSetConfig
    root: Path
    truth_dir: Path
    truth: dict
    room: Room
    calibration: CalibrationConfig | None = None  # the rendered device's true calibration

    def scanset(self) -> ScanSet:
        return ScanSet(self.root)


def simulate_scanset(out_dir: str | Path, *, steps: int = 180, width: int = 648, height: int = 486,
                     seed: int = 0, config: ScanSetConfig | None = None, room: Room | None = None,
                     jitter_deg: float = 0.0, noise_dn: float = 2.0, workers: int | None = None,
                     progress: Callable[[int], None] | None = None,
                     true_position_m=None, true_start_angle_deg: float | None = None) -> SimResult:
    """Render a scan set of the room into ``out_dir`` and its truth into ``<out_dir>.truth/``.

    Args:
        out_dir: the scan set folder (created; existing frames are overwritten).
        steps: K frames over a full turn (ignored when ``config`` is given).
        width, height: frame size in pixels (ignored when ``config`` is given); the test scanner's
            horizontal field of view is kept.
        seed: seeds the sensor noise and the angle jitter.
        config: a full scan set configuration (camera, laser, scan) to use instead.
        room: the scene (default :func:`default_room`).
        jitter_deg: standard deviation of the stepper's angle error per frame, degrees; the actual
            angles are in the truth (``angles_rad``), scan.toml keeps the nominal ones.
        noise_dn: sensor noise standard deviation, DN.
        workers: threads rendering frames (default: the CPU count, at most 8).
        progress: called with 1 after each frame is written.
        true_position_m, true_start_angle_deg: where the head really is (default: as in the
            config). The frames are rendered from this true pose; scan.toml keeps the config's
            (nominal, as measured with a tape) pose. The truth records both.

    Returns:
        A :class:`SimResult`.
    """
    if config is None:
        config = sim_config(steps=steps, width=width, height=height)
    room = default_room() if room is None else room
    nominal_config = config
    config = _true_config(config, true_position_m, true_start_angle_deg)
    room.check_inside(config.scan.position_m)
    for name, value in (("jitter_deg", jitter_deg), ("noise_dn", noise_dn)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise InputError(f"must be a number >= 0, got {value!r}", key=name)
    root = Path(out_dir)
    truth_dir = truth_dir_for(root)
    if root.exists() and not root.is_dir():
        raise InputError("exists and is not a folder", path=root)
    cam = config.camera
    k_frames, height, width = config.scan.steps, cam.height_px, cam.width_px
    nominal = np.deg2rad(np.asarray(config.scan.angles_deg(), np.float64))
    jitter_rng = np.random.default_rng([seed, 0x5EED])
    angles = nominal + np.deg2rad(jitter_deg) * jitter_rng.standard_normal(k_frames)

    # the central window a shift estimator would match: the middle half in both directions
    win = (slice(height // 4, height - height // 4), slice(width // 4, width - width // 4))
    plain_id = room.surface(room.plain_wall).id

    device = config.calibration  # a calibrated head is rendered through its camera model
    # a real head's scan set knows only the data sheet and the pose measured with a tape
    nominal_config = dataclasses.replace(nominal_config, calibration=None)

    def one(k: int) -> dict:
        if device is not None:
            image, rows, sid, poster = render_calibrated(
                room, config, device, float(angles[k]), rng=np.random.default_rng([seed, k]),
                noise_dn=noise_dn)
            write_frame(building, config, k, image)
        else:
            rows = laser_rows(room, config, float(angles[k]))
            image, saturated = compose(ambient_frame(room, config, float(angles[k])), rows,
                                       laser_color=config.laser.color,
                                       rng=np.random.default_rng([seed, k]), noise_dn=noise_dn)
            write_frame(building, config, k, image)
            sid, poster = frame_labels(room, config, float(angles[k]))
            rows["saturated"] = saturated
        rows["plain_fraction"] = float(np.mean(sid[win] == plain_id))
        rows["laser_object_in_row"] = poster.any(axis=1)
        if progress is not None:
            progress(1)
        return rows

    workers = workers or min(8, os.cpu_count() or 1)
    # build the shared panorama (and a calibrated head's pixel rays) once, before the threads
    if device is None:
        ambient_frame(room, config, float(angles[0]))
    else:
        prepare_calibrated(room, config, device)
    # the scan set is built under a temporary name and renamed when complete: an interrupted
    # simulation leaves no partial scan set, and an earlier one at the same path intact
    with atomic_dir(root) as building:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            per_frame = list(pool.map(one, range(k_frames)))
        write_scan_toml(building, nominal_config)

    def stack(key):
        return np.stack([r[key] for r in per_frame])

    nxt = np.roll(angles, -1)
    nxt[-1] += 2.0 * math.pi
    step = np.mod(nxt - angles + math.pi, 2.0 * math.pi) - math.pi
    plain_fraction = np.array([r["plain_fraction"] for r in per_frame])
    truth = {
        "laser_u": stack("laser_u"),
        "depth": stack("depth"),
        "points": stack("points"),
        "colors": np.clip(np.rint(stack("colors")), 0, 255).astype(np.uint8),
        "surface_id": stack("surface_id").astype(np.int32),
        "saturated": stack("saturated"),
        "laser_object": stack("laser_object"),
        "reflection_u": stack("reflection_u"),
        "visible": stack("visible"),
        "occluded": stack("occluded"),
        "amplitude": stack("amplitude"),
        "laser_object_in_row": stack("laser_object_in_row"),
        "angles_rad": angles,
        "shift_px": cam.f_px * np.tan(step),
        "plain_fraction": plain_fraction,
        "plain_wall_pair": (plain_fraction >= PLAIN_PAIR_FRACTION)
        & (np.roll(plain_fraction, -1) >= PLAIN_PAIR_FRACTION),
        "f_px": np.float64(cam.f_px),
        "cx": np.float64(cam.cx),
        "cy": np.float64(cam.cy),
        "baseline_m": np.float64(config.laser.baseline_m),
        "position_m": np.asarray(config.scan.position_m, np.float64),
        "start_angle_deg": np.float64(config.scan.start_angle_deg),
        "nominal_position_m": np.asarray(nominal_config.scan.position_m, np.float64),
        "nominal_start_angle_deg": np.float64(nominal_config.scan.start_angle_deg),
        "surface_names": np.array([s.name for s in room.surfaces]),
        "surface_kinds": np.array([s.kind for s in room.surfaces]),
        "seed": np.int64(seed),
        "noise_dn": np.float64(noise_dn),
        "jitter_deg": np.float64(jitter_deg),
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, **truth)
    planes = planes_document(room)
    with atomic_dir(truth_dir) as building:
        write_bytes_atomic(building / "truth.npz", buf.getvalue())
        write_text_atomic(building / "planes.json", json.dumps(planes, indent=1) + "\n")
        if device is not None:  # the device's true calibration, for `--calibration` and checks
            write_text_atomic(building / TRUTH_CALIBRATION, calibration_toml(device))
    truth["planes"] = planes["planes"]
    return SimResult(config=nominal_config, root=root, truth_dir=truth_dir, truth=truth, room=room,
                     calibration=device)


def calibration_toml(calibration: CalibrationConfig) -> str:
    """A ``--calibration`` file: the ``[calibration]`` table alone."""
    import tomli_w

    return tomli_w.dumps({"calibration": calibration.to_dict()})


def realistic_config(*, steps: int = 180, width: int = 648, height: int = 486) -> ScanSetConfig:
    """The realistic device (presets/realistic-scanner.toml, its [calibration] the truth) at
    another size and step count: the same lens and field of view, the principal point's offset
    from the centre and the focal lengths scaled with the width (as :func:`sim_config` scales
    the nominal camera)."""
    base = load_scanset_config(preset_path("realistic-scanner"))
    nominal = sim_config(steps=steps, width=width, height=height)
    cal, cam = base.calibration, base.camera
    scale = width / cam.width_px
    k = cal.camera_matrix
    cx = (k[0][2] - (cam.width_px - 1) / 2.0) * scale + (width - 1) / 2.0
    cy = (k[1][2] - (cam.height_px - 1) / 2.0) * scale + (height - 1) / 2.0
    matrix = ((k[0][0] * scale, 0.0, cx), (0.0, k[1][1] * scale, cy), (0.0, 0.0, 1.0))
    return dataclasses.replace(nominal, calibration=dataclasses.replace(cal, camera_matrix=matrix))


def _true_config(config: ScanSetConfig, position_m, start_angle_deg) -> ScanSetConfig:
    """The config with the head where it really is (the frames are rendered from there)."""
    changes = {}
    if position_m is not None:
        changes["position_m"] = position_m
    if start_angle_deg is not None:
        changes["start_angle_deg"] = start_angle_deg
    if not changes:
        return config
    return dataclasses.replace(config, scan=dataclasses.replace(config.scan, **changes))


def cloud_error(cloud, truth: dict, room: Room, cx: float):
    """A cloud against the simulator's truth: point-to-surface distances (m) of its true laser
    points, the share of visible rows giving one, and the colour errors (0-255).

    ``cloud`` has points, colors and extra frame, row, ppx (a CloudResult, or a ``cloud --extra``
    file read back); ``cx`` is the principal point the cloud was made with (ppx = u - cx). A point
    is a true laser point when its column is within 2 px of the rendered stripe.

    Returns:
        (distances (M,) float64, rows share float, colour errors (M', 3) int).
    """
    f, r = cloud.extra["frame"].astype(np.int64), cloud.extra["row"].astype(np.int64)
    u = cloud.extra["ppx"] + cx
    true_point = np.abs(u - truth["laser_u"][f, r]) <= 2
    sid = truth["surface_id"][f, r]
    ok = true_point & (sid >= 0)
    axis = np.array([s.axis for s in room.surfaces])
    offset = np.array([s.offset_m for s in room.surfaces])
    dist = np.abs(cloud.points[ok, axis[sid[ok]]].astype(np.float64) - offset[sid[ok]])
    found = np.zeros_like(truth["visible"])
    found[f[true_point], r[true_point]] = True
    colour = np.abs(cloud.colors[true_point].astype(int) - truth["colors"][f, r][true_point].astype(int))
    return dist, float(found[truth["visible"]].mean()), colour


def planes_document(room: Room) -> dict:
    """planes.json of the truth: the room's planes, and every surface's id, name and kind."""
    return {"planes": room.planes(),
            "surfaces": [{"id": s.id, "name": s.name, "kind": s.kind, "in_room": s.in_room}
                         for s in room.surfaces]}


def load_truth(scanset_dir: str | Path) -> dict:
    """Read ``<scanset_dir>.truth/``: the truth.npz arrays plus "planes" from planes.json."""
    tdir = truth_dir_for(scanset_dir)
    npz = tdir / "truth.npz"
    pj = tdir / "planes.json"
    for p in (npz, pj):
        if not p.is_file():
            raise InputError("no simulator truth here", path=p)
    try:
        with np.load(npz, allow_pickle=False) as data:
            truth = {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise InputError(f"unreadable truth ({exc})", path=npz) from None
    try:
        truth["planes"] = json.loads(pj.read_text("utf-8"))["planes"]
    except (ValueError, KeyError) as exc:
        raise InputError(f"unreadable planes ({exc})", path=pj) from None
    return truth
