"""What an estimator is: the interface the drivers call, and defaults for the rest.

Over the N runs of a batch, at each control step k: ``initial(m)`` at k = 0 (from the
first measurement), else ``update(m, active)``; then ``kappa_hat()`` and
``estimate(th_s)`` for the controller; over the step, ``predict`` per piece.
:class:`Estimator` is the interface a new estimator implements (checked structurally,
``isinstance(e, Estimator)``); :class:`EstimatorBase` gives the optional parts.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .._jit import jit as njit
from .._parts import Part
from ..errors import ScenarioError

_hook = njit(cache=True, error_model="numpy", inline="always")


@_hook
def no_consts(p):
    """No constants: the empty tuple."""
    return ()


@_hook
def no_start(x, y, c):
    """No state to start."""


@_hook
def measured_estimate(x, o, th, c, y, beta, gamma):
    """The measured x and the true angles (a part that measures the whole state)."""
    return y, math.sin(beta), math.cos(beta), math.sin(gamma), math.cos(gamma)


@_hook
def no_rates(s, o, y, sb, cb, cg, th, u, c, outs, r):
    """No continuous state."""


@_hook
def no_sampled(x, y, sb, cb, cg, th, u, c, p, h, last):
    """No sampled state."""


@_hook
def same_consts(c):
    """The constants as they are (no gain terms to take out)."""
    return c


@_hook
def no_gain_rates(y, o, f, rf, out, ro, c):
    """No gain terms."""


@_hook
def no_gain_jacobian(J, o, c):
    """No gain terms."""


def no_kappa_std(xe: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """No curvature standard deviation: NaN for each run."""
    return np.full(len(xe), np.nan)


@dataclass(frozen=True)
class EstimatorKernel:
    """An estimator's compiled functions, which :mod:`needlesim.loop.compose` composes
    into the kernel with a controller's (:class:`needlesim.controllers.base.ControllerKernel`).

    The kernel's continuous state is the plant's q (6), then the estimator's ``nx``
    states at offset o, then the controller's. Its constants per run are ``pack(batch)``
    (N, m) floats, and ``consts(row)`` turns a run's row into a tuple c once per run
    (what the functions called per evaluation take). Each function is numba-compiled
    (``needlesim._jit.jit``, ``inline="always"`` for the ones called per evaluation):

    - ``start(x, y, c)``: the state x (nx,) at step 0 from the first measured x, y;
    - ``estimate(x, o, th, c, y, beta, gamma) -> (x, sin b, cos b, sin g, cos g)``: the
      estimate from the state x[o:o + nx], the curvature value th, the measured x y and
      the true angles (an observer that does not read them ignores them);
    - ``rates(s, o, y, sb, cb, cg, th, u, c, outs, r)``: d/dl of its states into
      outs[r, o:o + nx], from the loop's state s, the measured y, the estimate's
      (sin b, cos b, cos g), th and u;
    - ``sampled(x, y, sb, cb, cg, th, u, c, p, h, last)``: its states over one sampled
      step of length h, x in place (p the run's row; ``last``: the final step, which
      may be shorter);
    - with ``output_feedback``, Rodas4's exact split of its stiff gain terms
      G (y - x_o): its estimate reads only its own states, and its rates read y only
      through those terms. ``no_gain(c)`` is c without them, ``gain_rates(y, o, f, rf,
      out, ro, c)`` adds them to rates f[rf] into out[ro], ``gain_jacobian(J, o, c)``
      adds their entries to the Jacobian J.

    ``columns``: the trajectory's columns its nx states are recorded in (the others
    of a part's columns are NaN). ``kappa_std(xe, rows)`` (plain Python, once per
    batch): each run's curvature standard deviation (1/m) from its final states xe
    (N, nx) and its constants' rows (N, m); NaN for an estimator with no such belief,
    as the per-step driver's ``kappa_std()``.
    """

    nx: int
    columns: tuple[str, ...]
    pack: Callable[[Any], np.ndarray]
    consts: Any = no_consts
    start: Any = no_start
    estimate: Any = measured_estimate
    rates: Any = no_rates
    sampled: Any = no_sampled
    output_feedback: bool = False
    no_gain: Any = same_consts
    gain_rates: Any = no_gain_rates
    gain_jacobian: Any = no_gain_jacobian
    kappa_std: Callable[[np.ndarray, np.ndarray], np.ndarray] = no_kappa_std

    def hooks(self) -> dict[str, Any]:
        """Its compiled functions by the names the composed kernel gives them."""
        names = ("consts", "start", "estimate", "rates", "sampled", "no_gain", "gain_rates",
                 "gain_jacobian")  # fmt: skip
        return {f"est_{k}": getattr(self, k) for k in names}


@runtime_checkable
class Estimator(Part, Protocol):
    """The belief about the tip state (and, for some, the curvature)."""

    #: Its compiled functions (:class:`EstimatorKernel`), or None (the per-step driver).
    kernel: EstimatorKernel | None
    #: The measurement.type values it consumes.
    measurements: tuple[str, ...]
    #: Whether it estimates the curvature itself (a kappa-adapting controller then
    #: has nothing to do); whether it takes a delayed measurement (imaging.latency > 0).
    estimates_kappa: bool
    latency_ok: bool

    @classmethod
    def from_batch(cls, batch) -> Estimator:
        """The estimator of a batch (:class:`needlesim.loop.batch.Batch`)."""
        ...

    def initial(self, m) -> None:
        """Step 0, from the first measurement (:class:`needlesim.sensors.Measurement`)."""

    def update(self, m, active: np.ndarray) -> None:
        """Step k >= 1: fuse the step's measurement for the runs of ``active``."""

    def estimate(self, th_s: np.ndarray) -> np.ndarray:
        """(N, 5) the estimate (x, sin b, cos b, sin g, cos g) at the signed curvature
        value th_s the controller uses (the high-gain observer's inverse map needs it)."""
        ...

    def kappa_hat(self) -> np.ndarray | None:
        """(N,) its own curvature estimate, 1/m, or None if it has none."""
        ...

    def predict(self, u, h: float, active: np.ndarray, spin: bool = False) -> None:
        """Advance over [l, l + h] with the spin input u (rad/m) held; ``spin``: the bevel
        spins over this piece (duty cycling, a flip)."""

    def pose(self) -> np.ndarray | None:
        """(N, 6) its estimate of (x, y, z, alpha, beta, gamma), or None."""
        ...

    def record(self) -> np.ndarray:
        """(N, 3) its internal states for the trajectory (w_hat_1..3; NaN if none)."""
        ...

    def kappa_std(self) -> np.ndarray:
        """(N,) its own standard deviation of the curvature, 1/m (NaN if none)."""
        ...


