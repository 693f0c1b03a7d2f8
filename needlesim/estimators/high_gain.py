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

from .. import core
from .._jit import jit as njit
from ..control import HighGainObserver, discretise_unique, inverse_map, regulation_frame
from ..errors import ScenarioError
from ..fields import float_field, list3_field
from ..loop.kernel import EST_HGO
from .base import EstimatorBase


@njit(cache=True, error_model="numpy")
def _zoh_all(w, y, t, th, u, Ad, by, bphi, active):
    for i in range(w.shape[0]):
        if active[i]:
            core.hgo_zoh(w[i], y[i], core.phi0(t[i, 1], t[i, 2], t[i, 4], th[i], u[i]),
                         Ad[i], by[i], bphi[i])  # fmt: skip


class HighGainEstimator(EstimatorBase):
    kernel_code = EST_HGO
    #: observer.a, observer.eps: its section's fields it reads (the scenario's schema is
    #: assembled from every registered part's OPTIONS).
    OPTIONS = {
        "a": list3_field(
            [3.0, 3.0, 1.0],
            "a1, a2, a3 with s^3 + a1 s^2 + a2 s + a3 Hurwitz.",
            lo=0.0,
            lo_open=True,
            hi=1e3,
            why="1e3: the polynomial's coefficients set its shape; eps sets the speed",
        ),
        "eps": float_field(
            0.005,
            "High-gain parameter eps, m: error poles are roots(a) / eps.",
            lo=1e-6,
            lo_open=False,
            hi=1.0,
            why="1 um to 1 m: the observer's gains grow as 1 / eps^3, 1e18 at 1 um",
        ),
    }

    @classmethod
    def check(cls, s, file: str) -> None:
        super().check(s, file)
        a1, a2, a3 = s["observer"]["a"]
        if not a1 * a2 > a3:
            raise ScenarioError(
                f"s^3 + {a1:g} s^2 + {a2:g} s + {a3:g} is not Hurwitz; allowed: "
                "a1, a2, a3 > 0 with a1 a2 > a3",
                file=file,
                field="observer.a",
            )

    def __init__(self, params, dl: float, last_h: float | None, a, eps):
        self.p = params
        self.dl, self.last_h = dl, last_h  # the step lengths of Ad and Ad_last
        self.a, self.eps = a, eps
        self._disc: dict[float, tuple] = {}  # other piece lengths (duty cycling)
        n = params.kappa.shape[0]
        self.n = n
        self.w = np.zeros((n, 3))
        self.y = np.zeros(n)
        self._t = np.full((n, 5), np.nan)
        self._th = np.full(n, np.nan)

    @classmethod
    def from_batch(cls, batch):
        ls = batch.lengths
        last = float(ls[-1] - ls[-2]) if batch.short_last_step else None
        return cls(batch.params, batch.dl, last, batch.col("observer.a"), batch.col("observer.eps"))

    def initial(self, m) -> None:
        self.w[:, 0] = m.position[:, 0]
        self.y = m.position[:, 0].copy()

    def update(self, m, active) -> None:
        self.y = np.where(active, m.position[:, 0], self.y)

    def estimate(self, th_s) -> np.ndarray:
        """The inverse map at the signed curvature th_s gives the estimate in the
        regulation frame (see controllers/kallem_cowan.py); returned in the true one."""
        self._th = np.asarray(th_s, float)
        self._t = inverse_map(self.w, th_s, self.p.sb_max, self.p.sg_max)
        return regulation_frame(self._t, self._th)

    def _discretisation(self, h: float) -> tuple:
        p = self.p
        if abs(h - self.dl) <= 1e-9 * self.dl:
            return p.Ad, p.by, p.bphi
        if self.last_h is not None and abs(h - self.last_h) <= 1e-9 * self.last_h:
            return p.Ad_last, p.by_last, p.bphi_last
        key = round(h, 15)
        if key not in self._disc:
            self._disc[key] = discretise_unique(HighGainObserver(self.a, self.eps), h)
        return self._disc[key]

    def predict(self, u, h, active, spin=False) -> None:
        """The exact ZOH over h with y and phi0 held. While the bevel spins the spin's
        share of phi0, th cos b cos g u, integrates to th cos b (sin g_end - sin g_start):
        zero over whole turns and over a bevel flip, which mirrors g to pi - g
        (:meth:`needlesim.controllers.plan_following.PlanFollowing._start_flip`); so over
        a spinning piece phi0 keeps only its -th^2 sin b part. A flip leaves w unchanged
        in the new regulation frame too (th_s -> -th_s, g - pi -> -g): w3 is the
        out-of-plane bending, which the mirror keeps."""
        Ad, by, bphi = self._discretisation(h)
        u = np.zeros(self.n) if spin else np.asarray(u, float)
        _zoh_all(self.w, self.y, self._t, self._th, u, Ad, by, bphi, active)

    def record(self) -> np.ndarray:
        return self.w
