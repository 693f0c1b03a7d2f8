"""The batch kernel: every step of many runs in compiled code, composed of its parts.

Why compiled: a control step is ~100 small operations (RK4 is four evaluations of the
closed loop), so a Python loop over steps pays interpreter overhead on each whatever
the batch size. Here the runs are the outer loop and each run's steps run as scalar
code calling the equations of :mod:`needlesim.core`, with no allocation per step.
Run i is computed from its own inputs only, so its numbers are bit-identical alone,
in any batch, and on any number of threads.

This module is the kernel's text, not a kernel: it names no estimator or controller.
It calls an estimator's and a controller's compiled functions (``est_*``, ``ctrl_*``:
:class:`needlesim.estimators.base.EstimatorKernel`,
:class:`needlesim.controllers.base.ControllerKernel`) and reads the state layout they
make (NX, the offsets O_E, O_C, O_Z) from its globals. :mod:`needlesim.loop.compose`
writes a copy of it per combination of parts, sets those globals to the parts', and
numba compiles that (and caches it, a file per combination), so every call is
resolved, inlined and specialised at compile time, as hand-written code would be.

The step order: the measurement of step k, the estimator (its start at k = 0), the
controller's start and law, the row recorded and summarised, then the plant, the
estimator and the controller over [l_k, l_k+1] with u held (the sampled mode), or the
continuous closed loop's state q (6) | the estimator's (EST_NX) | th (when the
controller adapts it) | the controller's other states (CTRL_NX) integrated by RK4,
dopri5 or Rodas4 (:mod:`needlesim.loop.integrators`).
"""

from __future__ import annotations

import math
import types

import numpy as np

from .. import core
from .._jit import jit as njit
from .._jit import prange
from .columns import INDEX
from .integrators import (
    DP_A,
    DP_E,
    DP_MAX_STEPS,
    INT_DOPRI5,
    INT_RK4,
    INT_RODAS4,
    ROS_A,
    ROS_C,
    ROS_FD,
    ROS_FD_FLOOR,
    ROS_GAMMA,
    dp_dense_coefficients,
    dp_state_at,
    lu_factor,
    lu_solve,
    ros_dense_coefficients,
)

# ---- the combination: set by needlesim.loop.compose in each composed copy ------------
#: The continuous state's size and where the parts' states start in it: the
#: estimator's at O_E, th at O_C when the controller adapts it, its other states at O_Z.
NX, O_E, O_C, O_Z = 6, 6, 6, 6
EST_NX, CTRL_NX = 0, 0
CTRL_ADAPTS = EST_OUTPUT_FEEDBACK = False
#: The recorded columns of the parts' states, and the part columns no part here has.
EST_COLS = CTRL_COLS = NAN_COLS = np.zeros(0, np.int64)
est_consts = est_start = est_estimate = est_rates = est_sampled = None
est_no_gain = est_gain_rates = est_gain_jacobian = None
ctrl_consts = ctrl_law = ctrl_start = ctrl_rates = ctrl_sampled = ctrl_project = None

#: Rows of a run's scratch space ``work`` (w_rows(NX), NX): RK4's stages (0..3), the
#: state and two temporaries, and for Rodas4 two rate rows (the Jacobian's differences;
#: a Rodas4 attempt reuses them for its core's indices and a solve's vector), the
#: pivots, J and the LU factors.
W_SV, W_TMP, W_YNEW, W_F0, W_F1, W_PIV, W_J = 4, 5, 6, 7, 8, 9, 10


def w_rows(nx: int) -> int:
    """Rows of the scratch space for a state of nx components."""
    return W_J + 2 * nx


_C_STEP, _C_L, _C_X, _C_Y, _C_Z = (INDEX[k] for k in ("step", "l", "x", "y", "z"))
_C_ALPHA, _C_BETA, _C_GAMMA, _C_U = (INDEX[k] for k in ("alpha", "beta", "gamma", "u"))
_C_KAPPA, _C_KHAT, _C_XHAT = (INDEX[k] for k in ("kappa", "kappa_hat", "x_hat"))
_C_BHAT, _C_GHAT = INDEX["beta_hat"], INDEX["gamma_hat"]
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


