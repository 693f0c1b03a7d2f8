"""The batch kernel: every step of many runs in compiled code (homogeneous tissue).

Why compiled: a control step is ~100 small operations (RK4 is four evaluations of the
closed loop), so a Python loop over steps pays interpreter overhead on each whatever
the batch size. Here the runs are the outer loop and each run's steps run as scalar
code calling the equations of :mod:`needlesim.core`, with no allocation per step.
Run i is computed from its own inputs only, so its numbers are bit-identical alone,
in any batch, and on any number of threads.

The kernel composes the parts it knows by their codes (``kernel_code`` of an
estimator or controller); :func:`needlesim.simulate` uses it when the parts of a
batch have one: whole in homogeneous tissue, one step per call (the environment
queried in between, :func:`needlesim.loop.drivers.run_kernel_per_step`) in a scene;
the per-step driver otherwise.
"""

from __future__ import annotations

import math
import types

import numpy as np

from .. import _compiled, core
from .._jit import jit as njit
from .._jit import prange
from .columns import INDEX

EST_NONE, EST_HGO = 0, 1
CTRL_NONE, CTRL_KC, CTRL_ADAPTIVE = 0, 1, 2
NX = 13  # the continuous closed loop's state: q (6), w_hat (3), th, zeta (3)
#: Error-controlled steps (accepted or not; dopri5 or rodas4) a run may take: a stiff
#: setting for dopri5 (e.g. observer eps 1e-6 m, error poles at -1e6 1/m), or a tolerance
#: below what double precision gives (rodas4 at eps 1e-6 m, atol 1e-10), would otherwise
#: crawl on for minutes or hours; the run stops there instead, with its rows so far
#: ("integration_stalled"). Measured: the paper case takes 394 dopri5 steps; eps 1e-4 m
#: over 4 m 19,427 dopri5 or 2,788 rodas4 steps.
DP_MAX_STEPS = 1_000_000

# Dormand-Prince 5(4) (Dormand & Prince 1980; Hairer, Norsett & Wanner, Solving Ordinary
# Differential Equations I, sec. II.5): 7 stages, the last one (FSAL) the rates at the
# step's end. Error estimate E = b5 - b4; dense output of order 4 (Shampine 1986), the
# coefficients scipy's RK45 uses (scipy/integrate/_ivp/rk.py).
# (The nodes c_i = 0, 1/5, 3/10, 4/5, 8/9, 1, 1 are not needed: the loop is autonomous
# in l once kappa is held.)
DP_A = np.zeros((7, 6))
DP_A[1, :1] = [1 / 5]
DP_A[2, :2] = [3 / 40, 9 / 40]
DP_A[3, :3] = [44 / 45, -56 / 15, 32 / 9]
DP_A[4, :4] = [19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729]
DP_A[5, :5] = [9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656]
DP_A[6, :6] = [35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84]
DP_E = np.array([71 / 57600, 0.0, -71 / 16695, 71 / 1920, -17253 / 339200, 22 / 525, -1 / 40])
DP_P = np.array([
    [1.0, -8048581381 / 2820520608, 8663915743 / 2820520608, -12715105075 / 11282082432],
    [0.0, 0.0, 0.0, 0.0],
    [0.0, 131558114200 / 32700410799, -68118460800 / 10900136933, 87487479700 / 32700410799],
    [0.0, -1754552775 / 470086768, 14199869525 / 1410260304, -10690763975 / 1880347072],
    [0.0, 127303824393 / 49829197408, -318862633887 / 49829197408, 701980252875 / 199316789632],
    [0.0, -282668133 / 205662961, 2019193451 / 616988883, -1453857185 / 822651844],
    [0.0, 40617522 / 29380423, -110615467 / 29380423, 69997945 / 29380423],
])  # fmt: skip

#: The continuous mode's integrators (the kernel's ``integ`` argument).
INT_RK4, INT_DOPRI5, INT_RODAS4 = 0, 1, 2
INTEGRATORS = {"rk4": INT_RK4, "dopri5": INT_DOPRI5, "rodas4": INT_RODAS4}

# Rodas4 (Hairer & Wanner, Solving Ordinary Differential Equations II, sec. IV.7, and
# their rodas.f): 6 stages, order 4 with an embedded order 3, L-stable and stiffly
# accurate, for a loop whose high-gain observer is stiff (error poles ~ a / eps). In
# the form that needs no matrix product: M = I / (gamma h) - J (J the rates' Jacobian at
# the step's start), stage s solves M k_s = f(y + sum_m A[s, m] k_m) + sum_m C[s, m]
# k_m / h; the new y is y + sum_m A[5, m] k_m + k_6, and k_6 is the error estimate.
# Dense output of order 3: y(t) = y0 (1 - t) + t (y1 + (1 - t) (c3 + t c4)), c3 and c4
# the rows of ROS_D times k_1..5. (Autonomous: the loop does not depend on l itself.)
ROS_GAMMA = 0.25
ROS_A = np.zeros((6, 5))
ROS_A[1, :1] = [1.544]
ROS_A[2, :2] = [0.9466785280815826, 0.2557011698983284]
ROS_A[3, :3] = [3.314825187068521, 2.896124015972201, 0.9986419139977817]
ROS_A[4, :4] = [1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950]
ROS_A[5, :5] = [1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950,
                1.0]  # fmt: skip
