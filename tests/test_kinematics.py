"""The SE(3) bicycle model against analytic geometry and independent integrations."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from needlesim import kinematics as kin


def _run(kappa, u, dl, n, q0=(0, 0, 0, 0, 0, 0)):
    R, p = kin.pose_from_coordinates(q0)
    pts = [p[0].copy()]
    for _ in range(n):
        R, p = kin.step(R, p, kappa, u, dl)
        pts.append(p[0].copy())
    return R, np.array(pts)


def test_arc_has_radius_one_over_kappa_and_stays_in_its_plane():
    kappa = 6.0
    R, pts = _run(kappa, 0.0, 1e-3, 500)
    # With R0 = I the tip bends about its x axis: the arc lies in x = 0 with its
    # centre at (0, -1/kappa, 0). Exact closed form, so only rounding is left (1e-12).
    centre = np.array([0.0, -1.0 / kappa, 0.0])
    np.testing.assert_allclose(np.linalg.norm(pts - centre, axis=1), 1.0 / kappa, atol=1e-12)
    np.testing.assert_allclose(pts[:, 0], 0.0, atol=1e-15)
    # Arc length 0.5 m on a circle of radius 1/6 m: angle 3 rad.
    v0, v1 = pts[0] - centre, pts[-1] - centre
    angle = np.arctan2(np.linalg.norm(np.cross(v0, v1)), v0 @ v1)
    assert angle == pytest.approx(3.0, abs=1e-9)


def test_constant_spin_gives_helix_with_analytic_radius_and_pitch():
    kappa, u = 8.0, 5.0
    _, pts = _run(kappa, u, 2e-3, 2000)
    theta2 = kappa**2 + u**2
    radius, pitch = kappa / theta2, 2 * np.pi * u / theta2
    axis = np.array([kappa, 0.0, u]) / np.sqrt(theta2)  # screw axis, fixed in space (R0 = I)
    point_on_axis = np.cross([kappa, 0.0, u], [0.0, 0.0, 1.0]) / theta2
    rel = pts - point_on_axis
    along = rel @ axis
    radial = np.linalg.norm(rel - np.outer(along, axis), axis=1)
    np.testing.assert_allclose(radial, radius, atol=1e-12)  # exact map: rounding only
    # Advance along the axis per unit length is u / |omega|; per turn (2 pi / |omega|) the pitch.
    lengths = np.arange(len(pts)) * 2e-3
    np.testing.assert_allclose(along - along[0], lengths * u / np.sqrt(theta2), atol=1e-12)
    turn_length = 2 * np.pi / np.sqrt(theta2)
    assert turn_length * u / np.sqrt(theta2) == pytest.approx(pitch, rel=1e-14)


def test_euler_rows_equal_finite_differences_of_se3_motion():
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = np.concatenate([rng.normal(size=3) * 0.01, rng.uniform(-1.2, 1.2, 3)])
        kappa, u1, u2 = rng.uniform(2, 20), rng.uniform(1e-3, 1e-2), rng.uniform(-3, 3)
        R, p = kin.pose_from_coordinates(q)
        h = 1e-4  # s; central difference error ~ h^2 |q'''|, far below the 1e-7 tolerance
        Rp, pp = kin.step(R, p, kappa, u2 / u1, u1 * h)
        Rm, pm = kin.step(R, p, kappa, u2 / u1, -u1 * h)  # the same twist backwards in time
        qp, qm = kin.coordinates_from_pose(Rp, pp)[0], kin.coordinates_from_pose(Rm, pm)[0]
        fd = (qp - qm) / (2 * h)
        rows = kin.euler_rates(q, kappa, u1, u2)[0]
        scale = np.maximum(np.abs(rows), 1e-3)
        np.testing.assert_array_less(np.abs(fd - rows) / scale, 1e-6)


def test_reduced_model_matches_se3_run_to_integration_accuracy():
    kappa, dl, n = 6.0, 1e-3, 300
    q0 = (0.001, 0.0, 0.0, 0.1, 0.2, 0.8)
    rng = np.random.default_rng(3)
    u_seq = rng.uniform(-20, 20, n)  # piecewise-constant spin, rad/m
    R, p = kin.pose_from_coordinates(q0)
    red = [kin.reduced_from_pose(R, p)[0]]
    for u in u_seq:
        R, p = kin.step(R, p, kappa, u, dl)
        red.append(kin.reduced_from_pose(R, p)[0])
    red = np.array(red)
    state = np.array([q0[0], q0[4], q0[5]])
    ref = [state]
    for u in u_seq:
        sol = solve_ivp(
            lambda _l, s, u=u: kin.reduced_rhs(s, kappa, u)[0],
            (0, dl),
            state,
            rtol=1e-12,
            atol=1e-14,
            method="DOP853",
        )
        state = sol.y[:, -1]
        ref.append(state)
    # The SE(3) map is exact, so the difference is solve_ivp's error (rtol 1e-12 over
    # 300 segments): 1e-9 leaves a margin of ~100.
    np.testing.assert_allclose(red, np.array(ref), atol=1e-9)


# Orthonormality of R over any number of steps.
#
# kin.step renormalises the quaternion after every product. Normalisation maps any
# finite nonzero quaternion onto |q| = 1 to within a few ulps, so the orthonormality
# error of R(q) after a step is set by that one step's rounding, whatever the history:
# it cannot accumulate. Two fast checks therefore give what a loop of 10^6 steps gave
# (that loop took 80 s in numpy):
#
# 1. One step of 10^6 random (pose, twist) pairs, from quaternions whose norms are off
#    by up to 1e-9 (more than 10^6 steps of rounding could accumulate, ~1e-10), gives
#    |R R' - I| <= ORTHO_TOL and |det R - 1| <= ORTHO_TOL: at any step k the next pose
#    is orthonormal to rounding, so by induction at every step.
# 2. A loop of 10^3 steps over 2000 needles: the error does not grow (mean over the
#    needles, last 10 steps against the first 10, within 25 %), and stays below
#    ORTHO_TOL at every step.
#
# A product of 3x3 matrices without renormalisation fails both, and the second test
# runs one beside the quaternion loop to show it. Measured (10^4 needles, random
# twists): its mean error grows 12x (4.4e-16 -> 5.1e-15) in 10^3 steps and its maximum
# reaches 8.8e-14 = 18 ORTHO_TOL; over 10^6 steps of a 3-needle loop it reached 8.9e-12,
# growing linearly. The renormalised quaternion stayed at mean 4e-16, max 2.7e-15.
ORTHO_TOL = 5e-15  # ~22 ulp of 1; measured maximum over 10^6 random steps: 2.7e-15


def _ortho_error(R):
    """max |R R' - I| per matrix, (N,)."""
    return np.abs(R @ np.transpose(R, (0, 2, 1)) - np.eye(3)).max(axis=(1, 2))


