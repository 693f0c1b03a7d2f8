"""1,000 continuous closed-loop insertions: the batch engine against solve_ivp.

Sampled true curvature U(4, 8) 1/m, initial estimate U(3, 7) 1/m, x0 U(-2, 2) mm,
beta0 U(-0.3, 0.3), gamma0 U(-1, 1) rad; adaptive controller with the high-gain
observer, 0.3 m of insertion. The batch engine integrates all 1,000 by fixed-step
RK4 (dl = 1e-4 m, 3,000 steps). The reference is one scipy solve_ivp (RK45, rtol
1e-8, atol 1e-10) per run of the same closed loop, its right-hand side the engine's
own rates function (sim._closed_loop_rates on a 1-run batch). 1,000 solve_ivp
calls would take tens of minutes, so a subset (default 8 runs) is timed and the
total extrapolated linearly (the calls are independent); the printout says so.

    python benchmarks/batch_vs_solve_ivp.py [--runs 1000] [--ivp-subset 8]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _common import machine, sampled_scenarios
from scipy.integrate import solve_ivp

from needlesim import control as ctl
from needlesim import sim


def ivp_run(s, rtol=1e-8, atol=1e-10):
    b = sim.Batch.from_scenarios([s])
    adaptive = b.controller == "adaptive"
    w0 = np.zeros((1, 3))
    w0[:, 0] = b.q0[:, 0]
    th0 = b.kappa_nominal.copy()
    z0 = ctl.W(ctl.W_inverse(w0, th0, b.params), th0)
    y0 = np.concatenate([b.q0[0], w0[0], th0, z0[0]])

    def rhs(_l, y):
        q, w, th, z = y[None, :6], y[None, 6:9], y[9:10], y[None, 10:13]
        dq, dw, dth, dz = sim._closed_loop_rates(b, q, w, th, z, b.kappa, adaptive)
        return np.concatenate([dq[0], dw[0], dth, dz[0]])

    sol = solve_ivp(rhs, (0.0, b.length), y0, method="RK45", rtol=rtol, atol=atol)
    return sol.y[:, -1], sol.nfev


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--ivp-subset", type=int, default=8)
    a = ap.parse_args()
    print(machine())
    scens = sampled_scenarios(a.runs, "continuous", 0.3)
    b = sim.Batch.from_scenarios(scens)
    sim.simulate(sim.Batch.from_scenarios(scens[:2]), record=[])  # compile / load the kernel
    sim.simulate(sim.Batch.from_scenarios(scens[:2]), record=[], threads=2)
    times = {}
    for threads in (1, 2):
        best = np.inf
        for _ in range(2):  # best of 2: the machine may be shared
            t = time.perf_counter()
            sim.simulate(b, record=[], threads=threads)
            best = min(best, time.perf_counter() - t)
        times[threads] = best
        print(
            f"batch engine (kernel, {threads} thread{'s' * (threads > 1)}): {a.runs} runs x "
            f"{b.steps} RK4 steps in {best:.3f} s ({best / a.runs * 1e3:.3f} ms per run)"
        )

    sub = min(a.ivp_subset, a.runs)
    t = time.perf_counter()
    finals, nfev = [], []
    for s in scens[:sub]:
        y, nf = ivp_run(s)
        finals.append(y)
        nfev.append(nf)
    t_ivp_sub = time.perf_counter() - t
    t_ivp = t_ivp_sub / sub * a.runs
    print(
        f"solve_ivp RK45 rtol 1e-8 atol 1e-10: {sub} runs timed in {t_ivp_sub:.2f} s "
        f"({t_ivp_sub / sub:.3f} s per run, {np.mean(nfev):.0f} RHS evaluations per run); "
        f"{a.runs} runs EXTRAPOLATED from the subset: {t_ivp:.1f} s"
    )
    # agreement of the final reduced state p = (x, beta, gamma) on the timed subset
    p_ivp = np.array(finals)[:, [0, 4, 5]]
    p_ivp[:, 1:] = sim.wrap_angle(p_ivp[:, 1:])
    r_sub = sim.simulate(sim.Batch.from_scenarios(scens[:sub]))
    p_b = np.array(
        [[r_sub.run_columns(i)[k][-1] for k in ("x", "beta", "gamma")] for i in range(sub)]
    )
    err = np.abs(p_b - p_ivp).max(axis=1)
    settled = np.isfinite(r_sub.summary["settle_length"])
    print(
        f"max |p_batch - p_solve_ivp| at l = 0.3 m, per run of the subset: "
        f"{' '.join(f'{e:.1e}' for e in err)}"
    )
    print(
        f"  runs that settle: max {err[settled].max() if settled.any() else np.nan:.1e}; "
        "runs that fail (u at its clip, bevel flipping) disagree more: the loop is "
        "non-smooth there, so fixed-step RK4 and adaptive RK45 part ways"
    )
    for threads, tb in times.items():
        print(
            f"speed-up batch ({threads} thread{'s' * (threads > 1)}) vs solve_ivp: "
            f"{t_ivp / tb:.0f}x (target >= 200x)"
        )


if __name__ == "__main__":
    main()
