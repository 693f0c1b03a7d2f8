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


@runtime_checkable
class Estimator(Protocol):
    """The belief about the tip state (and, for some, the curvature)."""

    #: The compiled kernel's code for this estimator, or None (the per-step driver).
    kernel_code: int | None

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
    """Defaults: no curvature estimate, no pose, nothing recorded."""

    kernel_code: int | None = None
    n: int

    def kappa_hat(self) -> np.ndarray | None:
        return None

    def pose(self) -> np.ndarray | None:
        return None

    def record(self) -> np.ndarray:
        return np.full((self.n, 3), np.nan)

    def kappa_std(self) -> np.ndarray:
        return np.full(self.n, np.nan)
