"""The high-gain observer of Motaharifar et al. on the linearising coordinates w.

w_hat' = A w_hat + H (y - w_hat1) + e3 phi0(p_hat, u, th), H = (a1/eps, a2/eps^2,
a3/eps^3), with y the measured x. In the sampled loop it is a one-step predictor: its
estimate at l_k was formed from y_0 .. y_{k-1}, and y_k enters the exact zero-order-
hold update to l_{k+1} (y and phi0 held). It starts at the first measurement for w1,
zero for w2 and w3. The estimate is the saturated principal-branch inverse
W^-1(w_hat, th) (:func:`needlesim.core.inverse_map`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .. import core
from ..control import inverse_map
from ..loop.kernel import EST_HGO


@njit(cache=True, error_model="numpy")
def _zoh_all(w, y, t, th, u, Ad, by, bphi, active):
    for i in range(w.shape[0]):
        if active[i]:
            core.hgo_zoh(w[i], y[i], core.phi0(t[i, 1], t[i, 2], t[i, 4], th[i], u[i]),
                         Ad[i], by[i], bphi[i])  # fmt: skip


class HighGainEstimator:
    kernel_code = EST_HGO

    def __init__(self, params, last_step: int | None):
        self.p = params
        self.last_step = last_step  # step index whose update uses the short-step ZOH
        n = params.kappa.shape[0]
        self.n = n
        self.w = np.zeros((n, 3))
        self.y = np.zeros(n)
        self._t = np.full((n, 5), np.nan)
        self._th = np.full(n, np.nan)
        self.k = 0

    @classmethod
    def from_batch(cls, batch):
        return cls(batch.params, batch.steps - 1 if batch.short_last_step else None)

    def initial(self, m) -> None:
        self.w[:, 0] = m.position[:, 0]
        self.y = m.position[:, 0].copy()

    def update(self, m, active) -> None:
        self.k += 1
        self.y = np.where(active, m.position[:, 0], self.y)

    def estimate(self, th) -> np.ndarray:
        self._th = np.asarray(th, float)
        self._t = inverse_map(self.w, th, self.p.sb_max, self.p.sg_max)
        return self._t

    def kappa_hat(self):
        return None

    def predict(self, u, h, active) -> None:
        p = self.p
        last = self.k == self.last_step
        Ad, by, bphi = (p.Ad_last, p.by_last, p.bphi_last) if last else (p.Ad, p.by, p.bphi)
        _zoh_all(self.w, self.y, self._t, self._th, np.asarray(u, float), Ad, by, bphi, active)

    def record(self) -> np.ndarray:
        return self.w

    def kappa_std(self) -> np.ndarray:
        return np.full(self.n, np.nan)
