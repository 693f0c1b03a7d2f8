"""What an estimator is: the interface the drivers call, and defaults for the rest.

Over the N runs of a batch, at each control step k: ``initial(m)`` at k = 0 (from the
first measurement), else ``update(m, active)``; then ``kappa_hat()`` and
``estimate(th_s)`` for the controller; over the step, ``predict`` per piece.
:class:`Estimator` is the interface a new estimator implements (checked structurally,
``isinstance(e, Estimator)``); :class:`EstimatorBase` gives the optional parts.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from .._parts import Part
from ..errors import ScenarioError


@runtime_checkable
class Estimator(Part, Protocol):
    """The belief about the tip state (and, for some, the curvature)."""

    #: The compiled kernel's code for this estimator, or None (the per-step driver).
    kernel_code: int | None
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

    kernel_code: int | None = None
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
