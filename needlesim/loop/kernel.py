"""The batch kernel: every step of many runs in compiled code (homogeneous tissue).

Why compiled: a control step is ~100 small operations (RK4 is four evaluations of the
closed loop), so a Python loop over steps pays interpreter overhead on each whatever
the batch size. Here the runs are the outer loop and each run's steps run as scalar
code calling the equations of :mod:`needlesim.core`, with no allocation per step.
Run i is computed from its own inputs only, so its numbers are bit-identical alone,
in any batch, and on any number of threads.

The kernel composes the parts it knows by their codes (``kernel_code`` of an
estimator or controller); :func:`needlesim.simulate` uses it when every part of a
batch has one and the tissue is homogeneous, and the per-step driver otherwise.
"""

from __future__ import annotations

import math
import types

import numpy as np
from numba import njit, prange

from .. import core
from .columns import INDEX

EST_NONE, EST_HGO = 0, 1
CTRL_NONE, CTRL_KC, CTRL_ADAPTIVE = 0, 1, 2

_C_STEP, _C_L, _C_X, _C_Y, _C_Z = (INDEX[k] for k in ("step", "l", "x", "y", "z"))
_C_ALPHA, _C_BETA, _C_GAMMA, _C_U = (INDEX[k] for k in ("alpha", "beta", "gamma", "u"))
_C_KAPPA, _C_KHAT, _C_XHAT = (INDEX[k] for k in ("kappa", "kappa_hat", "x_hat"))
_C_BHAT, _C_GHAT, _C_W, _C_Z1 = (INDEX[k] for k in ("beta_hat", "gamma_hat", "w_hat_1", "zeta_1"))

_jit = njit(cache=True, error_model="numpy")


@_jit
def estimate_trig(est, w0, w1, w2, th, sb_max, sg_max, y, beta, gamma):
    """The estimate in trigonometric form (x, sin b, cos b, sin g, cos g): the
    high-gain observer's inverse map, or the measured x and the true angles."""
    if est == EST_HGO:
        return core.inverse_map(w0, w1, w2, th, sb_max, sg_max)
    return y, math.sin(beta), math.cos(beta), math.sin(gamma), math.cos(gamma)


@_jit
def command(ctrl, x, sb, cb, sg, cg, th, P, i):
    """Spin input of run i: the linearising law, or 0 without a controller."""
    if ctrl == CTRL_NONE:
        return 0.0
    g = P.gains[i]
    return core.law(x, sb, cb, sg, cg, th, g[0], g[1], g[2], P.c_min[i], P.u_max[i])


@_jit
def _closed_loop_rates(s, kap, est, ctrl, P, i, out):
    """d/dl of the continuous closed loop's state s = (q (6), w_hat (3), th, zeta (3))."""
    th = s[9]
    x, sb, cb, sg, cg = estimate_trig(est, s[6], s[7], s[8], th, P.sb_max[i], P.sg_max[i],
                                      s[0], s[4], s[5])  # fmt: skip
    u = command(ctrl, x, sb, cb, sg, cg, th, P, i)
    out[0], out[1], out[2], out[3], out[4], out[5] = core.euler_rates(s[3], s[4], s[5], kap, u)
    if est == EST_HGO:
        H = P.H[i]
        out[6], out[7], out[8] = core.hgo_rates(
            s[6], s[7], s[8], s[0], core.phi0(sb, cb, cg, th, u), H[0], H[1], H[2]
        )
    else:
        out[6] = out[7] = out[8] = 0.0
    if ctrl == CTRL_ADAPTIVE:
        out[9], out[10], out[11], out[12] = core.adapt(
            x, sb, cb, sg, cg, th, s[10], s[11], s[12], u, P.gam[i], P.lam[i], P.P[i],
            P.kmin[i], P.kmax[i],
        )  # fmt: skip
    else:
        out[9] = out[10] = out[11] = out[12] = 0.0


