"""Benchmark: the paper's adaptive case, needlesim against scipy solve_ivp.

Runs in one process:
- needlesim continuous mode (fixed-step RK4) at the scenario's step and coarser steps;
- needlesim sampled mode at 7.5 Hz (a different, sampled-data loop: its error against
  the continuous reference is a modelling difference, not an integration error);
- scipy solve_ivp (RK45, rtol 1e-8, atol 1e-10, dense output) on the same continuous
  closed loop, the right-hand side being needlesim's own sim._closed_loop_rates.

Accuracy: max over the needlesim l grid of max(|dx|, |dbeta|, |dgamma|) against the
reference's dense output (m and rad mixed, as the issue defines max|dp|; gamma
differences wrapped to (-pi, pi]). Time: wall clock, best of --repeat runs.

    python benchmarks/paper_case.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.integrate import solve_ivp

from needlesim import control as ctl
from needlesim import scenario, sim


def load(overrides=()):
    return scenario.load(scenario.resolve("paper_adaptive"), list(overrides))


def run_needlesim(overrides=()):
    b = sim.Batch.from_scenarios([load(overrides)])
    t = time.perf_counter()
    r = sim.simulate(b)
    return r.run_columns(0), time.perf_counter() - t


def run_reference(rtol=1e-8, atol=1e-10, method="RK45"):
    """solve_ivp of the continuous closed loop, initial state as needlesim's."""
    b = sim.Batch.from_scenarios([load()])
    q0 = b.q0.copy()
    th0 = b.kappa_nominal.copy()
    w0 = np.zeros((1, 3))
    w0[0, 0] = q0[0, 0]  # observer starts at the first measurement (sim.simulate)
    zeta0 = ctl.W(ctl.W_inverse(w0, th0, b.params), th0)  # e(0) = 0
    y0 = np.concatenate([q0[0], w0[0], th0, zeta0[0]])
    adaptive = b.controller == "adaptive"

    def rhs(_l, y):
        q, w, th, zeta = y[None, :6], y[None, 6:9], y[6 + 3 : 10], y[None, 10:13]
        dq, dw, dth, dzeta = sim._closed_loop_rates(b, q, w, th, zeta, b.kappa, adaptive)
        return np.concatenate([dq[0], dw[0], dth, dzeta[0]])

    t = time.perf_counter()
    sol = solve_ivp(
        rhs, (0.0, b.length), y0, method=method, rtol=rtol, atol=atol, dense_output=True
    )
    return sol, time.perf_counter() - t


def max_dp(cols, sol):
    y = sol.sol(cols["l"])
    ref = np.vstack([y[0], y[4], y[5]])
    got = np.vstack([cols["x"], cols["beta"], cols["gamma"]])
    d = got - ref
    d[2] = sim.wrap_angle(d[2])
    return float(np.nanmax(np.abs(d)))


def best_of(fn, repeat):
    best, out = np.inf, None
    for _ in range(repeat):
        out, t = fn()
        best = min(best, t)
    return out, best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    sol, t_ref = best_of(run_reference, 1)
    print(
        f"solve_ivp RK45 rtol 1e-8 atol 1e-10: {t_ref:.2f} s, {sol.nfev} RHS evaluations, "
        f"status {sol.status}"
    )
    tight, _ = run_reference(1e-11, 1e-13, "DOP853")
    lg = np.linspace(0.0, float(sol.t[-1]), 4001)
    dref = np.abs(sol.sol(lg)[[0, 4, 5]] - tight.sol(lg)[[0, 4, 5]]).max()
    print(f"reference check: max|dp| RK45(1e-8) vs DOP853(rtol 1e-11) = {dref:.1e}")
    base = load()
    print(
        f"scenario paper_adaptive: length {base['insertion']['length']} m, "
        f"default step {base['measurement']['step']:g} m"
    )
    print(f"{'mode':34s} {'time (s)':>9s} {'max|dp|':>10s} {'ref/needlesim':>14s}")
    rows = []
    for step in (1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 4e-3):
        (cols, t) = best_of(lambda s=step: run_needlesim([f"measurement.step={s}"]), args.repeat)
        err = max_dp(cols, sol)
        rows.append((step, t, err))
        print(
            f"{'continuous RK4 step ' + format(step, 'g') + ' m':34s} {t:9.3f} "
            f"{err:10.2e} {t_ref / t:14.2f}"
        )
    cols, t = best_of(
        lambda: run_needlesim(["measurement.mode=sampled", "measurement.rate=7.5"]), args.repeat
    )
    print(
        f"{'sampled 7.5 Hz (dl 0.133 mm)':34s} {t:9.3f} {max_dp(cols, sol):10.2e} "
        f"{t_ref / t:14.2f}   (different loop: ZOH, not an integration error)"
    )
    ok = [r for r in rows if r[2] <= 1e-3]
    if ok:
        step, t, err = min(ok, key=lambda r: r[1])
        verdict = "meets" if t_ref / t >= 10 else "does NOT meet"
        print(
            f"fastest continuous step with max|dp| <= 1e-3: {step:g} m, {t:.3f} s, "
            f"{t_ref / t:.2f}x faster than solve_ivp: {verdict} the 10x target"
        )
    else:
        print("no continuous step tried reaches max|dp| <= 1e-3")


if __name__ == "__main__":
    main()
