"""Many scan sets at once: in-process, on a local process pool, or on a Dask cluster.

Each scan set becomes ROOT/<name>/ in the ``lvlgpu run`` layout (the unit of work is
:func:`lvlgpu.engine.job.run_scanset`, injectable for tests and embedding). The batch

- isolates failures: a scan set that raises is reported with its reason, the others finish;
- resumes: a finished scan set leaves a done record (:mod:`lvlgpu.engine.records`); a rerun skips
  it while its inputs, settings and outputs are unchanged, so an interrupted batch loses at most
  the scan sets in flight;
- writes ROOT/batch.json and ROOT/batch.csv (atomically) with one entry per scan set and totals,
  and ROOT/report.html, the index page linking to each scan set's report.html.

Scheduling never changes the outputs: every scan set is computed by the same function from the
same inputs whether it runs in-process, in a pool worker or on a Dask worker.
"""

from __future__ import annotations

import csv
import glob
import io
import json
import os
import socket
import statistics
import tempfile
import time
import traceback
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

from lvlgpu.config import CloudSettings, LevelSettings
from lvlgpu.engine.layout import SCAN_TOML, group_scansets, is_scanset
from lvlgpu.engine.records import finished_record, input_fingerprint, record_key, write_record
from lvlgpu.errors import InputError, LvlgpuError
from lvlgpu.io.atomic import check_writable_dir, write_text_atomic

SUMMARY_JSON = "batch.json"
SUMMARY_CSV = "batch.csv"
STATUSES = ("ok", "failed", "skipped", "interrupted")
DASK_CONNECT_TIMEOUT = "20s"
_RESERVED = {SUMMARY_JSON, SUMMARY_CSV, "batch-state", "report.html"}
_CSV_FIELDS = ("name", "status", "error", "frames", "points", "planes", "backend", "wall_s",
               "scanset", "out", "worker")

Work = Callable[..., dict]


@dataclass(frozen=True)
class BatchItem:
    """One scan set of a batch: its input folder and its output folder ROOT/<name>."""

    name: str
    scanset: Path
    out_dir: Path


# ----------------------------------------------------------------------------------------------
# Planning: which scan sets, under which names


def find_scansets(inputs: Sequence[str | Path]) -> list[Path]:
    """Expand the command line's SCANSET arguments into scan set folders.

    Each argument is a scan set folder (holding scan.toml), a folder of scan sets (its direct
    sub-folders holding scan.toml, in sorted order), a scan.toml file, or a glob of any of these
    (matches in sorted order). The same folder named twice is kept once, at its first place.

    Args:
        inputs: the arguments, in command-line order.

    Returns:
        Absolute scan set folders, in a deterministic order.

    Raises:
        InputError: an argument that names nothing, or a folder or glob holding no scan set.
    """
    if not inputs:
        raise InputError("no scan sets given", key="SCANSET")
    found: list[Path] = []
    seen: set[Path] = set()
    for arg in inputs:
        text = str(arg)
        path = Path(text)
        if glob.has_magic(text) and not path.exists():
            candidates = [Path(m) for m in sorted(glob.glob(text))]
            candidates = [c.parent if c.name == SCAN_TOML and c.is_file() else c for c in candidates]
            matches = [c for c in candidates if is_scanset(c)]
            if not matches:
                raise InputError("matches no scan set folder", path=text)
        elif path.is_file() and path.name == SCAN_TOML:
            matches = [path.parent]
        elif is_scanset(path):
            matches = [path]
        elif path.is_dir():
            matches = sorted(c for c in path.iterdir() if is_scanset(c))
            if not matches:
                raise InputError(f"neither a scan set nor a folder of scan sets (no {SCAN_TOML} "
                                 "in it or in its sub-folders)", path=path)
        else:
            raise InputError("no such scan set folder", path=path)
        for m in matches:
            resolved = m.resolve()
            if resolved not in seen:
                seen.add(resolved)
                found.append(resolved)
    return found


