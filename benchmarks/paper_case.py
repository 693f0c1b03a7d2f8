"""Benchmark: the paper's adaptive case, needlesim against scipy solve_ivp at matched accuracy.

Everything in one run, so the ratios hold on a noisy machine:

- reference: solve_ivp DOP853 at rtol 1e-12 (checked against RK45 at rtol 1e-10);
- needlesim continuous mode (fixed-step RK4) at the scenario's step and coarser ones,
  timed as a user calls it (``needlesim.simulate``, batch building included) and the
  compiled kernel alone (``needlesim.loop.drivers.run_kernel``);
- the competitor (``competitor.py``): a scalar right-hand side in plain Python floats
  and one solve_ivp call (RK45, DOP853 and LSODA; on the stiff case also BDF and Radau)
  at rtol 1e-3 .. 1e-10, three a decade (1, 2, 5), atol = rtol / 100;
- sampled mode at 7.5 Hz (a different, sampled-data loop) against the competitor's
  plain-float loop of the same sampled equations;
- whole-process times (a fresh ``python``, imports included) of both, at the matched
  settings.

Accuracy: max over a run's own grid of max(|dx|, |dbeta|, |dgamma|) against the
reference's dense output (m and rad mixed, as the issue defines max|dp|; angle
differences wrapped). Speed-up: the fastest competitor setting that reaches a given
max|dp| against the fastest needlesim setting that reaches it.

    python benchmarks/paper_case.py [--repeat 5] [--process-repeat 5]
"""

from __future__ import annotations

import argparse
import tempfile
import warnings
from pathlib import Path

import competitor as cp
import numpy as np
from _common import (
    best_of,
    check_competitor,
    machine,
    rtol_grid,
    whole_process,
    wrap,
    write_json,
)

import needlesim
from needlesim.loop import compose
from needlesim.loop.batch import Batch
from needlesim.loop.drivers import StopFlag, run_kernel

STEPS = (2.5e-5, 5e-5, 1e-4, 1.25e-4, 1.6e-4, 2e-4, 5e-4, 1e-3, 2e-3, 4e-3)
DP_RTOLS = (1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10)
RTOLS = rtol_grid(1e-3, 1e-10)
#: The solve_ivp methods a user would try: the explicit pairs, and LSODA (switches to BDF
#: where the problem is stiff; scipy's advice when stiffness is unknown). The implicit
#: BDF and Radau are tried on the stiff case, where they belong.
METHODS = ("RK45", "DOP853", "LSODA")


def max_dp(l, x, beta, gamma, ref) -> float:
    y = ref.sol(l)
    d = np.vstack([x - y[0], wrap(beta - y[4]), wrap(gamma - y[5])])
    return float(np.nanmax(np.abs(d)))