ROS_C = np.zeros((6, 5))
ROS_C[1, :1] = [-5.6688]
ROS_C[2, :2] = [-2.430093356833875, -0.2063599157091915]
ROS_C[3, :3] = [-0.1073529058151375, -9.594562251023355, -20.47028614809616]
ROS_C[4, :4] = [7.496443313967647, -10.24680431464352, -33.99990352819905, 11.70890893206160]
ROS_C[5, :5] = [8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136,
                -6.058818238834054]  # fmt: skip
ROS_D = np.array([
    [10.12623508344586, -7.487995877610167, -34.80091861555747, -7.992771707568823,
     1.025137723295662],
    [-0.6762803392801253, 6.087714651680015, 16.43084320892478, 24.76722511418386,
     -6.594389125716872],
])  # fmt: skip
#: The Jacobian by one-sided differences, step ROS_FD max(|y_j|, ROS_FD_FLOOR) in
#: component j towards 0 (sqrt of the double epsilon; the floor keeps the step above
#: rounding for the components that start at 0; towards 0, so that a beta within ~2e-8
#: of pi/2 is not stepped across cos(beta) = 0), except for the observer's gain terms
#: H (y - w_hat_1), whose entries (+-H, up to a3 / eps^3 ~ 1e12) are put in exactly:
#: differenced, their rounding alone (eps |f| / step) held Rodas4 to ~5x more steps on
#: the stiff case.
ROS_FD, ROS_FD_FLOOR = 1.4901161193847656e-08, 1e-5
#: Rows of a run's scratch space ``work`` (W_ROWS, NX): RK4's stages (0..3), the
#: state and two temporaries, and for Rodas4 two rate rows (the Jacobian's differences;
#: a Rodas4 attempt reuses them for its core's indices and a solve's vector), the
#: pivots, J and the LU factors.
W_SV, W_TMP, W_YNEW, W_F0, W_F1, W_PIV, W_J = 4, 5, 6, 7, 8, 9, 10
W_LU = W_J + NX
W_ROWS = W_LU + NX

_C_STEP, _C_L, _C_X, _C_Y, _C_Z = (INDEX[k] for k in ("step", "l", "x", "y", "z"))
_C_ALPHA, _C_BETA, _C_GAMMA, _C_U = (INDEX[k] for k in ("alpha", "beta", "gamma", "u"))
_C_KAPPA, _C_KHAT, _C_XHAT = (INDEX[k] for k in ("kappa", "kappa_hat", "x_hat"))
_C_BHAT, _C_GHAT, _C_W, _C_Z1 = (INDEX[k] for k in ("beta_hat", "gamma_hat", "w_hat_1", "zeta_1"))
#: The recorded rows hold sin(beta^) and sin(gamma^) in the beta_hat and gamma_hat
#: columns and their cosines in two more rows (REC_ROWS in all): the driver turns them
#: into the angles after each segment, vectorised (:func:`needlesim.control.angle`,
#: ~2 ns a value; atan2 here, twice a row, was ~15 % of a recorded run).
_C_CBH, _C_CGH = len(INDEX), len(INDEX) + 1
REC_ROWS = len(INDEX) + 2

_HALF_PI = math.pi / 2  # cos(b) > 0 exactly where |b| <= _HALF_PI, for doubles b

_jit = njit(cache=True, error_model="numpy")
#: Reference counting. numba increfs and decrefs (atomically) every array a function
#: receives or takes out of a bundle; at ~20 arrays per output row that was ~45 % of
#: the kernel's time (perf). So the small helpers are inlined at numba's IR level
#: (``_jit_inline``), and the functions of the step loop are compiled without numba's
#: runtime (``_jit_borrowed``: numba's ``_nrt=False``), which they need for nothing: they
#: allocate no array (their caller passes the scratch space) and only borrow views of
#: arrays their caller holds for the whole call.
_jit_inline = njit(cache=True, error_model="numpy", inline="always")
_jit_borrowed = njit(cache=True, error_model="numpy", _nrt=False)


# A run's constants as one tuple of floats, built once per run (_consts): passing the
# Params bundle (a tuple of arrays) into the per-evaluation functions increfs and
# decrefs its arrays at every call, which cost more than the maths.
(C_G0, C_G1, C_G2, C_CMIN, C_UMAX, C_SBMAX, C_SGMAX, C_H0, C_H1, C_H2, C_GAM, C_L0,
 C_L1, C_L2, C_P10, C_P11, C_P12, C_P20, C_P21, C_P22, C_KMIN, C_KMAX, C_RTOL,
 C_ATOL) = range(24)  # fmt: skip
assert (C_H0, C_H2) == (7, 9)  # _ros_jacobian slices the gains out by these (literal) indices


