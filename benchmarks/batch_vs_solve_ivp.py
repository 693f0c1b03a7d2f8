"""1,000 continuous closed-loop insertions: needlesim against solve_ivp at matched accuracy.

Sampled true curvature U(4, 8) 1/m, initial estimate U(3, 7) 1/m, x0 U(-2, 2) mm,
beta0 U(-0.3, 0.3), gamma0 U(-1, 1) rad; adaptive controller with the high-gain
observer, 0.3 m of insertion. needlesim integrates all 1,000 by fixed-step RK4
(dl = 1e-4 m, 3,000 steps), timed as a user calls it (``needlesim.simulate``, batch
building included) and the compiled kernel alone (``run_kernel``), on 1 and 2 threads.

The competitor (``competitor.py``) is what a user would write instead: a scalar
right-hand side in plain Python floats and one scipy solve_ivp call per run. Its
tolerance is matched to needlesim's accuracy on an accuracy subset (default 40 runs)
against a tight reference (DOP853, rtol 1e-12): the loosest setting whose error on the
runs that settle is no larger than needlesim's. That setting is then timed on all
runs (no extrapolation). Whole-process times (fresh python, imports included, both
reading the same JSON of scenarios) are printed beside.

    python benchmarks/batch_vs_solve_ivp.py [--runs 1000] [--accuracy-subset 40] [--repeat 5]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import competitor as cp
import numpy as np
from _common import (
    best_of,
    check_competitor,
    machine,
    sampled_scenarios,
    whole_process,
    wrap,
    write_json,
)

import needlesim
from needlesim.loop import compose
from needlesim.loop.batch import Batch
from needlesim.loop.drivers import StopFlag, run_kernel

SETTINGS = [(m, r) for m in ("RK45", "DOP853") for r in (1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9)]


def grid_error(l, x, beta, gamma, ref) -> float:
    y = ref.sol(l)
    d = np.vstack([x - y[0], wrap(beta - y[4]), wrap(gamma - y[5])])
    return float(np.nanmax(np.abs(d)))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--accuracy-subset", type=int, default=40)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--process-repeat", type=int, default=3)
    a = ap.parse_args()
    print(machine())
    scens = sampled_scenarios(a.runs, "continuous", 0.3)
    print(f"competitor's rates vs the kernel's: max rel. diff {check_competitor(scens[0]):.1e}")
    dicts = [s.to_dict() for s in scens]
    needlesim.simulate(scens[:2], record=False)  # load the compiled kernels
    needlesim.simulate(scens[:2], record=False, threads=2)
    b = Batch.from_scenarios(scens)
    parts = compose.parts(b)
    ours = {}
    for threads in (1, 2):
        t_sim, res = best_of(
            lambda th=threads: needlesim.simulate(scens, record=False, threads=th), a.repeat
        )
        t_k, _ = best_of(
            lambda th=threads: run_kernel(b, parts, [], None, 256, th, StopFlag(False)),
            a.repeat,
        )
        ours[threads] = t_sim
        print(
            f"needlesim ({threads} thread{'s' * (threads > 1)}): {a.runs} runs x {b.steps} RK4 "
            f"steps: simulate {t_sim:.3f} s ({t_sim / a.runs * 1e3:.3f} ms per run), kernel "
            f"alone {t_k:.3f} s ({t_k / (a.runs * b.steps) * 1e6:.3f} us per run-step)"
        )
    settled_all = np.array([r.summary.settled for r in res])
    print(f"  {settled_all.sum()} of {a.runs} runs settle")

    # accuracy on a subset, against a tight reference
    sub = list(range(min(a.accuracy_subset, a.runs)))
    t = time.perf_counter()
    refs = [cp.solve(dicts[i], 1e-12, 1e-14, "DOP853", dense=True) for i in sub]
    print(
        f"accuracy subset: {len(sub)} runs, reference DOP853 rtol 1e-12 "
        f"({time.perf_counter() - t:.1f} s)"
    )
    rs = needlesim.simulate([scens[i] for i in sub])
    err_ours = np.array(
        [
            grid_error(r["l"], r["x"], r["beta"], r["gamma"], ref)
            for r, ref in zip(rs, refs, strict=True)
        ]
    )
    settled = settled_all[sub]
    ok = settled & np.isfinite(err_ours)
    print(
        f"  needlesim RK4 dl 1e-4: max|dp| over the {ok.sum()} settling runs: max "
        f"{err_ours[ok].max():.1e}, median {np.median(err_ours[ok]):.1e}; the "
        f"{(~ok).sum()} others: {' '.join(f'{e:.0e}' for e in err_ours[~ok])}"
    )
    targets = {"max": err_ours[ok].max(), "median": np.median(err_ours[ok])}
    matched: dict[str, tuple] = {}
    print(
        "| solve_ivp setting | s per run (subset) | RHS evaluations per run | max max\\|dp\\| "
        "settling | median | others |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for method, rtol in SETTINGS:
        t = time.perf_counter()
        sols = [cp.solve(dicts[i], rtol, method=method) for i in sub]
        dt = (time.perf_counter() - t) / len(sub)
        e = np.array(
            [
                grid_error(s.t, s.y[0], s.y[4], s.y[5], ref)
                for s, ref in zip(sols, refs, strict=True)
            ]
        )
        nfev = np.mean([s.nfev for s in sols])
        print(
            f"| {method} rtol {rtol:g} | {dt * 1e3:.1f} ms | {nfev:.0f} | {e[ok].max():.1e} | "
            f"{np.median(e[ok]):.1e} | {' '.join(f'{v:.0e}' for v in e[~ok])} |"
        )
        for how, stat in (("max", e[ok].max()), ("median", np.median(e[ok]))):
            if stat <= targets[how] and (how not in matched or dt < matched[how][2]):
                matched[how] = (method, rtol, dt)
    if "max" not in matched:
        print("no solve_ivp setting tried reaches needlesim's accuracy")
        return
    timed: dict[tuple, float] = {}
    for how, (method, rtol, _) in matched.items():
        if (method, rtol) not in timed:
            best = np.inf
            for _ in range(max(1, a.repeat - 1)):
                t = time.perf_counter()
                for dd in dicts:
                    cp.solve(dd, rtol, method=method)
                best = min(best, time.perf_counter() - t)
            timed[method, rtol] = best
        best = timed[method, rtol]
        print(
            f"matched on the {how} error over the settling runs ({targets[how]:.1e}): "
            f"{method} rtol {rtol:g} (atol {rtol / 100:g}), the fastest setting that reaches "
            f"it; all {a.runs} runs in {best:.2f} s ({best / a.runs * 1e3:.2f} ms per run; "
            "measured, not extrapolated)"
        )
        for threads, tb in ours.items():
            print(
                f"  speed-up needlesim.simulate ({threads} thread{'s' * (threads > 1)}) vs "
                f"solve_ivp: {best / tb:.0f}x"
            )
    method, rtol, _ = matched["max"]

    # diagnostic: the parallel build of the kernel held to one thread
    import numba

    numba.set_num_threads(1)
    keep, numba.set_num_threads = numba.set_num_threads, lambda n: None
    try:
        t_p1, _ = best_of(lambda: run_kernel(b, parts, [], None, 256, 2, StopFlag(False)), a.repeat)
    finally:
        numba.set_num_threads = keep
    print(
        f"diagnostic: kernel alone, the parallel build held to 1 thread: {t_p1:.3f} s "
        f"({t_p1 / (a.runs * b.steps) * 1e6:.3f} us per run-step)"
    )

    with tempfile.TemporaryDirectory() as tmp:
        js = write_json(scens, Path(tmp) / "scens.json")
        code = (
            "import json, sys, needlesim; from needlesim.scenario import validate; "
            f"s = [validate(d) for d in json.load(open({str(js)!r}))]; "
            "r = needlesim.simulate(s, record=False, threads=THREADS); print(len(r))"
        )
        t1 = whole_process(["-c", code.replace("THREADS", "1")], a.process_repeat)
        t2 = whole_process(["-c", code.replace("THREADS", "2")], a.process_repeat)
        tp = whole_process(["competitor.py", str(js), "--rtol", repr(rtol), "--method", method], 1)
    print(
        f"whole process (fresh python reading the {a.runs} scenarios from JSON, imports "
        f"included): needlesim {t1:.2f} s (1 thread), {t2:.2f} s (2 threads); competitor "
        f"{tp:.2f} s: {tp / t1:.0f}x / {tp / t2:.0f}x"
    )


if __name__ == "__main__":
    main()
