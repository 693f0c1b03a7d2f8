"""Run time of the batch engine against the number of runs N and the insertion length.

Paper-like adaptive runs with sampled curvature, estimate and initial state. Times are
the best of 2 (the machine may be shared), one thread; the numpy engine (the
reference implementation, used for custom environments) is timed for N <= 1,000.

    python benchmarks/scaling.py
"""

from __future__ import annotations

import time

import numpy as np
from _common import machine, sampled_scenarios

from needlesim import sim


def best(b, engine="auto", reps=2):
    t_min = np.inf
    for _ in range(reps):
        t = time.perf_counter()
        sim.simulate(b, record=[], engine=engine)
        t_min = min(t_min, time.perf_counter() - t)
    return t_min


def main():
    print(machine())
    pool = {
        m: sampled_scenarios(10_000, m, 0.1, noise=1e-6 if m == "sampled" else 0.0)
        for m in ("sampled", "continuous")
    }
    for m in pool:  # compile / load the kernel
        sim.simulate(sim.Batch.from_scenarios(pool[m][:2]), record=[])

    print("\n## time against N (insertion 0.1 m)\n")
    print("| mode | N | steps | kernel s | kernel us per run-step | numpy s | numpy/kernel |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    numpy_max = {"sampled": 1000, "continuous": 100}
    for m, scens in pool.items():
        for n in (1, 10, 100, 1000, 10_000):
            b = sim.Batch.from_scenarios(scens[:n])
            tk = best(b)
            tn = best(b, "numpy", reps=1) if n <= numpy_max[m] else np.nan
            ratio = f"{tn / tk:.0f}" if np.isfinite(tn) else "-"
            tn_txt = f"{tn:.3f}" if np.isfinite(tn) else "-"
            print(f"| {m} | {n} | {b.steps} | {tk:.4f} | {tk / (n * b.steps) * 1e6:.3f} | "
                  f"{tn_txt} | {ratio} |")  # fmt: skip

    print("\n## time against insertion length (N = 100, kernel)\n")
    print("| mode | length m | steps | s | us per run-step |")
    print("| --- | --- | --- | --- | --- |")
    for m in ("sampled", "continuous"):
        for length in (0.05, 0.1, 0.2, 0.4, 0.8):
            scens = sampled_scenarios(100, m, length, noise=1e-6 if m == "sampled" else 0.0)
            b = sim.Batch.from_scenarios(scens)
            t = best(b)
            print(f"| {m} | {length} | {b.steps} | {t:.4f} | {t / (100 * b.steps) * 1e6:.3f} |")


if __name__ == "__main__":
    main()
