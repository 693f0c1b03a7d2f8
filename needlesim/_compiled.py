"""Loading compiled code: the ahead-of-time build of the kernel, or numba's JIT build.

The bottom of needlesim's import graph for compiled code (it imports no needlesim module
at import time): :mod:`needlesim.noise` and :mod:`needlesim.loop.compose` ask
:func:`compiled` or :func:`aot` for a function, and get the extension's when it is
current and was compiled for the arguments' types, else numba's JIT build of the same
function. The build itself is a tool, :mod:`needlesim.loop.aot`
(``python -m needlesim.loop.aot``).

numba compiles a combination's kernel (``run_segment``, :mod:`needlesim.loop.compose`)
to machine code at the first call of a process, or loads it from its cache: ~0.17 s to
import numba and ~0.4 s to load the cache, against a few ms for the paper's whole run.
``setup.sh`` therefore also compiles the same function of every built-in estimator x
controller pair, from the same source, into a CPython extension
(numba's ``pycc``) next to the kernel, ``_kernel_aot*.so`` and ``_kernel_aot.json``.
The extension needs only numpy at run time. Current means: the recorded hash of the
kernel's source files and of the numpy, numba and llvmlite versions matches, and this
CPU has every instruction-set flag of the machine it was built on (it is compiled for
the build machine's CPU, and an extension with instructions the CPU lacks would load
and then crash). So an edit of the kernel's source, an upgrade, a copy on another
machine or a wheel installed without ``setup.sh`` all fall back to the JIT build. Both
are compiled by numba from one body and give the same bits (tests/test_aot.py).
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import json
from pathlib import Path

import numpy as np

MODULE = "_kernel_aot"
HERE = Path(__file__).resolve().parent / "loop"  # where the build lives, beside the kernel
#: Where :func:`load` looks for the build (the package; the tests point it elsewhere).
BUILD_DIR = HERE
#: The files whose text is compiled into the extension, or fixes the layout of its
#: arguments (the namedtuples of batch.py, compose.py); any edit makes the build stale.
SOURCES = (
    "../core.py",
    "../noise.py",
    "../_compiled.py",
    "kernel.py",
    "integrators.py",
    "compose.py",
    "columns.py",
    "batch.py",
    "aot.py",
    # the built-in parts compiled into it (each pair's function is also named by their
    # digest, needlesim.loop.compose.name)
    "../estimators/base.py",
    "../estimators/none.py",
    "../estimators/high_gain.py",
    "../controllers/base.py",
    "../controllers/kallem_cowan.py",
    "../controllers/adaptive.py",
)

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


def aot(name: str, args):
    """The ahead-of-time build's function ``name`` if the build is current, has it and
    compiled it for these arguments' types; else None."""
    mod, functions = load()
    if mod is not None:
        specs = functions.get(name)
        if specs is not None and matches(tuple(args), ["t", specs]):
            return getattr(mod, name)
    return None


def compiled(name: str, jitted, args):
    """The function ``name`` for these arguments: the ahead-of-time build's (:func:`aot`),
    else ``jitted`` (numba's JIT build of the same function)."""
    f = aot(name, args)
    if f is not None:
        return f
    from . import _jit

    return _jit.compiled(jitted)  # the dispatcher itself (numba loads here)