@_jit
def _consts(P, i):
    """Run i's constants of the continuous closed loop (see the C_ indices)."""
    g, H, lam, Pm = P.gains[i], P.H[i], P.lam[i], P.P[i]
    return (g[0], g[1], g[2], P.c_min[i], P.u_max[i], P.sb_max[i], P.sg_max[i], H[0], H[1],
            H[2], P.gam[i], lam[0], lam[1], lam[2], Pm[1, 0], Pm[1, 1], Pm[1, 2], Pm[2, 0],
            Pm[2, 1], Pm[2, 2], P.kmin[i], P.kmax[i], P.rtol[i], P.atol[i])  # fmt: skip


@_jit
def estimate_trig(est, w0, w1, w2, th, sb_max, sg_max, y, beta, gamma):
    """The estimate in trigonometric form (x, sin b, cos b, sin g, cos g): the
    high-gain observer's inverse map, or the measured x and the true angles."""
    if est == EST_HGO:
        return core.inverse_map(w0, w1, w2, th, sb_max, sg_max)
    return y, math.sin(beta), math.cos(beta), math.sin(gamma), math.cos(gamma)


@_jit
def command(ctrl, x, sb, cb, sg, cg, th, c):
    """Spin input of a run (constants c): the linearising law, or 0 without a controller."""
    if ctrl == CTRL_NONE:
        return 0.0
    return core.law(x, sb, cb, sg, cg, th, c[C_G0], c[C_G1], c[C_G2], c[C_CMIN], c[C_UMAX])


@_jit_inline
def _closed_loop_rates(s, kap, est, ctrl, c, outs, r):
    """d/dl of the continuous closed loop's state s = (q (6), w_hat (3), th, zeta (3)),
    into row r of outs (a row index, not a view: a view costs an incref and decref)."""
    th = s[9]
    x, sb, cb, sg, cg = estimate_trig(est, s[6], s[7], s[8], th, c[C_SBMAX], c[C_SGMAX],
                                      s[0], s[4], s[5])  # fmt: skip
    u = command(ctrl, x, sb, cb, sg, cg, th, c)
    (outs[r, 0], outs[r, 1], outs[r, 2], outs[r, 3], outs[r, 4],
     outs[r, 5]) = core.euler_rates(s[3], s[4], s[5], kap, u)  # fmt: skip
    if est == EST_HGO:
        outs[r, 6], outs[r, 7], outs[r, 8] = core.hgo_rates(
            s[6], s[7], s[8], s[0], core.phi0(sb, cb, cg, th, u), c[C_H0], c[C_H1], c[C_H2]
        )
    else:
        outs[r, 6] = outs[r, 7] = outs[r, 8] = 0.0
    if ctrl == CTRL_ADAPTIVE:
        outs[r, 9], outs[r, 10], outs[r, 11], outs[r, 12] = core.adapt_s(
            x, sb, cb, sg, cg, th, s[10], s[11], s[12], u, c[C_GAM], c[C_L0], c[C_L1],
            c[C_L2], c[C_P10], c[C_P11], c[C_P12], c[C_P20], c[C_P21], c[C_P22], c[C_KMIN],
            c[C_KMAX],
        )  # fmt: skip
    else:
        outs[r, 9] = outs[r, 10] = outs[r, 11] = outs[r, 12] = 0.0


@_jit_inline
def _pack(q, w, th, z, s):
    """A run's rows of the state (q (6), w_hat (3), th, zeta (3)) into s (13)."""
    for j in range(6):
        s[j] = q[j]
    for j in range(3):
        s[6 + j] = w[j]
        s[10 + j] = z[j]
    s[9] = th


@_jit_inline
def _unpack(s, q, w, z, ctrl, c):
    """s (13) back into the run's rows q, w_hat, zeta; returns th, clipped to its
    projection bounds with the adaptive controller."""
    for j in range(6):
        q[j] = s[j]
    for j in range(3):
        w[j] = s[6 + j]
        z[j] = s[10 + j]
    th = s[9]
    if ctrl == CTRL_ADAPTIVE:
        th = core.clip(th, c[C_KMIN], c[C_KMAX])
    return th


@_jit_inline
def _rk4(q, w, z, th, kap, est, ctrl, c, h, ks, s, tmp):
    """One classical RK4 step of a run's continuous closed loop (kappa held): q (6),
    w (3), z (3) in place (the run's rows of the state); returns the new th."""
    _pack(q, w, th, z, s)
    for st in range(4):
        cs = 0.0 if st == 0 else (h / 2.0 if st < 3 else h)
        for j in range(13):
            tmp[j] = s[j] + cs * ks[st - 1, j] if st else s[j]
        _closed_loop_rates(tmp, kap, est, ctrl, c, ks, st)
    h6 = h / 6.0
    for j in range(13):
        s[j] = s[j] + h6 * (ks[0, j] + 2 * ks[1, j] + 2 * ks[2, j] + ks[3, j])
    return _unpack(s, q, w, z, ctrl, c)


@_jit
def _dp_used(est, ctrl, j) -> bool:
    """Whether state component j is integrated (w_hat only with the high-gain observer,
    th and zeta only with the adaptive controller; the others stay NaN or constant)."""
    if j < 6:
        return True
    if j < 9:
        return est == EST_HGO
    return ctrl == CTRL_ADAPTIVE


