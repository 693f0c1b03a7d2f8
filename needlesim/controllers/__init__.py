"""Controllers: the spin command from the estimate.

Every controller implements, over the N runs of a batch:

``begin(k, l, measurement, estimator)``
    the start of step k (the plan-following controller replans here);
``bevel_sign()``
    +1 to regulate gamma about 0, -1 about pi (the signed curvature's sign);
``kappa_value(kappa_hat)``
    the curvature value th the law uses this step, given the estimator's own
    estimate (None if it has none): the baseline's nominal value (or the estimator's
    kappa), the adaptive controller's running estimate;
``initial(t, th)``
    at step 0, with the first estimate t (trigonometric form, N x 5);
``command(t, th)``
    the spin input u (N,), rad/m;
``pieces(l, h, u)``
    [(length, u or None, spinning)]: how the step is applied; one piece (h, u) unless
    the bevel spins over part of it (None: the law on the estimate at that point);
``advance(t, th, u, h, active, spin)``
    the controller's own states over a piece (the adaptive zeta and th);
``record()``
    its internal states for the trajectory (zeta, NaN for others);
``report()``
    what it adds to the run's result (the plans).

``kernel`` is its compiled functions (:class:`~needlesim.controllers.base.ControllerKernel`;
None: the per-step driver runs it), which the compiled kernel is composed of.
The interface is :class:`needlesim.controllers.base.Controller`; a class's ``check``
says what it requires of the scenario. A new controller is one module with a class
(subclass :class:`~needlesim.controllers.base.ControllerBase` for the defaults) and one
line in :data:`REGISTRY`, or :func:`register` at run time.
"""

from __future__ import annotations

from ..registry import CONTROLLERS
from .adaptive import AdaptiveController
from .base import Controller, ControllerBase, ControllerKernel
from .kallem_cowan import KallemCowan, NoControl

#: controller.type -> controller class; each has ``from_batch(batch)`` (the registry of
#: :mod:`needlesim.registry`, at the bottom of the import graph).
REGISTRY = CONTROLLERS


def register(name: str, cls: type, *, replace: bool = False) -> None:
    """Make ``cls`` (a :class:`~needlesim.controllers.base.Controller`) the controller of
    ``controller.type = name``; one-line errors for a bad name or class."""
    from .._parts import register as _register

    _register(REGISTRY, "controllers", Controller, name, cls, replace, ControllerKernel)


def build(batch, env=None):
    """The controller a batch's scenarios name (controller.type); for a planar scenario
    (one with a [planar] table, run alone) that controller follows the plan."""
    if not batch.scenarios[0]["planar"]:
        return REGISTRY[batch.controller].from_batch(batch)
    from .plan_following import PlanFollowing

    return PlanFollowing.from_batch(batch, env)


__all__ = [
    "REGISTRY",
    "build",
    "register",
    "Controller",
    "ControllerKernel",
    "ControllerBase",
    "AdaptiveController",
    "KallemCowan",
    "NoControl",
]
