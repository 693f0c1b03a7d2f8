"""The closed loop's equations, each written once, as compiled scalar functions.

Every driver calls these: the batch kernel (:mod:`needlesim.loop.kernel`, all steps of
many runs in compiled code), the per-step driver (:mod:`needlesim.loop.drivers`, for
parts that are Python code: a MuJoCo scene, imaging, the EKF) and the numpy wrappers
that analysis code and the tests use (:mod:`needlesim.kinematics`,
:mod:`needlesim.control`). They take and return plain floats (numba ``@njit``), so a
run's numbers are the same whichever driver calls them.

Notation (docs/model.md): reduced state p = (x, beta, gamma); curvature estimate th
(1/m); spin input u (rad/m, spin rate over insertion speed); derivatives are with
respect to insertion length l (m). An *estimate* travels in trigonometric form
(x, sin b, cos b, sin g, cos g): the law and the observer need the angles only through
their sines and cosines, and the high-gain observer's inverse map gives exactly those,
so no asin/sin round trip is paid in the hot loop.

error_model="numpy": a division by zero gives inf or NaN (the run then stops as
non-finite) instead of raising, and costs no check.
"""

from __future__ import annotations

import math

from ._jit import jit as njit

#: Below this rotation angle (rad) the Rodrigues coefficients use their Taylor series:
#: at 1e-4 rad the series' truncation error is below 1e-17, while the closed forms
#: would lose ~8 digits to cancellation.
SMALL_ANGLE = 1e-4

_jit = njit(cache=True, error_model="numpy")


@_jit
def clip(v, lo, hi):
    """np.clip for finite bounds; NaN propagates."""
    if v < lo:
        return lo
    if v > hi:
        return hi
    return v


@_jit
def wrap(a):
    """An angle on (-pi, pi]: itself if it is there already (exactly: the fmod form alone
    rounds pi - a, which moves a small angle by up to ulp(pi) ~ 4e-16)."""
    if -math.pi < a <= math.pi:
        return a
    return math.pi - ((math.pi - a) % (2.0 * math.pi))


# ------------------------------------------------------------------------ plant


@_jit
def se3_step(qw, qx, qy, qz, px, py, pz, kappa, u, h):
    """The tip pose after an insertion h (m) at curvature kappa (1/m) and spin u (rad/m).

    The exact SE(3) exponential of the body twist xi = [e3 ; kappa e1 + u e3] held over
    h: arcs and helices carry no integration error. The orientation is the unit
    quaternion (w, x, y, z) (MuJoCo's order), renormalised after the product, which
    removes only rounding. Returns (qw, qx, qy, qz, px, py, pz).
    """
    wx = kappa * h
    wz = u * h
    t = math.hypot(wx, wz)
    t2 = t * t
    if t < SMALL_ANGLE:
        b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
        c = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
        sh = 0.5 - t2 / 48.0  # sin(t/2) / t
    else:
        b = (1.0 - math.cos(t)) / t2
        c = (t - math.sin(t)) / (t2 * t)
        sh = math.sin(0.5 * t) / t
    # Body-frame translation V(phi) (0, 0, h), V = I + b K + c K^2, K = hat(phi),
    # phi = h (kappa, 0, u): its third column written out.
    d0 = c * wx * wz * h
    d1 = -b * wx * h
    d2 = (1.0 - c * wx * wx) * h
    px += (
        (1 - 2 * (qy * qy + qz * qz)) * d0
        + 2 * (qx * qy - qw * qz) * d1
        + 2 * (qx * qz + qw * qy) * d2
    )
    py += (
        2 * (qx * qy + qw * qz) * d0
        + (1 - 2 * (qx * qx + qz * qz)) * d1
        + 2 * (qy * qz - qw * qx) * d2
    )
    pz += (
        2 * (qx * qz - qw * qy) * d0
        + 2 * (qy * qz + qw * qx) * d1
        + (1 - 2 * (qx * qx + qy * qy)) * d2
    )
    # q <- q * exp(phi / 2); the increment has no y part.
    bw, bx, bz = math.cos(0.5 * t), sh * wx, sh * wz
    nw = qw * bw - qx * bx - qz * bz
    nx = qw * bx + qx * bw + qy * bz
    ny = qy * bw - qx * bz + qz * bx
    nz = qw * bz - qy * bx + qz * bw
    inv = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    return nw * inv, nx * inv, ny * inv, nz * inv, px, py, pz  # fmt: skip


@_jit
def euler_from_quat(qw, qx, qy, qz):
    """(alpha, beta, gamma) of R = Rx(alpha) Ry(beta) Rz(gamma) from a unit quaternion.

    beta = asin(R13), gamma = atan2(-R12, R11), alpha = atan2(-R23, R33), the entries of
    R written out; R13 clipped to [-1, 1] so rounding never gives NaN.
    """
    beta = math.asin(clip(2.0 * (qx * qz + qw * qy), -1.0, 1.0))
    gamma = math.atan2(-2.0 * (qx * qy - qw * qz), 1.0 - 2.0 * (qy * qy + qz * qz))
    alpha = math.atan2(-2.0 * (qy * qz - qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy))
    return alpha, beta, gamma


