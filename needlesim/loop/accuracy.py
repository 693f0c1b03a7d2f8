"""The continuous loop's accuracy checks before a run: a fixed RK4 step too coarse for
the fastest linear mode (AccuracyWarning), and a loop stiff for dopri5
(StiffnessWarning)."""

from __future__ import annotations

import numpy as np

from ..control import HighGainObserver
from ..errors import AccuracyWarning, StiffnessWarning
from .batch import Batch

#: RK4's error per step on a mode e^(p l) is about (h p)^5 / 120; beyond h |p| = 0.2
#: (2.7e-6 of the transient per step) a fixed step is too coarse to trust, and at
#: h |p| = 2.785 RK4 is unstable.
RK4_HP_MAX = 0.2


def fastest_pole(s, bound: bool = False) -> tuple[str, float]:
    """(which, |pole| in 1/m) of a scenario's fastest linear mode: the controller's
    poles, the high-gain observer's error poles (roots of a / eps), the adaptation's
    Lambda. ``bound``: for the observer, Cauchy's bound on the roots of
    s^3 + a1 s^2 + a2 s + a3, (1 + max |a_i|) / eps, instead of the roots themselves
    (~2 us against ~30 us: enough to tell that no check can fire)."""
    c, o = s["controller"], s["observer"]
    poles = {"controller.poles": max(abs(p) for p in c["poles"])}
    if o["type"] == "high_gain":
        what = "observer (roots of a / eps)"
        if bound:
            poles[what] = (1.0 + max(abs(v) for v in o["a"])) / o["eps"]
        else:
            obs = HighGainObserver(np.array([o["a"]], float), np.array([o["eps"]], float))
            poles[what] = float(np.abs(obs.error_poles(0)).max())
    if c["type"] == "adaptive":
        poles["controller.lambda_poles"] = max(abs(p) for p in c["lambda_poles"])
    return max(poles.items(), key=lambda kv: kv[1])


def check_rk4_step(b: Batch) -> None:
    """Warn (AccuracyWarning) where the fixed RK4 step is too coarse for a run's fastest
    pole."""
    import warnings

    for s in b.scenarios:
        if b.dl * fastest_pole(s, bound=True)[1] <= RK4_HP_MAX:
            continue
        what, p = fastest_pole(s)
        if b.dl * p > RK4_HP_MAX:
            warnings.warn(
                f"{s.path}: measurement.step {b.dl:g} m is too coarse for RK4 at the "
                f"fastest pole, {p:.4g} 1/m ({what}): h |pole| = {b.dl * p:.3g} > "
                f"{RK4_HP_MAX}; allowed: measurement.integrator = 'dopri5' or 'rodas4' "
                f"(error-controlled) or measurement.step <= {RK4_HP_MAX / p:.2g} m",
                AccuracyWarning,
                stacklevel=4,
            )
            return


#: Dormand-Prince 5(4) is stable for h |lambda| up to ~3.3 on the negative real axis, so
#: a mode at |pole| (1/m) over an insertion L (m) forces at least L |pole| / 3.3 steps
#: whatever the tolerance. Above DP_STIFF_STEPS of them (~5 ms a run, several times the
#: paper case's 394 steps) the loop counts as stiff.
DP_STABILITY = 3.3
DP_STIFF_STEPS = 10_000


def check_dopri_stiffness(b: Batch) -> None:
    """Warn (StiffnessWarning) where a run's fastest pole bounds dopri5's step by
    stability: the run stays accurate, but slow."""
    import warnings

    for s in b.scenarios:
        length = s["insertion"]["length"]
        if length * fastest_pole(s, bound=True)[1] / DP_STABILITY <= DP_STIFF_STEPS:
            continue
        what, p = fastest_pole(s)
        n = length * p / DP_STABILITY
        if n > DP_STIFF_STEPS:
            warnings.warn(
                f"{s.path}: the loop is stiff for dopri5: its fastest pole, {p:.4g} 1/m "
                f"({what}), over {length:g} m needs at least {n:,.0f} "
                f"steps (stability, not the tolerance); allowed: measurement.integrator = "
                f"'rodas4' (implicit: its step is not bounded by the pole), measurement.mode "
                f"= 'sampled' (the observer's exact hold, any eps) or a larger observer.eps",
                StiffnessWarning,
                stacklevel=4,
            )
            return
