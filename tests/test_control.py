"""Observers and controllers against analytic answers (linear systems, Lyapunov)."""

import numpy as np
import pytest
from scipy.linalg import expm

import needlesim
from needlesim import control as ctl
from needlesim import scenario
from needlesim.loop.batch import control_step, latency_steps


def _scenario(**sections):
    """The test case (schema defaults elsewhere), then ``sections`` as Python values:
    ``_scenario(controller={"type": "adaptive"}, initial={"beta": 0.1})``."""
    raw = {
        "needle": {"kappa": 6.0},
        "insertion": {"length": 0.2, "speed": 1e-3},
        "initial": {"x": 1e-3, "beta": 0.05, "gamma": 0.1},
        "controller": {"type": "kallem_cowan", "kappa_nominal": 6.0},
        "observer": {"type": "none"},
        "measurement": {"type": "state", "mode": "continuous", "step": 1e-4},
    }
    return scenario.validate(raw, "test").replace(**sections)


def _run(s, engine="auto"):
    return needlesim.simulate(s, engine=engine).columns


def test_gains_from_poles_give_the_designed_polynomial():
    k = ctl.gains_from_poles([-10, -20, -30])
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(ctl.companion(k)).real), [-30, -20, -10])


def test_true_kappa_state_feedback_follows_the_designed_linear_system():
    s = _scenario()
    c = _run(s)
    kappa = 6.0
    p = np.column_stack([c["x"], c["beta"], c["gamma"]])
    w = ctl.W(p, kappa)
    A = ctl.companion(ctl.gains_from_poles(s["controller"]["poles"]))
    w_lin = np.array([expm(A * l) @ w[0] for l in c["l"]])
    # RK4 with h = 1e-4 m on poles at -25 1/m: global error ~ (h * 25)^4 ~ 4e-11 times the
    # state scale; 1e-8 is the bound and leaves two orders of margin.
    np.testing.assert_allclose(w, w_lin, atol=1e-8)
    assert np.abs(w[0]).max() > 1e-3  # the comparison is not trivially between zeros


def test_observer_error_decays_at_the_designed_rate():
    obs = ctl.HighGainObserver(np.array([[3.0, 3.0, 1.0]]), np.array([0.01]))
    poles = obs.error_poles()
    np.testing.assert_allclose(poles.real, -100.0, rtol=1e-4)  # (s+1)^3 / eps, eps = 0.01 m
    # Truth: w3' = c constant, so phi0 = c is the exact nominal model and the error
    # obeys e' = A_o e exactly. Integrate the observer ODE by RK4 with y(l) at each stage.
    c3, h, n = 2.0, 1e-5, 6000

    def w_true(l):
        # An exact chain w1' = w2, w2' = w3, w3' = c3.
        return np.array(
            [
                c3 * l**3 / 6 + 0.25 * l**2 + 0.1 * l + 0.01,
                c3 * l**2 / 2 + 0.5 * l + 0.1,
                c3 * l + 0.5,
            ]
        )

    def rates(w, l):
        return obs.rates(w, np.array([w_true(l)[0]]), np.array([c3]))

    w_hat = np.zeros((1, 3))
    l_grid = np.arange(n + 1) * h
    errs = [w_hat[0] - w_true(0.0)]
    for li in l_grid[:-1]:
        k1 = rates(w_hat, li)
        k2 = rates(w_hat + h / 2 * k1, li + h / 2)
        k3 = rates(w_hat + h / 2 * k2, li + h / 2)
        k4 = rates(w_hat + h * k3, li + h)
        w_hat = w_hat + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        errs.append(w_hat[0] - w_true(li + h))
    errs = np.array(errs)
    A_o = obs.A_o()[0]
    e_lin = np.array([expm(A_o * li) @ errs[0] for li in l_grid[::500]])
    # RK4 at h / eps = 1e-3: relative error ~ 1e-12 per unit; 1e-7 of the peak is generous
    # against rounding in the 1e6-scale gains a3 / eps^3.
    scale = np.abs(errs).max(axis=0)
    np.testing.assert_array_less(np.abs(errs[::500] - e_lin).max(axis=0) / scale, 1e-7)

    # Decay at the designed rate: a triple pole at -100 1/m has the envelope
    # l^2 exp(-100 l) after the peaking. The rate fitted to that envelope between 4 and 6
    # eps lies within 25 % of 100 1/m (the lower-order terms l and 1 of the triple-pole
    # response still bias it there); a wrong pole by a factor 1.5 would fail.
    def norm_at(l):
        return np.linalg.norm(errs[int(round(l / h))])

    l1, l2 = 0.04, 0.06
    rate = -(np.log(norm_at(l2) / norm_at(l1)) - 2 * np.log(l2 / l1)) / (l2 - l1)
    assert rate == pytest.approx(100.0, rel=0.25)


