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
from .problem import Circle, PlanarProblem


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
    from ..plots import figures

    fig, ax = figures().subplots(figsize=(6, 6))
    draw_plane(ax, problem, paths, executed)
    ax.set_title(title)
    fig.tight_layout()
    if png is not None:
        save(fig, png, dpi=110)
    return fig


def plane_paths(result) -> tuple[list, list]:
    """What a planar run's plane shows: its first plan and first replan [(label, (M, 2)
    y, z)], and its executed path."""
    plans = result.plans
    paths = [("plan", plans[0].plan.path)] if plans else []
    paths += [(f"replan at {l * 1e3:.0f} mm", p.path) for l, p in plans[1:2]]
    executed = []
    if result.columns is not None:
        executed = [("executed", np.column_stack([result["y"], result["z"]]))]
    return paths, executed


def draw_plane(ax, problem: PlanarProblem, paths, executed=()) -> None:
    """The insertion plane on ``ax`` (y right, z down as the needle goes in, mm):
    workspace, obstacles (with the margin dashed), start, target and its tolerance,
    planned paths [(label, (M, >=2) y, z)] and executed paths [(label, (M, 2))]."""
    import matplotlib
    from matplotlib.patches import Circle as Disc
    from matplotlib.patches import Rectangle

    mm = 1e3
    lo, hi = np.asarray(problem.workspace_min), np.asarray(problem.workspace_max)
    ax.add_patch(Rectangle(lo * mm, *(hi - lo) * mm, fill=False, color="0.5", lw=1))
    for o in problem.obstacles:
        if isinstance(o, Circle):
            ax.add_patch(Disc(np.asarray(o.center) * mm, o.radius * mm, color="0.35"))
            ax.add_patch(Disc(np.asarray(o.center) * mm, (o.radius + problem.margin) * mm,
                              fill=False, ls="--", color="0.6"))  # fmt: skip
        else:
            a, b = np.asarray(o.min), np.asarray(o.max)
            ax.add_patch(Rectangle(a * mm, *(b - a) * mm, color="0.35"))
            grown = (b - a + 2 * problem.margin) * mm
            ax.add_patch(Rectangle((a - problem.margin) * mm, *grown, fill=False, ls="--",
                                   color="0.6"))  # fmt: skip
    ty, tz = problem.target
    ax.add_patch(Disc((ty * mm, tz * mm), problem.tolerance * mm, color="tab:green",
                      alpha=0.5))  # fmt: skip
    ax.plot([ty * mm], [tz * mm], "+", color="tab:green", ms=10, label="target")
    sy, sz, sh = problem.start
    ax.plot([sy * mm], [sz * mm], "o", color="tab:blue", label="start")
    ax.arrow(sy * mm, sz * mm, 8 * math.sin(sh), 8 * math.cos(sh), head_width=2,
             color="tab:blue")  # fmt: skip
    colors = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, (label, pts) in enumerate(paths):
        pts = np.asarray(pts, float)
        if len(pts):
            ax.plot(pts[:, 0] * mm, pts[:, 1] * mm, "--", lw=1.2, color=colors[(j + 1) % 10],
                    label=label)  # fmt: skip
    for j, (label, pts) in enumerate(executed):
        pts = np.asarray(pts, float)
        color = "tab:red" if len(executed) == 1 else colors[(j + 1) % 10]
        if len(pts):
            ax.plot(pts[:, 0] * mm, pts[:, 1] * mm, "-", lw=1.8, color=color, label=label)
    ax.set_xlim(lo[0] * mm, hi[0] * mm)
    ax.set_ylim(hi[1] * mm, lo[1] * mm)  # depth downward
    ax.set_aspect("equal")
    ax.set_xlabel("y (mm)")
    ax.set_ylabel("z, depth (mm)")
    ax.legend(loc="lower left", fontsize=8)


def plan_points_3d(plan: Plan) -> np.ndarray:
    """The predicted path in the world frame: (M, 3) at x = 0."""
    p = np.asarray(plan.path, float).reshape(-1, 3)
    return np.column_stack([np.zeros(len(p)), p[:, 0], p[:, 1]])
