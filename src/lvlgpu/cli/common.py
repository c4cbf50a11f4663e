"""Arguments and helpers shared by several commands."""

from __future__ import annotations

import argparse


_COUNT_WORDS = {3: "three", 7: "seven"}


def parse_numbers(text: str, count: int, *, key: str, form: str) -> tuple[float, ...]:
    """``count`` finite comma-separated numbers, or an InputError naming ``key`` ("must be three
    numbers <form>, got ...")."""
    import math

    from lvlgpu.errors import InputError

    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise InputError(f"must be {_COUNT_WORDS.get(count, count)} numbers {form}, got {text!r}", key=key)
    return values


def add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", choices=("numpy", "torch", "jax"), default="numpy",
                        help="array backend (default numpy; torch and jax are extras)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")


def progress(iterable=None, *, total=None, desc=None, disable=None, unit="it"):
    """A tqdm progress bar on stderr, off under -q or when stderr is not a terminal.

    Off, it is a stand-in with tqdm's iteration, ``update``, ``close`` and context manager, and
    tqdm is not imported (its import, with importlib.metadata, costs about 30 ms of start-up).
    """
    import logging
    import sys

    if disable is None:
        disable = logging.getLogger("lvlgpu").level > logging.INFO or not sys.stderr.isatty()
    if disable:
        return _NoBar(iterable)
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, disable=False, unit=unit, leave=False)


class _NoBar:
    """What a disabled tqdm bar does: iterate, and ignore updates."""

    def __init__(self, iterable=None):
        self.iterable = iterable

    def __iter__(self):
        return iter(self.iterable if self.iterable is not None else ())

    def update(self, n=1):
        return None

    def close(self):
        return None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def add_report_argument(parser) -> None:
    """``--no-report``: skip OUT/report.html (``run``, ``planes``, ``demo``, ``batch``)."""
    parser.add_argument("--no-report", action="store_true",
                        help="do not write report.html (the page with the 3-D view, planes and figures)")


def add_cloud_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``lvlgpu cloud`` (also taken by ``run``, ``batch`` and ``demo``)."""
    g = parser.add_argument_group("cloud")
    g.add_argument("--geometry", choices=("exact", "paper"), default="exact",
                   help="exact (default) adds the laser's lateral offset h that the paper's eq. 5 omits")
    g.add_argument("--shift", choices=("ncc", "sad", "corr", "fixed"), default="ncc",
                   help="inter-frame shift: NCC template matching (default), SAD, plain "
                        "correlation, or the fixed standard shift f tan(360/K)")
    g.add_argument("--colour", "--color", dest="colour", choices=("reproject", "shift"),
                   default="reproject", help="colour by reprojecting each point into the next frame "
                   "(default) or by the paper's single global shift (eq. 10)")
    g.add_argument("--points-per-frame", type=int, default=None, metavar="N",
                   help="sample N evenly spaced rows per frame (the paper: 80); default every row")
    g.add_argument("--gamma", type=float, default=1.0, metavar="G", help="gamma for dark scans")
    g.add_argument("--chunk", type=int, default=16, metavar="N", help="frames per compute chunk")
    g.add_argument("--drop-uncoloured", "--drop-uncolored", dest="drop_uncoloured", action="store_true",
                   help="leave out points seen in neither the next nor the previous frame (kept "
                        "by default, grey 128)")
    add_backend_arguments(parser)


def add_level_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``lvlgpu planes`` (also taken by ``run``, ``batch`` and ``demo``)."""
    g = parser.add_argument_group("planes")
    g.add_argument("--qd", type=float, default=None, metavar="M",
                   help="cell size qD (default 0.05 m; a turntable's scan or cloud: its working volume's "
                        "diameter / 250, 1 mm for a 25 cm table)")
    g.add_argument("--min-area", type=float, default=None, metavar="M2",
                   help="keep planes larger than this (default 1 m^2; a turntable's: (diameter / 25)^2, 1 cm^2 "
                        "for a 25 cm table)")
    g.add_argument("--level-step", type=float, default=None, metavar="M",
                   help="level histogram step dL (default 0.4 qD: 0.02 m at qD 5 cm)")
    g.add_argument("--thickness", type=float, default=None, metavar="M",
                   help="slab thickness (default: from each level's peak)")
    g.add_argument("--max-gap", type=float, default=None, metavar="M",
                   help="fill gaps up to this wide between a rotary scanner's lines 2 deg apart; a "
                        "scan's cloud (frame and row) scales it by its step over 2 deg, never below "
                        "(default 5 qD: 0.25 m at qD 5 cm; 0: off)")
    g.add_argument("--min-hole", type=float, default=None, metavar="M2",
                   help="fill holes up to this large: missing returns, not openings (default 20 qD^2: "
                        "0.05 m^2 at qD 5 cm)")
    g.add_argument("--polygons", choices=("edges", "strips"), default="edges",
                   help="plane outlines along cell edges (default) or the paper's column strips")


def add_calibration_argument(parser: argparse.ArgumentParser) -> None:
    """``--calibration FILE`` (``cloud``, ``run``, ``batch``): the device's [calibration] table."""
    parser.add_argument("--calibration", metavar="FILE",
                        help="a TOML file with the device's [calibration] table (from lvlgpu "
                             "calibrate); wins over a [calibration] table in scan.toml")


def cloud_settings_from_args(args):
    from lvlgpu.config import CloudSettings, load_calibration

    path = getattr(args, "calibration", None)
    calibration = None if path is None else load_calibration(path)
    return CloudSettings(geometry=args.geometry, shift=args.shift, colour=args.colour,
                         points_per_frame=args.points_per_frame, gamma=args.gamma,
                         backend=args.backend, device=args.device, chunk_frames=args.chunk,
                         drop_uncoloured=args.drop_uncoloured,
                         calibration=calibration, calibration_source=path)


def level_options_from_args(args) -> dict:
    """The planes flags as LevelSettings keyword arguments (None: not given)."""
    return {"qd_m": args.qd, "min_area_m2": args.min_area, "level_step_m": args.level_step,
            "thickness_m": args.thickness, "max_gap_m": args.max_gap, "min_hole_m2": args.min_hole,
            "polygons": args.polygons, "backend": args.backend, "device": args.device}


def level_settings_from_args(args, *, radius_m: float | None = None):
    """LevelSettings of the planes flags over a scan's default scale: a turntable's working
    volume of ``radius_m`` (an object's qD and least area, :func:`lvlgpu.planes.scale.object_defaults`,
    with the cloud's own floor under a default qD; such a cloud is in the table frame, so its up is
    z, not searched), else a room's 5 cm and 1 m^2 (:func:`lvlgpu.planes.scale.level_settings`)."""
    from lvlgpu.planes.scale import level_settings

    return level_settings(radius_m=radius_m, options=level_options_from_args(args))
