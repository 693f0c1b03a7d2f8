"""The 6-DOF nonholonomic bicycle model of a bevel-tip needle on SE(3).

Model (model.md section 1, [Webster et al. 2006]): body twist per unit insertion
length

    xi = [e3 ; kappa*e1 + u*e3]        (linear ; angular, tip frame)

with kappa the curvature (1/m) and u = u2/u1 the spin per unit length (rad/m).
Over an insertion step dl with (kappa, u) held constant the pose is advanced by the
closed-form SE(3) exponential, g <- g exp(dl * hat(xi)): exact for arcs and helices,
no ODE error, no re-orthonormalisation.

Everything is batched: the orientation is a unit quaternion of shape (N, 4) in
MuJoCo's (w, x, y, z) order (R = rotation_from_quat(quat), shape (N, 3, 3)),
p has shape (N, 3), kappa and u shape (N,) or scalars. One call steps N needles.
The Euler convention is R = Rx(alpha) Ry(beta) Rz(gamma), the only Tait-Bryan
sequence that reproduces the paper's rows.
"""

from __future__ import annotations

import numpy as np

# Below this rotation angle (rad) the Rodrigues coefficients are evaluated by
# their Taylor series: at theta = 1e-4 the truncation error of the series below is
# below 1e-17 while the closed forms would lose ~8 digits to cancellation.
_SMALL_ANGLE = 1e-4


