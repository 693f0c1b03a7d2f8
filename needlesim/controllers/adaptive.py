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

from .. import core
from .._jit import jit as njit
from ..control import AdaptiveParams, W_trig, adaptive_step, regulation_frame
from .base import ControllerKernel, check_initial_kappa
from .kallem_cowan import KallemCowan, kc_law, pack_law

_hook = njit(cache=True, error_model="numpy", inline="always")

# ---- its compiled functions (see needlesim.controllers.base.ControllerKernel) -------
# A run's row: the law's five (kallem_cowan.pack_law), Gamma, Lambda's diagonal (3), P's
# rows 1 and 2 (6), kappa_min, kappa_max. Its states: th, then zeta (3).


def _pack(batch) -> np.ndarray:
    p, row = batch.params, np.empty((batch.n, 17))
    row[:, :5], row[:, 5], row[:, 6:9] = pack_law(batch), p.gam, p.lam
    row[:, 9:15], row[:, 15], row[:, 16] = p.P[:, 1:, :].reshape(batch.n, 6), p.kmin, p.kmax
    return row


@_hook
def _consts(p):
    return (p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8], p[9], p[10], p[11], p[12],
            p[13], p[14], p[15], p[16])  # fmt: skip


@_hook
def _start(z, x, sb, cb, sg, th, c):  # e(0) = 0
    z[0], z[1], z[2] = core.w_map(x, sb, cb, sg, th)


@_hook
def _rates(s, o, x, sb, cb, sg, cg, th, u, c, outs, r):
    outs[r, o], outs[r, o + 1], outs[r, o + 2], outs[r, o + 3] = core.adapt_s(
        x, sb, cb, sg, cg, th, s[o + 1], s[o + 2], s[o + 3], u, c[5], c[6], c[7], c[8], c[9],
        c[10], c[11], c[12], c[13], c[14], c[15], c[16],
    )  # fmt: skip


@_hook
def _sampled(x, sb, cb, sg, cg, th, z, u, c, h):
    return core.adaptive_step_s(x, sb, cb, sg, cg, th, z, u, c[5], c[6], c[7], c[8], c[9], c[10],
                                c[11], c[12], c[13], c[14], c[15], c[16], h)  # fmt: skip


@_hook
def _project(th, c):
    return core.clip(th, c[15], c[16])


KERNEL = ControllerKernel(
    nx=3, columns=("zeta_1", "zeta_2", "zeta_3"), pack=_pack, adapts=True, consts=_consts,
    law=kc_law, start=_start, rates=_rates, sampled=_sampled, project=_project,
)  # fmt: skip


class AdaptiveController(KallemCowan):
    kernel = KERNEL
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
