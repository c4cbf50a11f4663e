"""The Python API: the few calls a notebook reaches for, re-exported at the top level (``lvlgpu.X``).

``read_cloud`` / ``write_cloud`` (any format by suffix), ``find_planes`` (a cloud -> planes),
``scan_to_cloud`` (a scan set -> a coloured cloud), ``register_clouds`` (several positions -> one
frame), and conversions to and from Open3D and laspy objects where those are installed. They take
and return numpy arrays and small dataclasses; the commands (``lvlgpu planes``, ``register``, ...)
run the same functions underneath. Nothing heavy is imported until a call needs it.

Example (docs/python.md has more)::

    import lvlgpu
    cloud = lvlgpu.read_cloud("room.ply")
    result = lvlgpu.find_planes(cloud, min_area_m2=0.5)
    for plane in result.planes:
        print(plane.normal, plane.offset_m, plane.area_m2)
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from lvlgpu.errors import InputError
from lvlgpu.io.clouds import Cloud, read_cloud, write_cloud

if TYPE_CHECKING:  # the types in the signatures, without importing their modules at run time
    from lvlgpu.engine.cloud import CloudResult
    from lvlgpu.planes.extract import PlanesResult
    from lvlgpu.register.pipeline import Registration

__all__ = ["Cloud", "RegisterResult", "find_planes", "from_laspy", "from_open3d", "read_cloud",
           "register_clouds", "scan_to_cloud", "to_laspy", "to_open3d", "write_cloud"]

PathLike = str | os.PathLike


def _points_colors(cloud, colors) -> tuple[np.ndarray, np.ndarray | None]:
    """A Cloud (or anything with .points / .colors), or an (N, 3) array with optional colours."""
    if hasattr(cloud, "points"):
        if colors is None:
            colors = getattr(cloud, "colors", None)
        cloud = cloud.points
    return np.asarray(cloud), None if colors is None else np.asarray(colors)


def find_planes(cloud: Cloud | np.ndarray, colors: np.ndarray | None = None, *,
                qd_m: float = 0.05, min_area_m2: float = 1.0, backend: str = "numpy",
                device: str = "cpu", settings=None, **options: Any) -> PlanesResult:
    """Find the planes of a cloud in any frame (what ``lvlgpu planes`` computes).

    Args:
        cloud: a :class:`Cloud` (its colours are used) or (N, 3) float points, metres.
        colors: (N, 3) uint8 RGB for an array ``cloud`` (optional).
        qd_m: cell size qD of the level images, metres.
        min_area_m2: planes smaller than this are not reported.
        backend, device: "numpy", "torch" or "jax"; "cpu" or "cuda".
        settings: a full :class:`lvlgpu.config.LevelSettings` instead of the three above.
        **options: further keywords of :func:`lvlgpu.planes.extract.extract_planes`
            (``strip_px``, ``max_rms_m``, ...).

    Returns:
        PlanesResult: ``planes`` largest first, each with ``normal`` (3,), ``offset_m``
        (normal . x = offset_m), ``area_m2``, ``boundary_m`` (rings of (K, 3) points) and
        ``record`` (its planes.json object); ``up`` and ``frame`` of the cloud.
    """
    from lvlgpu.config import LevelSettings
    from lvlgpu.planes.extract import extract_planes

    points, colors = _points_colors(cloud, colors)
    if settings is None:
        settings = LevelSettings(qd_m=qd_m, min_area_m2=min_area_m2, backend=backend, device=device)
    return extract_planes(points, colors, settings=settings, **options)


def find_planes_file(path: PathLike, *, qd_m: float = 0.05, min_area_m2: float = 1.0, chunk_points: int = 1 << 20,
                     client=None, backend: str = "numpy", device: str = "cpu", settings=None,
                     **options: Any) -> PlanesResult:
    """:func:`find_planes` of a cloud file too large for memory: read in chunks, pass after pass
    (:func:`lvlgpu.planes.stream.extract_planes_file`); the same planes, bit for bit.

    Args:
        path: a cloud file (binary PLY/PCD, LAS/LAZ and E57 stream; other formats are read whole).
        qd_m, min_area_m2, backend, device, settings, **options: as for :func:`find_planes`.
        chunk_points: points read at a time.
        client: a ``distributed.Client``: the passes run on its workers (the file at the same path
            on every worker).
    """
    from lvlgpu.config import LevelSettings
    from lvlgpu.planes.stream import extract_planes_file

    if settings is None:
        settings = LevelSettings(qd_m=qd_m, min_area_m2=min_area_m2, backend=backend, device=device)
    return extract_planes_file(path, settings=settings, chunk_points=chunk_points, client=client, **options)[0]


def scan_to_cloud(scanset: PathLike | Any, *, settings=None, **options: Any) -> CloudResult:
    """A scan set (folder with scan.toml and frames, or a :class:`~lvlgpu.io.scanset.ScanSet`)
    -> its coloured cloud (what ``lvlgpu cloud`` computes).

    Args:
        scanset: the folder or ScanSet.
        settings: a :class:`lvlgpu.config.CloudSettings`; or give its fields as keywords
            (``geometry="paper"``, ``points_per_frame=80``, ``backend="torch"``, ...).

    Returns:
        CloudResult: ``points`` (N, 3) float32, ``colors`` (N, 3) uint8, ``extra`` per point
        (frame, row, ppx, ...), ``stats``.
    """
    from lvlgpu.config import CloudSettings
    from lvlgpu.engine.cloud import scan_to_cloud as _scan_to_cloud
    from lvlgpu.io.scanset import ScanSet

    if settings is not None and options:
        raise InputError("give settings or keywords, not both", key="settings")
    settings = settings if settings is not None else CloudSettings(**options)
    scan = scanset if isinstance(scanset, ScanSet) else ScanSet(scanset)
    return _scan_to_cloud(scan, settings)


@dataclass(frozen=True, eq=False)
class RegisterResult:
    """What :func:`register_clouds` found.

    Attributes:
        names: one per position (a path, ``FILE.e57#K`` for scan K of an E57, or ``cloud K``).
        poses: per position, (4, 4) float64 taking its points into the reference position's
            frame, or None for a position that overlaps no other.
        points: (M, 3) float64, every placed position's points in the reference frame.
        colors: (M, 3) uint8, or None unless every placed position has colour.
        source: (M,) int32, the position each merged point came from.
        registration: the full :class:`lvlgpu.register.Registration` (rmse, overlap, pairs,
            warnings).
    """

    names: list[str]
    poses: list[np.ndarray | None]
    points: np.ndarray
    colors: np.ndarray | None
    source: np.ndarray
    registration: Registration


def register_clouds(inputs: Sequence[PathLike | Cloud | np.ndarray], *,
                    has_pose: Sequence[bool] | None = None, settings=None,
                    **options: Any) -> RegisterResult:
    """Several scan positions of one place into one frame (what ``lvlgpu register`` computes).

    Args:
        inputs: paths (scan set folders, cloud files, E57 files: each scan one position, its pose
            the prior), :class:`Cloud` objects or (N, 3) arrays, mixed freely. The first position
            is the reference.
        has_pose: for arrays and Clouds, whether each is already placed near its true pose
            (default: not; paths decide for themselves, as the command does).
        settings: a :class:`lvlgpu.register.RegisterSettings`; or its fields as keywords
            (``voxel_m=0.02``, ``min_overlap=0.3``, ...).

    Returns:
        RegisterResult.
    """
    from lvlgpu.engine.place import PlaceInput, load_input
    from lvlgpu.register import RegisterSettings, merge_clouds
    from lvlgpu.register import register_clouds as _register

    if settings is not None and options:
        raise InputError("give settings or keywords, not both", key="settings")
    settings = settings if settings is not None else RegisterSettings(**options)
    inputs = list(inputs)
    if has_pose is not None and len(has_pose) != len(inputs):
        raise InputError(f"must have one entry per input ({len(inputs)}), got {len(has_pose)}",
                         key="has_pose")
    places: list[PlaceInput] = []
    posed: list[bool] = []
    for k, item in enumerate(inputs):
        if isinstance(item, (str, os.PathLike)):
            for place in load_input(str(item)):
                places.append(place)
                posed.append(place.has_pose)
        else:
            points, colors = _points_colors(item, None)
            name = str(getattr(item, "path", None) or f"cloud {k}")
            places.append(PlaceInput(name, "cloud", points, colors))
            posed.append(bool(has_pose[k]) if has_pose is not None else False)
    if len(places) < 2:
        raise InputError(f"needs at least two positions, got {len(places)}", key="inputs")
    reg = _register([p.points for p in places], has_pose=posed, names=[p.path for p in places],
                    settings=settings)
    points, colors, source = merge_clouds([p.points for p in places], reg.poses, [p.colors for p in places])
    return RegisterResult([p.path for p in places], list(reg.poses), points, colors, source, reg)


# --- conversions --------------------------------------------------------------------------

def _need(module: str, extra: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise InputError(f"needs {module.split('.')[0]}: pip install {extra}") from None


def to_open3d(cloud: Cloud | np.ndarray, colors: np.ndarray | None = None):
    """A Cloud or (N, 3) points (and (N, 3) uint8 colours) -> ``open3d.geometry.PointCloud``
    (float64 points, colours as 0..1 floats)."""
    o3d = _need("open3d", "open3d")
    points, colors = _points_colors(cloud, colors)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    if colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64) / 255.0)
    return pcd


def from_open3d(pcd) -> Cloud:
    """``open3d.geometry.PointCloud`` -> Cloud (float64 points; colours rounded to uint8;
    normals, where present, in ``extra`` as ``normal_x``, ``normal_y``, ``normal_z``)."""
    points = np.asarray(pcd.points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise InputError(f"must hold points, got {points.shape}", key="pcd")
    colors = None
    if pcd.has_colors():
        colors = np.clip(np.round(np.asarray(pcd.colors) * 255.0), 0, 255).astype(np.uint8)
    extra = {}
    if pcd.has_normals():
        normals = np.asarray(pcd.normals)
        extra = {f"normal_{c}": normals[:, i].copy() for i, c in enumerate("xyz")}
    return Cloud(points, colors, extra)


def to_laspy(cloud: Cloud | np.ndarray, colors: np.ndarray | None = None):
    """A Cloud or (N, 3) points -> ``laspy.LasData`` (LAS 1.2, point format 2 with colour or 0;
    coordinates as integers of 2**-13 m, as ``write_cloud`` stores .las)."""
    laspy = _need("laspy", "'lvlgpu[las]'")
    from lvlgpu.io.clouds import LAS_SCALE

    points, colors = _points_colors(cloud, colors)
    pts = np.asarray(points, np.float64)
    header = laspy.LasHeader(point_format=2 if colors is not None else 0, version="1.2")
    header.offsets = np.floor(pts.min(axis=0))
    header.scales = np.full(3, LAS_SCALE)
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    if colors is not None:
        c16 = np.asarray(colors, np.uint16) * 257
        las.red, las.green, las.blue = c16[:, 0], c16[:, 1], c16[:, 2]
    return las


def from_laspy(las) -> Cloud:
    """``laspy.LasData`` -> Cloud (float64 points; 16-bit colour shifted to 8 bits; intensity
    in ``extra`` where not all zero)."""
    points = np.stack([np.asarray(las.x, np.float64), np.asarray(las.y, np.float64),
                       np.asarray(las.z, np.float64)], axis=1)
    if len(points) == 0:
        raise InputError("holds no points", key="las")
    dims = set(las.point_format.dimension_names)
    colors = None
    if {"red", "green", "blue"} <= dims:
        rgb = np.stack([np.asarray(las[c]) for c in ("red", "green", "blue")], axis=1)
        colors = (rgb >> 8 if rgb.max(initial=0) > 255 else rgb).astype(np.uint8)
    extra = {}
    intensity = np.asarray(las.intensity)
    if intensity.any():
        extra["intensity"] = intensity
    return Cloud(points, colors, extra)