def _coefficients(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return b = (1-cos t)/t^2 and c = (t - sin t)/t^3, safe near t = 0.

    They are the coefficients of V = I + b K + c K^2, which maps the body velocity to the
    translation of exp(hat(xi) dl); the rotation itself is applied as a quaternion.
    """
    t2 = theta * theta
    small = theta < _SMALL_ANGLE
    ts = np.where(small, 1.0, theta)  # avoid 0/0 in the closed forms
    b = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - np.cos(ts)) / (ts * ts))
    c = np.where(small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (ts - np.sin(ts)) / ts**3)
    return b, c


def _quat_from_rotvec_xz(wx: np.ndarray, wz: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of the rotation vector (wx, 0, wz)."""
    theta = np.hypot(wx, wz)
    half = 0.5 * theta
    small = theta < _SMALL_ANGLE
    ts = np.where(small, 1.0, theta)
    # sin(theta/2)/theta, by its Taylor series near 0 (error < 1e-18 below 1e-4 rad).
    s = np.where(small, 0.5 - theta * theta / 48.0, np.sin(half) / ts)
    return np.column_stack([np.cos(half), s * wx, np.zeros_like(wx), s * wz])


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (N, 4) quaternions in MuJoCo's (w, x, y, z) order."""
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.column_stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def rotation_from_quat(q: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions (w, x, y, z) -> (N, 3, 3) rotation matrices."""
    q = np.atleast_2d(q)
    w, x, y, z = q.T
    R = np.empty((q.shape[0], 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - w * z)
    R[:, 0, 2] = 2 * (x * z + w * y)
    R[:, 1, 0] = 2 * (x * y + w * z)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - w * x)
    R[:, 2, 0] = 2 * (x * z - w * y)
    R[:, 2, 1] = 2 * (y * z + w * x)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def step(quat: np.ndarray, p: np.ndarray, kappa, u, dl) -> tuple[np.ndarray, np.ndarray]:
    """Advance N tip poses by an insertion ``dl`` (m) at curvature ``kappa`` and spin ``u``.

    The orientation is carried as a unit quaternion (N, 4), (w, x, y, z) as MuJoCo's
    mocap_quat, and p (N, 3) in the world frame; returns new arrays. The step is
    the exact SE(3) exponential. The quaternion is renormalised after the product:
    that removes only rounding (the exponential itself is exact), and it is why R
    built from it stays orthonormal to ~1e-15 over any number of steps, where a
    product of 3x3 matrices drifted by 6e-12 in 1e6 steps when we measured it.
    """
    kappa, u, dl = np.broadcast_arrays(
        np.atleast_1d(np.asarray(kappa, float)),
        np.atleast_1d(np.asarray(u, float)),
        np.atleast_1d(np.asarray(dl, float)),
    )
    if kappa.shape[0] != quat.shape[0]:
        kappa, u, dl = (np.broadcast_to(v, (quat.shape[0],)) for v in (kappa, u, dl))
    wx, wz = kappa * dl, u * dl
    b, c = _coefficients(np.hypot(wx, wz))
    # Body-frame translation V(phi) (0, 0, dl), V = I + b K + c K^2, with the rotation
    # vector phi = dl (kappa, 0, u) and K = hat(phi); its third column written out.
    dp = np.column_stack([c * wx * wz * dl, -b * wx * dl, (1.0 - c * wx * wx) * dl])
    p_new = p + np.einsum("nij,nj->ni", rotation_from_quat(quat), dp)
    q_new = quat_multiply(quat, _quat_from_rotvec_xz(wx, wz))
    q_new /= np.linalg.norm(q_new, axis=1, keepdims=True)
    return q_new, p_new


def quat_from_euler(alpha, beta, gamma) -> np.ndarray:
    """Quaternion (w, x, y, z) of R = Rx(alpha) Ry(beta) Rz(gamma), batched (N, 4)."""
    alpha, beta, gamma = np.broadcast_arrays(
        *(np.atleast_1d(np.asarray(v, float)) for v in (alpha, beta, gamma))
    )
    zero = np.zeros_like(alpha)
    qx = np.column_stack([np.cos(alpha / 2), np.sin(alpha / 2), zero, zero])
    qy = np.column_stack([np.cos(beta / 2), zero, np.sin(beta / 2), zero])
    qz = np.column_stack([np.cos(gamma / 2), zero, zero, np.sin(gamma / 2)])
    return quat_multiply(quat_multiply(qx, qy), qz)


def euler_from_quat(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(alpha, beta, gamma) of a unit quaternion, the entries of R written out (no matrix)."""
    w, x, y, z = np.atleast_2d(q).T
    beta = np.arcsin(np.clip(2 * (x * z + w * y), -1.0, 1.0))
    gamma = np.arctan2(-2 * (x * y - w * z), 1 - 2 * (y * y + z * z))
    alpha = np.arctan2(-2 * (y * z - w * x), 1 - 2 * (x * x + y * y))
    return alpha, beta, gamma


def rotation_from_euler(alpha, beta, gamma) -> np.ndarray:
    """R = Rx(alpha) Ry(beta) Rz(gamma), batched: returns (N, 3, 3)."""
    alpha, beta, gamma = (np.atleast_1d(np.asarray(v, float)) for v in (alpha, beta, gamma))
    alpha, beta, gamma = np.broadcast_arrays(alpha, beta, gamma)
    ca, sa = np.cos(alpha), np.sin(alpha)
    cb, sb = np.cos(beta), np.sin(beta)
    cg, sg = np.cos(gamma), np.sin(gamma)
    R = np.empty((alpha.shape[0], 3, 3))
    R[:, 0, 0] = cb * cg
    R[:, 0, 1] = -cb * sg
    R[:, 0, 2] = sb
    R[:, 1, 0] = ca * sg + sa * sb * cg
    R[:, 1, 1] = ca * cg - sa * sb * sg
    R[:, 1, 2] = -sa * cb
    R[:, 2, 0] = sa * sg - ca * sb * cg
    R[:, 2, 1] = sa * cg + ca * sb * sg
    R[:, 2, 2] = ca * cb
    return R


def euler_from_rotation(R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`rotation_from_euler` on beta in [-pi/2, pi/2].

    beta = asin(R13), gamma = atan2(-R12, R11), alpha = atan2(-R23, R33).
    R13 is clipped to [-1, 1] so rounding can never produce NaN.
    """
    R = np.asarray(R, float).reshape(-1, 3, 3)
    beta = np.arcsin(np.clip(R[:, 0, 2], -1.0, 1.0))
    gamma = np.arctan2(-R[:, 0, 1], R[:, 0, 0])
    alpha = np.arctan2(-R[:, 1, 2], R[:, 2, 2])
    return alpha, beta, gamma


def pose_from_coordinates(q) -> tuple[np.ndarray, np.ndarray]:
    """(x, y, z, alpha, beta, gamma), shape (N, 6) or (6,) -> (quat (N, 4), p (N, 3))."""
    q = np.atleast_2d(np.asarray(q, float))
    return quat_from_euler(q[:, 3], q[:, 4], q[:, 5]), q[:, :3].copy()


def coordinates_from_pose(quat: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(quat, p) -> (N, 6) array of (x, y, z, alpha, beta, gamma)."""
    alpha, beta, gamma = euler_from_quat(quat)
    p = np.asarray(p, float).reshape(-1, 3)
    return np.column_stack([p, alpha, beta, gamma])


def reduced_from_pose(quat: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Reduced coordinates p = (x, beta, gamma) of Kallem and Cowan, shape (N, 3)."""
    _, beta, gamma = euler_from_quat(quat)
    return np.column_stack([np.asarray(p, float).reshape(-1, 3)[:, 0], beta, gamma])


def euler_rates(q, kappa, u1, u2) -> np.ndarray:
    """Right-hand side of the Euler-angle rows of model.md section 1 (time derivative).

    ``q`` is (N, 6) (x, y, z, alpha, beta, gamma); u1 insertion speed (m/s), u2 spin
    rate (rad/s). Used for validation against the SE(3) motion; singular at cos(beta)=0.
    """
    q = np.atleast_2d(np.asarray(q, float))
    _, _, _, a, b, g = q.T
    out = np.empty_like(q)
    out[:, 0] = np.sin(b) * u1
    out[:, 1] = -np.cos(b) * np.sin(a) * u1
    out[:, 2] = np.cos(a) * np.cos(b) * u1
    out[:, 3] = kappa * np.cos(g) / np.cos(b) * u1
    out[:, 4] = kappa * np.sin(g) * u1
    out[:, 5] = -kappa * np.cos(g) * np.tan(b) * u1 + u2
    return out


def reduced_rhs(p, kappa, u) -> np.ndarray:
    """Reduced model p' = dp/dl of Kallem and Cowan (model.md section 2), batched (N, 3)."""
    p = np.atleast_2d(np.asarray(p, float))
    _, b, g = p.T
    return np.column_stack([np.sin(b), kappa * np.sin(g), -kappa * np.cos(g) * np.tan(b) + u])
