"""Planar planners for bevel-tip needles in the insertion plane x = 0.

Plane coordinates (y, z), heading from +z toward +y; plans are constant-curvature
segments (length, direction, duty cycle). ``plan(problem, planner, seed, **options)``
runs one of PLANNERS: ``"rrt"`` (kinodynamic goal-biased RRT over exact arcs),
``"smr"`` (Stochastic Motion Roadmap, Alterovitz et al. RSS 2007) or ``"ompl"``
(OMPL's RRT in a Dubins space; needs the optional ``ompl`` package).
Planners return data; they never print or log.
"""

import inspect as _inspect
import time as _time

from needlesim.errors import NeedlesimError as _NeedlesimError
from needlesim.planning.plan import Plan, Segment, failed_plan, validate_plan
from needlesim.planning.problem import Circle, PlanarProblem, Rect


def _rrt(problem, seed, **options):
    from needlesim.planning.rrt import plan_rrt

    return plan_rrt(problem, seed=seed, **options)


def _smr(problem, seed, **options):
    from needlesim.planning.smr import plan_smr

    return plan_smr(problem, seed=seed, **options)


def _ompl(problem, seed, **options):
    from needlesim.planning.ompl_planner import plan_ompl

    return plan_ompl(problem, seed=seed, **options)


#: name -> planner function(problem, seed, **options) -> Plan
PLANNERS = {"rrt": _rrt, "smr": _smr, "ompl": _ompl}


def option_names(name: str) -> list[str]:
    """The options a planner takes (its keyword arguments besides problem and seed)."""
    if name == "rrt":
        from needlesim.planning.rrt import plan_rrt as fn
    elif name == "smr":
        from needlesim.planning.smr import plan_smr as fn
    else:
        from needlesim.planning.ompl_planner import plan_ompl as fn
    return [p for p in _inspect.signature(fn).parameters if p not in ("problem", "seed")]


def plan(problem: PlanarProblem, planner: str = "rrt", seed: int = 0, **options) -> Plan:
    """Plan from problem.start to problem.target with the named planner.

    A problem that cannot have a plan (start or target outside the workspace or
    within the margin of an obstacle) gives a Plan with found False and that reason
    without running the planner. Unknown planners or options raise NeedlesimError.
    """
    if planner not in PLANNERS:
        raise _NeedlesimError(f"got {planner!r}; allowed: {', '.join(PLANNERS)}", field="planner")
    allowed = option_names(planner)
    for k in options:
        if k not in allowed:
            raise _NeedlesimError(
                f"got {k!r}; allowed: {', '.join(allowed)}", field=f"{planner} option"
            )
    # the budget options every planner takes: a count and a positive time
    n = options.get("max_expansions", 1)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise _NeedlesimError(f"got {n!r}; allowed: an integer >= 1", field="max_expansions")
    t = options.get("time_limit", 1.0)
    if isinstance(t, bool) or not isinstance(t, int | float) or not t > 0:
        raise _NeedlesimError(f"got {t!r}; allowed: a number of seconds > 0", field="time_limit")
    t0 = _time.perf_counter()
    bad = problem.infeasibility()
    if bad is not None:
        return failed_plan(problem, planner, bad[0], bad[1], _time.perf_counter() - t0)
    return PLANNERS[planner](problem, int(seed), **options)


__all__ = [
    "PLANNERS",
    "problem_for",
    "Circle",
    "Plan",
    "PlanarProblem",
    "Rect",
    "Segment",
    "plan",
    "validate_plan",
]


def problem_for(scenario, scene=None) -> PlanarProblem:
    """The planar problem of a scenario with a ``[planar]`` table, as its planner sees
    it: the curvature is ``controller.kappa_nominal`` (what the planner believes; the
    tissue's is ``needle.kappa``). With ``scene.model`` set, the obstacles are the
    sections of that MuJoCo scene's obstacles with the plane x = 0 (``scene``: its
    loaded :class:`needlesim.scene.Scene`), plus any listed in the table."""
    table = scenario.to_dict()["planar"]
    kappa = scenario["controller"]["kappa_nominal"]
    base = PlanarProblem.from_table(table, kappa, scenario.path)
    if scene is None:
        return base
    from .scene_builder import problem_from_scene

    cut = problem_from_scene(
        scene.model, scene.data, base.start, base.target, base.tolerance, base.margin,
        kappa, (base.workspace_min, base.workspace_max),
    )  # fmt: skip
    from dataclasses import replace

    return replace(base, obstacles=tuple(cut.obstacles) + tuple(base.obstacles))
