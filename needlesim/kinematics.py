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

from . import core
from ._jit import jit as njit

_jit = njit(cache=True, error_model="numpy")


@_jit
def _step_all(quat, p, kappa, u, dl):
    q_new, p_new = np.empty_like(quat), np.empty_like(p)
    for i in range(quat.shape[0]):
        (q_new[i, 0], q_new[i, 1], q_new[i, 2], q_new[i, 3],
         p_new[i, 0], p_new[i, 1], p_new[i, 2]) = core.se3_step(
            quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3], p[i, 0], p[i, 1], p[i, 2],
            kappa[i], u[i], dl[i])  # fmt: skip
    return q_new, p_new


@_jit
def _euler_all(quat):
    out = np.empty((quat.shape[0], 3))
    for i in range(quat.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = core.euler_from_quat(
            quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3]
        )
    return out


@_jit
def _euler_rates_all(q, kappa, u):
    out = np.empty_like(q)
    for i in range(q.shape[0]):
        (out[i, 0], out[i, 1], out[i, 2], out[i, 3], out[i, 4], out[i, 5]) = core.euler_rates(
            q[i, 3], q[i, 4], q[i, 5], kappa[i], u[i])  # fmt: skip
    return out


@_jit
def _wrap_all(a):
    out = np.empty_like(a)
    for j in range(a.size):
        out.flat[j] = core.wrap(a.flat[j])
    return out


def wrap(a) -> np.ndarray:
    """Angles on (-pi, pi], any shape (:func:`needlesim.core.wrap`)."""
    a = np.asarray(a, float)
    return _wrap_all(np.ascontiguousarray(a.reshape(-1))).reshape(a.shape)


def per_run(n: int, v) -> np.ndarray:
    """A scalar or an (N,) array as a contiguous float (N,) array (the array itself when
    it is one already; the per-step driver calls this several times a step, and numpy's
    broadcast_to alone costs ~5 us)."""
    if type(v) is np.ndarray and v.shape == (n,) and v.dtype == np.float64 and v.flags.c_contiguous:
        return v
    a = np.asarray(v, float)
    if a.ndim == 0:
        return np.full(n, float(a))
    if a.shape == (n,):  # e.g. a column of a state array: a copy, no broadcast
        return np.ascontiguousarray(a)
    return np.ascontiguousarray(np.broadcast_to(a, (n,)))


def _per_run(n: int, *values) -> list[np.ndarray]:
    """Scalars or (N,) arrays as contiguous float (N,) arrays."""
    return [per_run(n, v) for v in values]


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

    The orientation is a unit quaternion (N, 4), (w, x, y, z) as MuJoCo's mocap_quat,
    and p (N, 3) is in the world frame; returns new arrays. The step is the exact SE(3)
    exponential (:func:`needlesim.core.se3_step`); the quaternion is renormalised after
    the product, which removes only rounding, so R built from it stays orthonormal to
    ~1e-15 over any number of steps (a product of 3x3 matrices drifted by 6e-12 in 1e6
    steps when we measured it).
    """
    quat = np.ascontiguousarray(np.atleast_2d(quat), dtype=float)
    p = np.ascontiguousarray(np.atleast_2d(p), dtype=float)
    return _step_all(quat, p, *_per_run(quat.shape[0], kappa, u, dl))


def quat_from_euler(alpha, beta, gamma) -> np.ndarray:
    """Quaternion (w, x, y, z) of R = Rx(alpha) Ry(beta) Rz(gamma), batched (N, 4)."""
    alpha, beta, gamma = np.broadcast_arrays(
        *(np.atleast_1d(np.asarray(v, float)) for v in (alpha, beta, gamma))
    )
    # The product qx * qy * qz of the three axis rotations with its zero terms left out
    # (the same sums in the same order as quat_multiply, so the same numbers).
    ca, sa = np.cos(alpha / 2), np.sin(alpha / 2)
    cb, sb = np.cos(beta / 2), np.sin(beta / 2)
    cg, sg = np.cos(gamma / 2), np.sin(gamma / 2)
    w, x, y, z = ca * cb, sa * cb, ca * sb, sa * sb  # qx * qy
    out = np.empty((alpha.shape[0], 4))
    out[:, 0] = w * cg - z * sg
    out[:, 1] = x * cg + y * sg
    out[:, 2] = y * cg - x * sg
    out[:, 3] = w * sg + z * cg
    return out


def euler_from_quat(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(alpha, beta, gamma) of unit quaternions (N, 4) (:func:`needlesim.core.euler_from_quat`)."""
    e = euler_array(q)
    return e[:, 0], e[:, 1], e[:, 2]


def euler_array(q: np.ndarray) -> np.ndarray:
    """The same as one (N, 3) array of (alpha, beta, gamma) rows."""
    return _euler_all(np.ascontiguousarray(np.atleast_2d(q), dtype=float))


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
    """Right-hand side of the Euler-angle rows of the 6-DOF model (time derivative).

    ``q`` is (N, 6) (x, y, z, alpha, beta, gamma); u1 insertion speed (m/s), u2 spin
    rate (rad/s): the rows per unit length (:func:`needlesim.core.euler_rates`) times u1.
    Singular at cos(beta) = 0.
    """
    q = np.ascontiguousarray(np.atleast_2d(np.asarray(q, float)))
    n = q.shape[0]
    u1, u2 = _per_run(n, u1, u2)
    kappa, u = _per_run(n, kappa, u2 / u1)
    return _euler_rates_all(q, kappa, u) * u1[:, None]


def reduced_rhs(p, kappa, u) -> np.ndarray:
    """Reduced model p' = dp/dl of Kallem and Cowan, batched (N, 3): the x, beta and
    gamma rows of :func:`euler_rates` at u1 = 1 (they do not depend on alpha)."""
    p = np.atleast_2d(np.asarray(p, float))
    q = np.zeros((p.shape[0], 6))
    q[:, 0], q[:, 4], q[:, 5] = p[:, 0], p[:, 1], p[:, 2]
    return euler_rates(q, kappa, 1.0, u)[:, [0, 4, 5]]
