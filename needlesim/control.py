"""Observers and plane-stabilising controllers for the reduced needle model.

Everything here is batched over N needles (arrays of shape (N,) or (N, 3)) and
stateless: functions take the controller state and return rates or new values.
The drivers (:mod:`needlesim.loop.drivers`) own the state and the integration.

Notation (model.md sections 2-3): reduced state p = (x, beta, gamma), curvature
estimate th, spin input u (rad/m), derivatives with respect to insertion length l.

- Linearising coordinates  w = W(p, th) = (x, sin beta, th cos beta sin gamma).
- Kallem-Cowan law        u = (v + th^2 sin b) / (th cos b cos g),  v = -k . w.
  The baseline holds th = kappa_nominal; the adaptive controller of Motaharifar et
  al. uses the running estimate.
- High-gain observer on w, poles at roots(s^3 + a1 s^2 + a2 s + a3) / eps.
- Adaptation (Campion-Bastin, in the form of model.md section 3):
  e = z - zeta,  th' = Gamma g1' P e,  zeta' = g0 + g1 th + g2 th' - Lambda e,
  so that e' = Lambda e + g1 (kappa - th) and V = e'Pe + (kappa - th)^2 / Gamma has
  V' = -e'Qe.

Singular set and peaking guard
------------------------------
The linearising law divides by th cos(beta) cos(gamma), which vanishes on the
singular set cos(beta) cos(gamma) = 0. Two mechanisms keep every output finite:

1. Estimates are saturated (Khalil's remedy for observer peaking): the observer's
   w2 is clipped to |w2| <= sin(beta_max) and the inverse map's argument
   w3 / (th cos beta) to |.| <= sin(gamma_max), so the estimated state lies in
   |beta| <= beta_max, |gamma| <= gamma_max, where cos(b) cos(g) >= cos(beta_max)
   cos(gamma_max) > 0. The inverse is the principal branch, so a bevel flipped past
   gamma = pi/2 is seen as its mirror image; this is a property of the paper's
   observer, not a bug of ours.
2. With full-state measurement the true state can approach the singular set. The
   denominator is then replaced by sign(c) max(|c|, c_min) with c = cos b cos g
   and c_min = cos(beta_max) cos(gamma_max), the same bound as in 1.

Finally |u| <= u_max, the spin-rate limit over the insertion speed (rad/m).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from . import core
from ._jit import jit as njit
from .kinematics import per_run

_jit = njit(cache=True, error_model="numpy")


def gains_from_poles(poles) -> np.ndarray:
    """Gains (k1, k2, k3) with s^3 + k3 s^2 + k2 s + k1 = prod(s - pole).

    ``poles`` are in 1/m (the closed loop evolves in insertion length). Complex
    poles must come in conjugate pairs.
    """
    return np.array(_gains(tuple(poles)), dtype=float)


@functools.lru_cache(maxsize=1024)
def _gains(poles: tuple) -> tuple[float, float, float]:
    """(k1, k2, k3) of a tuple of poles (cached: every run of a sweep has the same few)."""
    c = np.real_if_close(np.poly(np.asarray(poles)))
    if np.iscomplexobj(c):
        raise ValueError("complex poles must come in conjugate pairs")
    # np.poly gives [1, k3, k2, k1].
    return float(c[3]), float(c[2]), float(c[1])


def companion(gains) -> np.ndarray:
    """Closed-loop matrix A of w' = A w for v = -k . w (companion form, last row -k)."""
    k1, k2, k3 = gains
    return np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-k1, -k2, -k3]])