def unique_names(scansets: Sequence[str | Path]) -> list[str]:
    """Output names for scan set folders: the folder's name, made unique deterministically.

    A name used once stays as it is. Folders sharing a name get ``name``, ``name-2``, ``name-3``
    ... in the order given, skipping any name another folder already has (compared without case,
    for case-insensitive file systems), and the batch's own file names.

    Example:
        unique_names(["a/scan", "b/scan", "c/other"]) == ["scan", "scan-2", "other"]
    """
    natural = [Path(p).name for p in scansets]
    counts: dict[str, int] = {}
    for n in natural:
        counts[n.casefold()] = counts.get(n.casefold(), 0) + 1
    taken = {n.casefold() for n in natural if counts[n.casefold()] == 1 and n not in _RESERVED}
    taken |= {r.casefold() for r in _RESERVED}
    names = []
    for n in natural:
        if counts[n.casefold()] == 1 and n not in _RESERVED:
            names.append(n)
            continue
        candidate, i = n, 1
        while candidate.casefold() in taken:
            i += 1
            candidate = f"{n}-{i}"
        taken.add(candidate.casefold())
        names.append(candidate)
    return names


def plan_batch(inputs: Sequence[str | Path], root: str | Path, *, groups: bool = False) -> list[BatchItem]:
    """The scan sets of ``inputs`` (see :func:`find_scansets`) and their folders under ``root``.

    With ``groups`` each input is a place: a folder of scan sets of one place, registered together
    (:func:`lvlgpu.engine.place.run_group`); the item's ``scanset`` is then that folder.
    """
    root = Path(root).resolve()
    if groups:
        places = find_groups(inputs)
        return [BatchItem(name, p, root / name) for name, p in zip(unique_names(places), places)]
    scansets = find_scansets(inputs)
    return [BatchItem(name, s, root / name) for name, s in zip(unique_names(scansets), scansets)]


def find_groups(inputs: Sequence[str | Path]) -> list[Path]:
    """Place folders (each holding two or more scan sets) from folders or globs, deduplicated."""
    if not inputs:
        raise InputError("no places given", key="SCANSET")
    found: list[Path] = []
    for arg in inputs:
        text = str(arg)
        if glob.has_magic(text) and not Path(text).exists():
            matches = [Path(m) for m in sorted(glob.glob(text)) if Path(m).is_dir()]
        else:
            matches = [Path(text)]
        for m in matches:
            if not m.is_dir():
                raise InputError("no such place folder", path=m)
            if len(group_scansets(m)) < 2:
                raise InputError(f"a place needs two or more scan sets in it (found "
                                 f"{len(group_scansets(m))})", path=m)
            if m.resolve() not in found:
                found.append(m.resolve())
    if not found:
        raise InputError("matches no place folder", path=str(inputs[0]))
    return found


# ----------------------------------------------------------------------------------------------
# The unit of work, wrapped: isolation and the done record


def _default_work() -> Work:
    from lvlgpu.engine.job import run_scanset

    return run_scanset


def _work_name(work: Work) -> str:
    return f"{getattr(work, '__module__', '?')}:{getattr(work, '__qualname__', repr(work))}"


def _result(item: BatchItem, status: str, *, error: str | None = None, backend: str = "",
            frames: int | None = None, points: int | None = None, planes: int | None = None,
            wall_s: float = 0.0, timings: dict | None = None, worker: str = "", **extra) -> dict:
    out = {"name": item.name, "scanset": str(item.scanset), "out": str(item.out_dir),
           "status": status, "error": error, "frames": frames, "points": points, "planes": planes,
           "backend": backend, "wall_s": round(wall_s, 4), "timings": dict(timings or {}),
           "worker": worker}
    out.update(extra)
    return out


def _as_int(value) -> int | None:
    try:
        return None if value is None else int(value)
    except (TypeError, ValueError):
        return None