@_jit_inline
def _dp_norm(est, ctrl, c, y, ynew, v):
    """RMS over the integrated components of v / (atol + rtol max(|y|, |ynew|))."""
    acc, n = 0.0, 0
    for j in range(NX):
        if _dp_used(est, ctrl, j):
            sc = c[C_ATOL] + c[C_RTOL] * max(abs(y[j]), abs(ynew[j]))
            acc += (v[j] / sc) ** 2
            n += 1
    return math.sqrt(acc / n)


@_jit_borrowed
def _dp_start(i, S, kap, est, ctrl, c, l_end, integ, work):
    """Load run i's state into the integrator, its rates into stage 6 (the next step's
    f(y): dopri5's FSAL stage 0, Rodas4's k_1 right-hand side) and pick the first step
    (Hairer, Norsett & Wanner II.4, for the error estimate's order)."""
    y, kk, ytmp, ftmp = S.dp_y[i], S.dp_k[i], work[W_SV], work[W_TMP]
    _pack(S.q[i], S.w_hat[i], S.th[i], S.zeta[i], y)
    _closed_loop_rates(y, kap, est, ctrl, c, kk, 6)
    d0 = _dp_norm(est, ctrl, c, y, y, y)
    d1 = _dp_norm(est, ctrl, c, y, y, kk[6])
    h0 = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
    for j in range(NX):
        ytmp[j] = y[j] + h0 * kk[6, j]
    _closed_loop_rates(ytmp, kap, est, ctrl, c, kk, 0)  # (row 0 is free until a step)
    for j in range(NX):
        ftmp[j] = (kk[0, j] - kk[6, j]) / h0
    d2 = _dp_norm(est, ctrl, c, y, y, ftmp)
    big = max(d1, d2)
    q = 0.2 if integ == INT_DOPRI5 else 0.25  # 1 / (the estimate's order + 1)
    h1 = max(1e-6, h0 * 1e-3) if big <= 1e-15 else (0.01 / big) ** q
    S.dp_h[i] = min(100.0 * h0, h1, l_end)
    S.dp_l[i] = 0.0
    S.dp_hl[i] = 0.0


@_jit_borrowed
def _dp_advance(i, S, kap, est, ctrl, c, l_to, l_end, integ, work):
    """Integrate run i with dopri5 or Rodas4 steps (``integ``) until its integrator
    reaches l_to (never past l_end), each step's local error within rtol / atol (RMS
    norm over the integrated components). S.dp_y0, dp_k and dp_hl keep the last step for
    the dense output of the rows inside it. Returns False when the step size underflows
    or the run has taken DP_MAX_STEPS steps.

    The law is not smooth everywhere (the saturation of |u|, the clamps of the
    estimated angles, the projection of kappa_hat): at such a point the local error is
    of low order and the controller shrinks the step until it meets the tolerance,
    then grows it again - the switch is not located, the tolerance is met across it."""
    y, y0, kk = S.dp_y[i], S.dp_y0[i], S.dp_k[i]
    ytmp, ynew, err_v = work[W_SV], work[W_YNEW], work[W_TMP]
    dp_l, dp_h, dp_n, dp_hl = S.dp_l, S.dp_h, S.dp_n, S.dp_hl
    rodas = integ == INT_RODAS4
    q, fmax = (0.25, 5.0) if rodas else (0.2, 10.0)  # 1 / (estimate's order + 1), growth
    stepped = False
    while dp_l[i] < l_to - 1e-12 * max(1.0, l_to):
        l0 = dp_l[i]
        if rodas:  # the Jacobian at the step's start, for every attempt, and f(y)
            _ros_jacobian(y, kap, est, ctrl, c, work, kk)
        else:
            for j in range(NX):
                kk[0, j] = kk[6, j]  # FSAL: the last step's end rates
        h = min(dp_h[i], l_end - l0)
        rejected = False
        while True:
            dp_n[i] += 1.0
            if h <= 1e-14 * max(1.0, l0) or dp_n[i] > DP_MAX_STEPS:
                return False
            if rodas:
                ok = _ros_try(y, kk, h, kap, est, ctrl, c, work)
            else:
                ok = True
                _dp_try(y, kk, h, kap, est, ctrl, c, ytmp, ynew, err_v)
            err = _dp_norm(est, ctrl, c, y, ynew, err_v) if ok else math.inf
            if err <= 1.0:
                break
            h *= max(0.2, 0.9 * err**-q) if ok else 0.25  # (a singular M: a smaller h)
            rejected = True
        grow = fmax if err == 0.0 else min(fmax, 0.9 * err**-q)
        dp_h[i] = h * (min(1.0, grow) if rejected else grow)
        for j in range(NX):
            y0[j] = y[j]
            y[j] = ynew[j]
        if ctrl == CTRL_ADAPTIVE:
            y[9] = core.clip(y[9], c[C_KMIN], c[C_KMAX])
        dp_l[i] = l0 + h if l0 + h < l_end else l_end
        dp_hl[i] = h
        stepped = True
    if stepped:  # the rows inside the last step are read from its dense output
        if rodas:
            _ros_dense_coefficients(y0, y, kk, dp_hl[i])
        else:
            _dp_dense_coefficients(kk)
    return True


