"""Issue 31: the modules of io/, levels/ and planes/ import one way. Every import (at the top or
inside a function, ``from lvlgpu.x import y`` naming a module too) is read from the source, and
the graph of each folder's modules must have no cycle; each module must also import on its own in
a fresh interpreter (an import cycle shows there as a half-initialised module)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
FOLDERS = ("io", "levels", "planes")


def _modules(folder: str) -> dict[str, Path]:
    return {f"lvlgpu.{folder}.{p.stem}": p for p in sorted((SRC / "lvlgpu" / folder).glob("*.py"))
            if p.stem != "__init__"}


def _imports(path: Path, known: set[str]) -> set[str]:
    """The modules of ``known`` that ``path`` imports (anywhere in it)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name in known}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module in known:
                out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names if f"{node.module}.{a.name}" in known}
    return out


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the graph (its modules in order), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                return stack[stack.index(n):] + [n]
            if n not in state:
                found = visit(n)
                if found:
                    return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


@pytest.mark.parametrize("folder", FOLDERS)
def test_no_import_cycle_in_folder(folder):
    mods = _modules(folder)
    graph = {m: _imports(p, set(mods)) - {m} for m, p in mods.items()}
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))
    assert sum(len(v) for v in graph.values()) > 0  # the reader sees imports at all


def test_the_checker_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_each_module_imports_alone():
    names = [m for f in FOLDERS for m in _modules(f) if not m.endswith("e57_child")]
    code = "import importlib, sys\nfor m in sys.argv[1:]:\n    importlib.import_module(m)\n" \
           "    [sys.modules.pop(k) for k in list(sys.modules) if k.startswith('lvlgpu')]\n"
    run = subprocess.run([sys.executable, "-c", code, *names], capture_output=True, text=True,
                         env={"PYTHONPATH": str(SRC), "PATH": "/usr/bin:/bin"})
    assert run.returncode == 0, run.stderr[-2000:]
