"""The package's import graph: no cycles, counting every import statement (those
inside functions too), so each module can be read, tested and replaced from the
bottom up."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parent.parent / "needlesim"


def _modules() -> dict[str, Path]:
    out = {}
    for p in PKG.rglob("*.py"):
        parts = p.relative_to(PKG.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


def _targets(name: str, path: Path, node, mods) -> list[str]:
    """The needlesim modules an import statement loads (a name imported from a package
    that is a module of its own counts as that module)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    if isinstance(node, ast.Import):
        wanted = [a.name for a in node.names]
    else:
        if node.level:
            base = package.split(".")[: len(package.split(".")) - node.level + 1]
            stem = ".".join(base + ([node.module] if node.module else []))
        else:
            stem = node.module or ""
        wanted = [f"{stem}.{a.name}" if f"{stem}.{a.name}" in mods else stem for a in node.names]
    out = []
    for t in wanted:
        while t and t not in mods:
            t = t.rpartition(".")[0]
        if t and t != name:
            out.append(t)
    return out


def import_graph() -> dict[str, set[str]]:
    mods = _modules()
    graph = {m: set() for m in mods}
    for name, path in mods.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import | ast.ImportFrom):
                graph[name].update(_targets(name, path, node, mods))
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_package_has_no_import_cycle():
    graph = import_graph()
    assert len(graph) > 50 and "needlesim.loop.kernel" in graph["needlesim.loop.drivers"]
    assert cycles(graph) == []


def test_the_cycle_finder_finds_a_cycle():
    # The check above can fail: a two-module and a three-module cycle are found.
    g = {"a": {"b"}, "b": {"a"}, "c": {"d"}, "d": {"e"}, "e": {"c", "a"}, "f": set()}
    assert cycles(g) == [["a", "b"], ["c", "d", "e"]]


def test_the_compiled_code_loader_is_at_the_bottom():
    # It imports no needlesim module but the JIT placeholder (loaded on first use).
    assert import_graph()["needlesim._compiled"] <= {"needlesim._jit"}
    assert import_graph()["needlesim.registry"] == set()


#: The public API's modules: what a user imports and calls, and the part interfaces.
PUBLIC = ["__init__.py", "api.py", "simulation.py", "loop/result.py", "registry.py", "_parts.py",
          "errors.py", "estimators/base.py", "controllers/base.py", "sensors/base.py"]  # fmt: skip


@pytest.mark.slow
def test_the_type_checker_is_clean_on_the_public_api(tmp_path):
    # mypy (a dev dependency) on the public modules, following their imports silently;
    # its cache in tmp_path (no file outside it). It must be able to fail: a planted
    # type error in a copy of a public module is found.
    pytest.importorskip("mypy")
    args = [sys.executable, "-m", "mypy", "--follow-imports=silent", "--ignore-missing-imports",
            "--cache-dir", str(tmp_path / "cache"), "--no-error-summary"]  # fmt: skip
    files = [str(PKG / f) for f in PUBLIC]
    p = subprocess.run([*args, *files], capture_output=True, text=True, timeout=600)
    errors = [ln for ln in p.stdout.splitlines() if ": error:" in ln]
    assert p.returncode == 0 and not errors, p.stdout[-3000:]
    bad = tmp_path / "planted.py"
    bad.write_text("from needlesim.api import load\n\nx: int = load('paper_adaptive')\n")
    p = subprocess.run([*args, str(bad)], capture_output=True, text=True, timeout=600)
    assert p.returncode != 0 and "Incompatible types in assignment" in p.stdout, p.stdout


def test_every_package_is_declared_for_the_wheel():
    # pyproject lists the packages explicitly (the data folders map onto
    # needlesim.scenarios and needlesim.models): a code package missing from the list is
    # missing from a wheel (needlesim.sensors once was), which only an install shows.
    import tomllib

    root = PKG.parent
    declared = set(tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
                   ["packages"])  # fmt: skip
    found = {
        ".".join(p.parent.relative_to(root).parts)
        for p in PKG.rglob("__init__.py")
        if "__pycache__" not in p.parts and "_composed" not in p.parts
    }
    assert found - declared == set()
