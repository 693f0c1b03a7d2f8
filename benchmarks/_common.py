"""Shared helpers of the benchmarks: the machine, and sampled scenarios."""

from __future__ import annotations

import os
import platform

import numpy as np

from needlesim import scenario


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

    return (
        f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy "
        f"{np.__version__}, scipy {scipy.__version__}, numba {numba.__version__}"
    )


def sampled_scenarios(n: int, mode: str, length: float, seed: int = 1, noise: float = 0.0):
    """n paper_adaptive scenarios with sampled curvature, estimate and initial state."""
    rng = np.random.default_rng(seed)
    base = scenario.load(scenario.bundled_dir() / "paper_adaptive.toml")
    raw = base.to_dict()
    raw["measurement"]["mode"] = mode
    raw["insertion"]["length"] = length
    raw["measurement"]["noise"] = noise
    out = []
    for i in range(n):
        r = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()}
        r["needle"]["kappa"] = float(rng.uniform(4, 8))
        r["controller"] = dict(r["controller"], kappa_nominal=float(rng.uniform(3, 7)))
        r["initial"] = dict(
            r["initial"],
            x=float(rng.uniform(-2e-3, 2e-3)),
            beta=float(rng.uniform(-0.3, 0.3)),
            gamma=float(rng.uniform(-1, 1)),
        )
        r["seed"] = i
        out.append(scenario.validate(r, "<benchmark>"))
    return out