@_jit
def euler_rates(a, b, g, kappa, u):
    """d/dl of (x, y, z, alpha, beta, gamma): the Euler-angle rows of the 6-DOF model
    per unit insertion length (u1 = 1, u = u2 / u1). Singular at cos(beta) = 0."""
    sb, cb = math.sin(b), math.cos(b)
    sg, cg = math.sin(g), math.cos(g)
    return (
        sb,
        -cb * math.sin(a),
        math.cos(a) * cb,
        kappa * cg / cb,
        kappa * sg,
        -kappa * cg * (sb / cb) + u,
    )


@_jit
def euler_rates_jacobian(a, b, g, kappa):
    """The partial derivatives of :func:`euler_rates` by (alpha, beta, gamma): a tuple of
    the 6 rates' rows (d/dalpha, d/dbeta, d/dgamma); u enters gamma' additively."""
    sa, ca = math.sin(a), math.cos(a)
    sb, cb = math.sin(b), math.cos(b)
    sg, cg = math.sin(g), math.cos(g)
    return (
        (0.0, cb, 0.0),
        (-cb * ca, sb * sa, 0.0),
        (-sa * cb, -ca * sb, 0.0),
        (0.0, kappa * cg * sb / (cb * cb), -kappa * sg / cb),
        (0.0, 0.0, kappa * cg),
        (0.0, -kappa * cg / (cb * cb), kappa * sg * sb / cb),
    )


# ------------------------------------------------------------- maps and the law


@_jit
def w_map(x, sb, cb, sg, th):
    """Linearising coordinates w = W(p, th) = (x, sin b, th cos b sin g)."""
    return x, sb, th * cb * sg


@_jit
def inverse_map(w0, w1, w2, th, sb_max, sg_max):
    """Saturated principal-branch p = W^-1(w, th), in trigonometric form.

    |sin b| <= sin(beta_max) and |w3 / (th cos b)| <= sin(gamma_max) (Khalil's remedy
    for peaking), so cos b cos g >= cos(beta_max) cos(gamma_max) > 0. Returns
    (x, sin b, cos b, sin g, cos g) with cos = sqrt(1 - sin^2) on the principal branch.
    """
    sb = clip(w1, -sb_max, sb_max)
    cb = math.sqrt(1.0 - sb * sb)
    sg = clip(w2 / (th * cb), -sg_max, sg_max)
    return w0, sb, cb, sg, math.sqrt(1.0 - sg * sg)


@_jit
def law(x, sb, cb, sg, cg, th, k1, k2, k3, c_min, u_max):
    """The Kallem-Cowan feedback-linearising law at curvature value th (rad/m).

    u = (v + th^2 sin b) / (th c), v = -k . W(p, th), with c = cos b cos g replaced by
    sign(c) max(|c|, c_min) (the singular-set guard), then |u| <= u_max.
    """
    w0, w1, w2 = w_map(x, sb, cb, sg, th)
    v = -(w0 * k1 + w1 * k2 + w2 * k3)
    c = cb * cg
    ac = abs(c)
    m = ac if (ac != ac or ac > c_min) else c_min  # NaN propagates as in np.maximum
    den = m if c >= 0.0 else -m
    return clip((v + th * th * sb) / (th * den), -u_max, u_max)


@_jit
def phi0(sb, cb, cg, th, u):
    """w3' = -th^2 sin b + th cos b cos g u: the observer's nominal model."""
    return -th * th * sb + th * cb * cg * u


# --------------------------------------------------------------------- observer


@_jit
def hgo_rates(w0, w1, w2, y, phi, H0, H1, H2):
    """High-gain observer w_hat' = A w_hat + H (y - w_hat1) + e3 phi0."""
    innov = y - w0
    return w1 + H0 * innov, w2 + H1 * innov, phi + H2 * innov


@_jit
def hgo_zoh(w, y, phi, d, o):
    """The observer's exact zero-order-hold step, in place on w (3,):
    w <- Ad w + by y + bphi phi0, with y and phi0 held over the step. d[o:o + 15] holds
    Ad (3 x 3, by rows), by (3) and bphi (3): one run's discretisation, flat."""
    w0, w1, w2 = w[0], w[1], w[2]
    for r in range(3):
        a = o + 3 * r
        w[r] = (
            (d[a] * w0 + d[a + 1] * w1 + d[a + 2] * w2) + (d[o + 9 + r] * y) + (d[o + 12 + r] * phi)
        )


# ------------------------------------------------------------------- adaptation


@_jit
def adapt(x, sb, cb, sg, cg, th, z0, z1, z2, u, gam, lam, P, kmin, kmax):
    """:func:`adapt_s` with Lambda's diagonal lam (3,) and the Lyapunov matrix P (3, 3)."""
    return adapt_s(x, sb, cb, sg, cg, th, z0, z1, z2, u, gam, lam[0], lam[1], lam[2],
                   P[1, 0], P[1, 1], P[1, 2], P[2, 0], P[2, 1], P[2, 2], kmin, kmax)  # fmt: skip


