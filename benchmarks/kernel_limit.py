"""Benchmark: the compiled kernel against what this machine can do for the same maths.

The limit: one RK4 step of the paper's adaptive loop (plant, high-gain observer,
adaptive law; four right-hand-side evaluations) needs about 15 sin, 17 cos, 4 tan,
2 asin, 1 atan2, 3 fmod (floored modulo, as the angle wrap), 8 sqrt, 14 divisions
and 500 multiplications and additions (counted in the issue that set the target).
``op_mix`` runs exactly that mix per iteration, compiled by numba like the kernel:
the calls in four independent chains, the multiply-adds in six (more independent
work than the loop's data flow allows), no memory traffic, no branches. It is a floor,
not a model of the loop.

Against it, the kernel alone (``run_kernel`` on a prebuilt batch, one thread, no rows
recorded) on N paper_adaptive runs with sampled curvature and initial state:

- continuous RK4 at the scenario's step: ns per run and RK4 step (the target: within
  1.5x of the op-mix limit), on the default build (ahead of time, when current) and on
  numba's JIT build of the same body;
- continuous dopri5 (the default): ns per output row, and per right-hand-side
  evaluation;
- sampled mode (7.5 Hz): ns per run and control step;
- the same body compiled with numba's ``parallel=True``, held to one thread: faster
  per step, but it starts numba's threading layer, so it serves only ``threads > 1``
  (see ``needlesim/loop/kernel.py``); and that build on two threads.

    python benchmarks/kernel_limit.py [--runs 200] [--repeat 7]
"""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path

from _common import best_of, machine, sampled_scenarios
from numba import njit

from needlesim import _compiled
from needlesim.loop import compose
from needlesim.loop.batch import Batch
from needlesim.loop.drivers import StopFlag, run_kernel


@njit(cache=False, error_model="numpy")
def op_mix(n: int, seed: float) -> float:
    """n iterations of one RK4 step's operation mix; returns a value so nothing is
    optimised away (every map is a contraction, so the chains stay bounded)."""
    a, b, c, d = seed, 0.5 * seed, 0.25 * seed, 0.125 * seed
    p0, p1, p2, p3, p4, p5 = seed, 2 * seed, 3 * seed, 4 * seed, 5 * seed, 6 * seed
    for _ in range(n):
        for _j in range(4):  # 15 sin and 17 cos, four chains
            a = math.sin(a) * 0.9 + 0.01
            b = math.cos(b) * 0.9 + 0.01
            c = math.sin(c) * 0.9 + 0.01
            d = math.cos(d) * 0.9 + 0.01
        for _j in range(3):
            a = math.sin(a) * 0.9 + 0.01
            b = math.cos(b) * 0.9 + 0.01
            c = math.sin(c) * 0.9 + 0.01
            d = math.cos(d) * 0.9 + 0.01
        a = math.sin(a) * 0.9 + 0.01
        b = math.cos(b) * 0.9 + 0.01
        d = math.cos(d) * 0.9 + 0.01
        b = math.cos(b) * 0.9 + 0.01
        a = math.tan(0.5 * a) * 0.5 + 0.01  # 4 tan, 2 asin, 1 atan2
        b = math.tan(0.5 * b) * 0.5 + 0.01
        c = math.tan(0.5 * c) * 0.5 + 0.01
        d = math.tan(0.5 * d) * 0.5 + 0.01
        a = math.asin(0.5 * a) + 0.01
        c = math.asin(0.5 * c) + 0.01
        b = math.atan2(b, 1.0 + d * d)
        a = (a + 3.0) % 6.283185307179586 - 3.0  # 3 fmod (as core.wrap: floored modulo)
        c = (c + 3.0) % 6.283185307179586 - 3.0
        d = (d + 3.0) % 6.283185307179586 - 3.0
        for _j in range(2):  # 8 sqrt
            a = math.sqrt(a * a + 1.0) - 0.99
            b = math.sqrt(b * b + 1.0) - 0.99
            c = math.sqrt(c * c + 1.0) - 0.99
            d = math.sqrt(d * d + 1.0) - 0.99
        for _j in range(3):  # 14 divisions
            a = 0.5 / (1.0 + a * a)
            b = 0.5 / (1.0 + b * b)
            c = 0.5 / (1.0 + c * c)
            d = 0.5 / (1.0 + d * d)
        a = 0.5 / (1.0 + a * a)
        b = 0.5 / (1.0 + b * b)
        for _j in range(20):  # 360 multiplications and additions (20 x 6 chains x 3),
            # + ~140 in the chains above (2 per sin and cos, 3 per sqrt, ...): ~500
            p0 = p0 * 0.999 + 1e-3 * a
            p1 = p1 * 0.998 + 1e-3 * b
            p2 = p2 * 0.997 + 1e-3 * c
            p3 = p3 * 0.996 + 1e-3 * d
            p4 = p4 * 0.995 + 1e-3 * a
            p5 = p5 * 0.994 + 1e-3 * b
    return a + b + c + d + p0 + p1 + p2 + p3 + p4 + p5