def _random_unit_quaternions(rng, n):
    q = rng.normal(size=(n, 4))  # uniform on SO(3) after normalisation
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_one_step_from_any_pose_and_twist_is_orthonormal_to_rounding():
    rng = np.random.default_rng(11)
    n = 250_000
    for _ in range(4):  # 10^6 (pose, twist) pairs in 4 batched calls (memory ~0.3 GB each)
        quat = _random_unit_quaternions(rng, n) * (1.0 + rng.uniform(-1e-9, 1e-9, (n, 1)))
        p = rng.normal(size=(n, 3))
        # Twists from none (kappa = u = 0), through the Taylor branch (angle < 1e-4 rad:
        # ~10 % of these), to several radians per step.
        kappa = np.where(rng.random(n) < 0.05, 0.0, rng.uniform(0.0, 50.0, n))
        u = np.where(rng.random(n) < 0.05, 0.0, rng.uniform(-1000.0, 1000.0, n))
        dl = 10.0 ** rng.uniform(-7, -2, n)
        quat1, _ = kin.step(quat, p, kappa, u, dl)
        R = kin.rotation_from_quat(quat1)
        err = _ortho_error(R)
        assert err.max() <= ORTHO_TOL, err.max()
        np.testing.assert_allclose(np.linalg.det(R), 1.0, rtol=0, atol=ORTHO_TOL)


