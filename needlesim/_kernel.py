"""Compiled closed-loop kernel (numba) for the homogeneous-tissue environment.

Why numba: the numpy engine in :mod:`needlesim.sim` is vectorised over runs, but a
control step is ~100 small array operations (RK4 is four evaluations of the closed
loop), so at small N each step costs ~0.3-0.8 ms of interpreter and allocation
overhead whatever N is. This kernel runs the same equations as scalar code, one run
at a time, all steps of a segment in a compiled loop: no allocation per step, and
cost proportional to N x steps from N = 1 on.

Same run alone or in a batch: each run is computed by the same scalar code from its
own inputs only (the loop over runs is the outer loop; the step recurrence cannot be
vectorised across runs by the compiler), so run i's numbers are bit-identical in any
batch. The noise comes in precomputed (numpy Philox, :mod:`needlesim.noise`).

Differences to the numpy engine are rounding only (libm versus numpy's SIMD
transcendentals, summation order); tests/test_batch.py bounds them.

error_model="numpy": a division by zero gives inf or NaN as in the numpy engine
(then the run stops as non-finite) instead of raising, and costs no check.

Everything here mirrors :mod:`needlesim.control` and :mod:`needlesim.kinematics`;
the formulas are documented there.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

# column order of the record array, the same as sim.COLUMNS
C_STEP, C_L, C_X, C_Y, C_Z, C_ALPHA, C_BETA, C_GAMMA = 0, 1, 2, 3, 4, 5, 6, 7
C_U, C_KAPPA, C_KHAT, C_XHAT, C_BHAT, C_GHAT = 8, 9, 10, 11, 12, 13
C_WHAT, C_ZETA = 14, 17  # w_hat_1..3 and zeta_1..3 (NaN where there is none)

CTRL_NONE, CTRL_KC, CTRL_ADAPTIVE = 0, 1, 2
SMALL_ANGLE = 1e-4  # kinematics._SMALL_ANGLE


@njit(cache=True, error_model="numpy")
def _clip(v, lo, hi):
    # np.clip semantics for finite bounds; NaN propagates
    if v < lo:
        return lo
    if v > hi:
        return hi
    return v


@njit(cache=True, error_model="numpy")
def _w_inverse(w0, w1, w2, th, sb_max, sg_max):
    b = math.asin(_clip(w1, -sb_max, sb_max))
    sg = _clip(w2 / (th * math.cos(b)), -sg_max, sg_max)
    return w0, b, math.asin(sg)


@njit(cache=True, error_model="numpy")
def _law(x, sb, cb, sg, cg, th, k1, k2, k3, c_min, u_max):
    """The linearising law at p_hat = (x, b, g), given sin/cos of b and g."""
    w2 = th * cb * sg
    v = -(x * k1 + sb * k2 + w2 * k3)
    c = cb * cg
    s = 1.0 if c >= 0.0 else -1.0
    ac = abs(c)
    # np.maximum propagates NaN
    if ac != ac:
        m = ac
    else:
        m = ac if ac > c_min else c_min
    u = (v + th * th * sb) / (th * (s * m))
    return _clip(u, -u_max, u_max)


@njit(cache=True, error_model="numpy")
def _adapt(x, sb, cb, sg, cg, th, z0, z1, z2, u, gam, lam, P, kmin, kmax):
    """(dth, dzeta0, dzeta1, dzeta2) of control.adaptation_rates for one run."""
    g00, g01, g02 = sb, 0.0, th * cb * cg * u
    g11, g12 = cb * sg, -th * sb
    g22 = cb * sg
    e0 = x - z0
    e1 = sb - z1
    e2 = th * cb * sg - z2
    # g1' P e with g1 = (0, g11, g12)
    pe1 = P[1, 0] * e0 + P[1, 1] * e1 + P[1, 2] * e2
    pe2 = P[2, 0] * e0 + P[2, 1] * e1 + P[2, 2] * e2
    dth = gam * (g11 * pe1 + g12 * pe2)
    if th <= kmin and dth < 0.0:
        dth = 0.0
    if th >= kmax and dth > 0.0:
        dth = 0.0
    # g0 + g1 th + g2 th' - Lambda e, with g1[0] = g2[0] = g2[1] = 0
    dz0 = g00 - e0 * lam[0]
    dz1 = g01 + g11 * th - e1 * lam[1]
    dz2 = g02 + g12 * th + g22 * dth - e2 * lam[2]
    return dth, dz0, dz1, dz2


@njit(cache=True, error_model="numpy", inline="always")
def _rates(
    q,
    w,
    th,
    z,
    kappa,
    i,
    has_obs,
    ctrl,
    adaptive,
    H,
    gains,
    sb_max,
    sg_max,
    c_min,
    u_max,
    gam,
    lam,
    P,
    kmin,
    kmax,
    dq,
    dw,
    dz,
):
    """Continuous closed-loop rates into dq (6,), dw (3,), dz (3,); returns dth."""
    # The rates need the estimate only through sin and cos, so the inverse map is
    # taken without asin: sin(asin(s)) = s and cos(asin(s)) = sqrt(1 - s^2) (|s| < 1
    # after the saturation). Same values as control.W_inverse to rounding; the
    # transcendentals bound this kernel's speed, and this removes 7 of 13.
    a, b, g = q[3], q[4], q[5]
    sb, cb = math.sin(b), math.cos(b)
    sg, cg = math.sin(g), math.cos(g)
    if has_obs:
        xh = w[0]
        sbh = _clip(w[1], -sb_max[i], sb_max[i])
        cbh = math.sqrt(1.0 - sbh * sbh)
        sgh = _clip(w[2] / (th * cbh), -sg_max[i], sg_max[i])
        cgh = math.sqrt(1.0 - sgh * sgh)
    else:
        xh, sbh, cbh, sgh, cgh = q[0], sb, cb, sg, cg
    if ctrl == CTRL_NONE:
        u = 0.0
    else:
        u = _law(xh, sbh, cbh, sgh, cgh, th, gains[i, 0], gains[i, 1], gains[i, 2], c_min[i],
                 u_max[i])  # fmt: skip
    dq[0] = sb
    dq[1] = -cb * math.sin(a)
    dq[2] = math.cos(a) * cb
    dq[3] = kappa * cg / cb
    dq[4] = kappa * sg
    dq[5] = -kappa * cg * math.tan(b) + u
    if has_obs:
        innov = q[0] - w[0]
        phi0 = -th * th * sbh + th * cbh * cgh * u
        dw[0] = w[1] + H[i, 0] * innov
        dw[1] = w[2] + H[i, 1] * innov
        dw[2] = phi0 + H[i, 2] * innov
    else:
        dw[0] = dw[1] = dw[2] = 0.0
    if adaptive:
        dth, dz[0], dz[1], dz[2] = _adapt(
            xh, sbh, cbh, sgh, cgh, th, z[0], z[1], z[2], u, gam[i], lam[i], P[i], kmin[i], kmax[i]
        )
        return dth
    dz[0] = dz[1] = dz[2] = 0.0
    return 0.0


@njit(cache=True, error_model="numpy")
def _wrap(a):
    return math.pi - ((math.pi - a) % (2.0 * math.pi))


@njit(cache=True, error_model="numpy")
def _run_one(
    i, k0, k1, K, lengths, dl, sampled, has_obs, ctrl,
    kappa_true, gains, u_max, sb_max, sg_max, c_min,
    gam, lam, P, kmin, kmax,
    H, Ad, by, bphi, Ad_last, by_last, bphi_last, use_last,
    noise, noise_d0, settle_x_tol, settle_angle_tol, sat_rel,
    R, pos, q, w_hat, th_all, zeta, zeta_set,
    active, stop_index, non_finite,
    max_abs, final, last_bad_l, final_l, saturated,
    rec_slot, rec,
):  # fmt: skip
    """Run i through steps k0 .. k1-1 (see run_segment)."""
    adaptive = ctrl == CTRL_ADAPTIVE
    dq = np.empty((4, 6))
    dw = np.empty((4, 3))
    dz = np.empty((4, 3))
    dth = np.empty(4)
    qs = np.empty(6)
    ws = np.empty(3)
    zs = np.empty(3)
    if not active[i]:
        return
    th = th_all[i]
    kap = kappa_true[i]
    slot = rec_slot[i]
    for k in range(k0, k1):
        l = lengths[k]
        if sampled:
            x, y_, zc = pos[i, 0], pos[i, 1], pos[i, 2]
            # Euler angles from the unit quaternion (w, x, y, z) = R[i], as
            # kinematics.euler_from_quat.
            qw, qx, qy, qz = R[i, 0], R[i, 1], R[i, 2], R[i, 3]
            beta = math.asin(_clip(2.0 * (qx * qz + qw * qy), -1.0, 1.0))
            gamma = math.atan2(-2.0 * (qx * qy - qw * qz), 1.0 - 2.0 * (qy * qy + qz * qz))
            alpha = math.atan2(-2.0 * (qy * qz - qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy))
        else:
            for j in range(3, 6):
                q[i, j] = _wrap(q[i, j])
            x, y_, zc = q[i, 0], q[i, 1], q[i, 2]
            sa, ca = math.sin(q[i, 3]), math.cos(q[i, 3])
            cbq = math.cos(q[i, 4])
            alpha = math.atan2(sa * cbq, ca * cbq)
            beta, gamma = q[i, 4], q[i, 5]
        ymeas = x + noise[i, k + 1 - noise_d0]
        if has_obs:
            xh, bh, gh = _w_inverse(w_hat[i, 0], w_hat[i, 1], w_hat[i, 2], th, sb_max[i], sg_max[i])
        else:
            xh, bh, gh = ymeas, beta, gamma
        sbh, cbh, sgh, cgh = math.sin(bh), math.cos(bh), math.sin(gh), math.cos(gh)
        if not zeta_set[i]:
            zeta[i, 0] = xh
            zeta[i, 1] = sbh
            zeta[i, 2] = th * cbh * sgh
            zeta_set[i] = True
        if ctrl == CTRL_NONE:
            u = 0.0
        else:
            u = _law(xh, sbh, cbh, sgh, cgh, th, gains[i, 0], gains[i, 1], gains[i, 2],
                     c_min[i], u_max[i])  # fmt: skip
        if slot >= 0:
            rec[C_STEP, slot, k] = k
            rec[C_L, slot, k] = l
            rec[C_X, slot, k] = x
            rec[C_Y, slot, k] = y_
            rec[C_Z, slot, k] = zc
            rec[C_ALPHA, slot, k] = alpha
            rec[C_BETA, slot, k] = beta
            rec[C_GAMMA, slot, k] = gamma
            rec[C_U, slot, k] = u
            rec[C_KAPPA, slot, k] = kap
            rec[C_KHAT, slot, k] = th
            rec[C_XHAT, slot, k] = xh
            rec[C_BHAT, slot, k] = bh
            rec[C_GHAT, slot, k] = gh
            for r in range(3):
                rec[C_WHAT + r, slot, k] = w_hat[i, r]
                if ctrl == CTRL_ADAPTIVE:
                    rec[C_ZETA + r, slot, k] = zeta[i, r]
        h = lengths[k + 1] - l if k < K else 0.0
        # streaming summary (sim._Summary.update)
        for j, v in enumerate((x, beta, gamma)):
            av = abs(v)
            m = max_abs[i, j]
            if av != av or m != m:
                max_abs[i, j] = math.nan
            elif av > m:
                max_abs[i, j] = av
            final[i, j] = v
        final[i, 3] = th  # the estimate of the last finished row (final_kappa_hat)
        final_l[i] = l
        if (
            abs(x) > settle_x_tol[i]
            or abs(beta) > settle_angle_tol[i]
            or (abs(gamma) > settle_angle_tol[i])
        ):
            last_bad_l[i] = l
        if abs(u) >= u_max[i] * (1.0 - sat_rel):
            saturated[i] += h
        finite = (
            math.isfinite(x) and math.isfinite(y_) and math.isfinite(zc)
            and math.isfinite(alpha) and math.isfinite(beta) and math.isfinite(gamma)
            and math.isfinite(u) and math.isfinite(th)
        )  # fmt: skip
        if not finite:
            non_finite[i] = True
            stop_index[i] = k
            active[i] = False
            break
        if k == K:
            break
        # ---- advance over [l, l + h] with u held ---------------------------
        if sampled:
            wx = kap * h
            wz = u * h
            t = math.hypot(wx, wz)
            t2 = t * t
            if t < SMALL_ANGLE:
                b_ = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
                c_ = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
            else:
                b_ = (1.0 - math.cos(t)) / (t * t)
                c_ = (t - math.sin(t)) / t**3
            p0 = c_ * wx * wz * h
            p1 = -b_ * wx * h
            p2 = (1.0 - c_ * wx * wx) * h
            # The orientation is a unit quaternion, as in kinematics.step: the
            # translation is R(q) (p0, p1, p2); q <- q * exp(phi / 2), renormalised.
            qw, qx, qy, qz = R[i, 0], R[i, 1], R[i, 2], R[i, 3]
            pos[i, 0] += (
                (1 - 2 * (qy * qy + qz * qz)) * p0
                + 2 * (qx * qy - qw * qz) * p1
                + 2 * (qx * qz + qw * qy) * p2
            )
            pos[i, 1] += (
                2 * (qx * qy + qw * qz) * p0
                + (1 - 2 * (qx * qx + qz * qz)) * p1
                + 2 * (qy * qz - qw * qx) * p2
            )
            pos[i, 2] += (
                2 * (qx * qz - qw * qy) * p0
                + 2 * (qy * qz + qw * qx) * p1
                + (1 - 2 * (qx * qx + qy * qy)) * p2
            )
            if t < SMALL_ANGLE:
                sh = 0.5 - t2 / 48.0
            else:
                sh = math.sin(0.5 * t) / t
            bw, bx, bz = math.cos(0.5 * t), sh * wx, sh * wz  # by = 0
            nw = qw * bw - qx * bx - qz * bz
            nx = qw * bx + qx * bw + qy * bz
            ny = qy * bw - qx * bz + qz * bx
            nz = qw * bz - qy * bx + qz * bw
            inv = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
            R[i, 0], R[i, 1], R[i, 2], R[i, 3] = nw * inv, nx * inv, ny * inv, nz * inv
            if has_obs:
                phi0 = -th * th * sbh + th * cbh * cgh * u
                last = use_last and k == K - 1
                A = Ad_last[i] if last else Ad[i]
                bb = by_last[i] if last else by[i]
                bp = bphi_last[i] if last else bphi[i]
                w0, w1, w2 = w_hat[i, 0], w_hat[i, 1], w_hat[i, 2]
                for r in range(3):
                    w_hat[i, r] = (
                        (A[r, 0] * w0 + A[r, 1] * w1 + A[r, 2] * w2)
                        + (bb[r] * ymeas)
                        + bp[r] * phi0
                    )
            if adaptive:
                d_th, dz0, dz1, dz2 = _adapt(
                    xh, sbh, cbh, sgh, cgh, th, zeta[i, 0], zeta[i, 1], zeta[i, 2], u,
                    gam[i], lam[i], P[i], kmin[i], kmax[i],
                )  # fmt: skip
                # zeta' = r + lam zeta with r held over h: exact (ZOH) update, stable
                # for any h * |lam|, as in sim._zoh_diagonal.
                for r, dzr in ((0, dz0), (1, dz1), (2, dz2)):
                    lr = lam[i, r]
                    z_old = zeta[i, r]
                    rr = dzr - lr * z_old
                    zeta[i, r] = math.exp(lr * h) * z_old + math.expm1(lr * h) / lr * rr
                th = _clip(th + h * d_th, kmin[i], kmax[i])
        else:
            # classical RK4 on (q, w_hat, th, zeta), kappa held
            for s in range(4):
                c = 0.0 if s == 0 else (h / 2.0 if s < 3 else h)
                for j in range(6):
                    qs[j] = q[i, j] + c * dq[s - 1, j] if s else q[i, j]
                for j in range(3):
                    ws[j] = w_hat[i, j] + c * dw[s - 1, j] if s else w_hat[i, j]
                    zs[j] = zeta[i, j] + c * dz[s - 1, j] if s else zeta[i, j]
                ts = th + c * dth[s - 1] if s else th
                dth[s] = _rates(
                    qs, ws, ts, zs, kap, i, has_obs, ctrl, adaptive, H, gains, sb_max,
                    sg_max, c_min, u_max, gam, lam, P, kmin, kmax, dq[s], dw[s], dz[s],
                )  # fmt: skip
            h6 = h / 6.0
            for j in range(6):
                q[i, j] = q[i, j] + h6 * (dq[0, j] + 2 * dq[1, j] + 2 * dq[2, j] + dq[3, j])
            for j in range(3):
                w_hat[i, j] = w_hat[i, j] + h6 * (dw[0, j] + 2 * dw[1, j] + 2 * dw[2, j] + dw[3, j])
                zeta[i, j] = zeta[i, j] + h6 * (dz[0, j] + 2 * dz[1, j] + 2 * dz[2, j] + dz[3, j])
            th = th + h6 * (dth[0] + 2 * dth[1] + 2 * dth[2] + dth[3])
            if adaptive:
                th = _clip(th, kmin[i], kmax[i])
    th_all[i] = th


@njit(cache=True, error_model="numpy")
def run_segment(
    k0, k1, K, lengths, dl, sampled, has_obs, ctrl,
    kappa_true, gains, u_max, sb_max, sg_max, c_min,
    gam, lam, P, kmin, kmax,
    H, Ad, by, bphi, Ad_last, by_last, bphi_last, use_last,
    noise, noise_d0, settle_x_tol, settle_angle_tol, sat_rel,
    R, pos, q, w_hat, th_all, zeta, zeta_set,
    active, stop_index, non_finite,
    max_abs, final, last_bad_l, final_l, saturated,
    rec_slot, rec,
):  # fmt: skip
    """Advance every active run through control steps k0 .. k1-1 (state arrays in place).

    noise[i, d - noise_d0] is run i's x-noise of draw d (draw k + 1 at step k).
    rec_slot[i] >= 0 selects run i's row in rec (columns, runs, K + 1).
    """
    for i in range(kappa_true.shape[0]):
        _run_one(
            i,
            k0,
            k1,
            K,
            lengths,
            dl,
            sampled,
            has_obs,
            ctrl,
            kappa_true,
            gains,
            u_max,
            sb_max,
            sg_max,
            c_min,
            gam,
            lam,
            P,
            kmin,
            kmax,
            H,
            Ad,
            by,
            bphi,
            Ad_last,
            by_last,
            bphi_last,
            use_last,
            noise,
            noise_d0,
            settle_x_tol,
            settle_angle_tol,
            sat_rel,
            R,
            pos,
            q,
            w_hat,
            th_all,
            zeta,
            zeta_set,
            active,
            stop_index,
            non_finite,
            max_abs,
            final,
            last_bad_l,
            final_l,
            saturated,
            rec_slot,
            rec,
        )


@njit(cache=True, error_model="numpy", parallel=True)
def run_segment_parallel(
    k0, k1, K, lengths, dl, sampled, has_obs, ctrl,
    kappa_true, gains, u_max, sb_max, sg_max, c_min,
    gam, lam, P, kmin, kmax,
    H, Ad, by, bphi, Ad_last, by_last, bphi_last, use_last,
    noise, noise_d0, settle_x_tol, settle_angle_tol, sat_rel,
    R, pos, q, w_hat, th_all, zeta, zeta_set,
    active, stop_index, non_finite,
    max_abs, final, last_bad_l, final_l, saturated,
    rec_slot, rec,
):  # fmt: skip
    """run_segment with the runs spread over numba's threads (prange); same numbers."""
    for i in prange(kappa_true.shape[0]):
        _run_one(
            i,
            k0,
            k1,
            K,
            lengths,
            dl,
            sampled,
            has_obs,
            ctrl,
            kappa_true,
            gains,
            u_max,
            sb_max,
            sg_max,
            c_min,
            gam,
            lam,
            P,
            kmin,
            kmax,
            H,
            Ad,
            by,
            bphi,
            Ad_last,
            by_last,
            bphi_last,
            use_last,
            noise,
            noise_d0,
            settle_x_tol,
            settle_angle_tol,
            sat_rel,
            R,
            pos,
            q,
            w_hat,
            th_all,
            zeta,
            zeta_set,
            active,
            stop_index,
            non_finite,
            max_abs,
            final,
            last_bad_l,
            final_l,
            saturated,
            rec_slot,
            rec,
        )