@_jit_inline
def _dp_try(y, kk, h, kap, est, ctrl, c, ytmp, ynew, err_v):
    """One Dormand-Prince 5(4) attempt of length h from y (stage 0 in kk[0]): the
    stages into kk, the 5th-order solution into ynew and its error estimate into err_v."""
    for st in range(1, 7):
        for j in range(NX):
            acc = 0.0
            for m in range(st):
                acc += DP_A[st, m] * kk[m, j]
            ytmp[j] = y[j] + h * acc
        _closed_loop_rates(ytmp, kap, est, ctrl, c, kk, st)
    for j in range(NX):
        ynew[j] = ytmp[j]  # stage 6 is at the 5th-order solution (row 6 of A = b)
        e = 0.0
        for m in range(7):
            e += DP_E[m] * kk[m, j]
        err_v[j] = h * e


@_jit_borrowed
def _ros_jacobian(y, kap, est, ctrl, c, work, kk):
    """The closed loop's Jacobian at y into work[W_J:W_J + NX] (row: rate, column:
    component): forward differences of the rates without the observer's gain terms, whose
    exact entries are added (see ROS_FD). The columns of y and z are zero (no rate
    depends on the tip's y or z), as are those of components not integrated. With the
    high-gain observer the estimate, the law and the adaptation do not read the true
    pose, so the columns of x (only the gain terms) and of the angles (the plant's
    :func:`needlesim.core.euler_rates_jacobian`) are exact and not differenced.

    Also f(y) into kk[6] (the step's k_1 right-hand side), from the differences' base
    evaluation: :func:`needlesim.core.hgo_rates` adds the gain terms H (x - w_hat_1) to
    the base's observer rates (w + 0 (x - w_hat_1) is w), so the same bits as evaluating
    the rates again."""
    c0 = c[:7] + (0.0, 0.0, 0.0) + c[10:]  # the constants with H = 0 (C_H0..C_H2)
    J = work[W_J : W_J + NX]
    hgo = est == EST_HGO
    _closed_loop_rates(y, kap, est, ctrl, c0, work, W_F0)
    for r in range(NX):
        kk[6, r] = work[W_F0, r]
    if hgo:  # the base's (w_hat_2, w_hat_3, phi0) with the gain terms: core.hgo_rates
        kk[6, 6], kk[6, 7], kk[6, 8] = core.hgo_rates(
            y[6], work[W_F0, 6], work[W_F0, 7], y[0], work[W_F0, 8], c[C_H0], c[C_H1], c[C_H2]
        )
    for j in range(NX):
        for r in range(NX):
            J[r, j] = 0.0
    if hgo:
        rows = core.euler_rates_jacobian(y[3], y[4], y[5], kap)
        for r in range(6):
            J[r, 3], J[r, 4], J[r, 5] = rows[r]
    for j in range(NX):
        if j == 1 or j == 2 or not _dp_used(est, ctrl, j) or (hgo and j < 6):
            continue
        yj = y[j]
        d = ROS_FD * max(abs(yj), ROS_FD_FLOOR)
        y[j] = yj - d if yj > 0.0 else yj + d  # towards 0: never across beta = +-pi/2
        d = y[j] - yj  # the step as represented
        _closed_loop_rates(y, kap, est, ctrl, c0, work, W_F1)
        y[j] = yj
        for r in range(NX):
            J[r, j] = (work[W_F1, r] - work[W_F0, r]) / d
    if hgo:  # w_hat' = ... + H (x - w_hat_1)
        for r in range(3):
            J[6 + r, 0] += c[C_H0 + r]
            J[6 + r, 6] -= c[C_H0 + r]


#: The closed loop's passive components: alpha (3), then y (1) and z (2). No rate
#: depends on y or z, and only y' and z' on alpha (tests/test_integrator.py checks it on
#: the kernel's rates), so M = I / (gamma h) - J is block triangular: Rodas4 factorises
#: the core (the other, integrated, components: at most 10 x 10 instead of 13 x 13) and
#: gets the passive ones by substitution, exactly.
ROS_PASSIVE = (3, 1, 2)