def kernel_ns(scens, repeat: int, threads: int = 1, build: str = "default"
              ) -> tuple[float, Batch]:  # fmt: skip
    """Best wall time (s) of the kernel alone on ``scens``. ``build``: "default" (what
    the driver picks: the ahead-of-time build when current), "jit" (numba's JIT build
    of the same body), "parallel-1" (the body compiled with numba's parallel=True, held
    to one thread: a diagnostic)."""
    b = Batch.from_scenarios(scens)
    parts = compose.parts(b)
    saved_dir, pick = _compiled.BUILD_DIR, compose.serial_segment

    def spy(est, ctrl, args):  # record which build the driver was handed
        fn = pick(est, ctrl, args)
        jit = fn is compose.module(est, ctrl).run_segment
        CHOSEN[build] = "JIT build" if jit else "ahead-of-time build"
        if build == "parallel-1":
            return compose.parallel_segment(est, ctrl)
        return fn

    compose.serial_segment = spy
    if build != "default":
        _compiled.BUILD_DIR = Path(tempfile.gettempdir()) / "needlesim-no-aot-build"
    if build == "parallel-1":
        import numba

        numba.set_num_threads(1)
    try:
        t, _ = best_of(lambda: run_kernel(b, parts, None, None, 256, threads,
                                          StopFlag(False)), repeat)  # fmt: skip
    finally:
        _compiled.BUILD_DIR, compose.serial_segment = saved_dir, pick
    return t, b


#: build -> what the driver was handed on the last kernel_ns call
CHOSEN: dict[str, str] = {}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args(argv)
    print(machine())
    n_iter = 200_000
    op_mix(10, 0.3)  # compile
    t_mix, _ = best_of(lambda: op_mix(n_iter, 0.3), args.repeat)
    limit = t_mix / n_iter * 1e9
    print(f"op-mix limit (one RK4 step's operations, numba, one thread): {limit:.0f} ns")

    n, length = args.runs, 0.1
    rk4 = sampled_scenarios(n, "continuous", length, integrator="rk4")
    dp = sampled_scenarios(n, "continuous", length, integrator="dopri5")
    samp = sampled_scenarios(n, "sampled", length, noise=1e-6)
    for scens in (rk4, dp, samp):  # compile / load the cache outside the timing
        kernel_ns(scens[:2], 1)
    kernel_ns(rk4[:2], 1, build="jit")
    kernel_ns(rk4[:2], 1, build="parallel-1")
    t_rk4, b_rk4 = kernel_ns(rk4, args.repeat)
    t_jit, _ = kernel_ns(rk4, args.repeat, build="jit")
    t_p1, _ = kernel_ns(rk4, args.repeat, build="parallel-1")
    t_par, _ = kernel_ns(rk4, args.repeat, threads=2)
    t_dp, b_dp = kernel_ns(dp, args.repeat)
    t_s, b_s = kernel_ns(samp, args.repeat)
    per_rk4 = t_rk4 / (n * b_rk4.steps) * 1e9
    per_par = t_par / (n * b_rk4.steps) * 1e9
    per_p1 = t_p1 / (n * b_rk4.steps) * 1e9
    per_jit = t_jit / (n * b_rk4.steps) * 1e9
    chosen = CHOSEN.get("default", "?")
    per_row = t_dp / (n * b_dp.steps) * 1e9
    per_s = t_s / (n * b_s.steps) * 1e9
    print(f"\nkernel alone, {n} paper_adaptive runs (sampled kappa and start), {length} m, "
          "one thread:")  # fmt: skip
    print("| mode | per | ns | x op-mix limit |")
    print("| --- | --- | --- | --- |")
    print(
        f"| continuous RK4 (step 1e-4 m), the default (the driver was handed the {chosen}) "
        f"| run and RK4 step | {per_rk4:.0f} | {per_rk4 / limit:.2f} |"
    )
    print(
        f"| continuous RK4, numba's JIT build of the same body | run and RK4 step | "
        f"{per_jit:.0f} | {per_jit / limit:.2f} |"
    )
    print(
        f"| continuous RK4, the parallel build held to 1 thread (not the default) | run and "
        f"RK4 step | {per_p1:.0f} | {per_p1 / limit:.2f} |"
    )
    print(
        f"| continuous RK4 on 2 threads (wall time over runs x steps) | run and RK4 step | "
        f"{per_par:.0f} | {per_par / limit:.2f} |"
    )
    print(
        f"| continuous dopri5 (rtol 1e-8, rows every 1e-4 m) | run and output row | "
        f"{per_row:.0f} | - |"
    )
    print(f"| sampled 7.5 Hz (ZOH observer, exact arcs) | run and control step | {per_s:.0f} | - |")
    ok = per_rk4 <= 1.5 * limit
    print(
        f"\ntarget (RK4 within 1.5x of the limit, {1.5 * limit:.0f} ns): "
        f"{'met' if ok else 'NOT met'} ({per_rk4 / limit:.2f}x)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
