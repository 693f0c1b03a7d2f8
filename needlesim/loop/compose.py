"""The kernel of a combination of parts: an estimator's and a controller's compiled
functions put into the kernel's text (:mod:`needlesim.loop.kernel`).

:func:`module` writes a copy of the kernel's text per combination (a file whose name is
a digest of everything compiled into it), executes it with the kernel's globals set to
the parts' functions and state layout, and numba compiles it at its first call (and
caches it beside that file, as it caches any module). So a new estimator or controller
with compiled functions runs on the kernel without an edit to it, and each combination
is compiled as if written by hand: every part's call resolved and inlined, its state
sizes constants. The ahead-of-time build (:mod:`needlesim.loop.aot`) compiles the
built-in combinations' ``run_segment`` under the same names (:func:`name`).

Where the copies go: ``_composed/`` beside this module, or, where the package cannot be
written (an installed wheel), the user's cache (``$XDG_CACHE_HOME/needlesim/kernels``).
"""

from __future__ import annotations

import hashlib
import inspect
import os
import sys
import threading
import types
from collections import namedtuple
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import _compiled
from ..errors import NeedlesimError
from .columns import INDEX, PART_STATE

HERE = Path(__file__).resolve().parent
TEMPLATE = HERE / "kernel.py"
#: The files compiled into every combination besides the parts' own.
COMMON = (TEMPLATE, HERE / "integrators.py", HERE / "columns.py", HERE.parent / "core.py")

#: Per-run constants the kernel reads for every combination, and the parts' rows.
KernelParams = namedtuple(
    "KernelParams",
    [
        "kappa",  # (N,) true curvature of homogeneous tissue, 1/m (the scene's per step)
        "u_sat",  # (N,) |u| from which a step counts as saturated
        "settle_x_tol",  # (N,) m
        "settle_angle_tol",  # (N,) rad
        "rtol",  # (N,) the error-controlled integrators' relative tolerance
        "atol",  # (N,) and absolute tolerance, in each state component's unit
        "est",  # (N, m_e) the estimator's constants (its kernel's pack)
        "ctrl",  # (N, m_c) the controller's
    ],
)


@dataclass(frozen=True)
class Layout:
    """The continuous state of a combination: q (6) | the estimator's est_nx states
    (from o_e) | th (at o_c, when the controller adapts it) | its ctrl_nx others (from
    o_z); nx in all."""

    est_nx: int
    ctrl_nx: int
    adapts: bool

    @property
    def o_e(self) -> int:
        return 6

    @property
    def o_c(self) -> int:
        return 6 + self.est_nx

    @property
    def o_z(self) -> int:
        return self.o_c + int(self.adapts)

    @property
    def nx(self) -> int:
        return self.o_z + self.ctrl_nx


def layout(est, ctrl) -> Layout:
    """The state layout of an estimator's and a controller's kernels."""
    return Layout(est.nx, ctrl.nx, bool(ctrl.adapts))


def parts(b):
    """(estimator kernel, controller kernel) of a batch's parts, or None if either has
    none (the per-step driver runs them)."""
    from ..registry import CONTROLLERS, ESTIMATORS

    ek = getattr(ESTIMATORS[b.observer], "kernel", None)
    ck = getattr(CONTROLLERS[b.controller], "kernel", None)
    return None if ek is None or ck is None else (ek, ck)


def _py(f):
    """The Python function behind a compiled one (a needlesim._jit.Lazy or a dispatcher)."""
    return getattr(f, "py_func", f)


def _hook_files(est, ctrl) -> list[Path]:
    files = set()
    for f in (*est.hooks().values(), *ctrl.hooks().values()):
        src = inspect.getsourcefile(_py(f))
        if src is None:
            raise NeedlesimError(
                f"{_py(f).__qualname__} has no source file; allowed: compiled functions "
                "defined in a module's file",
                field="kernel",
            )
        files.add(Path(src).resolve())
    return sorted(files)


_digests: dict[tuple, str] = {}


