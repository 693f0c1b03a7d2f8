"""The ahead-of-time build of the kernel: a tool (``python -m needlesim.loop.aot``).

It compiles the kernel's entry points, from their source, into a CPython extension with
numba's ``pycc`` (see :mod:`needlesim._compiled`, which loads it; nothing in a run
imports this module). The build runs in a fresh process with an empty numba cache:
numba's cache is checked against a function's own file only, so a cached kernel could
still hold an older ``core.py``. numba marks ``pycc`` as pending deprecation; when it
goes, this build fails and every run uses numba's JIT build of the same functions
(cached after the first run), with the same bits.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

from .. import _compiled
from .._compiled import HERE, MODULE, _find, cpu_flags, source_hash

# ------------------------------------------------------------------ the build


def _spec(t):
    """The loader's record of an argument type (:func:`needlesim._compiled.matches`)."""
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
    """run_segment's argument types, spelled out (the same for every combination: the
    parts' sizes are in the arrays' shapes, not their types)."""
    import numba
    from numba.core import types as t

    from .batch import State, Stats
    from .compose import KernelParams

    def arr(dtype, ndim):
        return t.Array(dtype, ndim, "C")

    f1, f2, f3, i1, b1 = arr(t.float64, 1), arr(t.float64, 2), arr(t.float64, 3), \
        arr(t.int64, 1), arr(t.boolean, 1)  # fmt: skip

    def bundle(cls, kinds):
        return t.NamedUniTuple(kinds[0], len(kinds), cls) if len(set(kinds)) == 1 else \
            t.NamedTuple(kinds, cls)  # fmt: skip

    P = bundle(KernelParams, [f1] * 6 + [f2, f2])
    S = bundle(State, [f2, f2, f2, f2, f1, f2, f2, f1, f1, f2, f1, f3, f1])
    M = bundle(Stats, [f2, f2, f1, f1, f1, f2])
    i8, bo = numba.int64, numba.boolean
    # k0, k1, K, lengths, sampled, integ, use_last, measured, noise, noise_d0, P, S, M,
    # active, stop_index, non_finite, rec_slot, rec
    return (i8, i8, i8, f1, bo, i8, bo, bo, f2, i8, P, S, M, b1, i1, b1, i1, f3)


def combinations() -> list[tuple]:
    """(estimator kernel, controller kernel) of every built-in pair that has them."""
    from ..registry import CONTROLLERS, ESTIMATORS

    ests = [ESTIMATORS[k].kernel for k in ESTIMATORS if ESTIMATORS[k].kernel is not None]
    ctrls = [CONTROLLERS[k].kernel for k in CONTROLLERS if CONTROLLERS[k].kernel is not None]
    return [(e, c) for e in ests for c in ctrls]


def build(directory: Path | None = None, cache_dir: Path | None = None) -> Path:
    """Compile the kernel's entry points into ``directory`` (default the package's) in a fresh
    process whose numba cache is empty (``cache_dir``, default a temporary folder; see
    the module's docstring); returns the extension's path."""
    import subprocess
    import tempfile

    directory = Path(_compiled.BUILD_DIR if directory is None else directory).resolve()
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
    _compiled._loaded.pop(directory, None)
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
    from . import compose

    _jit.load()
    u64 = numba.types.Array(numba.types.uint64, 1, "C")
    f8_2d = numba.types.Array(numba.types.float64, 2, "C")
    seg = _segment_types()
    exports = {compose.name(e, c): (compose.module(e, c).run_segment, seg)
               for e, c in combinations()}  # fmt: skip
    exports["normal_block"] = (noise._normal_block, (u64, u64, numba.int64, numba.int64, f8_2d))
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
    _compiled._loaded.pop(directory, None)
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
