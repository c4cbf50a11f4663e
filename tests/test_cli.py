"""The command line frame: help everywhere, exit codes, no heavy imports at start-up."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import pytest

from lvlgpu.cli.main import COMMANDS, main


def test_every_command_has_a_module():
    missing = [n for n in COMMANDS if importlib.util.find_spec(f"lvlgpu.cli.{n}") is None]
    assert not missing, f"commands without a module: {missing}"


@pytest.mark.parametrize("command", list(COMMANDS))
def test_help_of_each_command(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert "usage: lvlgpu " + command in capsys.readouterr().out


def test_help_imports_no_heavy_backend():
    code = ("import sys\n"
            "from lvlgpu.cli.main import main\n"
            "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "for c in %r:\n"
            "    try:\n        main([c, '--help'])\n    except SystemExit:\n        pass\n"
            "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'jax', 'kornia', "
            "'dask', 'distributed', 'open3d', 'skimage', 'trimesh'))\n"
            "print('HEAVY', heavy)\n") % (list(COMMANDS),)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "HEAVY []" in out, out


def test_usage_errors_exit_2(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["no-such-command"])
    assert exc.value.code == 2
    assert main([]) == 2


def test_numpy_runs_import_no_heavy_backend(small_scan, tmp_path):
    """Start-up is part of every measured run: a numpy cloud + planes run loads no torch or jax."""
    code = (
        "import sys\n"
        "from lvlgpu.cli.main import main\n"
        f"assert main(['-q', 'cloud', {str(small_scan.root)!r}, '-o', {str(tmp_path / 'c.ply')!r}]) == 0\n"
        f"assert main(['-q', 'planes', {str(tmp_path / 'c.ply')!r}, '-o', {str(tmp_path / 'p')!r}, "
        "'--qd', '0.2']) == 0\n"
        "heavy = sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'jax', 'kornia', 'dask', "
        "'tqdm'})\n"
        "print('HEAVY', heavy)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "HEAVY []" in out.stdout, out.stdout  # -q: no progress bar, so tqdm is not imported


def test_cloud_imports_only_what_it_runs(small_scan, tmp_path):
    """Start-up of `lvlgpu cloud` (issue 23: 31 lvlgpu modules grew to 39, 0.2 s of a 1.3 s run):
    only its own command module, nothing of the level / plane path, the batch job or the report,
    and not numpy.ma (which np.unique imports on first use in numpy 2.4, 18 ms); `--version`
    imports the entry point alone."""
    code = (
        "import sys\n"
        "from lvlgpu.cli.main import main\n"
        "try:\n    main(['--version'])\nexcept SystemExit:\n    pass\n"
        "print('VERSION', sorted(m for m in sys.modules if m.startswith('lvlgpu')))\n"
        f"assert main(['-q', 'cloud', {str(small_scan.root)!r}, '-o', {str(tmp_path / 'c.ply')!r}]) == 0\n"
        "print('CLOUD', sorted(m for m in sys.modules if m.startswith('lvlgpu') or m == 'numpy.ma'))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    lines = dict(line.split(" ", 1) for line in out.stdout.splitlines() if " " in line)
    assert eval(lines["VERSION"]) == ["lvlgpu", "lvlgpu.cli", "lvlgpu.cli.main", "lvlgpu.errors"]
    cloud = eval(lines["CLOUD"])
    assert [m for m in cloud if m.startswith("lvlgpu.cli.")] == ["lvlgpu.cli.cloud", "lvlgpu.cli.common",
                                                                  "lvlgpu.cli.main"]
    assert not [m for m in cloud if m.split(".")[1:2] in (["levels"], ["planes"], ["report"], ["register"],
                                                           ["sim"], ["calibrate"], ["hardware"])]
    assert "lvlgpu.engine.job" not in cloud and "numpy.ma" not in cloud


def test_the_command_line_keeps_host_blas_to_one_thread_unless_told():
    """Set before numpy loads (which reads it once); a user's own setting wins."""
    import os

    code = ("import os, sys\n"
            "import lvlgpu.cli.main\n"
            "print('NUMPY', 'numpy' in sys.modules, os.environ.get('OPENBLAS_NUM_THREADS'))\n")
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert "NUMPY False 1" in out.stdout, out.stdout
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**env, "OPENBLAS_NUM_THREADS": "2"})
    assert "NUMPY False 2" in out.stdout, out.stdout


def test_disabled_progress_bar_stands_in_for_tqdm():
    from lvlgpu.cli.common import progress

    bar = progress([1, 2, 3], total=3, disable=True)
    assert list(bar) == [1, 2, 3]
    bar.update(2)
    bar.close()
    with progress(total=5, disable=True) as b:
        b.update()
    on = progress(total=2, disable=False)
    assert type(on).__module__.startswith("tqdm")
    on.close()


def test_output_piped_into_head_is_not_an_error(small_scan):
    """`lvlgpu shift SCANSET | head -0`: a closed pipe ends the command quietly, exit 0."""
    proc = subprocess.Popen([sys.executable, "-m", "lvlgpu.cli.main", "shift", str(small_scan.root)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader goes away before the first line is written, as `head` may
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 0, err
    assert "internal error" not in err and "Traceback" not in err
