"""The batch kernel compiled ahead of time, so that a run need not load numba.

numba compiles :func:`needlesim.loop.kernel.run_segment` to machine code at the first
call of a process, or loads it from its cache: ~0.17 s to import numba and ~0.4 s to
load the cache, against a few ms for the paper's whole run. ``setup.sh`` therefore
also compiles the same function, from the same source, into a CPython extension
(numba's ``pycc``): ``python -m needlesim.loop.aot`` writes ``_kernel_aot*.so`` and
``_kernel_aot.json`` next to this module. The extension needs only numpy at run time.

:func:`serial_segment` hands the driver that build when it is current and the
arguments have the types it was compiled for; otherwise numba's JIT build of the same
function (e.g. after an edit of the kernel's source, which changes the source hash
recorded at the build, or in a wheel installed without ``setup.sh``). Both are compiled
by numba from one body and give the same bits (tests/test_aot.py).
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import json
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


def source_hash(root: Path = HERE) -> str:
    """sha256 over the kernel's source files and the numpy version it is built against."""
    h = hashlib.sha256(np.__version__.encode())
    for rel in SOURCES:
        h.update(rel.encode())
        h.update((root / rel).read_bytes())
    return h.hexdigest()


def _find(directory: Path) -> Path | None:
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        p = directory / (MODULE + suffix)
        if p.exists():
            return p
    return None


def load(directory: Path | None = None):
    """(extension module, {function: argument specs}) of the current build in
    ``directory`` (default BUILD_DIR), or (None, why not) when there is none or it is
    stale."""
    directory = BUILD_DIR if directory is None else directory
    if directory in _loaded:
        return _loaded[directory]
    so, meta_path = _find(directory), directory / (MODULE + ".json")
    if so is None or not meta_path.exists():
        found = None, "not built (python -m needlesim.loop.aot)"
    else:
        meta = json.loads(meta_path.read_text())
        if meta.get("source_hash") != source_hash():
            found = None, "stale: the kernel's source changed since it was built"
        else:
            try:
                spec = importlib.util.spec_from_file_location(MODULE, so)
                mod = importlib.util.module_from_spec(spec)
                spec.loader.exec_module(mod)
                found = mod, meta["functions"]
            except ImportError as exc:  # e.g. built for another CPU
                found = None, f"does not load here ({exc})"
    _loaded[directory] = found
    return found


def matches(value, spec) -> bool:
    """Whether an argument has the numba type the extension was compiled for (its
    wrapper converts without checking, so the callers check): spec ["a", dtype, ndim]
    a C-contiguous, aligned, writeable array, ["t", [specs]] a tuple, ["b"] a bool,
    ["i"] an integer."""
    kind = spec[0]
    if kind == "a":
        if not isinstance(value, np.ndarray) or value.ndim != spec[2]:
            return False
        f = value.flags
        return (f.c_contiguous and f.aligned and f.writeable
                and value.dtype == _dtype(spec[1]))  # fmt: skip
    if kind == "t":
        return (
            isinstance(value, tuple)
            and len(value) == len(spec[1])
            and all(matches(v, s) for v, s in zip(value, spec[1], strict=True))
        )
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
        if (
            specs is not None
            and len(args) == len(specs)
            and all(matches(a, s) for a, s in zip(args, specs, strict=True))
        ):
            return getattr(mod, name)
    return jitted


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


def build(directory: Path | None = None, target_cpu: str = "host") -> Path:
    """Compile the kernel's entry points (run_segment, and the noise's normal block)
    into ``directory``/_kernel_aot*.so with their argument specs in _kernel_aot.json;
    returns the extension's path.

    ``target_cpu="host"``: this machine's instructions, as numba's JIT uses (a copy
    moved to an older CPU fails to load, and the JIT build takes over)."""
    import warnings

    import numba

    with warnings.catch_warnings():  # pycc is "pending deprecation" since numba 0.57,
        warnings.simplefilter("ignore")  # with no replacement yet; it is build-time only
        from numba.pycc import CC

    from .. import _jit, noise
    from . import kernel

    directory = BUILD_DIR if directory is None else Path(directory)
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
    meta = {"source_hash": source_hash(),
            "functions": {n: [_spec(t) for t in a] for n, (_, a) in exports.items()}}  # fmt: skip
    (directory / (MODULE + ".json")).write_text(json.dumps(meta) + "\n")
    _loaded.pop(directory, None)
    return _find(directory)


def main(argv=None) -> None:
    """``python -m needlesim.loop.aot [--out DIR]``: build, and say where and how long."""
    import argparse
    import time

    ap = argparse.ArgumentParser(prog="python -m needlesim.loop.aot", description=__doc__)
    ap.add_argument("--out", type=Path, default=HERE, help="directory (default: the package)")
    out = ap.parse_args(argv).out
    t0 = time.perf_counter()
    path = build(out)
    print(f"needlesim: ahead-of-time kernel {path} built in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":  # run as the package's module, so the driver sees the capture
    from needlesim.loop import aot as _aot

    _aot.main()
