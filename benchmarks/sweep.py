"""Benchmark: sweeps as a user runs them, against the fair competitor.

All in one run, so the ratios hold on a noisy machine:

1. **1,000 runs of paper_adaptive over needle.kappa ~ U(4, 8)**, whole processes
   (a fresh ``python``, imports included):
   ``python -m needlesim sweep paper_adaptive --vary needle.kappa=uniform(4,8)
   --runs 1000 [--no-plots]`` against ``python competitor.py runs.json --method M
   --rtol R``: one ``solve_ivp`` call per run on the same 1,000 scenarios, with the
   plain-float right-hand side. (M, R) is matched here: on a subset of the runs, both
   are measured against DOP853 at rtol 1e-12, and the competitor is the fastest of
   RK45, DOP853 and LSODA at rtol 1e-5 .. 1e-9 (three a decade) whose largest error on
   the subset is no larger than needlesim's default (dopri5, rtol 1e-8). The same
   comparison in-process too.
2. **10,000 runs, ``--workers 2`` against ``--workers 1``**, whole processes, with and
   without plots.
3. **Validation per run**: the full validation of a run's scenario against the
   sweep's (the validated base with the run's changed fields checked).

    python benchmarks/sweep.py [--runs 1000] [--big-runs 10000] [--subset 5] [--repeat 1]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import competitor as cp
import numpy as np
from _common import best_of, check_competitor, machine, rtol_grid, whole_process
from paper_case import max_dp

from needlesim import scenario as scn
from needlesim import simulate
from needlesim import sweeps as mc

VARY = "needle.kappa=uniform(4,8)"
#: The solve_ivp settings tried for the match (paper_case.py tries 1e-3 .. 1e-10; the
#: match on the paper case lies within these).
CANDIDATES = [(m, r) for m in ("RK45", "DOP853", "LSODA") for r in rtol_grid(1e-5, 1e-9)]


def sweep_argv(runs: int, out: Path, *extra: str) -> list[str]:
    return ["-m", "needlesim", "sweep", "paper_adaptive", "--vary", VARY, "--runs", str(runs),
            "--out", str(out), *extra]  # fmt: skip


def fresh(out: Path) -> None:
    shutil.rmtree(out, ignore_errors=True)


def timed_sweep(runs: int, out: Path, repeat: int, *extra: str) -> float:
    """Best-of-``repeat`` whole-process time of a sweep into a new folder each time."""
    best = np.inf
    for _ in range(repeat):
        fresh(out)
        best = min(best, whole_process(sweep_argv(runs, out, *extra), 1, quiet=True))
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--big-runs", type=int, default=10_000)
    ap.add_argument("--subset", type=int, default=5, help="runs checked for accuracy")
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args(argv)
    print(machine())
    spec = mc.SweepSpec.build("paper_adaptive", [], [VARY], args.runs, 200)
    scens, _ = mc.build_scenarios(spec, range(args.runs))
    print(f"competitor's rates vs the kernel's: max rel. diff {check_competitor(scens[0]):.1e}")

    # ---- matched accuracy on a subset: both against DOP853 rtol 1e-12 ---------------
    subset = [s.to_dict() for s in scens[: args.subset]]
    refs = [cp.solve(d, 1e-12, method="DOP853", dense=True) for d in subset]
    errs_n = []
    for s, ref in zip(scens[: len(refs)], refs, strict=True):
        r = simulate(s)
        errs_n.append(max_dp(r["l"], r["x"], r["beta"], r["gamma"], ref))
    tried = []  # (method, rtol, s on the subset, largest max|dp|)
    for method, rtol in CANDIDATES:
        t, sols = best_of(lambda m=method, r=rtol: [cp.solve(d, r, method=m) for d in subset],
                          args.repeat)  # fmt: skip
        err = max(
            max_dp(x.t, x.y[0], x.y[4], x.y[5], ref) for x, ref in zip(sols, refs, strict=True)
        )
        tried.append((method, rtol, t, err))
    ok = [c for c in tried if c[3] <= max(errs_n)]
    if not ok:
        raise SystemExit("no solve_ivp setting tried is as accurate as needlesim: widen CANDIDATES")
    method, rtol, t_sub, err_c = min(ok, key=lambda c: c[2])
    competitor = (method, rtol)
    print(f"accuracy on runs 0..{args.subset - 1} (max|dp| against DOP853 rtol 1e-12): "
          f"needlesim dopri5 rtol 1e-8 {max(errs_n):.1e} (median {np.median(errs_n):.1e}); "
          f"the fastest solve_ivp setting at least as accurate: {method} rtol {rtol:g} "
          f"({err_c:.1e}, {t_sub / len(subset) * 1e3:.1f} ms a run); tried: "
          + ", ".join(f"{m} {r:g} {e:.1e} {t / len(subset) * 1e3:.1f} ms" for m, r, t, e in tried)
    )  # fmt: skip

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        js = tmp / "runs.json"
        js.write_text(json.dumps([s.to_dict() for s in scens]))
        comp_argv = ["competitor.py", str(js), "--method", competitor[0], "--rtol",
                     repr(competitor[1])]  # fmt: skip

        # ---- in-process: the sweep against the loop of solve_ivp calls ------------
        def ours():  # a new folder each time (removing the last one is not timed)
            ours.k += 1
            return mc.run_sweep(spec, tmp / f"in{ours.k}", plots=False)

        ours.k = 0

        def theirs():
            return [cp.solve(s.to_dict(), competitor[1], method=competitor[0]).y[0, -1]
                    for s in scens]  # fmt: skip

        t_in, res = best_of(ours, args.repeat)
        t_cin, _ = best_of(theirs, args.repeat)
        assert res.complete
        print(f"\n{args.runs} runs in-process: needlesim run_sweep (no plots) {t_in:.2f} s, "
              f"{args.runs} solve_ivp calls ({competitor[0]} rtol {competitor[1]:g}) "
              f"{t_cin:.2f} s: {t_cin / t_in:.1f}x")  # fmt: skip

        # ---- whole processes --------------------------------------------------------
        t_c = whole_process(comp_argv, args.repeat)
        t_p = timed_sweep(args.runs, tmp / "p", args.repeat)
        t_np = timed_sweep(args.runs, tmp / "np", args.repeat, "--no-plots")
        print(f"{args.runs} runs, whole processes: competitor script {t_c:.2f} s; "
              f"needlesim sweep {t_p:.2f} s ({t_c / t_p:.1f}x), with --no-plots {t_np:.2f} s "
              f"({t_c / t_np:.1f}x)")  # fmt: skip

        # ---- workers ----------------------------------------------------------------
        rows = []
        for extra in ((), ("--no-plots",)):
            t1 = timed_sweep(args.big_runs, tmp / "w1", args.repeat, "--workers", "1", *extra)
            t2 = timed_sweep(args.big_runs, tmp / "w2", args.repeat, "--workers", "2", *extra)
            same = (tmp / "w1" / "runs.csv").read_bytes() == (tmp / "w2" / "runs.csv").read_bytes()
            rows.append((" ".join(extra) or "plots", t1, t2, same))
        print(f"\n{args.big_runs} runs, whole processes (`needlesim sweep ... --workers K`):")
        print("| plots | --workers 1 | --workers 2 | speed-up | runs.csv identical |")
        print("| --- | --- | --- | --- | --- |")
        for name, t1, t2, same in rows:
            print(f"| {name} | {t1:.2f} s | {t2:.2f} s | {t1 / t2:.2f}x | {same} |")

    # ---- validation per run --------------------------------------------------------
    vals = mc.sample(spec.varies, spec.runs, spec.seed)
    seeds = mc.run_seeds(spec.seed, range(spec.runs))
    changes = [list(mc.run_changes(spec, vals, i, seeds[i]).items()) for i in range(spec.runs)]
    base = spec.base.to_dict()

    def full():
        return [scn.validate(scn.apply_overrides(base, c, "x"), "x") for c in changes]

    def fast():
        return [scn.validate_changes(spec.base, c) for c in changes]

    t_full, a = best_of(full, 3)
    t_fast, b = best_of(fast, 3)
    assert a == b
    n = spec.runs
    print(f"\nvalidation per run: full {t_full / n * 1e6:.0f} us, the sweep's (changed fields "
          f"+ cross-field rules) {t_fast / n * 1e6:.0f} us; once per run (was twice)")  # fmt: skip
    print(f"(load average at the end {__import__('os').getloadavg()[0]:.2f}; {time.ctime()})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
