"""Scan sets on disk: ``scan.toml`` plus K frames (CONVENTIONS.md, "Scan set on disk").

Frames are read lazily, one at a time; nothing holds all K in memory.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from lvlgpu.config import ScanSetConfig, dumps_scanset_config, load_scanset_config
from lvlgpu.errors import InputError
from lvlgpu.io.atomic import write_bytes_atomic, write_text_atomic
from lvlgpu.io.images import encode_image, read_image_rgb

SCAN_TOML = "scan.toml"


class ScanSet:
    """A scan set folder.

    Args:
        root: the folder holding ``scan.toml``.
        check_frames: check at open time that every frame file exists (cheap: no decoding).
    """

    def __init__(self, root: str | Path, *, check_frames: bool = True):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError("no such scan set folder", path=self.root)
        toml = self.root / SCAN_TOML
        if not toml.is_file():
            raise InputError(f"not a scan set (no {SCAN_TOML})", path=self.root)
        self.config: ScanSetConfig = load_scanset_config(toml)
        cam = self.config.camera
        self._orient = {"rotate": cam.rotate, "flip": cam.flip}
        self._checked: list[Path] | None = None  # every frame's path, once check_frames passed
        if check_frames:
            self._checked = self._check_frames()

    def _check_frames(self) -> list[Path]:
        """Every frame's path, checked: it exists and is a file.

        The pattern cannot climb out of the scan set (scan.toml's check refuses ``../`` and
        absolute paths), and links the owner made are followed: a frames folder that is a link to
        a data disk is a normal thing to do (issue 30). A link to nowhere is named as such. One
        listing per frame folder, not one ``stat`` per frame (issue 23)."""
        paths = [self.root / self.config.scan.frames.format(k=k) for k in range(len(self))]
        folders: dict[Path, dict] = {}
        for k, p in enumerate(paths):
            if p.parent not in folders:
                folders[p.parent] = self._folder(p.parent)
            entry = folders[p.parent].get(p.name)
            if entry is not None and entry.is_symlink() and not p.exists():
                raise InputError(f"frame {k} is a link to nowhere (-> {os.readlink(p)})", path=p)
            if entry is None or not entry.is_file():  # DirEntry.is_file follows a link
                raise InputError(f"missing frame {k} of {len(self)}", path=p)
        return paths

    def _folder(self, folder: Path) -> dict:
        """A frame folder's entries by name; InputError where it is a link to nowhere."""
        try:
            with os.scandir(folder) as it:
                return {e.name: e for e in it}
        except (FileNotFoundError, NotADirectoryError):
            self._check_links(folder)
            return {}

    def _check_links(self, folder: Path) -> None:
        """InputError naming the first link on the way to ``folder`` that points nowhere."""
        p = self.root
        for part in folder.relative_to(self.root).parts:
            p = p / part
            if p.is_symlink() and not p.exists():
                raise InputError(f"the frames folder is a link to nowhere (-> {os.readlink(p)})",
                                 path=p, key="scan.frames")
            if not p.exists():
                return

    @property
    def name(self) -> str:
        return self.root.resolve().name

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of every frame as read: turned as ``[camera] rotate`` says."""
        return self.config.camera.image_shape

    def __len__(self) -> int:
        return self.config.scan.steps

    def frame_path(self, k: int) -> Path:
        """Path of frame k (inside the scan set by its pattern; links are followed)."""
        if not 0 <= k < len(self):
            raise IndexError(f"frame {k} out of range 0..{len(self) - 1}")
        if self._checked is not None:
            return self._checked[k]
        return self.root / self.config.scan.frames.format(k=k)

    def read_frame(self, k: int) -> np.ndarray:
        """Frame k as (H, W, 3) uint8 RGB (:attr:`shape`), checked against the camera size as
        stored and turned as the camera was mounted."""
        return read_image_rgb(self.frame_path(k), expect_shape=self.config.camera.stored_shape,
                              **self._orient)

    def frames(self, indices: Iterable[int] | None = None) -> Iterator[np.ndarray]:
        """Frames one at a time (lazy)."""
        for k in range(len(self)) if indices is None else indices:
            yield self.read_frame(k)

    def angles_rad(self) -> np.ndarray:
        """(K,) head angle phi_k of each frame, radians (float64)."""
        return np.deg2rad(np.asarray(self.config.scan.angles_deg(), dtype=np.float64))


def write_scan_toml(root: str | Path, config: ScanSetConfig) -> Path:
    root = Path(root)
    path = root / SCAN_TOML
    write_text_atomic(path, dumps_scanset_config(config))
    return path


def write_frame(root: str | Path, config: ScanSetConfig, k: int, rgb: np.ndarray) -> Path:
    """Write frame k atomically (lossless PNG unless the pattern says JPEG)."""
    cam = config.camera  # frames are written as stored (write_scanset's caller turns nothing)
    if rgb.shape != (cam.height_px, cam.width_px, 3) or rgb.dtype != np.uint8:
        raise InputError(f"frame {k} must be ({cam.height_px}, {cam.width_px}, 3) uint8, "
                         f"got {rgb.shape} {rgb.dtype}", key="frame")
    path = Path(root) / config.scan.frames.format(k=k)
    write_bytes_atomic(path, encode_image(rgb, path.suffix))
    return path


def write_scanset(root: str | Path, config: ScanSetConfig, frames: Iterable[np.ndarray]) -> ScanSet:
    """Write a whole scan set: the frames (each atomically) then ``scan.toml``."""
    root = Path(root)
    n = 0
    for k, rgb in enumerate(frames):
        write_frame(root, config, k, rgb)
        n += 1
    if n != config.scan.steps:
        raise InputError(f"got {n} frames, scan.steps is {config.scan.steps}", key="scan.steps")
    write_scan_toml(root, config)
    return ScanSet(root)
