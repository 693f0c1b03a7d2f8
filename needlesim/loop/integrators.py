"""The continuous mode's integrators: their tableaus, and what they do without the rates.

RK4 (the control step), Dormand-Prince 5(4) and Rodas4 (error-controlled, with dense
output for the rows inside a step). The steps themselves call a combination's closed-loop
rates, so they live in the composed kernel (:mod:`needlesim.loop.kernel`); here are the
coefficients, the LU factorisation of Rodas4's matrix and the dense outputs, for any
state size (the combination's NX: the arrays' shapes).
"""

from __future__ import annotations

import numpy as np

from .._jit import jit as njit

_jit = njit(cache=True, error_model="numpy")
_jit_inline = njit(cache=True, error_model="numpy", inline="always")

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


@_jit_inline
def lu_factor(a, piv, m) -> bool:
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
def lu_solve(a, piv, v, m):
    """Solve (factorised by :func:`lu_factor`) a[:m, :m] x = v[:m] in place."""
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
def ros_dense_coefficients(y0, y1, kk, h):
    """Rodas4's dense output written as dopri5's (rows 0..3 of kk, read by
    :func:`dp_state_at`): y0 (1 - t) + t (y1 + (1 - t) (c3 + t c4)) = y0 + h t (Q0 +
    Q1 t + Q2 t^2) with Q0 = (y1 - y0 + c3) / h, Q1 = (c4 - c3) / h, Q2 = -c4 / h."""
    for j in range(y0.shape[0]):
        c3 = c4 = 0.0
        for m in range(5):
            c3 += ROS_D[0, m] * kk[m, j]
            c4 += ROS_D[1, m] * kk[m, j]
        kk[0, j] = (y1[j] - y0[j] + c3) / h
        kk[1, j] = (c4 - c3) / h
        kk[2, j] = -c4 / h
        kk[3, j] = 0.0


@_jit
def dp_dense_coefficients(kk):
    """Replace rows 0..3 of an accepted step's stages kk (7, 13) by the coefficients of
    its dense output, Q[r] = sum_m kk[m] P[m, r] (once per step, not per output row).
    Row 6, the step's end rates, stays: the next step starts from it (FSAL)."""
    for j in range(kk.shape[1]):
        q0 = q1 = q2 = q3 = 0.0
        for m in range(7):
            km = kk[m, j]
            q0 += km * DP_P[m, 0]
            q1 += km * DP_P[m, 1]
            q2 += km * DP_P[m, 2]
            q3 += km * DP_P[m, 3]
        kk[0, j], kk[1, j], kk[2, j], kk[3, j] = q0, q1, q2, q3


@_jit_inline
def dp_state_at(y, y0, kk, l_end, hl, l, out):
    """A run's continuous state at l: the integrator's own y at its end l_end, else the
    dense output (order 4) of the last step (start y0, length hl, coefficients in rows
    0..3 of kk: :func:`dp_dense_coefficients`), which covers l."""
    if hl == 0.0 or abs(l - l_end) <= 1e-12 * max(1.0, l):
        for j in range(y.shape[0]):
            out[j] = y[j]
        return
    t = (l - (l_end - hl)) / hl
    for j in range(y.shape[0]):  # y0 + hl (Q0 t + Q1 t^2 + Q2 t^3 + Q3 t^4), by Horner
        out[j] = y0[j] + hl * t * (kk[0, j] + t * (kk[1, j] + t * (kk[2, j] + t * kk[3, j])))
