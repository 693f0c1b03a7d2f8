"""The continuous mode's error-controlled integrators (Dormand-Prince 5(4) and Rodas4,
dense output onto the rows) against closed-form answers and each other, and the
fixed-step RK4's and the stiffness warnings."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.linalg import expm

import needlesim
from needlesim.control import gains_from_poles

POLES = [-10.0, -20.0, -30.0]


def _state_feedback(**over):
    """Kallem-Cowan on the true state at the true kappa: in w = (x, sin b, k cos b sin g)
    the closed loop is exactly linear, w' = A w, A the companion matrix of the poles
    (the law is far from its saturation and clamps here: |u| < 20 rad/m)."""
    base = {
        "measurement.type": "state", "observer.type": "none",
        "controller.type": "kallem_cowan", "controller.kappa_nominal": 6.0,
        "needle.kappa": 6.0, "controller.poles": POLES,
        "initial.x": 1e-3, "initial.beta": 0.02, "initial.gamma": 0.1,
        "measurement.mode": "continuous", "insertion.length": 0.5,
    }  # fmt: skip
    return needlesim.load("paper_baseline", {**base, **over})


def _exact_w(l: np.ndarray, s) -> np.ndarray:
    """w(l) = expm(A l) w(0), an independent computation (scipy's matrix exponential)."""
    k = gains_from_poles(POLES)
    A = np.array([[0, 1, 0], [0, 0, 1], [-k[0], -k[1], -k[2]]], float)
    ini, kap = s["initial"], s["needle"]["kappa"]
    w0 = np.array([ini["x"], np.sin(ini["beta"]), kap * np.cos(ini["beta"]) * np.sin(ini["gamma"])])
    return np.array([expm(A * li) @ w0 for li in l])


def _w(r, kap=6.0) -> np.ndarray:
    b, g = r["beta"], r["gamma"]
    return np.column_stack([r["x"], np.sin(b), kap * np.cos(b) * np.sin(g)])


def _error(**over) -> float:
    s = _state_feedback(**over)
    r = needlesim.simulate(s)
    return float(np.abs(_w(r) - _exact_w(r["l"], s)).max())


def test_dopri5_meets_its_tolerance_against_the_closed_form():
    # The global error over 0.5 m (a stable loop: errors decay at the poles' rate) stays
    # within a few local tolerances of the largest component: 1e-8 relative of |w3| ~ 0.6
    # plus the absolute 1e-10, times 10 for the accumulation over the run's ~200 steps.
    err = _error()
    assert err < 10 * (1e-8 * 0.6 + 1e-10)
    # ... and it is the tolerance that sets it: 1e-5 is looser by orders of magnitude,
    # 1e-11 tighter (each measured against the same closed form).
    loose, tight = _error(**{"measurement.rtol": 1e-5, "measurement.atol": 1e-7}), _error(
        **{"measurement.rtol": 1e-11, "measurement.atol": 1e-13})  # fmt: skip
    assert tight < err < loose
    assert loose > 100 * tight


def test_rodas4_meets_its_tolerance_against_the_closed_form():
    # The same closed form and the same bound as dopri5's (the tolerance is per step,
    # whichever method takes it), and again the tolerance sets the error.
    rodas = {"measurement.integrator": "rodas4"}
    err = _error(**rodas)
    assert err < 10 * (1e-8 * 0.6 + 1e-10)
    loose = _error(**rodas, **{"measurement.rtol": 1e-5, "measurement.atol": 1e-7})
    tight = _error(**rodas, **{"measurement.rtol": 1e-11, "measurement.atol": 1e-13})
    assert tight < err < loose
    assert loose > 100 * tight


def test_rodas4_on_a_stiff_closed_form():
    # Poles at -1e4 .. -3e4 1/m: an explicit method's step is held to ~1e-4 m by
    # stability (dopri5 would warn), an L-stable one's is not. Rodas4 still meets the
    # tolerance against the closed form: the initial transient is resolved, the decayed
    # tail (|w| < 1e-100 past a few mm) costs nothing. Small initial values keep the law
    # linear (|u| ~ 1 rad/m, far from u_max and the angle clamps).
    global POLES
    old, POLES = POLES, [-1e4, -2e4, -3e4]
    try:
        over = {"controller.poles": POLES, "initial.x": 1e-13, "initial.beta": 1e-9,
                "initial.gamma": 1e-8, "measurement.integrator": "rodas4"}  # fmt: skip
        with warnings.catch_warnings():
            warnings.simplefilter("error", needlesim.NeedlesimWarning)  # (no stiffness one)
            err = _error(**over)
        # the scale of w: |w3| ~ 6e-8 at the start, so 1e-8 relative plus atol 1e-10,
        # times 10 for the accumulation (as above): atol sets this bound
        assert err < 10 * (1e-8 * 6e-8 + 1e-10)
        # with atol out of the way the error falls to the loop's rounding floor (w's
        # rounding at these gains, k1 = 6e12: dopri5 reaches the same 4.4e-14), far
        # below the atol-set bound, so the relative tolerance is met too
        fine = _error(**over, **{"measurement.atol": 1e-16})
        assert fine < 1e-13 < err
        # the same loop with dopri5 over 2 m: >= 2 x 3e4 / 3.3 = 18,182 steps by stability
        with pytest.warns(needlesim.StiffnessWarning, match="18,182 steps"):
            needlesim.simulate(_state_feedback(**{**over, "measurement.integrator": "dopri5",
                                                  "insertion.length": 2.0}))  # fmt: skip
    finally:
        POLES = old


def test_rodas4_agrees_with_a_tight_dopri5_on_the_stiff_observer():
    # The benchmarks' stiff case (observer eps 1e-4 m: error poles ~ -1e4 1/m), shortened
    # to 0.3 m. The reference is the other integrator (an explicit method, its own code)
    # at rtol 1e-11, far tighter than rodas4's default 1e-8: the difference is rodas4's
    # error, and it must be of the tolerance's order (global error of a decaying loop:
    # 1e-8 relative of |beta| <= 0.3 rad, 10x for accumulation, plus the reference's own).
    base = needlesim.load("paper_adaptive", {"observer.eps": 1e-4, "insertion.length": 0.3,
                                             "controller.poles": [-10.0] * 3,
                                             "observer.a": [3.0, 3.0, 1.0]})  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error", needlesim.NeedlesimWarning)
        r = needlesim.simulate(base.replace(measurement={"integrator": "rodas4"}))
    ref = needlesim.simulate(base.replace(measurement={"rtol": 1e-11, "atol": 1e-13}))
    for k in ("x", "beta", "gamma", "kappa_hat", "w_hat_3"):
        scale = np.abs(ref[k]).max()
        assert np.abs(r[k] - ref[k]).max() <= 10 * (1e-8 * scale + 1e-10), k
    assert r.summary.stopped_reason == "completed"


def test_the_rows_are_the_dense_output_not_the_steps():
    # Rows every 0.1 mm and every 1 mm: the same trajectory at the shared rows, to the
    # dense output's accuracy (order 4, within the tolerance's scale): the row spacing
    # does not set the integration.
    fine = needlesim.simulate(_state_feedback(**{"measurement.step": 1e-4}))
    coarse = needlesim.simulate(_state_feedback(**{"measurement.step": 1e-3}))
    np.testing.assert_allclose(fine["x"][::10], coarse["x"], rtol=0, atol=1e-10)
    assert len(fine["l"]) == 5001 and len(coarse["l"]) == 501


def test_rk4_at_a_step_too_coarse_for_the_observer_warns():
    # The high-gain observer at eps = 1e-4 m has error poles at -1e4 1/m: RK4 at a step
    # of 1e-4 m (h |pole| = 1) is inside RK4's stability region but far outside its
    # accuracy region; needlesim says so. dopri5 needs no warning (its step adapts).
    over = {"observer.eps": 1e-4, "insertion.length": 0.05, "measurement.integrator": "rk4"}
    s = needlesim.load("paper_adaptive", over)
    with pytest.warns(needlesim.AccuracyWarning, match=r"measurement.step.*observer"):
        needlesim.simulate(s)
    with warnings.catch_warnings():
        warnings.simplefilter("error", needlesim.AccuracyWarning)
        needlesim.simulate(s.replace(measurement={"integrator": "dopri5"}))


def test_a_stalled_integration_stops_with_its_rows_and_says_so():
    # eps 1e-6 m puts the observer's error poles at -1e6 1/m: an explicit integrator's
    # step is held to ~3e-6 m by stability, so 10 m would take ~3e6 steps. The run stops
    # at DP_MAX_STEPS (1e6, about a second) with its finished rows, finite, and the
    # reason, instead of crawling on.
    s = needlesim.load("paper_adaptive", {"observer.eps": 1e-6, "insertion.length": 10.0,
                                          "measurement.step": 1e-3})  # fmt: skip
    with pytest.warns(needlesim.StiffnessWarning, match=r"1e\+06 1/m.*3,030,\d{3} steps"):
        r = needlesim.simulate(s)  # told beforehand: 10 m x 1e6 1/m / 3.3
    assert r.summary.stopped_reason == "integration_stalled"
    assert 0 < r.summary.final_l < 10.0 and r.summary.nan_free
    assert np.isfinite(r["x"]).all() and r["l"][-1] == r.summary.final_l
    # The stability bound the warning uses: DP_MAX_STEPS steps of at most 3.3 / |pole|
    # each cannot cover more than this (it is a bound, not an estimate: the step
    # controller stays a little below the stability limit).
    from needlesim.loop import accuracy
    from needlesim.loop.kernel import DP_MAX_STEPS

    assert r.summary.final_l <= DP_MAX_STEPS * accuracy.DP_STABILITY / 1e6


def test_a_loop_stiff_for_dopri5_warns_and_the_paper_case_does_not():
    # eps 1e-4 m over 4 m (the benchmarks' stiff case): >= 4 x 1e4 / 3.3 = 12,121 steps
    stiff = needlesim.load("paper_adaptive", {"observer.eps": 1e-4, "insertion.length": 4.0})
    with pytest.warns(needlesim.StiffnessWarning, match=r"observer.*12,121 steps"):
        needlesim.simulate(stiff.replace(insertion={"length": 4.0}, measurement={"step": 0.01}))
    with warnings.catch_warnings():
        warnings.simplefilter("error", needlesim.NeedlesimWarning)
        needlesim.simulate(needlesim.load("paper_adaptive"))  # 394 steps: not stiff
        needlesim.simulate(stiff.replace(measurement={"mode": "sampled"}))  # the exact hold


#: The kernel's estimator x controller combinations, as scenarios of the stiff loop.
_COMBOS = {
    (est, ctrl): {
        "observer.type": "high_gain" if est == "hgo" else "none",
        "measurement.type": "x" if est == "hgo" else "state",
        "controller.type": ctrl,
        "observer.eps": 1e-4,
    }
    for est in ("hgo", "none")
    for ctrl in ("adaptive", "kallem_cowan", "none")
}


@pytest.mark.parametrize("combo", list(_COMBOS), ids=lambda c: "-".join(c))
def test_rodas4s_jacobian_and_its_structure_against_differences(combo):
    # Rodas4's Jacobian (forward differences, the observer's exact gain entries, with
    # the high-gain observer the plant's analytic angle columns) against central
    # differences of the kernel's own rates at random states, in every estimator x
    # controller combination the kernel runs; and the structure its solve relies on:
    # no rate depends on y or z, only y' and z' on alpha (ROS_PASSIVE). The gain terms
    # H (x - w_hat_1) (H up to a3 / eps^3 = 1e12) are left out of the differenced rates
    # (their rounding, 1e12 x ulp(x), would swamp the differences) and their exact
    # entries checked on their own.
    # Tolerance: 1e-5 of the column's largest entry, plus 1e-3 absolute for the forward
    # differences' rounding at their smallest step (eps |f| / (1.5e-8 x 1e-5), |f| <~ 1e3
    # here); measured: at most 0.2 of it in any combination. A wrong entry (a zero, a
    # sign) larger than that tolerance is caught; the few entries below it (~1e-6 ..
    # 1e-3 of a column's scale) are not checked here.
    from needlesim.loop import compose
    from needlesim.loop.batch import Batch

    s = needlesim.load("paper_adaptive", _COMBOS[combo])
    b = Batch.from_scenarios([s])
    est, ctrl = compose.parts(b)
    kk, lay, P = compose.module(est, ctrl), compose.layout(est, ctrl), compose.params(b, est, ctrl)
    nx = lay.nx
    ce, cc, th0 = est.consts(P.est[0]), ctrl.consts(P.ctrl[0]), float(b.kappa_nominal[0])
    kap = float(b.params.kappa[0])
    gain = np.zeros((nx, nx))  # the exact gain entries
    hgo = combo[0] == "hgo"
    if hgo:
        H = np.array(ce[2:5])
        gain[6:9, 0], gain[6:9, 6] = H, -H
    used = range(nx)
    c0 = est.no_gain(ce)  # the constants with H = 0
    out = np.empty((1, nx))

    def rates(state):
        kk._closed_loop_rates(state, kap, th0, c0, cc, out, 0)
        return out[0].copy()

    rng = np.random.default_rng(7)
    work = np.zeros((kk.w_rows(nx), nx))
    for _ in range(5):
        y13 = np.concatenate([rng.uniform(-2e-3, 2e-3, 3), rng.uniform(-0.3, 0.3, 3),
                              [rng.uniform(-2e-3, 2e-3), rng.uniform(-0.2, 0.2),
                               rng.uniform(-0.5, 0.5), rng.uniform(3.0, 8.0)],
                              rng.uniform(-0.2, 0.2, 3)])  # fmt: skip
        # (q, w_hat, th, zeta) to this combination's layout
        keep = list(range(6)) + (list(range(6, 9)) if hgo else []) + (
            list(range(9, 13)) if lay.adapts else [])  # fmt: skip
        y = y13[keep]
        f = np.zeros((7, nx))
        kk._ros_jacobian(y.copy(), kap, th0, ce, cc, work, f)
        # ... which also hands back f(y), the same bits as the rates evaluated directly
        direct = np.empty((1, nx))
        kk._closed_loop_rates(y.copy(), kap, th0, ce, cc, direct, 0)
        np.testing.assert_array_equal(f[6], direct[0])
        J = work[kk.W_J : kk.W_J + nx] - gain
        ref = np.zeros_like(J)
        for j in used:
            d = 1e-6 * max(abs(y[j]), 1e-3)
            yp, ym = y.copy(), y.copy()
            yp[j] += d
            ym[j] -= d
            ref[:, j] = (rates(yp) - rates(ym)) / (2 * d)
        for j in used:
            scale = np.abs(ref[:, j]).max()
            np.testing.assert_allclose(J[:, j], ref[:, j], rtol=0, atol=1e-5 * scale + 1e-3,
                                       err_msg=f"column {j}")  # fmt: skip
        if hgo:
            np.testing.assert_array_equal(
                work[kk.W_J + 6 : kk.W_J + 9][:, [0, 6]] - J[6:9][:, [0, 6]], gain[6:9][:, [0, 6]]
            )  # fmt: skip
        assert not ref[:, 1:3].any()  # y, z: no rate depends on them
        assert not np.delete(ref[:, 3], [1, 2]).any()  # alpha: only y' and z'