def run_one(task: dict) -> dict:
    """Run one scan set of a batch and return its result (never raises for the scan set's fault).

    This is what a pool worker or a Dask worker executes. On success the done record is written
    into the output folder, after the folder is complete.

    Args:
        task: ``{"item": BatchItem, "work": callable, "cloud_settings", "level_settings",
            "key", "fingerprint", "settings", "progress": tqdm-like factory or None}``.

    Returns:
        The scan set's result dict (status "ok" or "failed"; see :func:`run_batch`).
    """
    item: BatchItem = task["item"]
    cloud_settings: CloudSettings = task["cloud_settings"]
    worker = f"{socket.gethostname()}:{os.getpid()}"
    backend = cloud_settings.backend
    t0 = time.perf_counter()
    # only a batch without reports tells the work so: a work of its own need not know the flag
    no_report = {} if task.get("report", True) else {"report": False}
    try:
        summary = task["work"](item.scanset, item.out_dir, cloud_settings=cloud_settings,
                               level_settings=task["level_settings"], progress=task.get("progress"),
                               **no_report)
        summary = summary if isinstance(summary, dict) else {}
        if not item.out_dir.is_dir() or not any(item.out_dir.iterdir()):
            raise LvlgpuError(f"{item.out_dir}: the scan set's work wrote no output")
        wall = time.perf_counter() - t0
        outcome = {"frames": _as_int(summary.get("frames")), "points": _as_int(summary.get("points")),
                   "planes": _as_int(summary.get("planes")),
                   "timings": dict(summary.get("timings") or {}), "wall_s": round(wall, 4),
                   "backend": backend}
        write_record(item.out_dir, key=task["key"], scanset=str(item.scanset),
                     fingerprint=task["fingerprint"], settings=task["settings"], result=outcome)
        return _result(item, "ok", worker=worker, **outcome)
    except LvlgpuError as exc:
        return _result(item, "failed", error=str(exc), backend=backend, worker=worker,
                       wall_s=time.perf_counter() - t0)
    except MemoryError:
        return _result(item, "failed", error="out of memory", backend=backend, worker=worker,
                       wall_s=time.perf_counter() - t0)
    except Exception as exc:  # a bug in one scan set's work must not stop the others
        return _result(item, "failed", error=f"internal error: {type(exc).__name__}: {exc}",
                       backend=backend, worker=worker, wall_s=time.perf_counter() - t0,
                       traceback=traceback.format_exc())


def _fingerprint(item: BatchItem, *, content: bool, groups: bool) -> dict:
    if not groups:
        return input_fingerprint(item.scanset, content=content)
    return {"scansets": {s.name: input_fingerprint(s, content=content) for s in group_scansets(item.scanset)}}


def _task_or_result(item: BatchItem, *, settings: dict, force: bool, hash_frames: bool, backend: str,
                    done: Callable[[dict], None], groups: bool = False) -> dict | None:
    """The task for ``item``, or None after reporting it as failed (unreadable) or skipped (done)."""
    try:
        fingerprint = _fingerprint(item, content=hash_frames, groups=groups)
    except LvlgpuError as exc:  # a bad scan.toml or a missing frame: this scan set only
        done(_result(item, "failed", error=str(exc), backend=backend))
        return None
    except OSError as exc:
        done(_result(item, "failed", error=f"{item.scanset}: cannot read ({exc.strerror or exc})",
                     backend=backend))
        return None
    key = record_key(fingerprint, settings)
    record = None if force else finished_record(item.out_dir, key)
    if record is None:
        return {"item": item, "key": key, "fingerprint": fingerprint, "settings": settings}
    prev = record.get("result") or {}
    done(_result(item, "skipped", backend=prev.get("backend", backend), frames=prev.get("frames"),
                 points=prev.get("points"), planes=prev.get("planes"), timings=prev.get("timings")))
    return None


def _init_pool_worker(backend: str, device: str, threads: int) -> None:
    """Pool worker start: share the cores between workers and load the backend once."""
    import cv2

    from lvlgpu.engine.frames import set_thread_budget

    cv2.setNumThreads(threads)
    set_thread_budget(threads)  # the cloud's decode and compute threads share the cores too
    if backend == "torch":
        import torch

        torch.set_num_threads(threads)
    from lvlgpu.backend import get_backend

    get_backend(backend, device)


# ----------------------------------------------------------------------------------------------
# Running the batch


def _mp_context():
    import multiprocessing

    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")


def _run_in_process(tasks, done: Callable[[dict], None]) -> None:
    for task in tasks:
        done(run_one(task))


