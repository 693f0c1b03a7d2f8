"""The EKF observer (needlesim/estimators/ekf.py) standalone and in the closed loop."""

from __future__ import annotations

import numpy as np
import pytest

import needlesim
from needlesim import estimators, scenario
from needlesim import kinematics as kin
from needlesim.errors import ScenarioError
from needlesim.estimators import ekf as E
from needlesim.loop.batch import Batch
from needlesim.simulation import engines_for

DL = 1e-3 / 7.5  # the loop's control step at 1 mm/s and 7.5 Hz, m


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)
    n = 50
    s = np.column_stack(
        [
            rng.normal(0, 0.01, (n, 3)),
            rng.uniform(-np.pi, np.pi, n),
            rng.uniform(-1.2, 1.2, n),  # |beta| < 1.2: cos(beta) > 0.36, far from the clip
            rng.uniform(-np.pi, np.pi, n),
            rng.uniform(1.0, 20.0, n),
        ]
    )
    u = rng.normal(0, 50, n)
    A = E.jacobian(s, u)
    h = 1e-6
    fd = np.empty_like(A)
    for j in range(7):
        d = np.zeros(7)
        d[j] = h
        fd[:, :, j] = (E.rates(s + d, u) - E.rates(s - d, u)) / (2 * h)
    # Central differences: truncation h^2 |f'''| / 6 with |f'''| <~ 20 / cos^4(1.2) ~ 1e3
    # gives ~2e-10; rounding eps |f| / h ~ 1e-16 * 60 / 1e-6 ~ 1e-8. 1e-6 covers both.
    np.testing.assert_allclose(A, fd, rtol=0, atol=1e-6)
    # The clip keeps F finite at the singular set cos(beta) = 0.
    s_sing = s[:1].copy()
    s_sing[0, 4] = np.pi / 2
    assert np.isfinite(E.jacobian(s_sing)).all()


def _helix_truth(n, steps, kappa_of_l, u, q0):
    """Exact SE(3) truth for n needles at spin u (rad/m): list of (quat, p) per step."""
    quat, p = kin.pose_from_coordinates(np.tile(q0, (n, 1)))
    out = [(quat, p)]
    for k in range(steps):
        quat, p = kin.step(quat, p, kappa_of_l(k * DL), u, DL)
        out.append((quat, p))
    return out


def test_noise_free_tracking_and_exact_mean_on_helix():
    q0 = np.array([1e-3, 0.0, 0.005, 0.1, 0.2, 0.5])
    kappa, u, steps = 8.0, 20.0, 2000  # a helix, 0.27 m long
    truth = _helix_truth(1, steps, lambda l: kappa, u, q0)
    f = E.EKF.build(1, position_std=1e-6, kappa_walk=1.0, angle_walk=0.05)
    s, P = f.initial(truth[0][1], q0[3:], kappa)
    for k in range(steps + 1):
        quat, p = truth[k]
        if k:
            s, P = f.update(s, P, p)
        # The filter's state is the true state (rounding only: ~1e-13 after 2000 steps
        # of products of unit quaternions; 1e-9 leaves room).
        coords = kin.coordinates_from_pose(quat, p)
        np.testing.assert_allclose(s[:, :6], coords, rtol=0, atol=1e-9)
        assert s[0, 6] == pytest.approx(kappa, abs=1e-9)
        s_pred, P = f.predict(s, P, u, DL)
        # The mean prediction is exactly the SE(3) step of kinematics at the state's own
        # kappa (held over the step). Not at the true 8: the updates moved the state's
        # kappa by up to 2e-12 1/m, and at gamma ~ 1.77 rad (R11 small) that alone moves
        # gamma by 1e-15 rad; at the state's kappa 1e-15 is rounding of the read-back.
        q_exp, p_exp = kin.step(*kin.pose_from_coordinates(s[:, :6]), s[:, 6], u, DL)
        np.testing.assert_allclose(
            s_pred[:, :6], kin.coordinates_from_pose(q_exp, p_exp), rtol=0, atol=1e-15
        )
        s = s_pred
    # P stays symmetric positive definite.
    np.testing.assert_allclose(P, np.swapaxes(P, 1, 2), atol=0)
    assert (np.linalg.eigvalsh(P) > 0).all()


def _noisy_run(kappa_of_l, walk, n=8, length=0.3, sigma=3e-4, kappa0=4.2, u=3.0, seed=1):
    """Filter n noisy runs (independent noise) of one truth; returns l, kappa_hat, std."""
    q0 = np.array([0.0, 0.0, 0.005, 0.0, 0.1, 0.3])
    steps = round(length / DL)
    truth = _helix_truth(n, steps, kappa_of_l, u, q0)
    rng = np.random.default_rng(seed)
    f = E.EKF.build(n, position_std=sigma, kappa_walk=walk, angle_walk=0.05)
    ls, kh, sd = [], [], []
    for k in range(steps + 1):
        z = truth[k][1] + rng.standard_normal((n, 3)) * sigma
        if k == 0:
            # Prior angles off by (0.05, -0.05, 0.1) rad: within the 0.1 rad prior std.
            s, P = f.initial(z, np.tile(q0[3:] + [0.05, -0.05, 0.1], (n, 1)), kappa0)
        else:
            s, P = f.update(s, P, z)
        ls.append(k * DL)
        kh.append(s[:, 6].copy())
        sd.append(np.sqrt(P[:, 6, 6]))
        s, P = f.predict(s, P, u, DL)
    return np.array(ls), np.array(kh), np.array(sd)


