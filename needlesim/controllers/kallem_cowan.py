"""The Kallem-Cowan feedback-linearising plane controller (the baseline), and none.

u = (v + th^2 sin b) / (th cos b cos g), v = -k . W(p_hat, th), at a fixed nominal
curvature th = controller.kappa_nominal, or at the estimator's kappa when it has one
(the EKF). The law is :func:`needlesim.core.law`.

Bevel direction. The reduced model is symmetric under gamma -> gamma + pi,
kappa -> -kappa, so the same law regulates about the flipped bevel (gamma = pi) when
it is given the signed curvature value th_s = -th and the estimate in the flipped
frame (sin g, cos g negated). The loop passes th_s = bevel_sign * th, with
bevel_sign = -controller.direction; the plan-following controller
(:mod:`needlesim.controllers.plan_following`) sets it from its plan. The law itself
takes the same value in both frames (v and th cos b cos g both keep theirs); what the
sign selects is the branch of the high-gain observer's inverse map, which cannot
tell gamma from pi - gamma.
"""

from __future__ import annotations

import numpy as np

from ..control import law, regulation_frame
from ..loop.kernel import CTRL_KC, CTRL_NONE


class KallemCowan:
    kernel_code = CTRL_KC

    def __init__(self, params, kappa_nominal: np.ndarray, direction=-1):
        self.p = params
        self.kappa_nominal = kappa_nominal
        self.n = kappa_nominal.shape[0]
        self.sign = -np.broadcast_to(np.asarray(direction, float), (self.n,)).copy()

    @classmethod
    def from_batch(cls, batch):
        return cls(batch.params, batch.kappa_nominal.copy(), batch.col("controller.direction"))

    # ---- the controller interface (see needlesim.controllers) -----------------------
    def begin(self, k, l, m, est) -> None:
        pass

    def bevel_sign(self) -> np.ndarray:
        """+1: regulate gamma about 0 (direction -1); -1: about pi (direction +1)."""
        return self.sign

    def kappa_value(self, kappa_hat):
        return self.kappa_nominal if kappa_hat is None else kappa_hat

    def initial(self, t, th_s) -> None:
        pass

    def command(self, t, th_s) -> np.ndarray:
        p = self.p
        return law(regulation_frame(t, th_s), th_s, p.gains, p.c_min, p.u_max)

    def pieces(self, l: float, h: float, u: np.ndarray) -> list:
        """[(length m, u rad/m, spinning, a bevel flip ends here)]: u held over the step."""
        return [(h, u, False, False)]

    def flip(self, mask) -> None:
        """A bevel flip just completed on the runs of ``mask`` (nothing to do here)."""

    def advance(self, t, th_s, u, h, active, spin=False) -> None:
        pass

    def record(self) -> np.ndarray:
        return np.full((self.n, 3), np.nan)

    def report(self) -> dict:
        """What the controller adds to a run's result (nothing here)."""
        return {}


class NoControl(KallemCowan):
    """No spin at all (u = 0): the open-loop needle."""

    kernel_code = CTRL_NONE

    def command(self, t, th_s) -> np.ndarray:
        return np.zeros(t.shape[0])