def test_orthonormality_error_does_not_grow_along_a_run():
    rng = np.random.default_rng(0)
    n, steps = 2000, 1000
    quat = _random_unit_quaternions(rng, n)
    p = np.zeros((n, 3))
    R_product = kin.rotation_from_quat(quat)  # the control: R <- R R_step, no renormalisation
    kappa = rng.uniform(0.0, 30.0, n)
    dl = 10.0 ** rng.uniform(-5, -2, n)
    err_q, err_m = np.empty((steps, n)), np.empty((steps, n))
    for k in range(steps):
        u = rng.uniform(-200.0, 200.0, n)
        quat, p = kin.step(quat, p, kappa, u, dl)
        err_q[k] = _ortho_error(kin.rotation_from_quat(quat))
        R_step = Rotation.from_rotvec(np.column_stack([kappa * dl, 0.0 * dl, u * dl]))
        R_product = R_product @ R_step.as_matrix()
        err_m[k] = _ortho_error(R_product)

    def growth(err):
        return err[-10:].mean() / err[:10].mean()

    assert err_q.max() <= ORTHO_TOL, err_q.max()
    assert growth(err_q) < 1.25, growth(err_q)
    np.testing.assert_allclose(
        np.linalg.det(kin.rotation_from_quat(quat)), 1.0, rtol=0, atol=ORTHO_TOL
    )
    # The same criteria catch the matrix product (measured here: growth 11, max 3.4e-14),
    # so they are not too loose to fail.
    assert growth(err_m) > 3.0 and err_m.max() > ORTHO_TOL, (growth(err_m), err_m.max())


def test_step_equals_matrix_exponential_of_the_twist():
    from scipy.linalg import expm

    rng = np.random.default_rng(7)
    for kappa, u, dl in [
        (6.0, 3.0, 0.01),
        (6.0, 0.0, 1e-6),
        (0.0, 0.0, 0.1),
        (6.0, 200.0, 0.05),
        (12.0, -40.0, 1e-5),
    ]:
        q0 = np.concatenate([rng.normal(size=3), rng.uniform(-1, 1, 3)])
        quat, p = kin.pose_from_coordinates(q0)
        g = np.eye(4)
        g[:3, :3], g[:3, 3] = kin.rotation_from_quat(quat)[0], p[0]
        X = np.zeros((4, 4))
        X[:3, :3] = [[0, -u, 0], [u, 0, -kappa], [0, kappa, 0]]
        X[2, 3] = 1.0
        g1 = g @ expm(X * dl)
        quat1, p1 = kin.step(quat, p, kappa, u, dl)
        # expm (Pade) and the closed form agree to rounding: 1e-13 on O(1) entries.
        np.testing.assert_allclose(kin.rotation_from_quat(quat1)[0], g1[:3, :3], atol=1e-13)
        np.testing.assert_allclose(p1[0], g1[:3, 3], atol=1e-13)


def test_euler_round_trip_and_reduced_coordinates():
    rng = np.random.default_rng(5)
    q = np.column_stack(
        [
            rng.normal(size=(50, 3)),
            rng.uniform(-3, 3, 50),
            rng.uniform(-1.5, 1.5, 50),
            rng.uniform(-3, 3, 50),
        ]
    )
    quat, p = kin.pose_from_coordinates(q)
    np.testing.assert_allclose(kin.coordinates_from_pose(quat, p), q, atol=1e-12)
    np.testing.assert_allclose(kin.reduced_from_pose(quat, p), q[:, [0, 4, 5]], atol=1e-12)
    # The quaternion and the Euler matrix describe the same rotation.
    R = kin.rotation_from_euler(q[:, 3], q[:, 4], q[:, 5])
    np.testing.assert_allclose(kin.rotation_from_quat(quat), R, atol=1e-14)
    np.testing.assert_allclose(kin.euler_from_rotation(R)[1], q[:, 4], atol=1e-12)
    # Orthonormal by construction.
    np.testing.assert_allclose(
        R @ np.transpose(R, (0, 2, 1)), np.broadcast_to(np.eye(3), R.shape), atol=1e-14
    )
