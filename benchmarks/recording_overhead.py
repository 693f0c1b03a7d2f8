#!/usr/bin/env python3
"""Cost of recording a run with Rerun, against the cost of producing the run.

    python benchmarks/recording_overhead.py [--steps 3000] [--repeat 3] [--chunk 100]

Three timings, each the best of ``--repeat`` (to a .rrd in a temporary folder):

* produce: a closed-loop stand-in that does per step what a run does per step: one
  closed-form SE(3) step of the needle (the exponential written out below), a
  Euler-angle read-back and a feedback law, in a Python loop over N steps (N = 3000:
  the paper case at dl = 1e-4 m over 0.3 m); and the real closed loop
  (``needlesim.simulate`` on the bundled ``paper_adaptive`` scenario, 4,000 RK4 steps),
  whose own columns are then recorded the same ways.
* record, send_columns: ``Recorder.log_result`` (batched, one send_columns per entity),
  and the same in chunks of ``--chunk`` steps (the live runner's pattern).
* record, rr.log per step: ``Recorder(batched=False)``, one rr.log per entity and step.

Then what a user pays: ``needlesim run`` (``needlesim.runner.run``: load, simulate, write
CSV and JSON) with the recording on (``--headless``: OUT/run.rrd) against off, in this
process and as a whole process (``python -m needlesim.cli run ...``, imports included).

Prints seconds and the overhead ratios recording / producing. Target: < 30 %.
The baseline of the send_columns figures is what a user would write without
needlesim's recorder: one ``rr.log`` per entity and step.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import needlesim
from needlesim import runner
from needlesim.recording import Recorder, open_stream


def _step_standin(R, p, kappa, u, dl):
    """g <- g exp(dl hat(xi)), xi = (e3 ; kappa e1 + u e3): Rodrigues, closed form."""
    phi = dl * np.array([kappa, 0.0, u])
    th = np.linalg.norm(phi)
    K = np.array([[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]])
    if th < 1e-8:
        a, b, c = 1.0, 0.5, 1.0 / 6.0
    else:
        a, b, c = np.sin(th) / th, (1 - np.cos(th)) / th**2, (th - np.sin(th)) / th**3
    dR = np.eye(3) + a * K + b * K @ K
    dp = (np.eye(3) + b * K + c * K @ K) @ np.array([0.0, 0.0, dl])
    return R @ dR, p + R @ dp


def produce(n: int, dl: float = 1e-4, kappa: float = 6.0) -> dict[str, np.ndarray]:
    """A closed loop of n steps returning the recorder's columns."""
    R, p = np.eye(3), np.array([1e-3, 0.0, 0.0])
    cols = {k: np.empty(n) for k in ("l", "x", "y", "z", "alpha", "beta", "gamma", "u")}
    kappa_hat = 0.7 * kappa
    kh = np.empty(n)
    for i in range(n):
        beta = np.arcsin(np.clip(R[0, 2], -1, 1))
        gamma = np.arctan2(-R[0, 1], R[0, 0])
        alpha = np.arctan2(-R[1, 2], R[2, 2])
        w = np.array([p[0], np.sin(beta), kappa_hat * np.cos(beta) * np.sin(gamma)])
        v = -np.dot([1000.0, 300.0, 30.0], w)
        den = kappa_hat * np.cos(beta) * np.cos(gamma)
        u = float(
            np.clip((v + kappa_hat**2 * np.sin(beta)) / (den if abs(den) > 1e-6 else 1e-6), -50, 50)
        )
        kappa_hat += 1e-3 * (kappa - kappa_hat)
        for k, val in zip(
            ("l", "x", "y", "z", "alpha", "beta", "gamma", "u"),
            (i * dl, *p, alpha, beta, gamma, u),
            strict=True,
        ):
            cols[k][i] = val
        kh[i] = kappa_hat
        R, p = _step_standin(R, p, kappa, u, dl)
    cols.update(
        step=np.arange(n),
        kappa=np.full(n, kappa),
        kappa_hat=kh,
        x_hat=cols["x"] + 1e-5,
        beta_hat=cols["beta"],
        gamma_hat=cols["gamma"],
        min_clearance=0.02 - cols["l"] * 0.01,
    )
    return cols


def produce_core(name: str = "paper_adaptive"):
    """(seconds, columns) of the real closed loop on a bundled scenario."""
    scen = needlesim.load(name)
    t0 = time.perf_counter()
    result = needlesim.simulate(scen)
    seconds = time.perf_counter() - t0
    return seconds, {k: result[k] for k in result.columns}


def record(cols, folder: Path, *, batched: bool, chunk: int | None) -> float:
    t0 = time.perf_counter()
    stream, _, _ = open_stream(None, folder)
    rec = Recorder(stream, batched=batched)
    n = len(cols["step"])
    if chunk is None:
        rec.log_result(cols)
    else:
        for k in range(0, n, chunk):
            rec.log_chunk({key: v[k : k + chunk] for key, v in cols.items()})
    rec.close()
    return time.perf_counter() - t0


