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

from .. import core
from .._jit import jit as njit
from .._parts import pack_nothing
from ..control import law, regulation_frame
from .base import ControllerBase, ControllerKernel

_hook = njit(cache=True, error_model="numpy", inline="always")

# ---- its compiled functions (see needlesim.controllers.base.ControllerKernel) -------
# A run's row: the gains k1, k2, k3, c_min = cos(beta_max) cos(gamma_max), u_max.


def pack_law(batch) -> np.ndarray:
    """The law's constants of every run, (N, 5) (the adaptive controller's first five)."""
    p, row = batch.params, np.empty((batch.n, 5))
    row[:, :3], row[:, 3], row[:, 4] = p.gains, p.c_min, p.u_max
    return row


@_hook
def _consts(p):
    return (p[0], p[1], p[2], p[3], p[4])


@_hook
def kc_law(x, sb, cb, sg, cg, th, c):
    """:func:`needlesim.core.law` with the constants c[:5] (see :func:`pack_law`)."""
    return core.law(x, sb, cb, sg, cg, th, c[0], c[1], c[2], c[3], c[4])


class KallemCowan(ControllerBase):
    kernel = ControllerKernel(nx=0, columns=(), pack=pack_law, consts=_consts, law=kc_law)

    def __init__(self, params, kappa_nominal: np.ndarray, direction=-1):
        super().__init__(kappa_nominal.shape[0], direction)
        self.p = params
        self.kappa_nominal = kappa_nominal

    @classmethod
    def from_batch(cls, batch):
        return cls(batch.params, batch.kappa_nominal.copy(), batch.col("controller.direction"))

    # ---- the controller interface (needlesim.controllers.base) ----------------------
    def kappa_value(self, kappa_hat):
        return self.kappa_nominal if kappa_hat is None else kappa_hat

    def command(self, t, th_s) -> np.ndarray:
        p = self.p
        return law(regulation_frame(t, th_s), th_s, p.gains, p.c_min, p.u_max)


class NoControl(KallemCowan):
    """No spin at all (u = 0): the open-loop needle."""

    kernel = ControllerKernel(nx=0, columns=(), pack=pack_nothing)

    def command(self, t, th_s) -> np.ndarray:
        return np.zeros(t.shape[0])