def name(est, ctrl) -> str:
    """The combination's name: ``run_segment_`` and a digest of the kernel's text, the
    parts' functions (their qualified names and their modules' text), their layout
    and the numba version, so that no edit can reuse an older build."""
    key = (est, ctrl)
    d = _digests.get(key)
    if d is None:
        h = hashlib.sha256(_compiled._dist_version("numba").encode())
        for path in (*COMMON, *_hook_files(est, ctrl)):
            h.update(path.name.encode())
            h.update(path.read_bytes())
        for k, f in (*est.hooks().items(), *ctrl.hooks().items()):
            h.update(f"{k}={_py(f).__module__}.{_py(f).__qualname__}".encode())
        h.update(repr((est.nx, est.columns, est.output_feedback, ctrl.nx, ctrl.columns,
                       ctrl.adapts)).encode())  # fmt: skip
        d = _digests[key] = h.hexdigest()[:20]
    return "run_segment_" + d


def _globals(est, ctrl) -> dict:
    """The kernel's globals for this combination (see kernel.py's "the combination")."""
    from .. import _jit

    lay = layout(est, ctrl)
    cols = [INDEX[c] for c in est.columns] + [INDEX[c] for c in ctrl.columns]
    nan_cols = [INDEX[c] for c in PART_STATE if INDEX[c] not in cols]
    g = {k: _jit.compiled(f) for k, f in (*est.hooks().items(), *ctrl.hooks().items())}
    g.update(
        NX=lay.nx, O_E=lay.o_e, O_C=lay.o_c, O_Z=lay.o_z, EST_NX=est.nx, CTRL_NX=ctrl.nx,
        CTRL_ADAPTS=lay.adapts,
        EST_OUTPUT_FEEDBACK=bool(est.output_feedback),
        EST_COLS=np.array([INDEX[c] for c in est.columns], np.int64),
        CTRL_COLS=np.array([INDEX[c] for c in ctrl.columns], np.int64),
        NAN_COLS=np.array(nan_cols, np.int64),
    )  # fmt: skip
    return g


def directory() -> Path:
    """Where the combinations' copies are written (see the module's docstring)."""
    here = HERE / "_composed"
    try:
        here.mkdir(exist_ok=True)
        if os.access(here, os.W_OK):
            return here
    except OSError:
        pass
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    out = base / "needlesim" / "kernels"
    out.mkdir(parents=True, exist_ok=True)
    return out


_modules: dict[tuple, types.ModuleType] = {}
_lock = threading.Lock()


def module(est, ctrl) -> types.ModuleType:
    """The kernel module of a combination (numba loads here; see the module's docstring)."""
    key = (est, ctrl)
    mod = _modules.get(key)
    if mod is not None:
        return mod
    from .. import _jit

    _jit.load()
    with _lock:
        mod = _modules.get(key)
        if mod is not None:
            return mod
        nm = name(est, ctrl)
        path = directory() / f"{nm}.py"
        text = TEMPLATE.read_text()
        if not path.exists() or path.read_text() != text:
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            tmp.write_text(text)
            os.replace(tmp, path)  # whole or absent (another process may write the same)
        mod = types.ModuleType(f"needlesim.loop._composed_{nm}")
        mod.__file__ = str(path)
        mod.__package__ = "needlesim.loop"
        sys.modules[mod.__name__] = mod
        exec(compile(text, str(path), "exec"), vars(mod))
        vars(mod).update(_globals(est, ctrl))  # (before numba compiles anything of it)
        _modules[key] = mod
        if not any((path.parent / "__pycache__").glob(f"{path.stem}.run_segment*.nbi")):
            _notice(est, ctrl)
    return mod


def _notice(est, ctrl) -> None:
    """Say once that numba compiles this combination now (nothing cached for it)."""
    import warnings

    from ..errors import CompileNotice
    from ..registry import CONTROLLERS, ESTIMATORS

    def named(reg, spec):
        return next((k for k in reg if getattr(reg[k], "kernel", None) is spec), "?")

    warnings.warn(f"compiling the kernel for observer {named(ESTIMATORS, est)!r} and "
                  f"controller {named(CONTROLLERS, ctrl)!r}, once (about 15-30 s; numba "
                  "caches it)", CompileNotice, stacklevel=2)  # fmt: skip