def kernel_time(s, repeat: int) -> float:
    b = Batch.from_scenarios([s])
    parts = compose.parts(b)
    return best_of(lambda: run_kernel(b, parts, None, None, 256, 1, StopFlag(False)), repeat)[0]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--process-repeat", type=int, default=5)
    args = ap.parse_args(argv)
    print(machine())
    base = needlesim.load("paper_adaptive")
    d = base.to_dict()
    print(
        f"competitor's rates vs the kernel's, 20 random states: max rel. diff "
        f"{check_competitor(base):.1e}"
    )
    ref = cp.solve(d, 1e-12, 1e-14, "DOP853", dense=True)
    chk = cp.solve(d, 1e-10, 1e-12, "RK45", dense=True)
    lg = np.linspace(0.0, base.insertion.length, 4001)
    yc = chk.sol(lg)
    print(
        f"reference: DOP853 rtol 1e-12 ({ref.nfev} RHS evaluations); against RK45 rtol "
        f"1e-10: max|dp| {max_dp(lg, yc[0], yc[4], yc[5], ref):.1e}"
    )
    print(
        f"scenario paper_adaptive: length {base.insertion.length} m, default step "
        f"{base.measurement.step:g} m\n"
    )

    needlesim.simulate(base)  # load the compiled kernel
    print("| who | setting | in-process ms | kernel alone ms | max\\|dp\\| |")
    print("| --- | --- | --- | --- | --- |")
    ours = []  # (label, in-process s, max|dp|, overrides)
    settings = [
        (
            f"dopri5 rtol {rt:g} (rows every 1e-4 m)",
            {"measurement.rtol": rt, "measurement.atol": rt / 100},
        )
        for rt in DP_RTOLS
    ]
    settings += [(f"RK4, step {st:g} m", {"measurement.integrator": "rk4", "measurement.step": st})
                 for st in STEPS]  # fmt: skip
    for label, ov in settings:
        s = base.replace(ov)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", needlesim.AccuracyWarning)
            t, r = best_of(lambda s=s: needlesim.simulate(s), args.repeat)
            tk = kernel_time(s, args.repeat)
        err = max_dp(r["l"], r["x"], r["beta"], r["gamma"], ref)
        ours.append((label, t, err, ov))
        print(f"| needlesim | continuous {label} | {t * 1e3:.2f} | {tk * 1e3:.2f} | {err:.2e} |")
    theirs = []
    for method in METHODS:
        for rtol in RTOLS:
            t, sol = best_of(lambda m=method, r=rtol: cp.solve(d, r, method=m), args.repeat)
            err = max_dp(sol.t, sol.y[0], sol.y[4], sol.y[5], ref)
            theirs.append((method, rtol, t, err))
            print(
                f"| solve_ivp | {method} rtol {rtol:g} ({sol.nfev} RHS evaluations) | "
                f"{t * 1e3:.2f} | - | {err:.2e} |"
            )

    print("\nmatched accuracy: the fastest setting of each that reaches max|dp| <= target")
    matched = {}
    rk4_default = next(o for o in ours if o[3].get("measurement.step") == base.measurement.step)
    dp_default = next(o for o in ours if o[3].get("measurement.rtol") == 1e-8)
    for target in (1e-3, rk4_default[2], 1e-5, dp_default[2]):
        a = [o for o in ours if o[2] <= target]
        b = [o for o in theirs if o[3] <= target]
        if not a or not b:
            who = "needlesim step" if not a else "solve_ivp setting"
            print(f"  max|dp| <= {target:.2e}: no {who} tried reaches it")
            continue
        o, c = min(a, key=lambda v: v[1]), min(b, key=lambda v: v[2])
        matched[target] = (o, c)
        print(
            f"  max|dp| <= {target:.2e}: needlesim {o[0]} {o[1] * 1e3:.2f} ms "
            f"(max|dp| {o[2]:.1e}); solve_ivp {c[0]} rtol {c[1]:g} {c[2] * 1e3:.2f} ms "
            f"(max|dp| {c[3]:.1e}): needlesim {c[2] / o[1]:.1f}x faster"
            f"{'  [the default dopri5 tolerance]' if o is dp_default else ''}"
        )

    # sampled mode: needlesim against the competitor's plain-float loop of the same equations
    ss = base.replace({"measurement.mode": "sampled"})
    t_s, r_s = best_of(lambda: needlesim.simulate(ss), args.repeat)
    tk_s = kernel_time(ss, args.repeat)

    def competitor_sampled():  # one run: its observer's expm included, like needlesim's
        cp._zoh_cached.cache_clear()
        return cp.sampled_loop(ss.to_dict(), rows=True)

    t_c, rows = best_of(competitor_sampled, args.repeat)
    rows = np.array(rows)
    agree = max(np.abs(rows[:, j] - r_s[k]).max() for j, k in ((1, "x"), (2, "beta"), (3, "gamma")))
    print(
        f"\nsampled 7.5 Hz ({len(rows) - 1} steps): needlesim {t_s * 1e3:.2f} ms (kernel alone "
        f"{tk_s * 1e3:.2f} ms), plain-float Python loop {t_c * 1e3:.1f} ms: "
        f"{t_c / t_s:.0f}x; the two agree to max|dp| {agree:.1e}; against the continuous "
        f"reference max|dp| {max_dp(r_s['l'], r_s['x'], r_s['beta'], r_s['gamma'], ref):.1e} "
        "(a different loop: ZOH, not an integration error)"
    )

    # the two paper scenarios as single runs, on each engine that runs them
    print("\nsingle runs (needlesim.simulate, best of --repeat):")
    print(
        "| scenario | mode | steps | kernel ms | steps engine ms | settle_length m | "
        "final kappa_hat |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name in ("paper_adaptive", "paper_baseline"):
        for mode in ("continuous", "sampled"):
            s = needlesim.load(name, {"measurement.mode": mode})
            t_k, r = best_of(lambda s=s: needlesim.simulate(s, engine="kernel"), args.repeat)
            if mode == "sampled":
                t_st, r2 = best_of(lambda s=s: needlesim.simulate(s, engine="steps"), args.repeat)
                same = all(np.array_equal(r[k], r2[k], equal_nan=True) for k in r.columns)
                st = f"{t_st * 1e3:.1f} ({'bit-identical' if same else 'DIFFERENT'})"
            else:
                st = "- (kernel only)"
            sm = r.summary
            print(
                f"| {name} | {mode} | {len(r['l']) - 1} | {t_k * 1e3:.2f} | {st} | "
                f"{sm.settle_length:.4f} | {sm.final_kappa_hat:.10f} |"
            )

    # whole process: a fresh python, imports included
    print(f"\nwhole process (fresh python, imports included; best of {args.process_repeat})")
    with tempfile.TemporaryDirectory() as tmp:
        cases = []
        for target in (1e-3, dp_default[2]):
            if target not in matched:
                continue
            o, c = matched[target]
            cases.append(
                (
                    f"max|dp| <= {target:.1e}: needlesim {o[0]} / solve_ivp {c[0]} rtol {c[1]:g}",
                    o[3],
                    base,
                    ["--rtol", repr(c[1]), "--method", c[0]],
                )
            )
        cases.append(
            (
                "sampled 7.5 Hz: needlesim / plain-float loop",
                {"measurement.mode": "sampled"},
                ss,
                [],
            )
        )
        t_imp = whole_process(["-c", "import needlesim"], args.process_repeat)
        t_imp_sc = whole_process(
            ["-c", "import scipy.integrate, scipy.linalg"], args.process_repeat
        )
        print(
            f"  import needlesim alone {t_imp:.2f} s; import scipy.integrate, scipy.linalg "
            f"alone {t_imp_sc:.2f} s"
        )
        for what, ov, s, flags in cases:
            code = (
                f"import needlesim; r = needlesim.simulate(needlesim.load('paper_adaptive', "
                f"{ov!r})); print(r.summary.final_abs)"
            )
            t_n = whole_process(["-c", code], args.process_repeat)
            js = write_json([s], Path(tmp) / "s.json")
            t_p = whole_process(["competitor.py", str(js), *flags], args.process_repeat)
            print(f"  {what}: {t_n:.2f} s / {t_p:.2f} s (competitor / needlesim {t_p / t_n:.2f}x)")
        # `needlesim run` (the default dopri5) against the competitor script at the
        # setting matched to that default's accuracy
        _, c = matched.get(dp_default[2], (None, ("RK45", 1e-8)))
        js = write_json([base], Path(tmp) / "base.json")
        t_p = whole_process(["competitor.py", str(js), "--rtol", repr(c[1]), "--method", c[0]],
                            args.process_repeat)  # fmt: skip
        for flags in (["--no-recording"], ["--headless"]):
            t_n = whole_process(["-m", "needlesim", "run", "paper_adaptive", *flags, "--out",
                                 str(Path(tmp) / "run")], args.process_repeat)  # fmt: skip
            print(f"  needlesim run paper_adaptive {flags[0]}: {t_n:.2f} s; the competitor "
                  f"script ({c[0]} rtol {c[1]:g}) {t_p:.2f} s: ratio {t_p / t_n:.2f}")  # fmt: skip
        t_l = whole_process(["-m", "needlesim", "list"], args.process_repeat)
        print(f"  needlesim list: {t_l:.2f} s")
    stiff(args)


def stiff(args):
    """The stiff case: observer eps 1e-4 m (error poles -1e4 1/m) over a 4 m insertion,
    poles -10 1/m, a = (3, 3, 1). Reference: DOP853 rtol 1e-12."""
    over = {"observer.eps": 1e-4, "insertion.length": 4.0, "controller.poles": [-10.0] * 3,
            "observer.a": [3.0, 3.0, 1.0]}  # fmt: skip
    base = needlesim.load("paper_adaptive", over)
    d = base.to_dict()
    ref = cp.solve(d, 1e-12, 1e-12, "DOP853", dense=True)  # atol 1e-14 took 3.6e7 evaluations
    print(f"\nstiff case (eps 1e-4 m, 4 m, poles -10): reference DOP853 rtol 1e-12 atol 1e-12, "
          f"{ref.nfev} RHS evaluations")  # fmt: skip
    print("| who | setting | in-process ms | max\\|dp\\| | final kappa_hat |")
    print("| --- | --- | --- | --- | --- |")
    k_ref = ref.y[9, -1]
    ours, theirs = [], []  # (label, s, max|dp|)
    for label, ov in [
        ("dopri5 rtol 1e-6", {"measurement.rtol": 1e-6, "measurement.atol": 1e-8}),
        ("dopri5 rtol 1e-8 (the default integrator; warns: stiff)", {}),
        # the same integration with rows every 1 mm: 4,001 rows (the competitor returns
        # its own ~3,000 steps); the default 1e-4 m spacing makes 40,001
        ("dopri5 rtol 1e-8, rows every 1e-3 m", {"measurement.step": 1e-3}),
        # rodas4: what the StiffnessWarning names
        ("rodas4 rtol 1e-8", {"measurement.integrator": "rodas4"}),
        ("rodas4 rtol 1e-8, rows every 1e-3 m",
         {"measurement.integrator": "rodas4", "measurement.step": 1e-3}),
        ("rodas4 rtol 1e-6", {"measurement.integrator": "rodas4", "measurement.rtol": 1e-6,
                              "measurement.atol": 1e-8}),
        ("rodas4 rtol 1e-6, rows every 1e-3 m",
         {"measurement.integrator": "rodas4", "measurement.rtol": 1e-6,
          "measurement.atol": 1e-8, "measurement.step": 1e-3}),
        ("RK4 step 1e-4 m (warns)", {"measurement.integrator": "rk4"}),
        ("RK4 step 1e-5 m", {"measurement.integrator": "rk4", "measurement.step": 1e-5}),
    ]:  # fmt: skip
        s = base.replace(ov)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", needlesim.NeedlesimWarning)
            t, r = best_of(lambda s=s: needlesim.simulate(s), args.repeat)
        err = max_dp(r["l"], r["x"], r["beta"], r["gamma"], ref)
        ours.append((label, t, err))
        print(f"| needlesim | {label} | {t * 1e3:.1f} | {err:.2e} | "
              f"{r.summary.final_kappa_hat:.8f} |")  # fmt: skip
    # LSODA and BDF three a decade (below 2e-10 LSODA takes seconds; BDF below 5e-9
    # tens of seconds: 2e-9 took 3.8 s, 5e-10 21 s, measured once by hand); RK45 and
    # Radau (its finite-difference Jacobian at every step: 26 s at rtol 1e-8, by hand)
    # only where they finish in a second.
    grid = ([("LSODA", r) for r in rtol_grid(1e-6, 2e-10)]
            + [("BDF", r) for r in rtol_grid(1e-6, 5e-9)]
            + [("RK45", 1e-6), ("RK45", 1e-8), ("Radau", 1e-6)])  # fmt: skip
    for method, rtol in grid:
        t, sol = best_of(lambda m=method, r=rtol: cp.solve(d, r, method=m),
                         max(1, args.repeat // 2))  # fmt: skip
        err = max_dp(sol.t, sol.y[0], sol.y[4], sol.y[5], ref)
        theirs.append((f"{method} rtol {rtol:g}", t, err))
        print(f"| solve_ivp | {method} rtol {rtol:g} ({sol.nfev} RHS evaluations) | "
              f"{t * 1e3:.1f} | {err:.2e} | {sol.y[9, -1]:.8f} |")  # fmt: skip
    print(f"(reference final kappa_hat {k_ref:.8f})")
    for label, t, err in ours[:7]:  # the error-controlled settings
        c = [x for x in theirs if x[2] <= err]
        if c:
            name, tc, ec = min(c, key=lambda v: v[1])
            print(f"  needlesim {label} ({err:.1e}) against the fastest solve_ivp at least as "
                  f"accurate, {name} ({ec:.1e}): {tc / t:.1f}x faster")  # fmt: skip
        else:
            print(f"  needlesim {label} ({err:.1e}): no solve_ivp setting tried is as accurate")


if __name__ == "__main__":
    main()
