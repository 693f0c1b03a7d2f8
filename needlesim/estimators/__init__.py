"""Estimators: the belief about the tip state (and, for some, the curvature).

Every estimator implements the same small interface, called by the loop in this
order at each control step k (arrays over the N runs of a batch):

``initial(m)``
    at k = 0, from the first measurement ``m`` (:class:`needlesim.sensors.Measurement`);
``update(m, active)``
    at k >= 1, fuse the step's measurement;
``estimate(th)``
    the estimate in trigonometric form (N, 5): (x, sin b, cos b, sin g, cos g), given
    the curvature value th the controller uses (the high-gain observer's inverse map
    needs it);
``kappa_hat()``
    the estimator's own curvature estimate (N,), or None if it has none;
``predict(u, h, active)``
    advance over [l_k, l_k + h] with the spin input u held.

``record()`` gives the internal states for the trajectory (w_hat, NaN elsewhere),
``kappa_std()`` the estimator's own curvature standard deviation (NaN if none), and
``kernel`` its compiled functions (:class:`~needlesim.estimators.base.EstimatorKernel`;
None: the per-step driver runs it), which the compiled kernel is composed of.
The interface is :class:`needlesim.estimators.base.Estimator`; a class's ``check``
says what it requires of the scenario (the measurement it needs, ...).

A new estimator (a UKF, a particle filter) is one new module with a class like these
(subclass :class:`~needlesim.estimators.base.EstimatorBase` for the defaults) and
one line in :data:`REGISTRY`, or :func:`register` at run time: ``observer.type`` then
accepts its name and the per-step driver runs it; with a ``kernel``, the compiled kernel
runs it too (tests/test_parts.py defines one).
"""

from __future__ import annotations

from ..registry import ESTIMATORS
from .base import Estimator, EstimatorBase, EstimatorKernel
from .ekf import EKFEstimator
from .high_gain import HighGainEstimator
from .none import FullStateEstimator

#: observer.type -> estimator class; each has ``from_batch(batch)`` (the registry of
#: :mod:`needlesim.registry`, at the bottom of the import graph).
REGISTRY = ESTIMATORS


def register(name: str, cls: type, *, replace: bool = False) -> None:
    """Make ``cls`` (an :class:`~needlesim.estimators.base.Estimator`) the estimator of
    ``observer.type = name``; one-line errors for a bad name or class."""
    from .._parts import register as _register

    _register(REGISTRY, "estimators", Estimator, name, cls, replace, EstimatorKernel)


def build(batch):
    """The estimator a batch's scenarios name (observer.type)."""
    return REGISTRY[batch.observer].from_batch(batch)


__all__ = [
    "REGISTRY",
    "build",
    "register",
    "Estimator",
    "EstimatorKernel",
    "EstimatorBase",
    "EKFEstimator",
    "HighGainEstimator",
    "FullStateEstimator",
]