def lyapunov_P(Lambda: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """P solving Lambda' P + P Lambda = -Q (scipy's continuous Lyapunov solver; in closed
    form, P_ii = Q_ii / (-2 Lambda_ii), for the diagonal Lambda and Q every scenario has,
    so a run need not import scipy.linalg)."""
    if not (np.count_nonzero(Lambda - np.diag(np.diag(Lambda))) or np.count_nonzero(
            Q - np.diag(np.diag(Q)))):  # fmt: skip
        return lyapunov_P_diagonal(np.diag(Lambda)[None], np.diag(Q)[None])[0]
    import scipy.linalg

    P = scipy.linalg.solve_continuous_lyapunov(Lambda.T, -Q)
    return 0.5 * (P + P.T)


def lyapunov_P_diagonal(lam: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(N, 3, 3) P of :func:`lyapunov_P` for N diagonal Lambda and Q given by their
    diagonals lam, q (N, 3): P = diag(q / (-2 lam))."""
    lam, q = np.asarray(lam, float), np.asarray(q, float)
    P = np.zeros(lam.shape + lam.shape[-1:])
    j = np.arange(lam.shape[-1])
    P[..., j, j] = q / (-2.0 * lam)
    return P


@dataclass(frozen=True)
class ControlParams:
    """Numbers shared by both controllers and the observer.

    Attributes
    ----------
    Every attribute is per needle: shape (N, 3) or (N,), so one batch can mix gains.

    gains : (N, 3) k1, k2, k3 of v = -k . w, units 1/m^3, 1/m^2, 1/m.
    u_max : (N,) spin-rate bound per unit length, rad/m.
    beta_max, gamma_max : (N,) saturation of the estimated angles, rad (< pi/2).
    """

    gains: np.ndarray
    u_max: np.ndarray
    beta_max: np.ndarray
    gamma_max: np.ndarray

    @property
    def c_min(self) -> np.ndarray:
        """Lower bound on |cos(beta) cos(gamma)| used by the law (see module doc)."""
        return np.cos(self.beta_max) * np.cos(self.gamma_max)


@dataclass(frozen=True)
class AdaptiveParams:
    """Adaptation parameters of the Motaharifar et al. controller, per needle.

    gamma : (N,) adaptation gain Gamma > 0.
    lam : (N, 3) diagonal of the Hurwitz matrix Lambda (1/m); q : (N, 3) diagonal of Q > 0.
    P : (N, 3, 3) solution of Lambda' P + P Lambda = -Q (scipy).
    kappa_min, kappa_max : (N,) projection bounds, 1/m.
    """

    gamma: np.ndarray
    lam: np.ndarray
    q: np.ndarray
    P: np.ndarray
    kappa_min: np.ndarray
    kappa_max: np.ndarray

    @classmethod
    def build(cls, gamma, lam, q, kappa_min, kappa_max) -> AdaptiveParams:
        lam, q = np.atleast_2d(lam).astype(float), np.atleast_2d(q).astype(float)
        return cls(
            np.asarray(gamma, float),
            lam,
            q,
            lyapunov_P_diagonal(lam, q),  # Lambda and Q are diagonal: in closed form
            np.asarray(kappa_min, float),
            np.asarray(kappa_max, float),
        )


# --------------------------------------------------------------------------- maps
# numpy wrappers over N needles of the scalar equations in needlesim.core.


@_jit
def _w_all(trig, th):
    out = np.empty((trig.shape[0], 3))
    for i in range(trig.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = core.w_map(
            trig[i, 0], trig[i, 1], trig[i, 2], trig[i, 3], th[i]
        )
    return out


@_jit
def _inverse_all(w, th, sb_max, sg_max):
    out = np.empty((w.shape[0], 5))
    for i in range(w.shape[0]):
        (out[i, 0], out[i, 1], out[i, 2], out[i, 3], out[i, 4]) = core.inverse_map(
            w[i, 0], w[i, 1], w[i, 2], th[i], sb_max[i], sg_max[i])  # fmt: skip
    return out


@_jit
def _law_all(trig, th, gains, c_min, u_max):
    out = np.empty(trig.shape[0])
    for i in range(trig.shape[0]):
        t = trig[i]
        out[i] = core.law(t[0], t[1], t[2], t[3], t[4], th[i], gains[i, 0], gains[i, 1],
                          gains[i, 2], c_min[i], u_max[i])  # fmt: skip
    return out


@_jit
def _phi_all(trig, u, th):
    out = np.empty(trig.shape[0])
    for i in range(trig.shape[0]):
        out[i] = core.phi0(trig[i, 1], trig[i, 2], trig[i, 4], th[i], u[i])
    return out


_n = per_run  # a scalar or an (N,) array as a contiguous float (N,) array


def trig(p: np.ndarray) -> np.ndarray:
    """(x, beta, gamma) (N, 3) -> the trigonometric form (x, sin b, cos b, sin g, cos g)."""
    p = np.atleast_2d(np.asarray(p, float))
    b, g = p[:, 1], p[:, 2]
    return np.column_stack([p[:, 0], np.sin(b), np.cos(b), np.sin(g), np.cos(g)])


def angle(s, c, out=None) -> np.ndarray:
    """The angle of (cos, sin) = (c, s) on (-pi, pi], arrays (into ``out`` if given):
    numpy's arctan2 (SIMD, ~3 ns a value against libm's ~14; it differs from libm in the
    last bit of ~8 % of values, and gives the same bits for any array length or stride).
    Both drivers record the estimated angles through it, so they agree bit for bit."""
    return np.arctan2(s, c, out=out)


def angles(t: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """The trigonometric form (N, 5) -> (x, beta, gamma) (N, 3) (:func:`angle`), into
    ``out`` (N, 3) if given (a strided view, e.g. a transposed row block, is fine)."""
    t = np.asarray(t, dtype=float)
    if out is None:
        out = np.empty((t.shape[0], 3))
    out[:, 0] = t[:, 0]
    angle(t[:, 1], t[:, 2], out=out[:, 1])
    angle(t[:, 3], t[:, 4], out=out[:, 2])
    return out


def regulation_frame(t: np.ndarray, th_s: np.ndarray) -> np.ndarray:
    """The estimate (true frame, N x 5) in the frame of the signed curvature th_s:
    gamma - pi where th_s < 0, i.e. sin g and cos g negated (exact)."""
    th_s = np.asarray(th_s)
    if th_s.min() >= 0:  # (min: a C reduction; all() goes through a Python wrapper)
        return t
    out = t.copy()
    flip = th_s < 0
    out[flip, 3:5] = -out[flip, 3:5]
    return out


def W(p: np.ndarray, th) -> np.ndarray:
    """Linearising coordinates w = (x, sin b, th cos b sin g), shape (N, 3)."""
    return W_trig(trig(p), th)


def W_trig(t: np.ndarray, th) -> np.ndarray:
    """W at trigonometric-form states t (N, 5) (:func:`needlesim.core.w_map`)."""
    t = np.ascontiguousarray(t, dtype=float)
    return _w_all(t, _n(t.shape[0], th))


def inverse_map(w: np.ndarray, th, sb_max, sg_max) -> np.ndarray:
    """Saturated principal-branch inverse of W in trigonometric form, (N, 5)
    (:func:`needlesim.core.inverse_map`)."""
    w = np.ascontiguousarray(np.atleast_2d(w), dtype=float)
    n = w.shape[0]
    return _inverse_all(w, _n(n, th), _n(n, sb_max), _n(n, sg_max))


def W_inverse(w: np.ndarray, th, params: ControlParams) -> np.ndarray:
    """Saturated principal-branch inverse p = W^-1(w, th) as angles (see the module doc)."""
    return angles(inverse_map(w, th, np.sin(params.beta_max), np.sin(params.gamma_max)))


def law(t: np.ndarray, th, gains, c_min, u_max) -> np.ndarray:
    """The linearising law at trigonometric-form estimates t (N, 5); (N,) rad/m."""
    t = np.ascontiguousarray(t, dtype=float)
    n = t.shape[0]
    g = np.asarray(gains, float)
    if g.shape != (n, 3) or not g.flags.c_contiguous:  # (the batch's own gains: as they are)
        g = np.ascontiguousarray(np.broadcast_to(g, (n, 3)))
    return _law_all(t, _n(n, th), g, _n(n, c_min), _n(n, u_max))


def linearising_control(p: np.ndarray, th, params: ControlParams) -> np.ndarray:
    """Kallem-Cowan feedback-linearising law with curvature value ``th``; (N,) rad/m."""
    return law(trig(p), th, params.gains, params.c_min, params.u_max)


def phi(p: np.ndarray, u, th) -> np.ndarray:
    """w3' = -th^2 sin b + th cos b cos g u, the observer's nominal model phi0."""
    t = trig(p)
    n = t.shape[0]
    return _phi_all(t, _n(n, u), _n(n, th))


# ----------------------------------------------------------------- observer


@dataclass(frozen=True)
class HighGainObserver:
    """High-gain observer on w (model.md section 2), per needle.

    w_hat' = A_o w_hat + H y + e3 phi0,   A_o = A - H C,
    H = (a1/eps, a2/eps^2, a3/eps^3). eps is a length (m) because the loop runs in l.
    ``a`` has shape (N, 3) and ``eps`` (N,).
    """

    a: np.ndarray
    eps: np.ndarray

    @property
    def H(self) -> np.ndarray:
        """(N, 3) observer gains."""
        e = self.eps[:, None]
        return self.a / np.concatenate([e, e**2, e**3], axis=1)

    def A_o(self) -> np.ndarray:
        """(N, 3, 3) error-dynamics matrices A - H C."""
        A = np.zeros((self.eps.shape[0], 3, 3))
        A[:, 0, 1] = A[:, 1, 2] = 1.0
        A[:, :, 0] -= self.H
        return A

    def error_poles(self, i: int = 0) -> np.ndarray:
        """Poles of run i's estimation error, 1/m: roots(s^3 + a1 s^2 + a2 s + a3) / eps."""
        return np.roots(np.concatenate([[1.0], self.a[i]])) / self.eps[i]

    def rates(self, w_hat: np.ndarray, y: np.ndarray, phi0: np.ndarray) -> np.ndarray:
        """d w_hat / dl for N needles (:func:`needlesim.core.hgo_rates`)."""
        w_hat = np.ascontiguousarray(w_hat, dtype=float)
        n = w_hat.shape[0]
        return _hgo_rates_all(w_hat, _n(n, y), _n(n, phi0), np.ascontiguousarray(self.H))

    def discretise(self, dl: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact zero-order-hold discretisation over ``dl`` with y and phi0 held.

        Returns (Ad (N,3,3), by (N,3), bphi (N,3)) with
        w_hat[k+1] = Ad w_hat[k] + by y[k] + bphi phi0[k]. Exact for any dl, so a fast
        observer (dl/eps not small) stays stable and accurate.
        """
        n = self.eps.shape[0]
        M = np.zeros((n, 5, 5))
        M[:, :3, :3] = self.A_o()
        M[:, :3, 3] = self.H
        M[:, 2, 4] = 1.0
        # 5x5 products: BLAS threads only add their start-up and, with the other core
        # busy, their spin-waits (measured: 7.9 ms against 0.28 ms on one thread).
        import scipy.linalg

        with _one_blas_thread():
            E = scipy.linalg.expm(M * dl)
        return E[:, :3, :3], E[:, :3, 3], E[:, :3, 4]


def _one_blas_thread():
    """BLAS held to one thread for a block. threadpoolctl finds the BLAS libraries by
    reading /proc/self/maps, ~1 ms: once per process here, not at every call (it was
    most of a sampled high-gain run's set-up, ~0.4 us of its 0.8 us per step)."""
    return _blas_controller().limit(limits=1, user_api="blas")


@functools.cache
def _blas_controller():
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


@_jit
def _hgo_rates_all(w, y, phi0, H):
    out = np.empty((w.shape[0], 3))
    for i in range(w.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = core.hgo_rates(
            w[i, 0], w[i, 1], w[i, 2], y[i], phi0[i], H[i, 0], H[i, 1], H[i, 2]
        )
    return out


def discretise_unique(obs: HighGainObserver, h: float):
    """obs.discretise(h), one matrix exponential per distinct (a, eps) of the batch.

    scipy's expm of these stiff 5x5 matrices costs ~20 ms each, and a sweep's runs
    mostly share their observer; the rows are copied, so the numbers are unchanged.
    """
    keys = np.column_stack([obs.a, obs.eps])
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    sub = HighGainObserver(np.ascontiguousarray(uniq[:, :3]), uniq[:, 3].copy())
    return tuple(np.ascontiguousarray(m[inverse.reshape(-1)]) for m in sub.discretise(h))


# ----------------------------------------------------------------- adaptation


@_jit
def _adapt_all(t, th, zeta, u, gam, lam, P, kmin, kmax):
    dth, dz = np.empty(t.shape[0]), np.empty((t.shape[0], 3))
    for i in range(t.shape[0]):
        dth[i], dz[i, 0], dz[i, 1], dz[i, 2] = core.adapt(
            t[i, 0], t[i, 1], t[i, 2], t[i, 3], t[i, 4], th[i], zeta[i, 0], zeta[i, 1],
            zeta[i, 2], u[i], gam[i], lam[i], P[i], kmin[i], kmax[i],
        )  # fmt: skip
    return dth, dz


@_jit
def _adaptive_step_all(t, th, zeta, u, gam, lam, P, kmin, kmax, h, active):
    th_new = th.copy()
    for i in range(t.shape[0]):
        if active[i]:
            th_new[i] = core.adaptive_step(t[i, 0], t[i, 1], t[i, 2], t[i, 3], t[i, 4], th[i],
                                           zeta[i], u[i], gam[i], lam[i], P[i], kmin[i],
                                           kmax[i], h)  # fmt: skip
    return th_new


def adaptation_rates(
    p: np.ndarray, th: np.ndarray, zeta: np.ndarray, u: np.ndarray, ap: AdaptiveParams
) -> tuple[np.ndarray, np.ndarray]:
    """(th', zeta') per unit length, with th' projected onto [kappa_min, kappa_max]
    (:func:`needlesim.core.adapt`).

    Projection: where th sits on a bound and th' points outwards, th' = 0. In the
    sampled loop the update is also clipped to the bounds after each step; clipping
    onto a convex set that holds the true kappa cannot increase |kappa - th|.
    """
    t = trig(p)
    n = t.shape[0]
    return _adapt_all(
        t,
        _n(n, th),
        np.ascontiguousarray(zeta, dtype=float),
        _n(n, u),
        _n(n, ap.gamma),
        ap.lam,
        ap.P,
        _n(n, ap.kappa_min),
        _n(n, ap.kappa_max),
    )


def adaptive_step(t, th, zeta, u, ap: AdaptiveParams, h: float, active) -> np.ndarray:
    """One sampled step of the adaptive states of N needles: zeta (N, 3) in place (exact
    ZOH), returns the new th (Euler step, clipped). Stopped runs are left unchanged."""
    n = t.shape[0]
    return _adaptive_step_all(np.ascontiguousarray(t), _n(n, th), zeta, _n(n, u), _n(n, ap.gamma),
                              ap.lam, ap.P, _n(n, ap.kappa_min), _n(n, ap.kappa_max), float(h),
                              active)  # fmt: skip


def lyapunov_value(e: np.ndarray, th_error: np.ndarray, ap: AdaptiveParams) -> np.ndarray:
    """V = e'Pe + (kappa - th)^2 / Gamma for N needles."""
    return np.einsum("ni,nij,nj->n", e, ap.P, e) + th_error**2 / ap.gamma