def serial_segment(est, ctrl, args):
    """The serial run_segment of a combination for these arguments: the ahead-of-time
    build where it is current and has it, else numba's JIT build."""
    f = _compiled.aot(name(est, ctrl), args)
    return f if f is not None else module(est, ctrl).run_segment


def parallel_segment(est, ctrl):
    """The run_segment over numba's threads (see kernel.run_segment_parallel)."""
    return module(est, ctrl).run_segment_parallel


def _rows(part, what: str, b) -> np.ndarray:
    p = part.pack(b)
    if type(p) is np.ndarray and p.dtype == np.float64 and p.flags.c_contiguous and \
            p.ndim == 2 and p.shape[0] == b.n:  # fmt: skip
        return p
    if not (isinstance(p, np.ndarray) and p.ndim == 2 and p.shape[0] == b.n):
        got = getattr(p, "shape", type(p).__name__)
        raise NeedlesimError(f"{what}'s kernel pack gave {got}; allowed: an (N, m) float "
                             "array, a row per run", field="kernel.pack")  # fmt: skip
    return np.ascontiguousarray(p, dtype=float)


def params(b, est, ctrl) -> KernelParams:
    """The kernel's constants of a batch (its kappa array itself: the per-step driver
    sets it at every step)."""
    P = b.params
    return KernelParams(kappa=P.kappa, u_sat=P.u_sat, settle_x_tol=P.settle_x_tol,
                        settle_angle_tol=P.settle_angle_tol, rtol=P.rtol, atol=P.atol,
                        est=_rows(est, f"observer {b.observer!r}", b),
                        ctrl=_rows(ctrl, f"controller {b.controller!r}", b))  # fmt: skip


def _scenario_parts(scenario):
    from .batch import Batch

    b = Batch.from_scenarios([scenario])
    found = parts(b)
    if found is None:
        raise NeedlesimError(f"observer {b.observer!r} or controller {b.controller!r} has no "
                             "compiled functions; allowed: parts the kernel runs",
                             file=scenario.path, field="observer.type")  # fmt: skip
    return b, found


def scenario_layout(scenario) -> Layout:
    """The kernel's state layout for a scenario's parts."""
    _, (est, ctrl) = _scenario_parts(scenario)
    return layout(est, ctrl)


def closed_loop_rates(scenario, state) -> np.ndarray:
    """d/dl of a scenario's continuous closed loop at ``state`` (its combination's
    layout, :func:`layout`; e.g. x, y, z, alpha, beta, gamma, w_hat (3), th, zeta (3)
    for the high-gain observer and the adaptive controller): the kernel's own
    equations, for analysis (e.g. a numerical Jacobian). The true kappa is needle.kappa;
    a held th is controller.kappa_nominal."""
    b, (est, ctrl) = _scenario_parts(scenario)
    mod, P = module(est, ctrl), params(b, est, ctrl)
    state = np.asarray(state, float)
    if state.shape != (layout(est, ctrl).nx,):
        raise ValueError(f"state has shape {state.shape}; allowed: ({layout(est, ctrl).nx},)")
    out = np.empty((1, state.size))
    rates = _rates_of(mod)
    rates(state, P.kappa[0], b.kappa_nominal[0], P.est[0], P.ctrl[0], out)
    return out[0]


def _rates_of(mod):
    """A compiled caller of a combination's closed-loop rates (the rates are inlined)."""
    f = getattr(mod, "_rates_caller", None)
    if f is None:
        import numba

        g = vars(mod)

        def caller(s, kap, th0, pe, pc, out):
            g_rates(s, kap, th0, g_ce(pe), g_cc(pc), out, 0)

        g_rates, g_ce, g_cc = g["_closed_loop_rates"], g["est_consts"], g["ctrl_consts"]
        f = mod._rates_caller = numba.njit(caller)
    return f
