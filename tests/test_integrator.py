"""The continuous mode's error-controlled integrator (Dormand-Prince 5(4), dense
output onto the rows) against closed-form answers, and the fixed-step RK4's warning."""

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
    from needlesim import simulation
    from needlesim.loop.kernel import DP_MAX_STEPS

    assert r.summary.final_l <= DP_MAX_STEPS * simulation.DP_STABILITY / 1e6


def test_a_loop_stiff_for_dopri5_warns_and_the_paper_case_does_not():
    # eps 1e-4 m over 4 m (the benchmarks' stiff case): >= 4 x 1e4 / 3.3 = 12,121 steps
    stiff = needlesim.load("paper_adaptive", {"observer.eps": 1e-4, "insertion.length": 4.0})
    with pytest.warns(needlesim.StiffnessWarning, match=r"observer.*12,121 steps"):
        needlesim.simulate(stiff.replace(insertion={"length": 4.0}, measurement={"step": 0.01}))
    with warnings.catch_warnings():
        warnings.simplefilter("error", needlesim.NeedlesimWarning)
        needlesim.simulate(needlesim.load("paper_adaptive"))  # 394 steps: not stiff
        needlesim.simulate(stiff.replace(measurement={"mode": "sampled"}))  # the exact hold
