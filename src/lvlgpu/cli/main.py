"""``lvlgpu``: the entry point. Exit status 0 done, 1 some work failed, 2 bad input or usage."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import os
import sys

# The host BLAS single-threaded unless the user chose (before numpy loads, which reads it once):
# lvlgpu's matrix products are (N, 3) x (3, k) and small eigen-problems, where OpenBLAS's threads
# add nothing, while their spin-waits compete with the decode and compute threads and, on a busy
# machine, make a 200 k x 3 product 300 ms instead of 1.5 ms (the frame search halved).
if not any(k in os.environ for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")):
    os.environ["OPENBLAS_NUM_THREADS"] = "1"

# name -> one-line help; the module lvlgpu.cli.<name> holds add_arguments and run.
COMMANDS = {
    "demo": "the whole job on the built-in simulated scan",
    "simulate": "render a simulated scan set (or a room cloud) with ground truth",
    "cloud": "turn a scan set into a coloured point cloud",
    "shift": "measure the inter-frame shift of consecutive frames",
    "levels": "rasterise one level of a cloud into level images",
    "planes": "find planes in a cloud: polygons, areas, meshes",
    "mesh": "closed meshes of a cloud's objects (turntable) or a room, to print or measure",
    "run": "scan set to cloud, planes and preview",
    "batch": "run many scan sets, locally or on a Dask cluster",
    "acquire": "drive a rotary head over GRBL and capture a scan set",
    "calibrate": "calibrate a real head from board captures (camera, laser plane, axis)",
    "register": "several scan positions (scan sets or clouds) of one place into one frame",
    "bench": "measure throughput of every stage against baselines",
}

log = logging.getLogger("lvlgpu")


class _Parser(argparse.ArgumentParser):
    """argparse with exit status 2 and a one-line error (argparse's own prints usage too)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; only the command that ``argv`` names (if any) gets its module and arguments.

    Every command is listed with its help line, but importing all the command modules (and what
    their arguments pull in) cost every run the start-up of thirteen commands it does not run.
    Without ``argv`` every command is built in full.
    """
    parser = _Parser(prog="lvlgpu", description="Rotary laser rangefinder frames to coloured point "
                     "clouds, and point clouds to planes (level images).")
    from lvlgpu import __version__

    parser.add_argument("--version", action="version", version=f"lvlgpu {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    parser.add_argument("-q", "--quiet", action="store_true", help="errors only, no progress bars")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of unexpected errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    wanted = None if argv is None else _command_named(argv)
    for name, help_text in COMMANDS.items():
        if argv is not None and name != wanted:
            sub.add_parser(name, help=help_text)  # listed in the help, never parsed
            continue
        if importlib.util.find_spec(f"lvlgpu.cli.{name}") is None:  # tests check that none is missing
            continue
        module = importlib.import_module(f"lvlgpu.cli.{name}")
        p = sub.add_parser(name, help=help_text, description=(module.__doc__ or help_text).strip())
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def _command_named(argv: list[str]) -> str | None:
    """The command of a command line: its first word that is not an option (the top-level
    options take no values), where it is one of COMMANDS."""
    for word in argv:
        if not word.startswith("-"):
            return word if word in COMMANDS else None
    return None


def _configure_logging(args) -> None:
    level = logging.WARNING if args.quiet else (logging.DEBUG if args.verbose > 1 else logging.INFO)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(message)s"))
    log.handlers[:] = [handler]
    log.setLevel(level)
    log.propagate = False


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    _configure_logging(args)
    from lvlgpu.errors import LvlgpuError

    try:
        return int(args._module.run(args) or 0)
    except LvlgpuError as exc:
        print(f"lvlgpu {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"lvlgpu {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into `head` and the like: not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except MemoryError:
        print(f"lvlgpu {args.command}: error: out of memory", file=sys.stderr)
        return 1
    except Exception as exc:  # a bug: say so in one line unless asked for the traceback
        if args.debug:
            raise
        print(f"lvlgpu {args.command}: internal error: {type(exc).__name__}: {exc} "
              "(rerun with --debug for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