def best(f, repeat: int) -> float:
    return min(f() for _ in range(repeat))


def _timed(fn, *a, **kw) -> float:
    t = time.perf_counter()
    fn(*a, **kw)
    return time.perf_counter() - t


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--chunk", type=int, default=100)
    args = parser.parse_args(argv)
    n = args.steps
    produce(10)  # warm up imports
    cols = produce(n)
    t_produce = best(
        lambda: (t := time.perf_counter(), produce(n), time.perf_counter() - t)[2], args.repeat
    )
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        record(produce(10), tmp / "warm", batched=True, chunk=None)
        t_cols = best(lambda: record(cols, tmp / "a", batched=True, chunk=None), args.repeat)
        t_chunks = best(
            lambda: record(cols, tmp / "b", batched=True, chunk=args.chunk), args.repeat
        )
        t_rows = best(lambda: record(cols, tmp / "c", batched=False, chunk=None), args.repeat)
        size = (tmp / "a" / "run.rrd").stat().st_size
    print(f"N = {n} steps; producing with a per-step numpy SE(3) loop; best of {args.repeat}")
    print(f"  produce the run               {t_produce * 1e3:8.1f} ms")
    print(
        f"  record, send_columns (whole)  {t_cols * 1e3:8.1f} ms   "
        f"overhead {t_cols / t_produce:6.1%}"
    )
    print(
        f"  record, send_columns (K={args.chunk:<4d}) {t_chunks * 1e3:7.1f} ms   "
        f"overhead {t_chunks / t_produce:6.1%}"
    )
    print(
        f"  record, rr.log per step       {t_rows * 1e3:8.1f} ms   "
        f"overhead {t_rows / t_produce:6.1%}"
    )
    print(f"  send_columns is {t_rows / t_cols:.1f}x faster than rr.log; file {size / 1e6:.2f} MB")
    # The real closed loop, and its own columns recorded the same ways.
    produce_core()  # load the compiled kernel
    t_core = min(produce_core()[0] for _ in range(args.repeat))
    _, core_cols = produce_core()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        c_cols = best(lambda: record(core_cols, tmp / "a", batched=True, chunk=None), args.repeat)
        c_chunks = best(
            lambda: record(core_cols, tmp / "b", batched=True, chunk=args.chunk), args.repeat
        )
        c_rows = best(lambda: record(core_cols, tmp / "c", batched=False, chunk=None), args.repeat)
    nc = len(core_cols["step"])
    print(f"the real closed loop: needlesim.simulate(paper_adaptive), {nc} rows")
    print(f"  produce the run               {t_core * 1e3:8.1f} ms")
    for what, t in (
        ("record, send_columns (whole) ", c_cols),
        (f"record, send_columns (K={args.chunk:<4d})", c_chunks),
        ("record, rr.log per step      ", c_rows),
    ):
        print(f"  {what} {t * 1e3:8.1f} ms   overhead {t / t_core:8.0%}")
    print(f"  send_columns is {c_rows / c_cols:.1f}x faster than rr.log per step")

    # What a user pays: `needlesim run` (load, simulate, write CSV and JSON) with the
    # recording on (--headless: OUT/run.rrd) against off (--no-recording).
    from needlesim import cli

    sink_parser = argparse.ArgumentParser()
    cli.recording_args(sink_parser)
    sinks = sink_parser.parse_args(["--headless"])

    def run(name, out, sinks):
        runner.run(needlesim.load(name), out, sinks=sinks)

    print("needlesim run, recording on (run.rrd) against off; best of", args.repeat)
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name in ("paper_adaptive", "scene_paper_homogeneous"):
            run(name, tmp / "warm", sinks)  # imports, numba cache
            off = best(lambda n=name: _timed(run, n, tmp / "off", None), args.repeat)
            on = best(lambda n=name: _timed(run, n, tmp / "on", sinks), args.repeat)
            verdict = "meets" if on / off - 1 < 0.30 else "misses"
            print(
                f"  {name:26s} off {off * 1e3:8.1f} ms   on {on * 1e3:8.1f} ms   "
                f"overhead {on / off - 1:7.1%}  ({verdict} the 30 % aim)"
            )
            cmd = [sys.executable, "-m", "needlesim.cli", "run", name, "--out", str(tmp / "p")]
            p_off = best(
                lambda c=cmd: _timed(subprocess.run, [*c, "--no-recording"], check=True,
                                     env=env, stdout=subprocess.DEVNULL),
                args.repeat,
            )  # fmt: skip
            p_on = best(
                lambda c=cmd: _timed(subprocess.run, [*c, "--headless"], check=True, env=env,
                                     stdout=subprocess.DEVNULL),
                args.repeat,
            )  # fmt: skip
            print(
                f"  {'':26s} whole process (python -m needlesim.cli run): off {p_off:6.2f} s   "
                f"on {p_on:6.2f} s   overhead {p_on / p_off - 1:7.1%}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
