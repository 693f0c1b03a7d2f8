"""The public entry points beside :func:`needlesim.simulate`: load, list, sweep."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from . import scenario as scn
from .errors import ScenarioError


def list_scenarios() -> dict[str, str]:
    """The bundled scenarios: {name: description}. An empty list is an error (a broken
    installation), never a silent empty answer."""
    paths = scn.bundled()
    if not paths:
        raise ScenarioError(
            "no bundled scenario found; allowed: an installation with its package data "
            "(pip install needlesim, or an editable install of a checkout)",
            file=str(scn.bundled_dir()),
        )
    out = {}
    for p in paths:
        try:
            out[scn.bundled_name(p)] = scn.load(p)["description"]
        except ScenarioError as exc:
            out[scn.bundled_name(p)] = f"INVALID: {exc}"
    return out


def load(name_or_path: str | Path, overrides: Mapping[str, Any] | None = None,
         **sections: Any) -> scn.Scenario:  # fmt: skip
    """A validated, frozen scenario from a bundled name or a TOML path.

    Overrides are Python values: ``load("paper_adaptive", seed=3,
    controller={"poles": [-20, -20, -20]})`` or ``load(..., {"controller.poles": [...]})``.
    Mistakes are one-line :class:`needlesim.ScenarioError`s naming the file and field.
    """
    return scn.load_named(name_or_path, {**(overrides or {}), **sections})


def sweep(base, vary: Mapping[str, str] | Sequence[str], runs: int | None = None, *,
          workers: int = 1, out: str | Path | None = None, chunk_size: int = 200,
          scheduler: str | None = None, plots: bool = True,
          start_method: str = "spawn"):  # fmt: skip
    """Monte Carlo over sampled fields of ``base`` (a Scenario, name or path); returns
    the per-run table {column: array} (see :mod:`needlesim.sweep`).

    ``vary``: {"needle.kappa": "uniform(4, 8)", ...} or ["needle.kappa=uniform(4, 8)"].
    Row i equals :func:`needlesim.simulate` of run i. With ``out`` the chunk files and
    reports are written there (and a rerun resumes), with plots unless ``plots`` is
    False; without ``out``, a temporary folder and no plots. ``start_method``: how the
    ``workers - 1`` worker processes start (see :func:`needlesim.montecarlo.run_sweep`;
    "fork" saves ~0.3 s of imports per worker where this process has no other threads).
    """
    import tempfile

    from . import montecarlo as sw

    texts = [f"{k}={v}" for k, v in vary.items()] if isinstance(vary, Mapping) else list(vary)
    spec = sw.SweepSpec.build(base, [], texts, runs, chunk_size, ())
    if out is None:
        with tempfile.TemporaryDirectory() as tmp:
            res = sw.run_sweep(spec, Path(tmp), workers, scheduler, plots=False,
                               start_method=start_method)  # fmt: skip
            return sw.read_table(Path(tmp) / "runs.csv") if res.complete else None
    res = sw.run_sweep(spec, Path(out), workers, scheduler, plots=plots,
                       start_method=start_method)  # fmt: skip
    return sw.read_table(Path(out) / "runs.csv")


def plan(scenario, planner: str | None = None, seed: int | None = None):
    """Plan a planar scenario (one with a ``[planar]`` table) from its start, with the
    curvature its controller assumes (controller.kappa_nominal); returns a
    :class:`needlesim.planning.Plan`. ``planner`` defaults to planning.planner,
    ``seed`` to the scenario's seed; the budget is planning.max_expansions (with the
    wall-clock guard planning.time_limit), and the plan aims within
    planning.goal_tolerance of the target (as executed plans do)."""
    from .controllers.plan_following import plan_within

    s = scenario if isinstance(scenario, scn.Scenario) else load(scenario)
    if planner is not None:  # the arguments are checked as the scenario's own fields
        scn._check_value("needlesim.plan()", "planner", scn.SCHEMA["planning"]["planner"],
                         planner)  # fmt: skip
    if seed is not None:
        seed = scn._check_value("needlesim.plan()", "seed", scn.SCHEMA[""]["seed"], seed)
    problem = planar_problem(s)
    name = planner or s["planning"]["planner"]
    return plan_within(problem, name, s["seed"] if seed is None else seed,
                       s["planning"]["max_expansions"], s["planning"]["time_limit"],
                       s["planning"]["goal_tolerance"])  # fmt: skip


def planar_problem(s: scn.Scenario):
    """The planar problem of a scenario with a ``[planar]`` table, as its planner sees it
    (:func:`needlesim.planning.problem_for`; a ``scene.model`` is loaded for its
    sections with the plane and closed again)."""
    from .planning import problem_for

    if not s["planar"]:
        raise ScenarioError(
            "has no [planar] table; allowed: a planar scenario (needlesim list: planar/...)",
            file=s.path,
            field="planar",
        )
    if not s["scene"]["model"]:
        return problem_for(s)
    from .scene_loop import environment_for

    env = environment_for(s, 1)
    try:
        return problem_for(s, env.scene)
    finally:
        env.close()
