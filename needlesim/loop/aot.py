"""The batch kernel compiled ahead of time, so that a run need not load numba.

numba compiles :func:`needlesim.loop.kernel.run_segment` to machine code at the first
call of a process, or loads it from its cache: ~0.17 s to import numba and ~0.4 s to
load the cache, against a few ms for the paper's whole run. ``setup.sh`` therefore
also compiles the same function, from the same source, into a CPython extension
(numba's ``pycc``): ``python -m needlesim.loop.aot`` writes ``_kernel_aot*.so`` and
``_kernel_aot.json`` next to this module. The extension needs only numpy at run time.
The build runs in a fresh process with an empty numba cache: numba's cache is checked
against a function's own file only, so a cached kernel could still hold an older
``core.py``.

:func:`serial_segment` hands the driver that build when it is current and the
arguments have the types it was compiled for; otherwise numba's JIT build of the same
function. Current means: the recorded hash of the kernel's source files and of the
numpy, numba and llvmlite versions matches, and this CPU has every instruction-set
flag of the machine it was built on (it is compiled for the build machine's CPU, and an
extension with instructions the CPU lacks would load and then crash). So an edit of
the kernel's source, an upgrade, a copy on another machine or a wheel installed without
``setup.sh`` all fall back to the JIT build. Both are compiled by numba from one body
and give the same bits (tests/test_aot.py).
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import json
import os
import sys
from pathlib import Path

import numpy as np

MODULE = "_kernel_aot"
HERE = Path(__file__).resolve().parent
#: Where :func:`load` looks for the build (the package; the tests point it elsewhere).
BUILD_DIR = HERE
#: The files whose text is compiled into the extension, or fixes the layout of its
#: arguments (the namedtuples of batch.py); any edit makes the build stale.
SOURCES = ("../core.py", "../noise.py", "kernel.py", "columns.py", "batch.py", "aot.py")

_loaded: dict[Path, tuple] = {}


def _dist_version(name: str) -> str:
    """An installed distribution's version from its dist-info folder's name, without
    importing it (importlib.metadata takes ~35 ms, more than the run it would guard)."""
    spec = importlib.util.find_spec(name)
    if spec is None or spec.origin is None:
        return "absent"
    site = Path(spec.origin).resolve().parent.parent
    hits = sorted(site.glob(f"{name}-*.dist-info"))
    return hits[0].name[len(name) + 1 : -len(".dist-info")] if hits else "unknown"


def source_hash(root: Path = HERE) -> str:
    """sha256 over the kernel's source files and the numpy, numba and llvmlite versions."""
    h = hashlib.sha256(np.__version__.encode())
    for name in ("numba", "llvmlite"):
        h.update(f"{name}={_dist_version(name)}".encode())
    for rel in SOURCES:
        h.update(rel.encode())
        h.update((root / rel).read_bytes())
    return h.hexdigest()


