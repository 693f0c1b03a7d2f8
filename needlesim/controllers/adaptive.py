"""The adaptive output-feedback controller of Motaharifar et al. (ACC 2012).

The Kallem-Cowan law at the running estimate th of the curvature, which the
adaptation updates with the auxiliary system zeta (Campion-Bastin form, see
:func:`needlesim.core.adapt`): in the sampled loop zeta by the exact ZOH of its
stable linear part and th by one Euler step clipped to [kappa_min, kappa_max]
(:func:`needlesim.core.adaptive_step`). th starts at controller.kappa_nominal and
zeta at W(p_hat(0), th(0)), so e(0) = 0.

About the flipped bevel (signed curvature th_s < 0, see kallem_cowan.py) the same law
runs in the flipped frame on th_s with the bounds [-kappa_max, -kappa_min]; W, and so
zeta, take the same values in both frames, and a bevel flip (which mirrors the roll,
keeping the out-of-plane bending) leaves them unchanged. While the bevel spins (duty cycling, a
flip) the adaptation is held: its model assumes the law's own input.
"""

from __future__ import annotations

import numpy as np

from ..control import AdaptiveParams, W_trig, adaptive_step, regulation_frame
from ..loop.kernel import CTRL_ADAPTIVE
from .base import check_initial_kappa
from .kallem_cowan import KallemCowan


class AdaptiveController(KallemCowan):
    kernel_code = CTRL_ADAPTIVE
    estimates_kappa = True

    @classmethod
    def check(cls, s, file: str) -> None:
        check_initial_kappa(s, file, "the initial estimate")

    def __init__(self, params, kappa_nominal, direction=-1):
        super().__init__(params, kappa_nominal, direction)
        self.th = kappa_nominal.copy()
        self.zeta = np.full((kappa_nominal.shape[0], 3), np.nan)
        self.ap = AdaptiveParams(params.gam, params.lam, None, params.P, params.kmin, params.kmax)

    def kappa_value(self, kappa_hat):
        return self.th

    def initial(self, t, th_s) -> None:
        self.zeta = W_trig(regulation_frame(t, th_s), th_s)

    def advance(self, t, th_s, u, h, active, spin=False) -> None:
        if spin:
            return
        ap = self.ap
        if np.any(th_s < 0):
            f = th_s < 0
            ap = AdaptiveParams(
                ap.gamma,
                ap.lam,
                None,
                ap.P,
                np.where(f, -ap.kappa_max, ap.kappa_min),
                np.where(f, -ap.kappa_min, ap.kappa_max),
            )
        th_s_new = adaptive_step(regulation_frame(t, th_s), th_s, self.zeta, u, ap, h, active)
        self.th = np.abs(th_s_new)

    def record(self) -> np.ndarray:
        return self.zeta