@_jit
def _rk4(i, S, kap, est, ctrl, P, h, ks, s, tmp):
    """One classical RK4 step of run i's continuous closed loop (kappa held)."""
    s[0:6] = S.q[i]
    s[6:9] = S.w_hat[i]
    s[9] = S.th[i]
    s[10:13] = S.zeta[i]
    for st in range(4):
        c = 0.0 if st == 0 else (h / 2.0 if st < 3 else h)
        for j in range(13):
            tmp[j] = s[j] + c * ks[st - 1, j] if st else s[j]
        _closed_loop_rates(tmp, kap, est, ctrl, P, i, ks[st])
    h6 = h / 6.0
    for j in range(13):
        s[j] = s[j] + h6 * (ks[0, j] + 2 * ks[1, j] + 2 * ks[2, j] + ks[3, j])
    S.q[i] = s[0:6]
    S.w_hat[i] = s[6:9]
    S.zeta[i] = s[10:13]
    th = s[9]
    if ctrl == CTRL_ADAPTIVE:
        th = core.clip(th, P.kmin[i], P.kmax[i])
    S.th[i] = th


@_jit
def _run_one(i, k0, k1, K, lengths, sampled, est, ctrl, use_last, noise, noise_d0,
             P, S, M, active, stop_index, non_finite, rec_slot, rec):  # fmt: skip
    """Run i through control steps k0 .. k1-1 (see :func:`run_segment`)."""
    if not active[i]:
        return
    ks = np.empty((4, 13))
    sv = np.empty(13)
    tmp = np.empty(13)
    kap = P.kappa[i]
    slot = rec_slot[i]
    for k in range(k0, k1):
        l = lengths[k]
        th = S.th[i]
        if sampled:
            qw, qx, qy, qz = S.quat[i, 0], S.quat[i, 1], S.quat[i, 2], S.quat[i, 3]
            x, y, z = S.pos[i, 0], S.pos[i, 1], S.pos[i, 2]
            alpha, beta, gamma = core.euler_from_quat(qw, qx, qy, qz)
        else:  # RK4 integrates the angles unwrapped; report them on (-pi, pi]
            for j in range(3, 6):
                S.q[i, j] = core.wrap(S.q[i, j])
            x, y, z = S.q[i, 0], S.q[i, 1], S.q[i, 2]
            beta, gamma = S.q[i, 4], S.q[i, 5]
            cbq = math.cos(beta)
            alpha = math.atan2(math.sin(S.q[i, 3]) * cbq, math.cos(S.q[i, 3]) * cbq)
        # Step k's measurement is draw k + 1 of the run's noise stream.
        ymeas = x + noise[i, k + 1 - noise_d0]
        w = S.w_hat[i]
        xh, sbh, cbh, sgh, cgh = estimate_trig(est, w[0], w[1], w[2], th, P.sb_max[i],
                                               P.sg_max[i], ymeas, beta, gamma)  # fmt: skip
        zeta = S.zeta[i]
        if k == 0 and ctrl == CTRL_ADAPTIVE:  # e(0) = 0
            zeta[0], zeta[1], zeta[2] = core.w_map(xh, sbh, cbh, sgh, th)
        u = command(ctrl, xh, sbh, cbh, sgh, cgh, th, P, i)
        if slot >= 0:
            rec[_C_STEP, slot, k] = k
            rec[_C_L, slot, k] = l
            rec[_C_X, slot, k] = x
            rec[_C_Y, slot, k] = y
            rec[_C_Z, slot, k] = z
            rec[_C_ALPHA, slot, k] = alpha
            rec[_C_BETA, slot, k] = beta
            rec[_C_GAMMA, slot, k] = gamma
            rec[_C_U, slot, k] = u
            rec[_C_KAPPA, slot, k] = kap
            rec[_C_KHAT, slot, k] = th
            rec[_C_XHAT, slot, k] = xh
            rec[_C_BHAT, slot, k] = math.atan2(sbh, cbh)
            rec[_C_GHAT, slot, k] = math.atan2(sgh, cgh)
            for r in range(3):
                rec[_C_W + r, slot, k] = w[r]
                rec[_C_Z1 + r, slot, k] = zeta[r]
        finite = (
            math.isfinite(x) and math.isfinite(y) and math.isfinite(z)
            and math.isfinite(alpha) and math.isfinite(beta) and math.isfinite(gamma)
            and math.isfinite(u) and math.isfinite(th)
        )  # fmt: skip
        # h: the step this row's u drives (none on the last row or a stopping one)
        h = lengths[k + 1] - l if (k < K and finite) else 0.0
        core.summarise(
            i, l, x, beta, gamma, th, u, h, P.settle_x_tol[i], P.settle_angle_tol[i],
            P.u_sat[i], M.max_abs, M.final, M.last_bad_l, M.final_l, M.saturated, M.sumsq,
        )  # fmt: skip
        if not finite:
            non_finite[i] = True
            stop_index[i] = k
            active[i] = False
            return
        if k == K:
            return
        # ---- advance over [l, l + h] with u held -------------------------------
        if sampled:
            (S.quat[i, 0], S.quat[i, 1], S.quat[i, 2], S.quat[i, 3],
             S.pos[i, 0], S.pos[i, 1], S.pos[i, 2]) = core.se3_step(
                qw, qx, qy, qz, x, y, z, kap, u, h)  # fmt: skip
            if est == EST_HGO:
                last = use_last and k == K - 1
                core.hgo_zoh(
                    w, ymeas, core.phi0(sbh, cbh, cgh, th, u),
                    P.Ad_last[i] if last else P.Ad[i],
                    P.by_last[i] if last else P.by[i],
                    P.bphi_last[i] if last else P.bphi[i],
                )  # fmt: skip
            if ctrl == CTRL_ADAPTIVE:
                S.th[i] = core.adaptive_step(xh, sbh, cbh, sgh, cgh, th, zeta, u, P.gam[i],
                                             P.lam[i], P.P[i], P.kmin[i], P.kmax[i], h)  # fmt: skip
        else:
            _rk4(i, S, kap, est, ctrl, P, h, ks, sv, tmp)


