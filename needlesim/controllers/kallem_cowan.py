"""The Kallem-Cowan feedback-linearising plane controller (the baseline), and none.

u = (v + th^2 sin b) / (th cos b cos g), v = -k . W(p_hat, th), at a fixed nominal
curvature th = controller.kappa_nominal, or at the estimator's kappa when it has one
(the EKF). The law is :func:`needlesim.core.law`.
"""

from __future__ import annotations

import numpy as np

from ..control import law
from ..loop.kernel import CTRL_KC, CTRL_NONE


class KallemCowan:
    kernel_code = CTRL_KC

    def __init__(self, params, kappa_nominal: np.ndarray):
        self.p = params
        self.kappa_nominal = kappa_nominal

    @classmethod
    def from_batch(cls, batch):
        return cls(batch.params, batch.kappa_nominal.copy())

    def kappa_value(self, kappa_hat):
        return self.kappa_nominal if kappa_hat is None else kappa_hat

    def initial(self, t, th) -> None:
        pass

    def command(self, t, th) -> np.ndarray:
        p = self.p
        return law(t, th, p.gains, p.c_min, p.u_max)

    def advance(self, t, th, u, h, active) -> None:
        pass

    def record(self) -> np.ndarray:
        return np.full((self.kappa_nominal.shape[0], 3), np.nan)


class NoControl(KallemCowan):
    """No spin at all (u = 0): the open-loop needle."""

    kernel_code = CTRL_NONE

    def command(self, t, th) -> np.ndarray:
        return np.zeros(t.shape[0])
