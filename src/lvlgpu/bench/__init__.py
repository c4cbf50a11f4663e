"""``lvlgpu bench``: throughput of every stage on every backend, each beside a baseline.

:func:`run_bench` renders the frames once into memory (the simulator; the paper's 2590x1942
scanner and the 648x486 test scanner), then measures per stage and backend (medians over
repeats, warm-up excluded, the device synchronised inside the timed region):

==============  =====================================================  =========
stage           baseline, measured in the same run                     unit
==============  =====================================================  =========
decode          cv2.imread alone                                       frames
laser           plain per-frame laser (colour difference, row argmax)  frames
shift           cv2.matchTemplate per pair, same search window         pairs
triangulate     numpy eq. 1-9 per frame                                points
colour          cv2.remap of frame k+1 per frame (eq. 10)              points
cloud_compute   the plain per-frame loop, frames in memory             frames
cloud           the plain per-frame loop decoding as it goes (disk)    frames
scatter_mean    five np.bincount calls                                 points
planes          Open3D detect_planar_patches (skipped if no Open3D)    points
==============  =====================================================  =========

The document it returns (and the CLI writes as JSON) holds the machine, the versions, the date,
one row per stage, size and backend (see :func:`lvlgpu.bench.stages.record`) and the issue's CPU
targets at 2590x1942 (``must_show``).
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from lvlgpu.errors import InputError

log = logging.getLogger(__name__)

__all__ = ["BenchConfig", "SizeSpec", "SIZES", "bench_config", "prepare_frames", "run_bench"]


@dataclass(frozen=True)
class SizeSpec:
    """One frame size of the bench.

    Attributes:
        name: "test", "paper" or another label.
        width, height: frame size, pixels.
        frames: frames processed by the in-memory stages (one more is rendered: the next frame
            of the last pair).
        scan_steps: K of a whole simulated scan set on disk for the end-to-end stage, or None
            (no end-to-end run at this size: rendering K paper-size frames is too slow).
        paper: use the paper's scanner preset (paper-scanner.toml) instead of the test scanner.
    """

    name: str
    width: int
    height: int
    frames: int
    scan_steps: int | None
    paper: bool = False


SIZES = {
    "test": SizeSpec("test", 648, 486, frames=16, scan_steps=72),
    "paper": SizeSpec("paper", 2590, 1942, frames=8, scan_steps=None, paper=True),
}


@dataclass(frozen=True)
class BenchConfig:
    """What :func:`run_bench` measures.

    Attributes:
        sizes: the frame sizes.
        backends: backend names; those not installed are listed as skipped.
        device: "cpu" or "cuda[:N]" for torch and jax (numpy always runs on the CPU).
        repeat: timed calls per figure after the warm-up.
        scatter_points: points of the scatter-mean stage (0: skip).
        plane_points: points of the simulated room cloud for the planes stage (0: skip).
        batch_scansets: small simulated scan sets for the batch throughput with 1 and 2 workers
            (0: skip).
        turntable: (steps, width, height) of the simulated turntable scan timed against the
            head path on the same frames (:mod:`lvlgpu.bench.turntable`), or None (skip).
        seed: sensor-noise seed of the rendered frames.
    """

    sizes: tuple[SizeSpec, ...] = (SIZES["test"], SIZES["paper"])
    backends: tuple[str, ...] = ("numpy", "torch", "jax")
    device: str = "cpu"
    repeat: int = 3
    scatter_points: int = 5_000_000
    plane_points: int = 200_000
    batch_scansets: int = 4
    turntable: tuple[int, int, int] | None = (320, 640, 480)
    seed: int = 0
    workdir: Path | None = field(default=None, compare=False)

    def __post_init__(self):
        if not isinstance(self.repeat, int) or self.repeat < 1:
            raise InputError(f"must be a whole number >= 1, got {self.repeat!r}", key="--repeat")
        if not self.sizes:
            raise InputError("no frame size chosen", key="--size")
        for s in self.sizes:
            if s.frames < 1:
                raise InputError(f"size {s.name}: needs at least 1 frame, got {s.frames}", key="--size")


def bench_config(*, size: str = "both", backends: str | tuple = ("numpy", "torch", "jax"),
                 device: str = "cpu", repeat: int | None = None, quick: bool = False) -> BenchConfig:
    """The configuration behind the CLI flags.

    ``quick`` (about a minute on 2 cores): the test size only unless ``size`` names another,
    fewer frames, a 36-step scan set, 2 repeats, 1 M scatter points, 100 k plane points.
    """
    if size not in ("test", "paper", "both"):
        raise InputError(f"must be test, paper or both, got {size!r}", key="--size")
    if isinstance(backends, str):
        backends = tuple(b.strip() for b in backends.split(",") if b.strip())
    unknown = [b for b in backends if b not in ("numpy", "torch", "jax")]
    if unknown or not backends:
        raise InputError(f"unknown backend {unknown[0] if unknown else ''!r} (choose numpy, torch, jax)",
                         key="--backends")
    names = ("test", "paper") if size == "both" else (size,)
    sizes = tuple(SIZES[n] for n in names)
    if quick:
        sizes = tuple(replace(s, frames=max(2, s.frames // 4),
                              scan_steps=None if s.scan_steps is None else 36) for s in sizes)
        return BenchConfig(sizes=sizes, backends=tuple(backends), device=device,
                           repeat=repeat or 2, scatter_points=1_000_000, plane_points=100_000,
                           batch_scansets=2, turntable=(80, 320, 240))
    return BenchConfig(sizes=sizes, backends=tuple(backends), device=device, repeat=repeat or 3)


def prepare_frames(spec: SizeSpec, workdir: Path, *, seed: int = 0):
    """Render (or simulate) the frames of one size into memory and onto disk as PNG.

    Returns:
        :class:`lvlgpu.bench.stages.Frames`.
    """
    from lvlgpu.bench.stages import Frames
    from lvlgpu.config import load_scanset_config, preset_path
    from lvlgpu.io.images import encode_image
    from lvlgpu.io.scanset import ScanSet
    from lvlgpu.sim import default_room, render_frame, simulate_scanset

    folder = workdir / spec.name
    folder.mkdir(parents=True, exist_ok=True)
    n = spec.frames + 1
    if spec.paper:
        import dataclasses

        base = load_scanset_config(preset_path("paper-scanner"))
        cam = dataclasses.replace(base.camera, width_px=spec.width, height_px=spec.height)
        config = dataclasses.replace(base, camera=cam)
        angles = np.deg2rad(np.asarray(config.scan.angles_deg()[:n], np.float64))
        room = default_room()
        rgb = np.stack([render_frame(room, config, float(a), rng=np.random.default_rng([seed, k]))
                        for k, a in enumerate(angles)])
        paths = []
        for k, frame in enumerate(rgb):
            p = folder / f"{k:06d}.png"
            p.write_bytes(encode_image(frame))
            paths.append(p)
        return Frames(spec.name, config, rgb, angles, tuple(paths), None)
    steps = spec.scan_steps or max(36, n)
    if n > steps:
        raise InputError(f"size {spec.name}: {spec.frames} frames need a scan of more than "
                         f"{spec.frames} steps", key="--size")
    sim = simulate_scanset(folder / "scan", steps=steps, width=spec.width, height=spec.height, seed=seed)
    scanset = ScanSet(sim.root)
    rgb = np.stack([scanset.read_frame(k) for k in range(n)])
    paths = tuple(scanset.frame_path(k) for k in range(n))
    angles = scanset.angles_rad()[:n]
    return Frames(spec.name, scanset.config, rgb, angles, paths,
                  sim.root if spec.scan_steps is not None else None)


def _backends(config: BenchConfig):
    from lvlgpu.backend import available_backends, get_backend

    installed = available_backends()
    chosen, skipped = [], {}
    for name in config.backends:
        if name not in installed:
            skipped[name] = "not installed"
            continue
        chosen.append(get_backend(name, "cpu" if name == "numpy" else config.device))
    return chosen, skipped


def run_bench(config: BenchConfig | None = None) -> dict:
    """Measure every stage on every chosen backend and size against its baseline.

    Returns:
        The report document: "machine", "versions", "date", "config", "skipped_backends",
        "rows" (one per stage, size, backend), "errors" (stages that raised: the others still
        run, so one broken kernel does not lose the whole run), "must_show".

    Raises:
        BackendUnavailable: a chosen backend cannot use the chosen device.
    """
    from lvlgpu.backend import get_backend
    from lvlgpu.bench import baselines, report, stages
    from lvlgpu.bench.timing import measure

    config = config or BenchConfig()
    chosen, skipped = _backends(config)
    np_be = get_backend("numpy")
    rep = config.repeat
    rows: list[dict] = []
    errors: list[dict] = []
    doc = {"bench": "lvlgpu", "date": report.now_iso(), "machine": report.machine_info(config.device),
           "versions": report.versions(),
           "config": {"sizes": [{"name": s.name, "width_px": s.width, "height_px": s.height,
                                 "frames": s.frames, "scan_steps": s.scan_steps} for s in config.sizes],
                      "backends": [b.name for b in chosen], "device": config.device, "repeat": rep,
                      "scatter_points": config.scatter_points, "plane_points": config.plane_points,
                      "batch_scansets": config.batch_scansets, "turntable": config.turntable},
           "skipped_backends": skipped, "rows": rows, "errors": errors}
    with tempfile.TemporaryDirectory(prefix="lvlgpu-bench-",
                                     dir=None if config.workdir is None else str(config.workdir)) as tmp:
        for spec in config.sizes:
            log.info("bench: preparing %s frames (%dx%d)", spec.name, spec.width, spec.height)
            fr = prepare_frames(spec, Path(tmp), seed=config.seed)
            _frame_stages(fr, chosen, np_be, rows, rep, errors)
        if config.batch_scansets:
            log.info("bench: batch of %d scan sets with 1 and 2 workers", config.batch_scansets)
            try:
                doc["batch"] = bench_batch(Path(tmp) / "batch", config.batch_scansets, seed=config.seed)
            except Exception as exc:  # noqa: BLE001 - reported like a failing stage
                errors.append({"stage": "batch", "size": "batch", "backend": "numpy", "device": "cpu",
                               "error": f"{type(exc).__name__}: {exc}"})
        if config.turntable:
            from lvlgpu.bench.turntable import bench_turntable

            steps, width, height = config.turntable
            log.info("bench: turntable %dx%d, %d steps, beside the head path", width, height, steps)
            try:
                doc["turntable"] = bench_turntable(Path(tmp) / "turntable", steps=steps, width=width,
                                                   height=height, repeat=rep, seed=config.seed)
            except Exception as exc:  # noqa: BLE001 - reported like a failing stage
                errors.append({"stage": "turntable", "size": f"{width}x{height}", "backend": "numpy",
                               "device": "cpu", "error": f"{type(exc).__name__}: {exc}"})
    if config.scatter_points:
        log.info("bench: scatter-mean on %d points", config.scatter_points)
        inputs = stages.scatter_inputs(config.scatter_points)
        idx, depth, colors, size = inputs
        base = measure(lambda: baselines.bincount_scatter_mean(idx, depth, colors, size), repeat=rep)
        for be in chosen:
            _guard(errors, rows, "scatter_mean", "points", be,
                   lambda: stages.bench_scatter_mean(inputs, be, base, repeat=rep))
    if config.plane_points:
        log.info("bench: planes on %d points", config.plane_points)
        inputs = stages.planes_inputs(config.plane_points)
        base, note = stages.open3d_baseline(inputs[0], repeat=rep)
        for be in chosen:
            _guard(errors, rows, "planes", "points", be,
                   lambda: stages.bench_planes(inputs, be, base, note, repeat=rep))
    doc["must_show"] = stages.must_show(rows)
    return doc


BATCH_SCAN = {"steps": 36, "width": 216, "height": 162}  # small scans: the figure is scheduling


def bench_batch(folder: Path, n_scansets: int, *, seed: int = 0) -> dict:
    """Batch throughput of ``n_scansets`` simulated scan sets with 1 and 2 local workers.

    The single worker runs in-process, the baseline; two workers are a process pool (their start
    is included, as in a user's batch). See :func:`lvlgpu.engine.batch.batch_throughput`.
    """
    from lvlgpu.config import LevelSettings
    from lvlgpu.engine.batch import batch_throughput
    from lvlgpu.sim import simulate_scanset

    scans = [simulate_scanset(folder / f"scan-{i}", seed=seed + i, **BATCH_SCAN).root
             for i in range(n_scansets)]
    result = batch_throughput(scans, workers=(1, 2), root=folder / "runs",
                              level_settings=LevelSettings(qd_m=0.1))
    result["scan"] = dict(BATCH_SCAN)
    return result


def _guard(errors: list, rows: list, stage: str, size: str, be, fn) -> None:
    """Append ``fn()``'s row; a stage that raises is recorded in ``errors`` and the bench goes on."""
    try:
        rows.append(fn())
    except Exception as exc:  # noqa: BLE001 - a benchmark reports a failing stage and measures the rest
        log.warning("bench: %s (%s, %s) failed: %s: %s", stage, size, be.name, type(exc).__name__, exc)
        errors.append({"stage": stage, "size": size, "backend": be.name, "device": be.device,
                       "error": f"{type(exc).__name__}: {exc}"})


def _frame_stages(fr, chosen, np_be, rows: list, rep: int, errors: list) -> None:
    from lvlgpu.bench import stages
    from lvlgpu.config import CloudSettings
    from lvlgpu.rangefinder.shift import estimate_shifts

    settings = CloudSettings()
    log.info("bench %s: decode, laser", fr.size)
    _guard(errors, rows, "decode", fr.size, np_be, lambda: stages.bench_decode(fr, repeat=rep, numpy_backend=np_be))
    rec, u = stages.bench_laser(fr, repeat=rep, settings=settings, numpy_backend=np_be)
    rows.append(rec)

    log.info("bench %s: shift", fr.size)
    grey = stages.grey_frames(fr)
    base = stages.shift_baseline(fr, grey, repeat=rep)
    for be in chosen:
        _guard(errors, rows, "shift", fr.size, be, lambda: stages.bench_shift(fr, be, grey, base, repeat=rep))

    log.info("bench %s: triangulate, colour", fr.size)
    base = stages.triangulate_baseline(fr, u, repeat=rep)
    for be in chosen:
        _guard(errors, rows, "triangulate", fr.size, be,
               lambda: stages.bench_triangulate(fr, be, u, base, repeat=rep))
    lp = stages.laser_points(fr, u)
    shifts = estimate_shifts(grey, expected_dx=fr.expected_dx, cyclic=False, f_px=fr.config.camera.f_px)
    base = stages.colour_baseline(fr, lp, shifts.dx, repeat=rep)
    for be in chosen:
        _guard(errors, rows, "colour", fr.size, be,
               lambda: stages.bench_colour(fr, be, lp, shifts, base, repeat=rep, settings=settings))

    log.info("bench %s: cloud compute", fr.size)
    base = stages.cloud_loop_baseline(fr, repeat=rep)
    for be in chosen:
        cs = CloudSettings(backend=be.name, device=be.device)
        _guard(errors, rows, "cloud_compute", fr.size, be,
               lambda: stages.bench_cloud_compute(fr, be, base, repeat=rep, settings=cs))
    if fr.scanset is not None:
        log.info("bench %s: cloud end to end", fr.size)
        loop, decode = stages.end_to_end_baselines(fr, repeat=rep)
        for be in chosen:
            cs = CloudSettings(backend=be.name, device=be.device)
            _guard(errors, rows, "cloud", fr.size, be, lambda: stages.bench_cloud_end_to_end(
                fr, be, loop, decode, repeat=rep, settings=cs))
