"""Scan sets on disk: what a scan set folder is, and the scan sets of a place folder.

Shared by the batch (:mod:`lvlgpu.engine.batch`) and the places (:mod:`lvlgpu.engine.place`), so
that the batch depends on places and never the other way round.
"""

from __future__ import annotations

from pathlib import Path

from lvlgpu.io.scanset import SCAN_TOML


def is_scanset(path: Path) -> bool:
    """A folder holding scan.toml."""
    return path.is_dir() and (path / SCAN_TOML).is_file()


def group_scansets(place: Path) -> list[Path]:
    """The scan sets directly inside a place folder, sorted."""
    return sorted(c for c in Path(place).iterdir() if is_scanset(c))