def test_observer_zoh_discretisation_is_exact_for_held_inputs():
    obs = ctl.HighGainObserver(
        np.array([[3.0, 3.0, 1.0], [6.0, 11.0, 6.0]]), np.array([5e-3, 2e-3])
    )
    dl = 1e-3  # dl / eps up to 0.5: an explicit scheme would be poor, the ZOH map is exact
    Ad, by, bphi = obs.discretise(dl)
    w0 = np.array([[1e-3, 0.1, 2.0], [-2e-3, 0.05, -1.0]])
    y, phi0 = np.array([2e-3, 1e-3]), np.array([0.3, -0.2])
    w1 = np.einsum("nij,nj->ni", Ad, w0) + by * y[:, None] + bphi * phi0[:, None]
    # Reference: RK4 on the continuous observer with 1e4 substeps (error ~ (h/eps)^4).
    w = w0.copy()
    h = dl / 10_000
    for _ in range(10_000):
        k1 = obs.rates(w, y, phi0)
        k2 = obs.rates(w + h / 2 * k1, y, phi0)
        k3 = obs.rates(w + h / 2 * k2, y, phi0)
        k4 = obs.rates(w + h * k3, y, phi0)
        w = w + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(w1, w, rtol=1e-9, atol=1e-12)


def _lyapunov_along(c, s, kappa_true=6.0):
    """V = e'Pe + (kappa - th)^2 / Gamma along a run, e = W(p, th) - zeta."""
    n = len(c["kappa_hat"])
    cc = s["controller"]
    ap = ctl.AdaptiveParams.build(
        [cc["adaptation_gain"]] * n,
        [cc["lambda_poles"]] * n,
        [cc["q"]] * n,
        [cc["kappa_min"]] * n,
        [cc["kappa_max"]] * n,
    )
    p = np.column_stack([c["x"], c["beta"], c["gamma"]])
    th = c["kappa_hat"]
    zeta = np.column_stack([c["zeta_1"], c["zeta_2"], c["zeta_3"]])
    e = ctl.W(p, th) - zeta
    return ctl.lyapunov_value(e, kappa_true - th, ap), th


def test_adaptive_state_feedback_lyapunov_function_never_increases():
    s = _scenario(
        controller={"type": "adaptive", "kappa_nominal": 4.0, "adaptation_gain": 1e4},
        insertion={"length": 0.15},
        initial={"beta": 0.1, "gamma": 0.4},
    )
    c = _run(s)
    V, th = _lyapunov_along(c, s)
    assert V[0] > 0.0 and abs(th[-1] - th[0]) > 1e-3  # adaptation did something
    # RK4 local error ~ h^5 |d5 V| is far below 1e-12 per step; allow that much growth.
    assert np.diff(V).max() <= 1e-12 * max(1.0, V[0]), np.diff(V).max()
    # And V' = -e'Qe < 0 wherever e != 0: it decreased overall.
    assert V[-1] < V[0]


def test_projection_keeps_kappa_hat_in_bounds():
    s = _scenario(
        controller={"type": "adaptive", "kappa_nominal": 4.0, "adaptation_gain": 1e4,
                    "kappa_min": 3.9, "kappa_max": 4.1},
        observer={"type": "high_gain"},
        measurement={"type": "x", "mode": "sampled"},
        initial={"beta": 0.2, "gamma": 0.8},
    )  # fmt: skip
    c = _run(s)
    th = c["kappa_hat"]
    assert th.min() >= 3.9 and th.max() <= 4.1
    # The strong gain drives the estimate onto a bound, so the bound was exercised.
    assert np.isclose(th, 3.9).any() or np.isclose(th, 4.1).any()


@pytest.mark.parametrize("gamma0", [np.pi / 2, np.pi / 2 - 1e-9, -np.pi / 2])
def test_singular_set_gives_no_nan(gamma0):
    # The continuous mode runs on the kernel only; a sampled run on either driver.
    for mode, engine in (("continuous", "kernel"), ("sampled", "kernel"), ("sampled", "steps")):
        s = _scenario(
            initial={"gamma": float(gamma0), "beta": 0.3},
            measurement={"mode": mode},
            insertion={"length": 0.05},
        )
        c = _run(s, engine)
        for k in ("x", "beta", "gamma", "u"):
            assert np.isfinite(c[k]).all(), (k, mode, engine)
        assert np.abs(c["u"]).max() <= s["controller"]["u_max"]