@_jit_inline
def _closed_loop_rates(s, kap, th0, ce, cc, outs, r):
    """d/dl of the continuous closed loop's state s (see the module's docstring) into
    row r of outs (a row index, not a view: a view costs an incref and decref); th0 is
    the curvature value when the controller holds it."""
    th = s[O_C] if CTRL_ADAPTS else th0
    x, sb, cb, sg, cg = est_estimate(s, O_E, th, ce, s[0], s[4], s[5])
    u = ctrl_law(x, sb, cb, sg, cg, th, cc)
    (outs[r, 0], outs[r, 1], outs[r, 2], outs[r, 3], outs[r, 4],
     outs[r, 5]) = core.euler_rates(s[3], s[4], s[5], kap, u)  # fmt: skip
    est_rates(s, O_E, s[0], sb, cb, cg, th, u, ce, outs, r)
    ctrl_rates(s, O_C, x, sb, cb, sg, cg, th, u, cc, outs, r)


@_jit_inline
def _pack(q, xe, th, xc, s):
    """A run's rows of the state (q, the estimator's, th, the controller's) into s."""
    for j in range(6):
        s[j] = q[j]
    for j in range(EST_NX):
        s[O_E + j] = xe[j]
    if CTRL_ADAPTS:
        s[O_C] = th
    for j in range(CTRL_NX):
        s[O_Z + j] = xc[j]


@_jit_inline
def _unpack(s, q, xe, xc, th, cc):
    """s back into the run's rows; returns th (the integrated one, projected into its
    bounds, when the controller adapts it)."""
    for j in range(6):
        q[j] = s[j]
    for j in range(EST_NX):
        xe[j] = s[O_E + j]
    for j in range(CTRL_NX):
        xc[j] = s[O_Z + j]
    if CTRL_ADAPTS:
        th = ctrl_project(s[O_C], cc)
    return th


@_jit_inline
def _rk4(q, xe, xc, th, kap, ce, cc, h, ks, s, tmp):
    """One classical RK4 step of a run's continuous closed loop (kappa held): its rows
    q, xe, xc in place; returns the new th."""
    _pack(q, xe, th, xc, s)
    for st in range(4):
        cs = 0.0 if st == 0 else (h / 2.0 if st < 3 else h)
        for j in range(NX):
            tmp[j] = s[j] + cs * ks[st - 1, j] if st else s[j]
        _closed_loop_rates(tmp, kap, th, ce, cc, ks, st)
    h6 = h / 6.0
    for j in range(NX):
        s[j] = s[j] + h6 * (ks[0, j] + 2 * ks[1, j] + 2 * ks[2, j] + ks[3, j])
    return _unpack(s, q, xe, xc, th, cc)


@_jit_inline
def _dp_norm(ci, y, ynew, v):
    """RMS over the state of v / (atol + rtol max(|y|, |ynew|)), ci = (rtol, atol)."""
    acc = 0.0
    for j in range(NX):
        sc = ci[1] + ci[0] * max(abs(y[j]), abs(ynew[j]))
        acc += (v[j] / sc) ** 2
    return math.sqrt(acc / NX)


@_jit_borrowed
def _dp_start(i, S, kap, th0, ce, cc, ci, l_end, integ, work):
    """Load run i's state into the integrator, its rates into stage 6 (the next step's
    f(y): dopri5's FSAL stage 0, Rodas4's k_1 right-hand side) and pick the first step
    (Hairer, Norsett & Wanner II.4, for the error estimate's order)."""
    y, kk, ytmp, ftmp = S.dp_y[i], S.dp_k[i], work[W_SV], work[W_TMP]
    _pack(S.q[i], S.xe[i], S.th[i], S.xc[i], y)
    _closed_loop_rates(y, kap, th0, ce, cc, kk, 6)
    d0 = _dp_norm(ci, y, y, y)
    d1 = _dp_norm(ci, y, y, kk[6])
    h0 = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
    for j in range(NX):
        ytmp[j] = y[j] + h0 * kk[6, j]
    _closed_loop_rates(ytmp, kap, th0, ce, cc, kk, 0)  # (row 0 is free until a step)
    for j in range(NX):
        ftmp[j] = (kk[0, j] - kk[6, j]) / h0
    d2 = _dp_norm(ci, y, y, ftmp)
    big = max(d1, d2)
    q = 0.2 if integ == INT_DOPRI5 else 0.25  # 1 / (the estimate's order + 1)
    h1 = max(1e-6, h0 * 1e-3) if big <= 1e-15 else (0.01 / big) ** q
    S.dp_h[i] = min(100.0 * h0, h1, l_end)
    S.dp_l[i] = 0.0
    S.dp_hl[i] = 0.0


