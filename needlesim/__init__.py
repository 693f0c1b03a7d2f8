"""needlesim: MuJoCo-based 3D simulation of image-guided bevel-tip needle steering.

SI units throughout: lengths in m, angles in rad, curvature in 1/m. The closed loop
is parametrised by insertion length l, so rates are per metre of insertion (the spin
input u in rad/m).

The Python API::

    import needlesim
    s = needlesim.load("paper_adaptive", controller={"adaptation_gain": 500.0})
    r = needlesim.simulate(s)              # a Result
    r.summary.settle_length, r["x"], r.units["x"]
    r.save("out/run")                      # trajectory.csv, summary.json
    needlesim.run("paper_adaptive", "out/run")  # what `needlesim run` writes, run.rrd too
    table = needlesim.sweep(s, {"needle.kappa": "uniform(4, 8)"}, runs=100)
"""

import os as _os

# Offscreen rendering on the CPU (Mesa EGL) unless the user chose another backend; it
# must be set before mujoco is first imported, so a scene runs with no variable set.
_os.environ.setdefault("MUJOCO_GL", "egl")

from .api import (  # noqa: E402
    compare,
    list_scenarios,
    load,
    paper,
    plan,
    planar_random,
    run,
    sweep,
)
from .errors import (  # noqa: E402
    AccuracyWarning,
    CompileNotice,
    NeedlesimError,
    NeedlesimWarning,
    ScenarioError,
    StiffnessWarning,
)
from .scenario import Scenario  # noqa: E402

__version__ = "0.2.0"

# The simulation and its results come in on first use (PEP 562): numba, scipy and the
# compiled kernel are then loaded only by what runs (``needlesim list`` never does).
_LAZY = {
    "simulate": ("simulation", "simulate"),
    "Result": ("loop.result", "Result"),
    "Summary": ("loop.result", "Summary"),
    "Event": ("loop.result", "Event"),
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(f".{module}", __name__), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'needlesim' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *_LAZY])


__all__ = [
    "AccuracyWarning",
    "CompileNotice",
    "StiffnessWarning",
    "NeedlesimWarning",
    "Event",
    "NeedlesimError",
    "Result",
    "Scenario",
    "ScenarioError",
    "Summary",
    "compare",
    "list_scenarios",
    "load",
    "paper",
    "plan",
    "planar_random",
    "run",
    "simulate",
    "sweep",
    "__version__",
]