@_jit_borrowed
def _ros_try(y, kk, h, kap, est, ctrl, c, work):
    """One Rodas4 attempt of length h from y (f(y) in kk[6], the Jacobian in work): the
    stages k_1..k_6 into kk[0..5], the solution into work[W_YNEW], its error estimate
    (k_6) into work[W_TMP]. False if M = I / (gamma h) - J is singular."""
    J, LU, piv, core_j = work[W_J : W_J + NX], work[W_LU : W_LU + NX], work[W_PIV], work[W_F0]
    ytmp, ynew, err_v, v = work[W_SV], work[W_YNEW], work[W_TMP], work[W_F1]
    g, hinv = 1.0 / (ROS_GAMMA * h), 1.0 / h
    m = 0  # the core's components (core_j[:m], as floats)
    for j in range(NX):
        if j != 1 and j != 2 and j != 3 and _dp_used(est, ctrl, j):
            core_j[m] = j
            m += 1
    for a in range(m):
        ra = int(core_j[a])
        for b in range(m):
            LU[a, b] = -J[ra, int(core_j[b])]
        LU[a, a] += g
    if not _lu_factor(LU, piv, m):
        return False
    for j in range(NX):
        kk[0, j] = kk[6, j]
    _ros_solve(J, LU, piv, core_j, m, g, kk, 0, v)
    for st in range(1, 6):
        for j in range(NX):
            acc = y[j]
            for mm in range(st):
                acc += ROS_A[st, mm] * kk[mm, j]
            ytmp[j] = acc
        _closed_loop_rates(ytmp, kap, est, ctrl, c, kk, st)
        for j in range(NX):
            acc = 0.0
            for mm in range(st):
                acc += ROS_C[st, mm] * kk[mm, j]
            kk[st, j] += acc * hinv
        _ros_solve(J, LU, piv, core_j, m, g, kk, st, v)
    for j in range(NX):  # ytmp is stage 6's argument, y + sum_m A[5, m] k_m
        ynew[j] = ytmp[j] + kk[5, j]
        err_v[j] = kk[5, j]
    return True


@_jit_inline
def _ros_solve(J, LU, piv, core_j, m, g, b, r0, v):
    """Solve M k = b[r0] in place: the core by its LU (v: scratch), then the passive
    components (ROS_PASSIVE, in order) by substitution, k_p = (b_p + sum_j J[p, j] k_j) / g
    over the components already solved."""
    for a in range(m):
        v[a] = b[r0, int(core_j[a])]
    _lu_solve(LU, piv, v, m)
    for a in range(m):
        b[r0, int(core_j[a])] = v[a]
    for n, p in enumerate(ROS_PASSIVE):
        acc = b[r0, p]
        for a in range(m):
            acc += J[p, int(core_j[a])] * v[a]
        for q in range(n):  # the passive ones before p (alpha for y and z)
            acc += J[p, ROS_PASSIVE[q]] * b[r0, ROS_PASSIVE[q]]
        b[r0, p] = acc / g


@_jit_inline
def _lu_factor(a, piv, m) -> bool:
    """LU factorisation in place of a[:m, :m] with partial pivoting (Doolittle; row k
    swapped with piv[k]); the diagonal keeps U's reciprocals (a solve multiplies: a
    division's latency, ~15 cycles, in a chain of 10 per solve, was the step's largest
    cost). False if it is singular."""
    for k in range(m):
        p, big = k, abs(a[k, k])
        for r in range(k + 1, m):
            if abs(a[r, k]) > big:
                p, big = r, abs(a[r, k])
        piv[k] = p
        if p != k:
            for j in range(m):
                a[k, j], a[p, j] = a[p, j], a[k, j]
        if a[k, k] == 0.0:
            return False
        inv = 1.0 / a[k, k]
        a[k, k] = inv
        for r in range(k + 1, m):
            f = a[r, k] * inv
            a[r, k] = f
            if f != 0.0:
                for j in range(k + 1, m):
                    a[r, j] -= f * a[k, j]
    return True


@_jit_inline
def _lu_solve(a, piv, v, m):
    """Solve (factorised by :func:`_lu_factor`) a[:m, :m] x = v[:m] in place."""
    for k in range(m):
        p = int(piv[k])
        if p != k:
            v[k], v[p] = v[p], v[k]
    for r in range(m):
        acc = v[r]
        for j in range(r):
            acc -= a[r, j] * v[j]
        v[r] = acc
    for r in range(m - 1, -1, -1):
        acc = v[r]
        for j in range(r + 1, m):
            acc -= a[r, j] * v[j]
        v[r] = acc * a[r, r]


@_jit
def _ros_dense_coefficients(y0, y1, kk, h):
    """Rodas4's dense output written as dopri5's (rows 0..3 of kk, read by
    :func:`_dp_state_at`): y0 (1 - t) + t (y1 + (1 - t) (c3 + t c4)) = y0 + h t (Q0 +
    Q1 t + Q2 t^2) with Q0 = (y1 - y0 + c3) / h, Q1 = (c4 - c3) / h, Q2 = -c4 / h."""
    for j in range(NX):
        c3 = c4 = 0.0
        for m in range(5):
            c3 += ROS_D[0, m] * kk[m, j]
            c4 += ROS_D[1, m] * kk[m, j]
        kk[0, j] = (y1[j] - y0[j] + c3) / h
        kk[1, j] = (c4 - c3) / h
        kk[2, j] = -c4 / h
        kk[3, j] = 0.0


@_jit
def _dp_dense_coefficients(kk):
    """Replace rows 0..3 of an accepted step's stages kk (7, 13) by the coefficients of
    its dense output, Q[r] = sum_m kk[m] P[m, r] (once per step, not per output row).
    Row 6, the step's end rates, stays: the next step starts from it (FSAL)."""
    for j in range(NX):
        q0 = q1 = q2 = q3 = 0.0
        for m in range(7):
            km = kk[m, j]
            q0 += km * DP_P[m, 0]
            q1 += km * DP_P[m, 1]
            q2 += km * DP_P[m, 2]
            q3 += km * DP_P[m, 3]
        kk[0, j], kk[1, j], kk[2, j], kk[3, j] = q0, q1, q2, q3


