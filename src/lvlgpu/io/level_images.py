"""Level-image folders: DIR/level.tiff (float32 depth), DIR/color.png (RGBA), DIR/level.json
(CONVENTIONS.md "Level images"; "rotation", the 3x3 levelling matrix, where R(h, v) cannot express it)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lvlgpu.errors import InputError

LEVEL_JSON_KEYS = ("axis", "image_axes", "level_m", "thickness_m", "qd_m", "origin_m", "width_px",
                   "height_px", "rotation_deg", "points")


def write_level_image(directory: str | Path, image) -> Path:
    """Write a :class:`lvlgpu.levels.LevelImage` as one folder, atomically (one folder swap)."""
    from lvlgpu.io.atomic import atomic_dir
    from lvlgpu.io.images import write_float_tiff, write_image

    directory = Path(directory)
    with atomic_dir(directory) as tmp:
        write_float_tiff(tmp / "level.tiff", image.depth)
        write_image(tmp / "color.png", image.color)
        (tmp / "level.json").write_text(json.dumps(image.to_json(), indent=2) + "\n")
    return directory


def read_level_image(directory: str | Path):
    """Read a folder written by :func:`write_level_image` (count is 1 where occupied: the files
    keep no counts).

    Raises:
        InputError: a missing or unreadable file, a missing key, images of the wrong size.
    """
    import cv2

    from lvlgpu.io.images import read_float_tiff
    from lvlgpu.levels.image import LevelImage, check_axis
    from lvlgpu.levels.rotation import check_rotation_matrix

    directory = Path(directory)
    path = directory / "level.json"
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError("missing level.json", path=path) from None
    except (OSError, ValueError) as exc:
        raise InputError(f"not a readable level.json ({exc})", path=path) from None
    missing = [k for k in LEVEL_JSON_KEYS if k not in meta]
    if missing:
        raise InputError(f"missing key {missing[0]!r}", path=path)
    depth = read_float_tiff(directory / "level.tiff").astype(np.float32)
    bgra = cv2.imread(str(directory / "color.png"), cv2.IMREAD_UNCHANGED)
    if bgra is None or bgra.ndim != 3 or bgra.shape[2] != 4:
        raise InputError("not an RGBA PNG", path=directory / "color.png")
    color = cv2.cvtColor(bgra, cv2.COLOR_BGRA2RGBA)
    shape = (int(meta["height_px"]), int(meta["width_px"]))
    if depth.shape != shape or color.shape[:2] != shape:
        raise InputError(f"images are not {shape[1]}x{shape[0]} px as level.json says", path=path)
    matrix = None
    if meta.get("rotation") is not None:
        try:
            matrix = check_rotation_matrix(meta["rotation"])
        except InputError as exc:
            raise InputError(exc.reason, path=path, key="rotation") from None
    return LevelImage(depth=depth, color=color, count=np.isfinite(depth).astype(np.int32),
                      axis=check_axis(meta["axis"]), image_axes=tuple(meta["image_axes"]),
                      level_m=float(meta["level_m"]), thickness_m=float(meta["thickness_m"]),
                      qd_m=float(meta["qd_m"]), origin_m=tuple(float(o) for o in meta["origin_m"]),
                      rotation_deg=tuple(float(a) for a in meta["rotation_deg"]), points=int(meta["points"]),
                      matrix=matrix)
