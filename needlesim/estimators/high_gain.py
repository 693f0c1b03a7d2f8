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
from .base import EstimatorBase, EstimatorKernel

_hook = njit(cache=True, error_model="numpy", inline="always")


@njit(cache=True, error_model="numpy")
def _zoh_all(w, y, t, th, u, d, active):
    for i in range(w.shape[0]):
        if active[i]:
            core.hgo_zoh(w[i], y[i], core.phi0(t[i, 1], t[i, 2], t[i, 4], th[i], u[i]), d[i], 0)


def flat(disc) -> np.ndarray:
    """(Ad, by, bphi) of N runs as the (N, 15) rows :func:`needlesim.core.hgo_zoh` reads."""
    Ad, by, bphi = disc
    return np.ascontiguousarray(np.concatenate([Ad.reshape(-1, 9), by, bphi], axis=1))


def discretisations(batch) -> tuple[np.ndarray, np.ndarray]:
    """The exact ZOH of every run's observer over the control step and over the shorter
    final step (the same when there is none), each (N, 15) (:func:`flat`); zeros in the
    continuous mode, which does not use them."""
    if batch.mode != "sampled":
        z = np.zeros((batch.n, 15))
        return z, z
    obs = HighGainObserver(batch.col("observer.a"), batch.col("observer.eps"))
    d = d_last = flat(discretise_unique(obs, batch.dl))
    if batch.short_last_step:
        ls = batch.lengths
        d_last = flat(discretise_unique(obs, ls[-1] - ls[-2]))
    return d, d_last


# ---- its compiled functions (see needlesim.estimators.base.EstimatorKernel) ---------
# A run's row: sin(beta_max), sin(gamma_max) (the inverse map's clamps), H (3), the ZOH
# over the control step (15) and over the final step (15).


def _pack(batch) -> np.ndarray:
    p, row = batch.params, np.empty((batch.n, 35))
    row[:, 0], row[:, 1] = p.sb_max, p.sg_max
    row[:, 2:5] = HighGainObserver(batch.col("observer.a"), batch.col("observer.eps")).H
    row[:, 5:20], row[:, 20:35] = discretisations(batch)
    return row


@_hook
def _consts(p):
    return (p[0], p[1], p[2], p[3], p[4])


@_hook
def _start(w, y, c):  # w1 at the first measurement, w2 = w3 = 0
    w[0] = y
    w[1] = 0.0
    w[2] = 0.0


@_hook
def _estimate(w, o, th, c, y, beta, gamma):
    return core.inverse_map(w[o], w[o + 1], w[o + 2], th, c[0], c[1])


@_hook
def _rates(s, o, y, sb, cb, cg, th, u, c, outs, r):
    outs[r, o], outs[r, o + 1], outs[r, o + 2] = core.hgo_rates(
        s[o], s[o + 1], s[o + 2], y, core.phi0(sb, cb, cg, th, u), c[2], c[3], c[4]
    )


@_hook
def _sampled(w, y, sb, cb, cg, th, u, c, p, h, last):  # (h: dl, or the final step's)
    core.hgo_zoh(w, y, core.phi0(sb, cb, cg, th, u), p, 20 if last else 5)


@_hook
def _no_gain(c):  # H = 0
    return (c[0], c[1], 0.0, 0.0, 0.0)


@_hook
def _gain_rates(y, o, f, rf, out, ro, c):  # H (y - w1) added to the rates without it
    out[ro, o], out[ro, o + 1], out[ro, o + 2] = core.hgo_rates(
        y[o], f[rf, o], f[rf, o + 1], y[0], f[rf, o + 2], c[2], c[3], c[4]
    )


@_hook
def _gain_jacobian(J, o, c):  # d/dx and d/dw1 of H (x - w1)
    for r in range(3):
        J[o + r, 0] += c[2 + r]
        J[o + r, o] -= c[2 + r]


KERNEL = EstimatorKernel(
    nx=3, columns=("w_hat_1", "w_hat_2", "w_hat_3"), pack=_pack, consts=_consts,
    start=_start, estimate=_estimate, rates=_rates, sampled=_sampled, output_feedback=True,
    no_gain=_no_gain, gain_rates=_gain_rates, gain_jacobian=_gain_jacobian,
)  # fmt: skip


class HighGainEstimator(EstimatorBase):
    kernel = KERNEL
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

    def __init__(self, params, dl: float, last_h: float | None, a, eps, disc):
        self.p = params
        self.d, self.d_last = disc  # (N, 15) each: the ZOH over dl and over last_h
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
        return cls(batch.params, batch.dl, last, batch.col("observer.a"),
                   batch.col("observer.eps"), discretisations(batch))  # fmt: skip

    def initial(self, m) -> None:
        self.y = m.position[:, 0].copy()
        for i in range(self.n):  # the start state, as the kernel's (written once: _start)
            _start(self.w[i], self.y[i], ())

    def update(self, m, active) -> None:
        self.y = np.where(active, m.position[:, 0], self.y)

    def estimate(self, th_s) -> np.ndarray:
        """The inverse map at the signed curvature th_s gives the estimate in the
        regulation frame (see controllers/kallem_cowan.py); returned in the true one."""
        self._th = np.asarray(th_s, float)
        self._t = inverse_map(self.w, th_s, self.p.sb_max, self.p.sg_max)
        return regulation_frame(self._t, self._th)

    def _discretisation(self, h: float) -> tuple:
        if abs(h - self.dl) <= 1e-9 * self.dl:
            return self.d
        if self.last_h is not None and abs(h - self.last_h) <= 1e-9 * self.last_h:
            return self.d_last
        key = round(h, 15)
        if key not in self._disc:
            self._disc[key] = flat(discretise_unique(HighGainObserver(self.a, self.eps), h))
        return self._disc[key]

    def predict(self, u, h, active, spin=False) -> None:
        """The exact ZOH over h with y and phi0 held. While the bevel spins the spin's
        share of phi0, th cos b cos g u, integrates to th cos b (sin g_end - sin g_start):
        zero over whole turns and over a bevel flip, which mirrors g to pi - g
        (:meth:`needlesim.controllers.plan_following.PlanFollowing._start_flip`); so over
        a spinning piece phi0 keeps only its -th^2 sin b part. A flip leaves w unchanged
        in the new regulation frame too (th_s -> -th_s, g - pi -> -g): w3 is the
        out-of-plane bending, which the mirror keeps."""
        d = self._discretisation(h)
        u = np.zeros(self.n) if spin else np.asarray(u, float)
        _zoh_all(self.w, self.y, self._t, self._th, u, d, active)

    def record(self) -> np.ndarray:
        return self.w
