"""Shared helpers of the benchmarks: the machine, sampled scenarios, best-of-N timing,
whole-process timing and the check that the competitor (``competitor.py``) computes
needlesim's closed loop."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import needlesim
from needlesim import scenario

HERE = Path(__file__).resolve().parent


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import numba
    import scipy

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (
        f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy "
        f"{np.__version__}, scipy {scipy.__version__}, numba {numba.__version__}, "
        f"needlesim {needlesim.__version__}; load average {load:.2f} at start"
    )


def sampled_scenarios(n: int, mode: str, length: float, seed: int = 1, noise: float = 0.0,
                      integrator: str = "rk4"):  # fmt: skip
    """n paper_adaptive scenarios with sampled curvature, estimate and initial state
    (continuous mode: fixed-step RK4 by default, the figures these benchmarks report
    per step; ``integrator="dopri5"`` for the error-controlled one)."""
    rng = np.random.default_rng(seed)
    base = needlesim.load(
        "paper_adaptive",
        {"measurement.mode": mode, "insertion.length": length, "measurement.noise": noise,
         "measurement.integrator": integrator},
    )  # fmt: skip
    raw = base.to_dict()
    out = []
    for i in range(n):
        r = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()}
        r["needle"]["kappa"] = float(rng.uniform(4, 8))
        r["controller"]["kappa_nominal"] = float(rng.uniform(3, 7))
        r["initial"]["x"] = float(rng.uniform(-2e-3, 2e-3))
        r["initial"]["beta"] = float(rng.uniform(-0.3, 0.3))
        r["initial"]["gamma"] = float(rng.uniform(-1, 1))
        r["seed"] = i
        out.append(scenario.validate(r, "<benchmark>"))
    return out


def rtol_grid(hi: float, lo: float) -> tuple[float, ...]:
    """The competitor's tolerances from hi down to lo, three a decade (1, 5, 2 x 10^-k):
    its time and error are not monotone in rtol (LSODA switches methods), so a grid of
    decades alone can miss the fastest setting that is as accurate as needlesim."""
    out, e = [], 0
    while True:
        for m in (5.0, 2.0, 1.0):
            v = float(f"{m}e{e}")
            if lo * (1 - 1e-9) <= v <= hi * (1 + 1e-9):
                out.append(v)
        if 10.0**e < lo:
            return tuple(sorted(out, reverse=True))
        e -= 1


def best_of(fn, repeat: int):
    """(smallest wall time over ``repeat`` calls, the last call's value)."""
    best, out = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def whole_process(argv: list[str], repeat: int, quiet: bool = False) -> float:
    """Best-of-``repeat`` wall time of a fresh Python process (imports included);
    ``quiet`` also drops its stderr (progress lines)."""
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    # A user's Python keeps bytecode: with PYTHONDONTWRITEBYTECODE (set on this machine)
    # every process would recompile needlesim's source (an editable install) while
    # numpy and scipy load pip's precompiled bytecode.
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    err = subprocess.DEVNULL if quiet else None

    def go():
        subprocess.run([sys.executable, *argv], check=True, env=env, cwd=HERE,
                       stdout=subprocess.DEVNULL, stderr=err)  # fmt: skip

    return best_of(go, repeat)[0]


def write_json(scenarios, path: Path) -> Path:
    """Scenarios as the competitor script reads them (plain dicts)."""
    path.write_text(json.dumps([s.to_dict() for s in scenarios]))
    return path


def check_competitor(s) -> float:
    """Largest |rate difference| between competitor.make_rhs and the kernel's own
    closed-loop rates at random states near the scenario's start (relative to the
    largest rate): the two compute the same loop, or the benchmark is void."""
    import competitor as cp

    from needlesim.loop.compose import closed_loop_rates

    c = cp.constants(s.to_dict())
    rhs = cp.make_rhs(c)
    rng = np.random.default_rng(0)
    scale = np.array([1e-3, 1e-3, 1e-3, 0.3, 0.3, 0.3, 1e-3, 0.1, 0.5, 1, 1e-3, 0.1, 0.5])
    worst = 0.0
    for _ in range(20):
        st = np.array(cp.initial_state(c)) + rng.normal(size=13) * scale
        a, b = closed_loop_rates(s, st), np.array(rhs(0.0, st))
        worst = max(worst, float(np.abs(a - b).max() / np.abs(a).max()))
    return worst


def wrap(a):
    return np.pi - np.mod(np.pi - a, 2 * np.pi)