def test_curvature_converges_from_30_percent_off():
    # Position noise 0.3 mm, kappa_nominal 4.2 = 0.7 * 6; slow helix u = 3 rad/m.
    l, kh, sd = _noisy_run(lambda l: 6.0, walk=0.5)
    err = kh[-1] - 6.0
    # The filter's own 3-sigma bound, for every one of the 8 noise realisations
    # (P(|N(0,1)| > 3) = 0.27 %; the seed is fixed, so this is deterministic).
    assert (np.abs(err) < 3 * sd[-1]).all(), (err, sd[-1])
    # ... and that bound is informative: the std shrank from 2.1 (50 % prior) to < 0.3.
    assert (sd[-1] < 0.3).all()
    # Consistency (not overconfident): RMS error over l in [0.1, 0.3] and over runs is
    # below 1.5 times the filter's std there.
    sel = l >= 0.1
    assert np.sqrt(np.mean((kh[sel] - 6.0) ** 2)) < 1.5 * sd[sel].mean()


def test_curvature_follows_a_layer_step():
    # kappa 6 -> 10 at l = 0.12 m (the layered scene's fat/muscle change), walk 5.
    def kap(l):
        return 6.0 if l < 0.12 else 10.0

    l, kh, sd = _noisy_run(kap, walk=5.0)
    before = np.searchsorted(l, 0.119)
    assert (np.abs(kh[before] - 6.0) < 3 * sd[before]).all()
    # From 4 cm after the step on (the filter's time constant at this walk is about
    # 2 cm in the numbers above), every estimate is within 3 sigma of 10.
    after = l >= 0.16
    assert (np.abs(kh[after] - 10.0) < 3 * sd[after]).all()
    assert np.sqrt(np.mean((kh[after] - 10.0) ** 2)) < 1.5 * sd[after].mean()


# ----------------------------------------------------------------- closed loop


def _hard_entry(observer: str, **extra) -> scenario.Scenario:
    """obstacles_offplane's hard entry (x = 3 mm, beta = 0.15) in homogeneous tissue,
    position measured with 0.3 mm noise at 7.5 Hz (no MuJoCo scene: fast)."""
    raw = {
        "seed": 0,
        "needle": {"kappa": 4.0},
        "insertion": {"length": 0.45, "speed": 1e-3},
        "initial": {"x": 3e-3, "z": 0.005, "beta": 0.15},
        "controller": {"type": "kallem_cowan", "kappa_nominal": 4.0, "poles": [-20.0] * 3},
        "observer": {"type": observer, **extra},
        "measurement": {"type": "position", "mode": "sampled", "rate": 7.5, "noise": 3e-4},
    }
    return scenario.validate(raw)


def test_closed_loop_ekf_settles_where_the_x_only_observer_does_not():
    r_hg, r_ekf = needlesim.simulate(
        [_hard_entry("high_gain"), _hard_entry("ekf", ekf_position_std=3e-4)]
    )
    hg, ek = r_hg.summary, r_ekf.summary
    print(
        "\nhigh_gain: settle", hg.settle_length, "max", hg.max_abs, "final", hg.final_abs,
        "\nekf:       settle", ek.settle_length, "max", ek.max_abs, "final", ek.final_abs,
        "kappa_hat", ek.final_kappa_hat,
    )  # fmt: skip
    assert ek.stopped_reason == "completed" and ek.nan_free
    # Settled: |x| < 0.5 mm and |beta|, |gamma| < 0.05 from some l to the end.
    assert np.isfinite(ek.settle_length)
    # Roll estimated through gamma's wrap-free integration: the needle never flips.
    assert ek.max_abs[2] < np.pi / 2
    # kappa estimate within the filter's own 3 sigma of the true 4 1/m, and that
    # sigma is below the 2 1/m (50 %) prior.
    sd = ek.final_kappa_hat_std
    assert abs(ek.final_kappa_hat - 4.0) < 3 * sd
    assert sd < 1.0
    # The paper's x-only observer with the principal-branch inverse loses the roll:
    # |gamma| passes pi/2 and x ends centimetres away.
    assert not np.isfinite(hg.settle_length)
    assert hg.max_abs[2] > np.pi / 2
    assert hg.final_abs[0] > 10 * ek.final_abs[0]


def test_schema_cross_checks():
    with pytest.raises(ScenarioError, match="measurement.type"):
        scenario.validate({"observer": {"type": "ekf"}, "measurement": {"type": "x"}})
    with pytest.raises(ScenarioError, match="measurement.mode"):
        scenario.validate(
            {"observer": {"type": "ekf"}, "measurement": {"type": "position", "mode": "continuous"}}
        )
    with pytest.raises(ScenarioError, match="controller.type"):
        scenario.validate(
            {
                "observer": {"type": "ekf"},
                "controller": {"type": "adaptive"},
                "measurement": {"type": "position"},
            }
        )
    with pytest.raises(ScenarioError, match="ekf_position_std"):
        scenario.validate(
            {
                "observer": {"type": "ekf", "ekf_position_std": 0.0},
                "controller": {"type": "kallem_cowan"},
                "measurement": {"type": "position"},
            }
        )


@pytest.mark.parametrize("name", ["obstacles_ekf", "layered_ekf"])
def test_bundled_ekf_scenarios_build(name):
    s = needlesim.load(name)
    est = estimators.build(Batch.from_scenarios([s]))
    # The EKF is the estimator (not the high-gain observer), with the file's noise level,
    # and as numpy code it runs on the per-step driver only.
    assert isinstance(est, estimators.EKFEstimator)
    assert est.ekf.position_std[0] == pytest.approx(3e-4)
    assert est.kernel is None and engines_for(s) == ["steps"]