def _run_pool(tasks, workers: int, cloud_settings: CloudSettings, done: Callable[[dict], None]) -> None:
    from concurrent.futures import ProcessPoolExecutor, as_completed

    threads = max(1, (os.cpu_count() or 1) // workers)
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=_mp_context(),
                               initializer=_init_pool_worker,
                               initargs=(cloud_settings.backend, cloud_settings.device, threads))
    try:
        futures = {pool.submit(run_one, {**task, "progress": None}): task["item"] for task in tasks}
        for fut in as_completed(futures):
            try:
                res = fut.result()
            except Exception as exc:  # the worker process died (killed, crashed) or failed to start
                res = _result(futures[fut], "failed", backend=cloud_settings.backend,
                              error=f"worker process failed: {type(exc).__name__}: {exc}")
            done(res)
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def connect_scheduler(scheduler: str, *, flag: str = "--scheduler"):
    """A ``distributed.Client`` of ``scheduler``; InputError naming ``flag`` when it cannot be had."""
    try:
        from distributed import Client
    except ImportError:
        raise InputError("needs dask.distributed (pip install 'lvlgpu[dask]')", key=flag) from None
    try:
        return Client(scheduler, timeout=DASK_CONNECT_TIMEOUT, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError(f"cannot reach the Dask scheduler {scheduler!r} ({exc})", key=flag) from None



def _run_dask(tasks, client, backend: str, done: Callable[[dict], None]) -> None:
    from distributed import as_completed

    token = uuid.uuid4().hex[:8]
    futures = {}
    for task in tasks:
        item = task["item"]
        fut = client.submit(run_one, {**task, "progress": None}, pure=False,
                            key=f"lvlgpu-batch-{item.name}-{token}")
        futures[fut] = item
    try:
        for fut in as_completed(list(futures), loop=client.loop):
            try:
                res = fut.result()
            except Exception as exc:  # the worker died (KilledWorker) or lacks lvlgpu
                res = _result(futures[fut], "failed", backend=backend,
                              error=f"dask worker failed: {type(exc).__name__}: {exc}")
            done(res)
    except BaseException:
        client.cancel(list(futures))
        raise


def run_batch(inputs: Sequence[str | Path], root: str | Path, *,
              cloud_settings: CloudSettings | None = None,
              level_settings: LevelSettings | None = None, level_options: dict | None = None,
              workers: int = 1, scheduler: str | None = None, client=None,
              force: bool = False, hash_frames: bool = False, work: Work | None = None,
              progress: Callable | None = None, work_progress: Callable | None = None,
              on_result: Callable[[dict], None] | None = None, report: bool = True,
              groups: bool = False) -> dict:
    """Run many scan sets; write ROOT/<name>/ for each and ROOT/batch.json, batch.csv, report.html.

    Args:
        inputs: scan set folders, folders of scan sets, or globs (see :func:`find_scansets`).
        root: the batch's output folder.
        cloud_settings: how frames become clouds (default CloudSettings()).
        level_settings: how clouds become planes, the same for every scan set; None (the
            default): each scan set's own (:func:`lvlgpu.engine.job.scanset_level_settings`: a
            room's qD 5 cm and 1 m^2, a turntable's from its working volume, as ``lvlgpu run``
            takes them), with ``level_options`` over them.
        level_options: LevelSettings keyword arguments (None values not given) over each scan
            set's own settings, where ``level_settings`` is None (``lvlgpu batch``'s planes flags).
        workers: local worker processes; 1 runs in this process. Ignored with a scheduler.
        scheduler: a Dask scheduler address (``tcp://HOST:PORT``) to submit the scan sets to.
        client: an existing ``distributed.Client`` to use instead of ``scheduler``.
        force: redo every scan set, finished or not.
        hash_frames: fingerprint frames by their content (SHA-256) rather than size and mtime.
        work: the unit of work, ``work(scanset_dir, out_dir, *, cloud_settings, level_settings,
            progress) -> summary dict`` writing one output folder atomically; must be importable
            by name (a module-level function) for pool workers. Default
            :func:`lvlgpu.engine.job.run_scanset`.
        progress: a tqdm-like factory for the batch's bar (one tick per scan set).
        work_progress: handed to the work as its ``progress`` when it runs in this process
            (``workers=1``; its form is the work's contract). Workers elsewhere get None.
        on_result: called with each scan set's result as it arrives (in completion order).
        report: write ROOT/report.html (the index) and each scan set's report.html; False hands
            the work ``report=False``.
        groups: each input is a place (a folder of several scan sets of one place): its scan sets
            are registered and merged into ROOT/<place>/ (:func:`lvlgpu.engine.place.run_group`,
            the default work then).

    Returns:
        The summary written to ROOT/batch.json: ``{"root", "lvlgpu", "settings", "mode",
        "workers", "scheduler", "interrupted", "scansets": [result, ...] (in input order),
        "totals": {...}}``. A result holds name, scanset, out, status (ok, failed, skipped, or
        interrupted when the batch was stopped first), error, frames, points, planes, backend,
        wall_s, timings (per stage, seconds) and worker.

    Raises:
        InputError: no scan sets, an unwritable ROOT, a bad ``workers``, an unreachable scheduler.
        BackendUnavailable: the backend is not installed (checked here for local runs).
    """
    from lvlgpu import __version__

    t_start = time.perf_counter()
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InputError(f"must be a whole number >= 1, got {workers!r}", key="--workers")
    cloud_settings = cloud_settings or CloudSettings()
    options = {k: v for k, v in (level_options or {}).items() if v is not None}
    if level_settings is None:  # each scan set's own; the backend checked is the one they get
        backend = (options.get("backend", cloud_settings.backend), options.get("device", cloud_settings.device))
        levels_record = {"per_scan_set": True, "options": options}
    else:
        backend = (level_settings.backend, level_settings.device)
        levels_record = asdict(level_settings)
    if work is None and groups:
        from lvlgpu.engine.place import run_group

        work = run_group
    work = work or _default_work()
    root = Path(root)
    items = plan_batch(inputs, root, groups=groups)
    # the batch's planes settings, or each scan set's own scale (a turntable's from its working
    # volume, as `lvlgpu run` takes it) with the batch's options over it: resolved (and a bad
    # option refused) before anything is written
    from lvlgpu.engine.job import scanset_level_settings

    own_levels = [level_settings or scanset_level_settings(item.scanset, cloud_settings, options=options)
                  for item in items]
    distributed_run = scheduler is not None or client is not None
    if not distributed_run:
        from lvlgpu.backend import get_backend

        get_backend(cloud_settings.backend, cloud_settings.device)
        if (cloud_settings.backend, cloud_settings.device) != backend:
            get_backend(*backend)
    settings = {"lvlgpu": __version__, "work": _work_name(work),
                "cloud": asdict(cloud_settings), "levels": levels_record}

    own_client = connect_scheduler(scheduler) if distributed_run and client is None else None
    try:
        check_writable_dir(root / SUMMARY_JSON, flag="-o")
    except BaseException:
        if own_client is not None:
            own_client.close()
        raise
    client = client or own_client
    results: dict[str, dict] = {}
    bar = progress(total=len(items), desc="batch", unit="scan set") if progress else None

    def done(res: dict) -> None:
        results[res["name"]] = res
        if bar is not None:
            bar.update(1)
        if on_result is not None:
            on_result(res)

    mode, interrupted, n_workers = "in-process", True, 1
    try:
        tasks = []
        for item, own in zip(items, own_levels):
            # the record that says it is finished holds the planes settings it got
            task = _task_or_result(item, settings={**settings, "levels": asdict(own)}, force=force,
                                   hash_frames=hash_frames, backend=cloud_settings.backend, done=done,
                                   groups=groups)
            if task is not None:
                tasks.append({**task, "work": work, "cloud_settings": cloud_settings,
                              "level_settings": own, "progress": work_progress, "report": report})
        if distributed_run:
            mode, n_workers = "dask", _dask_worker_count(client)
            if tasks:
                _run_dask(tasks, client, cloud_settings.backend, done)
        elif workers > 1 and len(tasks) > 1:
            mode, n_workers = "process", min(workers, len(tasks))
            _run_pool(tasks, n_workers, cloud_settings, done)
        else:
            _run_in_process(tasks, done)
        interrupted = False
    finally:
        if own_client is not None:
            own_client.close()
        if bar is not None:
            bar.close()
        ordered = [results.get(it.name) or _result(it, "interrupted", backend=cloud_settings.backend)
                   for it in items]
        summary = {"root": str(root.resolve()), "lvlgpu": __version__, "settings": settings,
                   "mode": mode, "workers": n_workers,
                   "scheduler": scheduler if distributed_run else None, "interrupted": interrupted,
                   "scansets": ordered, "totals": _totals(ordered, time.perf_counter() - t_start)}
        write_summary(root, summary)
        if report:
            from lvlgpu.report import write_batch_report

            write_batch_report(root, summary)
    return summary


def _dask_worker_count(client) -> int | None:
    try:
        return len(client.scheduler_info().get("workers", {}))
    except Exception:  # the scheduler went away; the count is informative only
        return None


def _totals(results: list[dict], wall_s: float) -> dict:
    ran = [r for r in results if r["status"] == "ok"]
    frames = sum(r["frames"] or 0 for r in ran)
    counts = {s: sum(r["status"] == s for r in results) for s in STATUSES}
    return {"scansets": len(results), **counts,
            "frames": frames, "points": sum(r["points"] or 0 for r in ran),
            "planes": sum(r["planes"] or 0 for r in ran), "wall_s": round(wall_s, 4),
            "scansets_per_hour": round(3600.0 * len(ran) / wall_s, 3) if wall_s > 0 else None,
            "frames_per_s": round(frames / wall_s, 3) if wall_s > 0 else None}


def summary_csv(summary: dict) -> str:
    """batch.csv's text: one row per scan set, stage timings as ``time.<stage>`` columns (sorted)."""
    stages = sorted({k for r in summary["scansets"] for k in r.get("timings") or {}})
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow([*_CSV_FIELDS, *(f"time.{s}" for s in stages)])
    for r in summary["scansets"]:
        row = ["" if r.get(f) is None else r.get(f) for f in _CSV_FIELDS]
        timings = r.get("timings") or {}
        writer.writerow([*row, *("" if timings.get(s) is None else timings[s] for s in stages)])
    return buf.getvalue()


def write_summary(root: str | Path, summary: dict) -> None:
    """Write ROOT/batch.json and ROOT/batch.csv atomically."""
    root = Path(root)
    write_text_atomic(root / SUMMARY_JSON, json.dumps(summary, indent=2, default=str))
    write_text_atomic(root / SUMMARY_CSV, summary_csv(summary))


# ----------------------------------------------------------------------------------------------
# Throughput, for the bench


def batch_throughput(inputs: Sequence[str | Path], *, workers: Sequence[int] = (1, 2),
                     repeats: int = 1, root: str | Path | None = None,
                     cloud_settings: CloudSettings | None = None,
                     level_settings: LevelSettings | None = None, work: Work | None = None) -> dict:
    """Batch throughput of the same scan sets with each worker count (the bench's figure).

    Every run redoes all scan sets (``force``) into its own folder. One scan set is run first in
    this process as a warm-up (imports, caches) and left out. Each timed run includes starting
    its worker processes, as a user's batch does. The first worker count is the baseline.

    Args:
        inputs: scan sets, as for :func:`run_batch`.
        workers: worker counts to measure, baseline first.
        repeats: timed runs per worker count; the median is reported.
        root: where the runs write (default: a temporary folder, removed afterwards).
        cloud_settings, level_settings, work: as for :func:`run_batch`.

    Returns:
        ``{"scansets", "frames", "repeats", "cpu_count", "backend", "runs": [{"workers",
        "wall_s" (median), "runs_s", "scansets_per_hour", "frames_per_s", "speedup"}, ...]}``.

    Raises:
        LvlgpuError: a scan set failed (throughput of a partial batch is not comparable).
    """
    if not workers:
        raise ValueError("workers: give at least one worker count")
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"repeats: must be a whole number >= 1, got {repeats!r}")
    items = plan_batch(inputs, ".")
    cloud_settings = cloud_settings or CloudSettings()
    with tempfile.TemporaryDirectory(prefix="lvlgpu-bench-batch-") as tmp:
        base = Path(root) if root is not None else Path(tmp)
        kw = {"cloud_settings": cloud_settings, "level_settings": level_settings, "work": work,
              "force": True}
        run_batch([items[0].scanset], base / "warmup", workers=1, **kw)
        runs = []
        frames = None
        for n in workers:
            times = []
            for r in range(repeats):
                summary = run_batch([it.scanset for it in items], base / f"workers-{n}-run-{r}",
                                    workers=n, **kw)
                failed = [s for s in summary["scansets"] if s["status"] != "ok"]
                if failed:
                    raise LvlgpuError(f"{failed[0]['name']}: {failed[0]['error']}")
                frames = summary["totals"]["frames"]
                times.append(summary["totals"]["wall_s"])
            wall = statistics.median(times)
            runs.append({"workers": n, "wall_s": round(wall, 4), "runs_s": times,
                         "scansets_per_hour": round(3600.0 * len(items) / wall, 3),
                         "frames_per_s": round(frames / wall, 3)})
    for run in runs:
        run["speedup"] = round(runs[0]["wall_s"] / run["wall_s"], 3)
    return {"scansets": len(items), "frames": frames, "repeats": repeats,
            "cpu_count": os.cpu_count(), "backend": cloud_settings.backend, "runs": runs}
