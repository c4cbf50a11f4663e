"""Arguments and helpers shared by several commands."""

from __future__ import annotations

import argparse


def add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", choices=("numpy", "torch", "jax"), default="numpy",
                        help="array backend (default numpy; torch and jax are extras)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")


def progress(iterable=None, *, total=None, desc=None, disable=None, unit="it"):
    """A tqdm progress bar on stderr, off under -q or when stderr is not a terminal."""
    import logging
    import sys

    from tqdm import tqdm

    if disable is None:
        disable = logging.getLogger("lvlgpu").level > logging.INFO or not sys.stderr.isatty()
    return tqdm(iterable, total=total, desc=desc, disable=disable, unit=unit, leave=False)
