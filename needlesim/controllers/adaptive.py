"""The adaptive output-feedback controller of Motaharifar et al. (ACC 2012).

The Kallem-Cowan law at the running estimate th of the curvature, which the
adaptation updates with the auxiliary system zeta (Campion-Bastin form, see
:func:`needlesim.core.adapt`): in the sampled loop zeta by the exact ZOH of its
stable linear part and th by one Euler step clipped to [kappa_min, kappa_max]
(:func:`needlesim.core.adaptive_step`). th starts at controller.kappa_nominal and
zeta at W(p_hat(0), th(0)), so e(0) = 0.
"""

from __future__ import annotations

import numpy as np

from ..control import AdaptiveParams, W_trig, adaptive_step
from ..loop.kernel import CTRL_ADAPTIVE
from .kallem_cowan import KallemCowan


class AdaptiveController(KallemCowan):
    kernel_code = CTRL_ADAPTIVE

    def __init__(self, params, kappa_nominal):
        super().__init__(params, kappa_nominal)
        self.th = kappa_nominal.copy()
        self.zeta = np.full((kappa_nominal.shape[0], 3), np.nan)
        self.ap = AdaptiveParams(params.gam, params.lam, None, params.P, params.kmin, params.kmax)

    def kappa_value(self, kappa_hat):
        return self.th

    def initial(self, t, th) -> None:
        self.zeta = W_trig(t, th)

    def advance(self, t, th, u, h, active) -> None:
        self.th = adaptive_step(t, th, self.zeta, u, self.ap, h, active)

    def record(self) -> np.ndarray:
        return self.zeta