@_jit
def adapt_s(x, sb, cb, sg, cg, th, z0, z1, z2, u, gam, l0, l1, l2, p10, p11, p12, p20, p21,
            p22, kmin, kmax):  # fmt: skip
    """Adaptation rates (th', zeta0', zeta1', zeta2') of Motaharifar et al., from
    scalars: Lambda = diag(l0, l1, l2), and rows 1 and 2 of P (row 0 does not enter).

    e = W(p, th) - zeta, th' = Gamma g1' P e projected onto [kmin, kmax] (th' = 0 where
    th sits on a bound and th' points out), zeta' = g0 + g1 th + g2 th' - Lambda e, with
    g0 = (sin b, 0, th cos b cos g u), g1 = (0, cos b sin g, -th sin b),
    g2 = (0, 0, cos b sin g). Then e' = Lambda e + g1 (kappa - th) and
    V = e'Pe + (kappa - th)^2 / Gamma has V' = -e'Qe.
    """
    w0, w1, w2 = w_map(x, sb, cb, sg, th)
    e0, e1, e2 = w0 - z0, w1 - z1, w2 - z2
    g11, g12, g22 = cb * sg, -th * sb, cb * sg
    pe1 = p10 * e0 + p11 * e1 + p12 * e2
    pe2 = p20 * e0 + p21 * e1 + p22 * e2
    dth = gam * (g11 * pe1 + g12 * pe2)
    if (th <= kmin and dth < 0.0) or (th >= kmax and dth > 0.0):
        dth = 0.0
    dz0 = sb - e0 * l0
    dz1 = g11 * th - e1 * l1
    dz2 = th * cb * cg * u + g12 * th + g22 * dth - e2 * l2
    return dth, dz0, dz1, dz2


@_jit
def zoh_diagonal(z, dz, lam, h):
    """Exact step of z' = r + lam z (lam < 0) over h with r = dz - lam z held.

    Stable for any h |lam| (an Euler step diverges once h |lam| > 2).
    """
    return math.exp(lam * h) * z + math.expm1(lam * h) / lam * (dz - lam * z)


@_jit
def adaptive_step(x, sb, cb, sg, cg, th, zeta, u, gam, lam, P, kmin, kmax, h):
    """:func:`adaptive_step_s` with Lambda's diagonal lam (3,) and P (3, 3)."""
    return adaptive_step_s(x, sb, cb, sg, cg, th, zeta, u, gam, lam[0], lam[1], lam[2], P[1, 0],
                           P[1, 1], P[1, 2], P[2, 0], P[2, 1], P[2, 2], kmin, kmax, h)  # fmt: skip


@_jit
def adaptive_step_s(x, sb, cb, sg, cg, th, zeta, u, gam, l0, l1, l2, p10, p11, p12, p20, p21,
                    p22, kmin, kmax, h):  # fmt: skip
    """One sampled-loop step of the adaptive controller's states, zeta (3,) in place.

    zeta by the exact ZOH of its stable linear part, th by one Euler step clipped to
    its projection bounds (clipping onto a convex set that holds the true kappa cannot
    increase |kappa - th|). Returns the new th.
    """
    dth, d0, d1, d2 = adapt_s(x, sb, cb, sg, cg, th, zeta[0], zeta[1], zeta[2], u, gam, l0, l1,
                              l2, p10, p11, p12, p20, p21, p22, kmin, kmax)  # fmt: skip
    zeta[0] = zoh_diagonal(zeta[0], d0, l0, h)
    zeta[1] = zoh_diagonal(zeta[1], d1, l1, h)
    zeta[2] = zoh_diagonal(zeta[2], d2, l2, h)
    return clip(th + h * dth, kmin, kmax)


# -------------------------------------------------------------------- summary


@njit(cache=True, error_model="numpy", inline="always")  # (its arrays: see kernel)
def summarise(i, l, x, beta, gamma, th, u, h, settle_x_tol, settle_angle_tol, u_sat,
              max_abs, final, last_bad_l, final_l, saturated, sumsq):  # fmt: skip
    """Fold row (l, x, beta, gamma, th, u) of run i into its streaming summary.

    max_abs (N, 3) of |x|, |beta|, |gamma| (NaN sticks); final (N, 4) the last row's
    (x, beta, gamma, th); last_bad_l the last l where |x| > settle_x_tol or an angle
    exceeds settle_angle_tol; saturated the length run with |u| >= u_sat (the next
    step's h); sumsq (N, 4) the sums of x^2, beta^2, gamma^2 and the row count (RMS).
    """
    sumsq[i, 3] += 1.0
    for j, v in enumerate((x, beta, gamma)):
        sumsq[i, j] += v * v
        av = abs(v)
        m = max_abs[i, j]
        if av != av or m != m:
            max_abs[i, j] = math.nan
        elif av > m:
            max_abs[i, j] = av
        final[i, j] = v
    final[i, 3] = th
    final_l[i] = l
    if abs(x) > settle_x_tol or abs(beta) > settle_angle_tol or abs(gamma) > settle_angle_tol:
        last_bad_l[i] = l
    if abs(u) >= u_sat:
        saturated[i] += h