def closed_loop_rates(scenario, state) -> np.ndarray:
    """d/dl of a scenario's continuous closed loop at ``state`` = (x, y, z, alpha, beta,
    gamma, w_hat (3), th, zeta (3)): the kernel's own equations, for analysis (e.g. a
    numerical Jacobian). The true kappa is needle.kappa."""
    from .. import controllers, estimators
    from .batch import Batch

    b = Batch.from_scenarios([scenario])
    est = estimators.REGISTRY[b.observer].kernel_code
    ctrl = controllers.REGISTRY[b.controller].kernel_code
    out = np.empty(13)
    _closed_loop_rates(np.asarray(state, float), b.params.kappa[0], est, ctrl, b.params, 0, out)
    return out


def _segment(k0, k1, K, lengths, sampled, est, ctrl, use_last, noise, noise_d0,
             P, S, M, active, stop_index, non_finite, rec_slot, rec):  # fmt: skip
    """Advance every active run through control steps k0 .. k1-1, state in place.

    noise[i, d - noise_d0] is run i's x noise of draw d (draw k + 1 at step k);
    rec_slot[i] >= 0 selects run i's rows in rec (columns, recorded runs, K + 1).
    """
    for i in prange(active.shape[0]):
        _run_one(i, k0, k1, K, lengths, sampled, est, ctrl, use_last, noise, noise_d0,
                 P, S, M, active, stop_index, non_finite, rec_slot, rec)  # fmt: skip


def _twin(fn, name: str):
    """The same function under another name: numba's on-disk cache is keyed by the
    qualified name, so the serial and the parallel compilation of one body never mix."""
    twin = types.FunctionType(fn.__code__, fn.__globals__, name, fn.__defaults__, fn.__closure__)
    twin.__qualname__ = name
    twin.__doc__ = fn.__doc__
    return twin


#: One body compiled twice: serial (prange is range) and over numba's threads.
run_segment = _jit(_twin(_segment, "run_segment"))
run_segment_parallel = njit(cache=True, error_model="numpy", parallel=True)(
    _twin(_segment, "run_segment_parallel")
)