@_jit_inline
def _dp_state_at(y, y0, kk, l_end, hl, l, out):
    """A run's continuous state at l: the integrator's own y at its end l_end, else the
    dense output (order 4) of the last step (start y0, length hl, coefficients in rows
    0..3 of kk: :func:`_dp_dense_coefficients`), which covers l."""
    if hl == 0.0 or abs(l - l_end) <= 1e-12 * max(1.0, l):
        for j in range(NX):
            out[j] = y[j]
        return
    t = (l - (l_end - hl)) / hl
    for j in range(NX):  # y0 + hl (Q0 t + Q1 t^2 + Q2 t^3 + Q3 t^4), by Horner
        out[j] = y0[j] + hl * t * (kk[0, j] + t * (kk[1, j] + t * (kk[2, j] + t * kk[3, j])))


@_jit_borrowed
def _run_one(i, k0, k1, K, lengths, sampled, integ, est, ctrl, use_last, measured, noise,
             noise_d0, P, S, M, active, stop_index, non_finite, rec_slot, rec,
             work):  # fmt: skip
    """Run i through control steps k0 .. k1-1 (see :func:`run_segment`); ``work``
    (W_ROWS, NX) is its scratch space (stages, state, temporaries, Rodas4's matrices).
    Everything the step loop reads is taken out of the bundles before it."""
    if not active[i]:
        return
    ks, sv, tmp = work[0:4], work[W_SV], work[W_TMP]
    adaptive = not sampled and integ != INT_RK4  # error-controlled, rows by dense output
    kap = P.kappa[i]
    c = _consts(P, i)
    sb_max, sg_max = P.sb_max[i], P.sg_max[i]
    x_tol, angle_tol, u_sat = P.settle_x_tol[i], P.settle_angle_tol[i], P.u_sat[i]
    gam, lam, Pm, kmin, kmax = P.gam[i], P.lam[i], P.P[i], P.kmin[i], P.kmax[i]
    Ad, by, bphi = P.Ad[i], P.by[i], P.bphi[i]
    Ad_l, by_l, bphi_l = P.Ad_last[i], P.by_last[i], P.bphi_last[i]
    slot = rec_slot[i]
    q_i, w, zeta = S.q[i], S.w_hat[i], S.zeta[i]  # this run's rows of the state
    quat, pos, th_all = S.quat[i], S.pos[i], S.th
    dy, dy0, dk = S.dp_y[i], S.dp_y0[i], S.dp_k[i]
    dp_l, dp_hl, dp_n = S.dp_l, S.dp_hl, S.dp_n
    max_abs, final, last_bad_l, final_l = M.max_abs, M.final, M.last_bad_l, M.final_l
    saturated, sumsq = M.saturated, M.sumsq
    for k in range(k0, k1):
        l = lengths[k]
        th = th_all[i]
        if sampled:
            qw, qx, qy, qz = quat[0], quat[1], quat[2], quat[3]
            x, y, z = pos[0], pos[1], pos[2]
            alpha, beta, gamma = core.euler_from_quat(qw, qx, qy, qz)
        else:  # RK4 integrates the angles unwrapped; report them on (-pi, pi]
            if adaptive and k > 0:  # the row's state: the integrator's, or its dense output
                _dp_state_at(dy, dy0, dk, dp_l[i], dp_hl[i], l, sv)
                th = _unpack(sv, q_i, w, zeta, ctrl, c)
                th_all[i] = th
            for j in range(3, 6):
                q_i[j] = core.wrap(q_i[j])
            x, y, z = q_i[0], q_i[1], q_i[2]
            beta, gamma = q_i[4], q_i[5]
            # alpha as the sampled mode reads it off R, atan2(sin a cos b, cos a cos b):
            # the wrapped alpha itself while cos b > 0 (|b| <= pi/2 in doubles), which
            # saves an atan2 and a sincos per row
            alpha = q_i[3]
            if not abs(beta) <= _HALF_PI:
                cbq = math.cos(beta)
                alpha = math.atan2(math.sin(alpha) * cbq, math.cos(alpha) * cbq)
        # Step k's measurement is draw k + 1 of the run's noise stream added to the true
        # x, or (``measured``) that column holds the measured x itself (e.g. imaging's).
        ymeas = noise[i, k + 1 - noise_d0] if measured else x + noise[i, k + 1 - noise_d0]
        xh, sbh, cbh, sgh, cgh = estimate_trig(est, w[0], w[1], w[2], th, sb_max, sg_max,
                                               ymeas, beta, gamma)  # fmt: skip
        if k == 0 and ctrl == CTRL_ADAPTIVE:  # e(0) = 0
            zeta[0], zeta[1], zeta[2] = core.w_map(xh, sbh, cbh, sgh, th)
        if k == 0 and adaptive:
            _dp_start(i, S, kap, est, ctrl, c, lengths[K], integ, work)
        u = command(ctrl, xh, sbh, cbh, sgh, cgh, th, c)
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
            rec[_C_BHAT, slot, k] = sbh  # (angles: see REC_ROWS)
            rec[_C_CBH, slot, k] = cbh
            rec[_C_GHAT, slot, k] = sgh
            rec[_C_CGH, slot, k] = cgh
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
        core.summarise(i, l, x, beta, gamma, th, u, h, x_tol, angle_tol, u_sat, max_abs,
                       final, last_bad_l, final_l, saturated, sumsq)  # fmt: skip
        if not finite:
            non_finite[i] = True
            stop_index[i] = k
            active[i] = False
            return
        if k == K:
            return
        # ---- advance over [l, l + h] with u held -------------------------------
        if sampled:
            quat[0], quat[1], quat[2], quat[3], pos[0], pos[1], pos[2] = core.se3_step(
                qw, qx, qy, qz, x, y, z, kap, u, h)  # fmt: skip
            if est == EST_HGO:
                last = use_last and k == K - 1
                core.hgo_zoh(w, ymeas, core.phi0(sbh, cbh, cgh, th, u), Ad_l if last else Ad,
                             by_l if last else by, bphi_l if last else bphi)  # fmt: skip
            if ctrl == CTRL_ADAPTIVE:
                th_all[i] = core.adaptive_step(xh, sbh, cbh, sgh, cgh, th, zeta, u, gam, lam,
                                               Pm, kmin, kmax, h)  # fmt: skip
        elif adaptive:
            l1 = lengths[k + 1]
            if dp_l[i] < l1 - 1e-12 * max(1.0, l1) and not _dp_advance(
                    i, S, kap, est, ctrl, c, l1, lengths[K], integ, work):  # fmt: skip
                dp_n[i] = -1.0  # stalled: the run stops at this (finished) row
                stop_index[i] = k
                active[i] = False
                return
        else:
            th_all[i] = _rk4(q_i, w, zeta, th_all[i], kap, est, ctrl, c, h, ks, sv, tmp)