def cpu_flags() -> list[str]:
    """This CPU's instruction-set flags (Linux: /proc/cpuinfo; elsewhere none known)."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return sorted(line.split(":", 1)[1].split())
    except OSError:
        pass
    return []


def _find(directory: Path) -> Path | None:
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        p = directory / (MODULE + suffix)
        if p.exists():
            return p
    return None


def load(directory: Path | None = None):
    """(extension module, {function: argument specs}) of the current build in
    ``directory`` (default BUILD_DIR), or (None, why not) when there is none, it is
    stale, it was built for a CPU with instructions this one lacks, or its record is
    unreadable."""
    directory = BUILD_DIR if directory is None else directory
    if directory in _loaded:
        return _loaded[directory]
    _loaded[directory] = found = _load(directory)
    return found


def _load(directory: Path):
    so, meta_path = _find(directory), directory / (MODULE + ".json")
    if so is None or not meta_path.exists():
        return None, "not built (python -m needlesim.loop.aot)"
    try:
        meta = json.loads(meta_path.read_text())
        functions, built_flags = meta["functions"], set(meta["cpu_flags"])
        recorded = meta["source_hash"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return None, f"unreadable record {meta_path.name} ({type(exc).__name__})"
    if recorded != source_hash():
        return None, "stale: the kernel's source or numpy/numba changed since it was built"
    if not built_flags <= set(cpu_flags()):
        return None, "built for a CPU with instructions this one lacks"
    try:
        spec = importlib.util.spec_from_file_location(MODULE, so)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    except ImportError as exc:
        return None, f"does not load here ({exc})"
    return mod, functions


#: numpy's flag bits C_CONTIGUOUS | ALIGNED | WRITEABLE (``ndarray.flags.num``).
_ARRAY_FLAGS = 0x1 | 0x100 | 0x400


def matches(value, spec) -> bool:
    """Whether an argument has the numba type the extension was compiled for (its
    wrapper converts without checking, so the callers check): spec ["a", dtype, ndim]
    a C-contiguous, aligned, writeable array, ["t", [specs]] a tuple, ["b"] a bool,
    ["i"] an integer. (~0.3 us an array: it runs on every argument of every run.)"""
    kind = spec[0]
    if kind == "a":
        return (
            isinstance(value, np.ndarray)
            and value.ndim == spec[2]
            and value.flags.num & _ARRAY_FLAGS == _ARRAY_FLAGS
            and value.dtype == _dtype(spec[1])
        )
    if kind == "t":
        subs = spec[1]
        if not isinstance(value, tuple) or len(value) != len(subs):
            return False
        for v, s in zip(value, subs):  # noqa: B905 (lengths checked)
            if not matches(v, s):
                return False
        return True
    if kind == "b":
        return isinstance(value, bool | np.bool_)
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


_dtypes: dict[str, np.dtype] = {}


def _dtype(text: str) -> np.dtype:
    d = _dtypes.get(text)
    if d is None:
        d = _dtypes[text] = np.dtype(text)
    return d


def compiled(name: str, jitted, args):
    """The function ``name`` for these arguments: the ahead-of-time build if it is
    current and was compiled for their types, else ``jitted`` (numba's JIT build of the
    same function)."""
    mod, functions = load()
    if mod is not None:
        specs = functions.get(name)
        if specs is not None and matches(tuple(args), ["t", specs]):
            return getattr(mod, name)
    from .. import _jit

    return _jit.compiled(jitted)  # the dispatcher itself (numba loads here)


def serial_segment(args):
    """The serial run_segment for these arguments (see :func:`compiled`)."""
    from . import kernel

    return compiled("run_segment", kernel.run_segment, args)


# ------------------------------------------------------------------ the build


def _spec(t):
    from numba.core import types

    if isinstance(t, types.Array):
        if t.layout != "C" or not t.mutable or not t.aligned:
            raise TypeError(f"only C-contiguous, writeable arrays are exported, not {t}")
        return ["a", np.dtype(str(t.dtype)).str, t.ndim]
    if isinstance(t, types.BaseTuple):
        return ["t", [_spec(u) for u in t.types]]
    if isinstance(t, types.Boolean):
        return ["b"]
    if isinstance(t, types.Integer):
        return ["i"]
    raise TypeError(f"no export for argument type {t}")


def _segment_types():
    """run_segment's argument types as the driver passes them on a real run (the
    paper's case, shortened): captured at the driver's call, before any compilation."""
    import numba

    from .. import api, simulation

    class Captured(Exception):
        pass

    def capture(args):
        raise Captured(tuple(numba.typeof(a) for a in args))

    this = sys.modules["needlesim.loop.aot"]
    old, this.serial_segment = this.serial_segment, capture
    try:
        simulation.simulate(api.load("paper_adaptive").replace(insertion={"length": 0.001}))
    except Captured as c:
        return c.args[0]
    finally:
        this.serial_segment = old
    raise RuntimeError("the driver never called run_segment")


def build(directory: Path | None = None, cache_dir: Path | None = None) -> Path:
    """Compile the kernel's entry points into ``directory`` (default BUILD_DIR) in a fresh
    process whose numba cache is empty (``cache_dir``, default a temporary folder; see
    the module's docstring); returns the extension's path."""
    import subprocess
    import tempfile

    directory = Path(BUILD_DIR if directory is None else directory).resolve()
    with tempfile.TemporaryDirectory(prefix="needlesim-aot-") as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir or tmp))
        root = str(HERE.parent.parent)  # this needlesim: -m puts the cwd first on sys.path
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [root, env.get("PYTHONPATH")]))
        p = subprocess.run([sys.executable, "-m", "needlesim.loop.aot", "--out", str(directory),
                            "--in-process"], env=env, cwd=root, capture_output=True,
                           text=True)  # fmt: skip
    if p.returncode != 0:
        tail = (p.stderr or p.stdout).strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"the ahead-of-time build failed: {tail[0]}")
    _loaded.pop(directory, None)
    return _find(directory)


def _build_here(directory: Path, target_cpu: str = "host") -> Path:
    """The build itself, in this process (:func:`build` runs it in a fresh one).

    ``target_cpu="host"``: this machine's instructions, as numba's JIT uses; the CPU's
    flags are recorded, and a CPU without one of them is handed the JIT build."""
    import warnings

    import numba

    with warnings.catch_warnings():  # pycc is "pending deprecation" since numba 0.57,
        warnings.simplefilter("ignore")  # with no replacement yet; it is build-time only
        from numba.pycc import CC

    from .. import _jit, noise
    from . import kernel

    _jit.load()
    u64 = numba.types.Array(numba.types.uint64, 1, "C")
    f8_2d = numba.types.Array(numba.types.float64, 2, "C")
    exports = {
        "run_segment": (kernel.run_segment, _segment_types()),
        "normal_block": (noise._normal_block, (u64, u64, numba.int64, numba.int64, f8_2d)),
    }
    cc = CC(MODULE)
    cc.output_dir = str(directory)
    cc.target_cpu = target_cpu
    cc.verbose = False
    for name, (fn, argtypes) in exports.items():
        cc.export(name, numba.void(*argtypes))(fn.py_func)
    cc.compile()
    meta = {"source_hash": source_hash(), "cpu_flags": cpu_flags(),
            "functions": {n: [_spec(t) for t in a] for n, (_, a) in exports.items()}}  # fmt: skip
    meta_path = directory / (MODULE + ".json")
    tmp = meta_path.with_name(meta_path.name + ".tmp")
    tmp.write_text(json.dumps(meta) + "\n")
    os.replace(tmp, meta_path)  # whole or absent
    _loaded.pop(directory, None)
    return _find(directory)


def main(argv=None) -> None:
    """``python -m needlesim.loop.aot [--out DIR]``: build, and say where and how long."""
    import argparse
    import time

    ap = argparse.ArgumentParser(prog="python -m needlesim.loop.aot", description=__doc__)
    ap.add_argument("--out", type=Path, default=HERE, help="directory (default: the package)")
    ap.add_argument("--in-process", action="store_true",
                    help="build in this process, with its numba cache (for build())")  # fmt: skip
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    path = _build_here(args.out) if args.in_process else build(args.out)
    if not args.in_process:
        print(f"needlesim: ahead-of-time kernel {path} built in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":  # run as the package's module, so the driver sees the capture
    from needlesim.loop import aot as _aot

    _aot.main()