@_jit_borrowed
def _dp_advance(i, S, kap, th0, ce, cc, ci, l_to, l_end, integ, work):
    """Integrate run i with dopri5 or Rodas4 steps (``integ``) until its integrator
    reaches l_to (never past l_end), each step's local error within rtol / atol (RMS
    norm over the state). S.dp_y0, dp_k and dp_hl keep the last step for the dense
    output of the rows inside it. Returns False when the step size underflows or the
    run has taken DP_MAX_STEPS steps.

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
            _ros_jacobian(y, kap, th0, ce, cc, work, kk)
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
                ok = _ros_try(y, kk, h, kap, th0, ce, cc, work)
            else:
                ok = True
                _dp_try(y, kk, h, kap, th0, ce, cc, ytmp, ynew, err_v)
            err = _dp_norm(ci, y, ynew, err_v) if ok else math.inf
            if err <= 1.0:
                break
            h *= max(0.2, 0.9 * err**-q) if ok else 0.25  # (a singular M: a smaller h)
            rejected = True
        grow = fmax if err == 0.0 else min(fmax, 0.9 * err**-q)
        dp_h[i] = h * (min(1.0, grow) if rejected else grow)
        for j in range(NX):
            y0[j] = y[j]
            y[j] = ynew[j]
        if CTRL_ADAPTS:
            y[O_C] = ctrl_project(y[O_C], cc)
        dp_l[i] = l0 + h if l0 + h < l_end else l_end
        dp_hl[i] = h
        stepped = True
    if stepped:  # the rows inside the last step are read from its dense output
        if rodas:
            ros_dense_coefficients(y0, y, kk, dp_hl[i])
        else:
            dp_dense_coefficients(kk)
    return True


@_jit_inline
def _dp_try(y, kk, h, kap, th0, ce, cc, ytmp, ynew, err_v):
    """One Dormand-Prince 5(4) attempt of length h from y (stage 0 in kk[0]): the
    stages into kk, the 5th-order solution into ynew and its error estimate into err_v."""
    for st in range(1, 7):
        for j in range(NX):
            acc = 0.0
            for m in range(st):
                acc += DP_A[st, m] * kk[m, j]
            ytmp[j] = y[j] + h * acc
        _closed_loop_rates(ytmp, kap, th0, ce, cc, kk, st)
    for j in range(NX):
        ynew[j] = ytmp[j]  # stage 6 is at the 5th-order solution (row 6 of A = b)
        e = 0.0
        for m in range(7):
            e += DP_E[m] * kk[m, j]
        err_v[j] = h * e


@_jit_borrowed
def _ros_jacobian(y, kap, th0, ce, cc, work, kk):
    """The closed loop's Jacobian at y into work[W_J:W_J + NX] (row: rate, column:
    component), by forward differences (see integrators.ROS_FD). The columns of y and z
    are zero (no rate depends on the tip's y or z).

    With an output-feedback estimator the differences are of the rates without its
    stiff gain terms, whose exact entries it adds (``est_gain_jacobian``); its estimate,
    and so the law and the controller, do not read the true pose, so the columns of x
    (only the gain terms) and of the angles (the plant's
    :func:`needlesim.core.euler_rates_jacobian`) are exact and not differenced.

    Also f(y) into kk[6] (the step's k_1 right-hand side), from the differences' base
    evaluation with the gain terms added back (the same bits as evaluating the rates
    again: w + 0 (x - w_1) is w)."""
    ce0 = est_no_gain(ce)
    J = work[W_J : W_J + NX]
    _closed_loop_rates(y, kap, th0, ce0, cc, work, W_F0)
    for r in range(NX):
        kk[6, r] = work[W_F0, r]
    if EST_OUTPUT_FEEDBACK:
        est_gain_rates(y, O_E, work, W_F0, kk, 6, ce)
    for j in range(NX):
        for r in range(NX):
            J[r, j] = 0.0
    if EST_OUTPUT_FEEDBACK:
        rows = core.euler_rates_jacobian(y[3], y[4], y[5], kap)
        for r in range(6):
            J[r, 3], J[r, 4], J[r, 5] = rows[r]
    for j in range(NX):
        if j == 1 or j == 2 or (EST_OUTPUT_FEEDBACK and j < 6):
            continue
        yj = y[j]
        d = ROS_FD * max(abs(yj), ROS_FD_FLOOR)
        y[j] = yj - d if yj > 0.0 else yj + d  # towards 0: never across beta = +-pi/2
        d = y[j] - yj  # the step as represented
        _closed_loop_rates(y, kap, th0, ce0, cc, work, W_F1)
        y[j] = yj
        for r in range(NX):
            J[r, j] = (work[W_F1, r] - work[W_F0, r]) / d
    if EST_OUTPUT_FEEDBACK:
        est_gain_jacobian(J, O_E, ce)


#: The closed loop's passive components: alpha (3), then y (1) and z (2). No rate
#: depends on y or z, and only y' and z' on alpha (tests/test_integrator.py checks it on
#: the kernel's rates), so M = I / (gamma h) - J is block triangular: Rodas4 factorises
#: the core (the other, integrated, components: at most 10 x 10 instead of 13 x 13) and
#: gets the passive ones by substitution, exactly.
ROS_PASSIVE = (3, 1, 2)


@_jit_borrowed
def _ros_try(y, kk, h, kap, th0, ce, cc, work):
    """One Rodas4 attempt of length h from y (f(y) in kk[6], the Jacobian in work): the
    stages k_1..k_6 into kk[0..5], the solution into work[W_YNEW], its error estimate
    (k_6) into work[W_TMP]. False if M = I / (gamma h) - J is singular."""
    J, LU = work[W_J : W_J + NX], work[W_J + NX : W_J + 2 * NX]
    piv, core_j = work[W_PIV], work[W_F0]
    ytmp, ynew, err_v, v = work[W_SV], work[W_YNEW], work[W_TMP], work[W_F1]
    g, hinv = 1.0 / (ROS_GAMMA * h), 1.0 / h
    m = 0  # the core's components (core_j[:m], as floats)
    for j in range(NX):
        if j != 1 and j != 2 and j != 3:
            core_j[m] = j
            m += 1
    for a in range(m):
        ra = int(core_j[a])
        for b in range(m):
            LU[a, b] = -J[ra, int(core_j[b])]
        LU[a, a] += g
    if not lu_factor(LU, piv, m):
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
        _closed_loop_rates(ytmp, kap, th0, ce, cc, kk, st)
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
    lu_solve(LU, piv, v, m)
    for a in range(m):
        b[r0, int(core_j[a])] = v[a]
    for n, p in enumerate(ROS_PASSIVE):
        acc = b[r0, p]
        for a in range(m):
            acc += J[p, int(core_j[a])] * v[a]
        for q in range(n):  # the passive ones before p (alpha for y and z)
            acc += J[p, ROS_PASSIVE[q]] * b[r0, ROS_PASSIVE[q]]
        b[r0, p] = acc / g


@_jit_borrowed
def _run_one(i, k0, k1, K, lengths, sampled, integ, use_last, measured, noise, noise_d0, P, S,
             M, active, stop_index, non_finite, rec_slot, rec, work):  # fmt: skip
    """Run i through control steps k0 .. k1-1 (see :func:`run_segment`); ``work``
    (w_rows(NX), NX) is its scratch space (stages, state, temporaries, Rodas4's
    matrices). Everything the step loop reads is taken out of the bundles before it."""
    if not active[i]:
        return
    ks, sv, tmp = work[0:4], work[W_SV], work[W_TMP]
    adaptive = not sampled and integ != INT_RK4  # error-controlled, rows by dense output
    kap = P.kappa[i]
    pe = P.est[i]
    ce, cc, ci = est_consts(pe), ctrl_consts(P.ctrl[i]), (P.rtol[i], P.atol[i])
    x_tol, angle_tol, u_sat = P.settle_x_tol[i], P.settle_angle_tol[i], P.u_sat[i]
    slot = rec_slot[i]
    q_i, xe, xc = S.q[i], S.xe[i], S.xc[i]  # this run's rows of the state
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
                dp_state_at(dy, dy0, dk, dp_l[i], dp_hl[i], l, sv)
                th = _unpack(sv, q_i, xe, xc, th, cc)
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
        if k == 0:  # the estimator starts at the first measurement
            est_start(xe, ymeas, ce)
        xh, sbh, cbh, sgh, cgh = est_estimate(xe, 0, th, ce, ymeas, beta, gamma)
        if k == 0:
            ctrl_start(xc, xh, sbh, cbh, sgh, th, cc)
        if k == 0 and adaptive:
            _dp_start(i, S, kap, th, ce, cc, ci, lengths[K], integ, work)
        u = ctrl_law(xh, sbh, cbh, sgh, cgh, th, cc)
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
            for j in range(EST_COLS.shape[0]):
                rec[EST_COLS[j], slot, k] = xe[j]
            for j in range(CTRL_COLS.shape[0]):
                rec[CTRL_COLS[j], slot, k] = xc[j]
            for j in range(NAN_COLS.shape[0]):
                rec[NAN_COLS[j], slot, k] = math.nan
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
            est_sampled(xe, ymeas, sbh, cbh, cgh, th, u, ce, pe, h, use_last and k == K - 1)
            th_all[i] = ctrl_sampled(xh, sbh, cbh, sgh, cgh, th, xc, u, cc, h)
        elif adaptive:
            l1 = lengths[k + 1]
            if dp_l[i] < l1 - 1e-12 * max(1.0, l1) and not _dp_advance(
                    i, S, kap, th, ce, cc, ci, l1, lengths[K], integ, work):  # fmt: skip
                dp_n[i] = -1.0  # stalled: the run stops at this (finished) row
                stop_index[i] = k
                active[i] = False
                return
        else:
            th_all[i] = _rk4(q_i, xe, xc, th_all[i], kap, ce, cc, h, ks, sv, tmp)


def _segment(k0, k1, K, lengths, sampled, integ, use_last, measured, noise, noise_d0, P, S, M,
             active, stop_index, non_finite, rec_slot, rec):  # fmt: skip
    """Advance every active run through control steps k0 .. k1-1, state in place.

    noise[i, d - noise_d0] is run i's x noise of draw d (draw k + 1 at step k), or with
    ``measured`` its measured x itself (sampled mode: an environment's sensor, one step
    per call). A run ends at row K, recorded and summarised with no next step (a K
    short of the grid's last row stops it there). rec_slot[i] >= 0 selects run i's rows
    in rec (REC_ROWS, recorded runs, the grid's rows); integ is the continuous mode's
    integrator (integrators.INT_RK4, INT_DOPRI5, INT_RODAS4).
    """
    for i in prange(active.shape[0]):
        work = np.empty((W_J + 2 * NX, NX))
        _run_one(i, k0, k1, K, lengths, sampled, integ, use_last, measured, noise, noise_d0, P,
                 S, M, active, stop_index, non_finite, rec_slot, rec, work)  # fmt: skip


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


#: One body compiled twice: serial (prange is range) and over numba's threads, at the
#: same speed per step on one thread (benchmarks/kernel_limit.py). The parallel build
#: starts numba's threading layer, which breaks a later fork (OpenMP layer) or
#: concurrent calls from several Python threads (workqueue layer): so it serves only an
#: explicit ``threads > 1``.
run_segment = _jit(_twin(_segment, "run_segment"))
run_segment_parallel = njit(cache=True, error_model="numpy", parallel=True)(
    _twin(_segment, "run_segment_parallel")
)
