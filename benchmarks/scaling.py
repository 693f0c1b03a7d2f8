"""Run time against the number of runs N and the insertion length.

Paper-like adaptive runs with sampled curvature, estimate and initial state (sampled
mode with 1 um of measurement noise). One thread; best of --repeat (the machine may
be shared). Per N:

- the compiled kernel alone (``needlesim.loop.drivers.run_kernel`` on a prebuilt
  batch) and ``needlesim.simulate`` (what a user calls: batch building included);
- sampled mode: the per-step driver (``engine="steps"``, which replaced the numpy
  engine and runs the same compiled per-run equations from a Python loop over steps)
  against the kernel (``engine="kernel"``);
- the competitor a user would write (``competitor.py``): per run, a plain-float
  Python loop of the sampled equations, or for the continuous mode one solve_ivp call
  on a plain-float right-hand side at the setting matched to RK4 dl = 1e-4 in
  ``batch_vs_solve_ivp.py`` (DOP853, rtol 1e-5). It is timed on min(N, --competitor-runs)
  runs in this process and scaled to N (its runs are independent calls).

    python benchmarks/scaling.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import competitor as cp
from _common import best_of, machine, sampled_scenarios

import needlesim
from needlesim.loop import compose
from needlesim.loop.batch import Batch
from needlesim.loop.drivers import StopFlag, run_kernel


def kernel_alone(b: Batch, repeat: int) -> float:
    parts = compose.parts(b)
    return best_of(lambda: run_kernel(b, parts, [], None, 256, 1, StopFlag(False)), repeat)[0]


def competitor_cost(scens, m: int, rtol: float, method: str) -> tuple[float, float]:
    """(fixed s, s per run) of the competitor: the observer's expm once per process (its
    runs share the observer; cached, as needlesim does), then its loop or solve_ivp."""
    dicts = [s.to_dict() for s in scens[:m]]
    fixed = 0.0
    if dicts[0]["measurement"]["mode"] == "sampled":
        cp._zoh_cached.cache_clear()
        t = time.perf_counter()
        c = cp.constants(dicts[0])
        cp._zoh(c, c["dl"])
        fixed = time.perf_counter() - t
    t = time.perf_counter()
    for d in dicts:
        if d["measurement"]["mode"] == "sampled":
            cp.sampled_loop(d, seed=d["seed"])
        else:
            cp.solve(d, rtol, method=method)
    return fixed, (time.perf_counter() - t) / len(dicts)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--competitor-runs", type=int, default=20)
    ap.add_argument("--ivp-rtol", type=float, default=1e-5)
    ap.add_argument("--ivp-method", default="DOP853")
    a = ap.parse_args()
    print(machine())
    pool = {
        m: sampled_scenarios(10_000, m, 0.1, noise=1e-6 if m == "sampled" else 0.0)
        for m in ("sampled", "continuous")
    }
    for m in pool:  # load the compiled kernel and the per-step driver's functions
        needlesim.simulate(pool[m][:2], record=False)
        if m == "sampled":
            needlesim.simulate(pool[m][:2], record=False, engine="steps")
    comp = {m: competitor_cost(pool[m], a.competitor_runs, a.ivp_rtol, a.ivp_method) for m in pool}
    print(
        f"competitor: sampled plain-float loop {comp['sampled'][1] * 1e3:.2f} ms per run "
        f"(+ {comp['sampled'][0] * 1e3:.1f} ms once: the observer's expm); continuous "
        f"solve_ivp {a.ivp_method} rtol {a.ivp_rtol:g} {comp['continuous'][1] * 1e3:.2f} ms per run"
    )

    print("\n## time against N (insertion 0.1 m)\n")
    print(
        "| mode | N | steps | kernel alone s | kernel us per run-step | simulate s | "
        "simulate us per run-step | steps engine s | steps/kernel | competitor s | "
        "competitor/simulate |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for m, scens in pool.items():
        for n in (1, 10, 100, 1000, 10_000):
            reps = a.repeat if n <= 100 else max(2, a.repeat - 2)
            sub = scens[:n]
            b = Batch.from_scenarios(sub)
            tk = kernel_alone(b, reps)
            ts, _ = best_of(
                lambda s=sub: needlesim.simulate(s, record=False, engine="kernel"), reps
            )
            if m == "sampled":
                tst, _ = best_of(
                    lambda s=sub: needlesim.simulate(s, record=False, engine="steps"),
                    reps if n <= 100 else 1,
                )
                st_txt, ratio = f"{tst:.3f}", f"{tst / ts:.1f}"
            else:
                st_txt = ratio = "-"
            tc = comp[m][0] + comp[m][1] * n
            per = n * b.steps
            print(
                f"| {m} | {n} | {b.steps} | {tk:.4f} | {tk / per * 1e6:.3f} | {ts:.4f} | "
                f"{ts / per * 1e6:.3f} | {st_txt} | {ratio} | {tc:.3f} | {tc / ts:.0f} |"
            )

    # The fixed cost of one call (simulate minus kernel at N = 1) is mostly building the
    # batch, whose scipy expm (the observer's ZOH) goes through OpenBLAS: on a busy
    # machine its threads can make a 5x5 expm take milliseconds. Measured both ways.
    code = (
        "import time, needlesim; from needlesim.loop.batch import Batch; "
        "s = needlesim.load('paper_adaptive', {'measurement.mode': 'sampled'}); "
        "Batch.from_scenarios([s]); ts = []\n"
        "for _ in range(7):\n t = time.perf_counter(); Batch.from_scenarios([s]); "
        "ts.append(time.perf_counter() - t)\n"
        "print(min(ts))"
    )
    fixed = {}
    for label, threads in (("default BLAS threads", None), ("OPENBLAS_NUM_THREADS=1", "1")):
        env = dict(os.environ)
        if threads:
            env["OPENBLAS_NUM_THREADS"] = threads
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                             text=True, check=True)  # fmt: skip
        fixed[label] = float(out.stdout.split()[-1])
    print(
        "\nbatch building, one sampled paper_adaptive run (best of 7, fresh process): "
        + "; ".join(f"{k} {v * 1e3:.2f} ms" for k, v in fixed.items())
    )

    print("\n## time against insertion length (N = 100)\n")
    print(
        "| mode | length m | steps | kernel alone s | kernel us per run-step | simulate s | "
        "simulate us per run-step |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for m in ("sampled", "continuous"):
        for length in (0.05, 0.1, 0.2, 0.4, 0.8):
            scens = sampled_scenarios(100, m, length, noise=1e-6 if m == "sampled" else 0.0)
            b = Batch.from_scenarios(scens)
            tk = kernel_alone(b, a.repeat)
            ts, _ = best_of(lambda s=scens: needlesim.simulate(s, record=False), a.repeat)
            per = 100 * b.steps
            print(
                f"| {m} | {length} | {b.steps} | {tk:.4f} | {tk / per * 1e6:.3f} | {ts:.4f} | "
                f"{ts / per * 1e6:.3f} |"
            )


if __name__ == "__main__":
    main()