def test_linearising_law_guard_and_bound():
    params = ctl.ControlParams(
        np.array([[1e3, 1e2, 10.0]]), np.array([50.0]), np.array([1.2]), np.array([1.3])
    )
    # Exactly on the singular set the denominator is replaced by c_min (sign kept:
    # cos(pi/2) = +6e-17), and u is clipped: w = (0, 0, 6), v = -60,
    # u = -60 / (6 cos(1.2) cos(1.3)) = -103.2 rad/m, clipped to -u_max.
    u = ctl.linearising_control(np.array([[0.0, 0.0, np.pi / 2]]), np.array([6.0]), params)
    assert u[0] == -50.0
    # Away from it the law is the textbook formula.
    p = np.array([[1e-3, 0.1, 0.2]])
    u = ctl.linearising_control(p, np.array([6.0]), params)
    w = ctl.W(p, 6.0)[0]
    v = -(params.gains[0] @ w)
    expected = (v + 36 * np.sin(0.1)) / (6 * np.cos(0.1) * np.cos(0.2))
    assert u[0] == pytest.approx(np.clip(expected, -50, 50), rel=1e-14)


def test_projection_stops_an_outward_rate_at_the_bounds_and_zeta_uses_it():
    ap = ctl.AdaptiveParams.build(
        [1e4] * 2, [[-50.0] * 3] * 2, [[1.0] * 3] * 2, [3.0] * 2, [5.0] * 2
    )
    # A state whose g1' P e is nonzero: e = W(p, th) - zeta with zeta = 0.
    p = np.array([[1e-3, 0.1, 0.4], [1e-3, 0.1, 0.4]])
    u = np.array([2.0, 2.0])
    free, _ = ctl.adaptation_rates(p, np.array([4.0, 4.0]), np.zeros((2, 3)), u, ap)
    assert free[0] != 0.0
    sign = np.sign(free[0])
    # Put run 0 on the bound the rate points to, run 1 on the other one.
    th = np.array([5.0, 3.0]) if sign > 0 else np.array([3.0, 5.0])
    dth, dzeta = ctl.adaptation_rates(p, th, np.zeros((2, 3)), u, ap)
    assert dth[0] == 0.0  # outward: stopped
    assert dth[1] != 0.0 and np.sign(dth[1]) == sign  # inward: free
    # zeta' = g0 + g1 th + g2 th' - Lambda e uses the projected th'. The model's terms,
    # written out here as the independent reference (docs/model.md section 3):
    # g0 = (sin b, 0, th cos b cos g u), g1 = (0, cos b sin g, -th sin b),
    # g2 = (0, 0, cos b sin g).
    b, g = p[:, 1], p[:, 2]
    zero = np.zeros_like(b)
    g0 = np.column_stack([np.sin(b), zero, th * np.cos(b) * np.cos(g) * u])
    g1 = np.column_stack([zero, np.cos(b) * np.sin(g), -th * np.sin(b)])
    g2 = np.column_stack([zero, zero, np.cos(b) * np.sin(g)])
    e = np.column_stack([p[:, 0], np.sin(b), th * np.cos(b) * np.sin(g)])  # W(p, th) - 0
    # The same few products and sums in another order: agreement to rounding (1e-14).
    expected = g0 + g1 * th[:, None] + g2 * dth[:, None] - e * ap.lam
    np.testing.assert_allclose(dzeta, expected, rtol=1e-14, atol=0)


def test_guard_replaces_the_singular_denominator_by_c_min_exactly():
    params = ctl.ControlParams(
        np.array([[1e3, 1e2, 10.0]]), np.array([1e30]), np.array([1.2]), np.array([1.3])
    )
    for gamma in (np.pi / 2, -np.pi / 2, np.pi / 2 + 1e-7):
        p = np.array([[1e-3, 0.2, gamma]])
        th = 6.0
        u = ctl.linearising_control(p, np.array([th]), params)[0]
        w = ctl.W(p, th)[0]
        v = -(params.gains[0] @ w)
        c = np.cos(0.2) * np.cos(gamma)
        c_guarded = np.copysign(params.c_min[0], c if c != 0 else 1.0)
        # u_max = 1e30 cannot clip, so only the guard keeps u finite and it is exact.
        assert u == pytest.approx((v + th * th * np.sin(0.2)) / (th * c_guarded), rel=1e-12)


