"""Peak memory of a 10,000-run x 2,000-step sweep (per-run summaries only).

Sampled mode (7.5 Hz at 1 mm/s: dl = 0.133 mm, so 0.2667 m is 2,000 steps), adaptive
controller, measurement noise 1 um, with needle.kappa, controller.kappa_nominal and
initial.beta sampled. Measures the whole `needlesim sweep` path (sampling and
validation of 10,000 scenarios, chunks of 200 runs, chunk files, runs.csv,
aggregates, plots):

- time and ru_maxrss of this process and of the largest worker process
  (RUSAGE_CHILDREN), from an untraced pass,
- tracemalloc peak of this process (Python and numpy allocations), from a second
  pass (tracing slows the Python parts, so it is not timed),

and, for scale, what keeping every trajectory would take. The baseline is what a user
would write instead: a Python loop calling the competitor's plain-float sampled loop
(``competitor.py``) once per run and keeping its final state; it is timed on
--competitor-runs runs in this process and scaled to --runs (independent calls).

    python benchmarks/sweep_memory.py [--runs 10000] [--workers 1]
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
import tracemalloc
from pathlib import Path

import competitor as cp
from _common import machine

import needlesim
from needlesim import sweeps
from needlesim.loop.batch import Batch
from needlesim.loop.columns import COLUMNS


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=10_000)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--competitor-runs", type=int, default=20)
    a = ap.parse_args()
    print(machine())
    dl = 1e-3 / 7.5
    sets = [
        "measurement.mode=sampled",
        f"insertion.length={a.steps * dl!r}",
        "measurement.noise=1e-6",
    ]
    vary = [
        "needle.kappa=uniform(4, 8)",
        "controller.kappa_nominal=uniform(3, 7)",
        "initial.beta=uniform(-0.3, 0.3)",
    ]
    spec = sweeps.SweepSpec.build("paper_adaptive", sets, vary, a.runs, 200)
    steps = Batch.from_scenarios([spec.base]).steps
    assert steps == a.steps, steps
    needlesim.simulate(spec.base, record=False)  # load the kernel
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    # pass 1, untraced: time and resident memory
    t = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        res = sweeps.run_sweep(spec, tmp, workers=a.workers)
        dt = time.perf_counter() - t
        size = sum(p.stat().st_size for p in Path(tmp).rglob("*") if p.is_file())
    # pass 2, traced: tracemalloc's peak of Python and numpy allocations (slower)
    tracemalloc.start()
    with tempfile.TemporaryDirectory() as tmp:
        sweeps.run_sweep(spec, tmp, workers=a.workers)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rss_child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    full = a.runs * (steps + 1) * len(COLUMNS) * 8 / 2**20
    print(f"{a.runs} runs x {steps} steps, {a.workers} worker(s): {dt:.1f} s "
          f"({dt / (a.runs * steps) * 1e6:.2f} us per run-step), success rate "
          f"{res.aggregates['success_rate']:.3f}")  # fmt: skip
    print(f"tracemalloc peak (this process, second pass): {peak / 2**20:.1f} MiB")
    print(
        f"ru_maxrss this process: {rss:.0f} MiB (before the sweep: {rss0:.0f} MiB, "
        "the imported libraries and the compiled kernel)"
    )
    if a.workers > 1:
        print(f"ru_maxrss largest worker process: {rss_child:.0f} MiB")
    print(
        f"files written: {size / 2**20:.1f} MiB; all trajectories in memory would be {full:.0f} MiB"
    )
    # the baseline: a user's loop over runs (plain-float sampled loop, final state kept)
    comp, _ = sweeps.build_scenarios(spec, range(a.competitor_runs))
    t = time.perf_counter()
    for s in comp:
        cp.sampled_loop(s.to_dict(), seed=s["seed"])
    t_comp = (time.perf_counter() - t) / len(comp) * a.runs
    print(
        f"competitor (a Python loop over runs of the plain-float sampled loop), timed on "
        f"{len(comp)} runs and scaled to {a.runs}: {t_comp:.0f} s, {t_comp / dt:.0f}x the sweep"
    )


if __name__ == "__main__":
    main()