def closed_loop_rates(scenario, state) -> np.ndarray:
    """d/dl of a scenario's continuous closed loop at ``state`` = (x, y, z, alpha, beta,
    gamma, w_hat (3), th, zeta (3)): the kernel's own equations, for analysis (e.g. a
    numerical Jacobian). The true kappa is needle.kappa."""
    from ..registry import CONTROLLERS, ESTIMATORS
    from .batch import Batch

    b = Batch.from_scenarios([scenario])
    est = ESTIMATORS[b.observer].kernel_code
    ctrl = CONTROLLERS[b.controller].kernel_code
    out = np.empty((1, NX))
    c = _consts(b.params, 0)
    _closed_loop_rates(np.asarray(state, float), b.params.kappa[0], est, ctrl, c, out, 0)
    return out[0]


def _segment(k0, k1, K, lengths, sampled, integ, est, ctrl, use_last, measured, noise,
             noise_d0, P, S, M, active, stop_index, non_finite, rec_slot, rec):  # fmt: skip
    """Advance every active run through control steps k0 .. k1-1, state in place.

    noise[i, d - noise_d0] is run i's x noise of draw d (draw k + 1 at step k), or with
    ``measured`` its measured x itself (sampled mode: an environment's sensor, one step
    per call). A run ends at row K, recorded and summarised with no next step (a K
    short of the grid's last row stops it there). rec_slot[i] >= 0 selects run i's rows
    in rec (REC_ROWS, recorded runs, the grid's rows); integ is the continuous mode's
    integrator (INT_RK4, INT_DOPRI5, INT_RODAS4).
    """
    for i in prange(active.shape[0]):
        work = np.empty((W_ROWS, NX))
        _run_one(i, k0, k1, K, lengths, sampled, integ, est, ctrl, use_last, measured, noise,
                 noise_d0, P, S, M, active, stop_index, non_finite, rec_slot, rec,
                 work)  # fmt: skip


def _twin(fn, name: str):
    """The same function under another name: numba's on-disk cache is keyed by the
    qualified name, so the serial and the parallel compilation of one body never mix."""
    twin = types.FunctionType(fn.__code__, fn.__globals__, name, fn.__defaults__, fn.__closure__)
    twin.__qualname__ = name
    twin.__doc__ = fn.__doc__
    return twin


#: One body compiled twice: serial (prange is range) and over numba's threads, at the
#: same speed per step on one thread (benchmarks/kernel_limit.py). The parallel build
#: starts numba's threading layer, which breaks a later fork (OpenMP layer) or
#: concurrent calls from several Python threads (workqueue layer): so it serves only an
#: explicit ``threads > 1``.
run_segment = _jit(_twin(_segment, "run_segment"))
run_segment_parallel = njit(cache=True, error_model="numpy", parallel=True)(
    _twin(_segment, "run_segment_parallel")
)


def serial_segment(args):
    """The serial run_segment for these arguments: the ahead-of-time build where it is
    current and compiled for their types, else numba's JIT build
    (:func:`needlesim._compiled.compiled`)."""
    return _compiled.compiled("run_segment", run_segment, args)