def test_sampled_adaptation_is_stable_for_any_step_and_keeps_v_nonincreasing():
    # A stiff auxiliary system (Lambda = -3e4 1/m) at a 1.3e-4 m step: h |lambda| = 4,
    # where an explicit Euler step diverges. The exact ZOH update stays finite.
    s = _scenario(
        controller={"type": "adaptive", "kappa_nominal": 4.0, "lambda_poles": [-3e4] * 3},
        measurement={"mode": "sampled", "rate": 7.5},
        insertion={"speed": 1e-3, "length": 0.1},
    )
    c = _run(s)
    assert np.isfinite(c["kappa_hat"]).all() and np.isfinite(c["zeta_3"]).all()

    # In state feedback V = e'Pe + (kappa - th)^2 / Gamma has V' = -e'Qe in continuous
    # time. The sampled loop holds u and the rates over a step, so V may rise per step by
    # a local error O(h^2): check that the largest rise shrinks ~16x when h shrinks 4x
    # (at least 8x), so the rises are discretisation error and not a wrong sign.
    def max_rise(rate):
        s = _scenario(
            controller={"type": "adaptive", "kappa_nominal": 4.0, "adaptation_gain": 1e4},
            measurement={"mode": "sampled", "rate": rate},
            insertion={"length": 0.15},
            initial={"beta": 0.1, "gamma": 0.4},
        )
        c = _run(s)
        V, th = _lyapunov_along(c, s)
        assert abs(th[-1] - th[0]) > 1e-3 and V[-1] < V[0]
        return np.diff(V).max()

    coarse, fine = max_rise(10.0), max_rise(40.0)
    assert coarse > 0 and coarse / max(fine, 1e-300) > 8.0, (coarse, fine)


def test_latency_delays_the_measurement_by_whole_control_steps():
    # 0.4 s at 1 mm/s is 0.4 mm of insertion: 3 control steps of 0.1333 mm at 7.5 Hz.
    s = _scenario(
        observer={"type": "high_gain"},
        measurement={"type": "x", "mode": "sampled", "rate": 7.5},
        imaging={"latency": 0.4},
        insertion={"length": 0.02},
        initial={"beta": 0.1, "gamma": 0.4},
    )
    dl = control_step(s)
    assert dl == pytest.approx(1e-3 / 7.5, rel=1e-15) and latency_steps(s) == 3
    c = _run(s)
    # Recover the measurement y_k that entered the observer's exact ZOH update from the
    # recorded states: w[k+1] = Ad w[k] + by y_k + bphi phi0_k, with the ZOH built here
    # from the scenario's own a and eps.
    obs = ctl.HighGainObserver(np.array([s.observer.a]), np.array([s.observer.eps]))
    Ad, by, bphi = obs.discretise(dl)
    w = np.column_stack([c["w_hat_1"], c["w_hat_2"], c["w_hat_3"]])
    p_hat = np.column_stack([c["x_hat"], c["beta_hat"], c["gamma_hat"]])
    phi0 = ctl.phi(p_hat, c["u"], c["kappa_hat"])
    y = (w[1:, 0] - w[:-1] @ Ad[0, 0] - bphi[0, 0] * phi0[:-1]) / by[0, 0]
    # y_k is the tip's x three steps earlier, and the entry point before that. The
    # inversion divides by by[0] ~ 0.1, so rounding of the 1e-3 m states grows to ~1e-13.
    expected = np.concatenate([np.full(3, c["x"][0]), c["x"][:-4]])
    np.testing.assert_allclose(y[:-1], expected[: len(y) - 1], rtol=0, atol=1e-12)
    assert np.abs(np.diff(c["x"][:5])).max() > 1e-6  # the delay is visible: x moves


def test_lyapunov_P_closed_form_is_scipys_solution():
    # Diagonal Lambda and Q (every scenario's) take the closed form P_ii = Q_ii / (-2
    # Lambda_ii); it must be scipy's solution, and a full Lambda still goes to scipy.
    import scipy.linalg

    from needlesim.control import lyapunov_P

    lam, q = np.diag([-50.0, -20.0, -7.0]), np.diag([1.0, 3.0, 0.5])
    want = scipy.linalg.solve_continuous_lyapunov(lam.T, -q)
    np.testing.assert_allclose(lyapunov_P(lam, q), want, rtol=1e-13, atol=0)
    full = lam + np.array([[0, 1.0, 0], [0, 0, 2.0], [0, 0, 0]])
    P = lyapunov_P(full, q)
    np.testing.assert_allclose(full.T @ P + P @ full, -q, atol=1e-12)
