"""Files of a plan: plan.json, the predicted path (CSV) and a picture of the plane.

Planners return data (:class:`needlesim.planning.Plan`); these functions write it.
Units: SI in the files (m, rad); mm on the picture's axes.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .._io import atomic_open, write_atomic
from ..plots import save
from .plan import Plan
from .problem import PlanarProblem


def plan_json(plan: Plan) -> dict:
    """plan.json's content: planner, found, reason, kappa (1/m), segments [{length m,
    direction, duty_cycle}], predicted_target_error (m), min_clearance (m),
    success_probability (SMR, else null), message. No timing: the same problem and seed
    give the same plan.json bit for bit (the wall time is in timings.json)."""
    d = plan.to_dict()
    del d["planning_time_s"]
    for k in ("predicted_target_error", "min_clearance"):
        v = d.get(k)
        if isinstance(v, float) and not math.isfinite(v):
            d[k] = None
    return d


def write_plan(out: Path, problem: PlanarProblem, plan: Plan) -> dict[str, Path]:
    """plan.json, path.csv (y, z, heading per 0.5 mm), plan.png and timings.json (the
    planner's wall time, the one thing a rerun changes) into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "plan.json", "csv": out / "path.csv", "png": out / "plan.png",
             "timings": out / "timings.json"}  # fmt: skip
    write_atomic(paths["json"], json.dumps(plan_json(plan), indent=2) + "\n")
    timing = {"planning_time_s": float(plan.planning_time_s)}
    write_atomic(paths["timings"], json.dumps(timing, indent=2) + "\n")
    with atomic_open(paths["csv"]) as fh:
        fh.write("y,z,heading\n")
        if len(plan.path):
            np.savetxt(fh, np.asarray(plan.path, float), delimiter=",", fmt="%.17g")
    plane_figure(problem, [("plan", plan.path)], paths["png"],
                 title=f"{plan.planner}: {'found' if plan.found else plan.reason}")  # fmt: skip
    return paths


def plane_figure(problem: PlanarProblem, paths, png: Path | None = None, title: str = "",
                 executed=()):  # fmt: skip
    """The insertion plane (:func:`draw_plane`) as a figure of its own, saved to ``png``
    if given; returns the Figure."""
    from ..plots import draw_plane, figures

    fig, ax = figures().subplots(figsize=(6, 6))
    draw_plane(ax, problem, paths, executed)
    ax.set_title(title)
    fig.tight_layout()
    if png is not None:
        save(fig, png, dpi=110)
    return fig


def plan_points_3d(plan: Plan) -> np.ndarray:
    """The predicted path in the world frame: (M, 3) at x = 0."""
    p = np.asarray(plan.path, float).reshape(-1, 3)
    return np.column_stack([np.zeros(len(p)), p[:, 0], p[:, 1]])
