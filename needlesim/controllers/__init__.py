"""Controllers: the spin command from the estimate.

Every controller implements, over the N runs of a batch:

``kappa_value(kappa_hat)``
    the curvature value th the law uses this step, given the estimator's own
    estimate (None if it has none): the baseline's nominal value (or the estimator's
    kappa), the adaptive controller's running estimate;
``initial(t, th)``
    at step 0, with the first estimate t (trigonometric form, N x 5);
``command(t, th)``
    the spin input u (N,), rad/m;
``advance(t, th, u, h, active)``
    the controller's own states over the step (the adaptive zeta and th);
``record()``
    its internal states for the trajectory (zeta, NaN for others).

``kernel_code`` is the compiled kernel's code for it (None: the per-step driver).
"""

from __future__ import annotations

from .adaptive import AdaptiveController
from .kallem_cowan import KallemCowan, NoControl

#: controller.type -> controller class; each has ``from_batch(batch)``.
REGISTRY = {
    "none": NoControl,
    "kallem_cowan": KallemCowan,
    "adaptive": AdaptiveController,
}


def build(batch, env=None):
    """The controller a batch's scenarios name (controller.type); for a planar scenario
    (one with a [planar] table, run alone) that controller follows the plan."""
    base = REGISTRY[batch.controller].from_batch(batch)
    s = batch.scenarios[0]
    if not s["planar"]:
        return base
    from ..planning import problem_for
    from .plan_following import PlanFollowing

    scene = env.scene if (env is not None and s["scene"]["model"]) else None
    return PlanFollowing(base, problem_for(s, scene), s["planning"], s["seed"])


__all__ = ["REGISTRY", "build", "AdaptiveController", "KallemCowan", "NoControl"]