class EstimatorBase:
    """Defaults: no curvature estimate, no pose, nothing recorded; and what the
    estimator requires of the scenario (:meth:`check`)."""

    kernel: EstimatorKernel | None = None
    n: int
    #: The measurement.type values it consumes, and how to say what they are.
    measurements: tuple[str, ...] = ("x", "position")
    needs: str = "a measured x or tip position"
    #: Whether it has its own curvature estimate (a controller that adapts kappa then
    #: has nothing to do).
    estimates_kappa: bool = False
    #: Whether it takes a delayed measurement (imaging.latency > 0).
    latency_ok: bool = True
    #: The fields of the observer section it reads, beyond the common ones: name -> Field
    #: (:mod:`needlesim.fields`); the scenario's schema is assembled from them.
    OPTIONS: dict = {}

    @classmethod
    def check(cls, s, file: str) -> None:
        """Raise a one-line :class:`needlesim.ScenarioError` where the scenario ``s``
        does not give this estimator what it needs (called by the validation of every
        scenario, file, override and sweep run)."""
        m = s["measurement"]["type"]
        if m in cls.measurements:
            return
        if m == "state":
            raise ScenarioError(
                "measurement.type 'state' measures the whole state; allowed: observer.type "
                f"= {_names(lambda c: 'state' in c.measurements)}",
                file=file,
                field="observer.type",
            )
        raise ScenarioError(
            f"observer {s['observer']['type']!r} needs {cls.needs}, got measurement.type "
            f"{m!r}; allowed: {', '.join(repr(v) for v in cls.measurements)}",
            file=file,
            field="measurement.type",
        )

    def kappa_hat(self) -> np.ndarray | None:
        return None

    def pose(self) -> np.ndarray | None:
        return None

    def record(self) -> np.ndarray:
        return np.full((self.n, 3), np.nan)

    def kappa_std(self) -> np.ndarray:
        return np.full(self.n, np.nan)


def _names(keep) -> str:
    """The registered estimators' names for which keep(class) holds, quoted."""
    from ..registry import ESTIMATORS

    return ", ".join(repr(k) for k, c in ESTIMATORS.items() if keep(c))
