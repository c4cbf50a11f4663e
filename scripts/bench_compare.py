"""What the benchmarks' ``--compare REV`` shares: another revision's source tree, timed beside ours.

``compare_tree`` checks REV out with ``git worktree add --detach`` under a temporary folder (the
same virtual environment runs both trees: only ``PYTHONPATH`` differs), ``child_env`` gives a
child process one tree or the other, ``startup`` times ``lvlgpu --version`` of both trees
interleaved, and ``ratios`` turns interleaved runs into per-round ratios with their median and
range (a noisy, shared machine slows neighbouring runs alike, so a round's ratio is steadier than
either wall time).
"""

from __future__ import annotations

import contextlib
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def our_src() -> Path:
    """The source folder of the lvlgpu this interpreter imports (the tree under test)."""
    import lvlgpu

    return Path(lvlgpu.__file__).resolve().parents[1]


@contextlib.contextmanager
def compare_tree(rev: str, parent: Path):
    """Yields (src folder, full commit) of REV checked out under ``parent``; removed afterwards."""
    commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--verify", f"{rev}^{{commit}}"],
                            check=True, capture_output=True, text=True).stdout.strip()
    dest = Path(parent) / f"compare-{commit[:10]}"
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "--quiet", str(dest), commit],
                   check=True, capture_output=True, text=True)
    try:
        yield dest / "src", commit
    finally:
        subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(dest)],
                       capture_output=True, text=True)
        subprocess.run(["git", "-C", str(REPO), "worktree", "prune"], capture_output=True, text=True)


def child_env(src: Path | None) -> dict:
    """The environment of a child that imports lvlgpu from ``src`` (None: our tree)."""
    return {**os.environ, "PYTHONPATH": str(src or our_src())}


def head_commit() -> str | None:
    res = subprocess.run(["git", "-C", str(our_src()), "rev-parse", "HEAD"], capture_output=True, text=True)
    return res.stdout.strip() or None


def startup(trees: dict, repeats: int) -> dict:
    """Wall seconds of ``python -m lvlgpu.cli.main --version`` (the interpreter's start, our
    imports and the parser) per tree, interleaved in ABBA order, the first round a warm-up.

    Args:
        trees: {name: src folder or None (ours)}.
    """
    runs = {name: [] for name in trees}
    names = list(trees)
    for r in range(repeats + 1):
        for name in (names if r % 2 == 0 else names[::-1]):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "lvlgpu.cli.main", "--version"], check=True,
                           capture_output=True, env=child_env(trees[name]))
            runs[name].append(time.perf_counter() - t0)
    out = {name: {"median_s": statistics.median(w[1:]), "walls_s": [round(x, 4) for x in w[1:]]}
           for name, w in runs.items()}
    if len(names) == 2:
        out["ratio"] = ratios(runs[names[0]][1:], runs[names[1]][1:])
    return out


def ratios(ours: list, theirs: list) -> dict:
    """Per-round ratios ours / theirs of interleaved runs: their median and range."""
    per = [a / b for a, b in zip(ours, theirs)]
    return {"median": statistics.median(per), "min": min(per), "max": max(per),
            "per_round": [round(x, 4) for x in per],
            "of_medians": statistics.median(ours) / statistics.median(theirs)}


def load() -> dict:
    """The machine's load average and CPU count, for the JSON."""
    return {"load_average": [round(x, 2) for x in os.getloadavg()], "cpus": os.cpu_count()}
