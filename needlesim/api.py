"""The public entry points beside :func:`needlesim.simulate`: one per command.

``load``, ``list_scenarios``, ``run`` (what ``needlesim run`` writes), ``sweep``,
``plan``, ``compare`` and ``paper``: the command line is a thin layer over these (it
parses flags, prints and sets the exit status; these return data and write files).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from . import scenario as scn
from ._io import check_folder_arg
from .errors import NeedlesimError, ScenarioError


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


def sweep(base, vary, runs: int | None = None, *, workers: int = 1,
          out: str | Path | None = None, chunk_size: int = 200, scheduler: str | None = None,
          plots: bool = True, start_method: str = "spawn", sets: Sequence[str] = (),
          record: Sequence[int] = (), max_chunks: int | None = None, progress=None,
          on_start=None):  # fmt: skip
    """Monte Carlo over sampled fields of ``base`` (a Scenario, name or path); returns a
    :class:`needlesim.sweeps.SweepResult`: its ``table`` (runs.csv's columns, with
    ``.to_pandas()``; ``result["settle_length"]`` reads it too) and ``aggregates``.

    ``vary``: {"needle.kappa": Uniform(4, 8), ...} (the distributions of
    :mod:`needlesim.sweeps`), the same with texts ({"needle.kappa": "uniform(4, 8)"}),
    or ["needle.kappa=uniform(4, 8)", ...]. Row i equals :func:`needlesim.simulate` of
    run i. With ``out`` the chunk files and reports are written there (and a rerun
    resumes), with plots unless ``plots`` is False; without ``out``, a temporary folder
    and no plots (``result.out`` is None). ``start_method``: how the ``workers - 1``
    worker processes start (see :func:`needlesim.sweeps.run_sweep`; "fork" saves ~0.3 s
    of imports per worker where this process has no other threads).

    Also: ``sets``, "KEY=VALUE" overrides of ``base`` (TOML values; part of a resume's
    identity); ``record``, run indices whose whole trajectories are written
    (records/); ``max_chunks``, stop after this many new chunks (``result.complete``
    False; a rerun resumes); ``progress(runs)`` as each chunk lands and
    ``on_start(total_runs, runs_on_disk)`` once the arguments are valid.
    """
    import tempfile

    from . import sweeps as sw

    if isinstance(vary, Mapping):
        varies = list(vary.items())
    elif isinstance(vary, str) or not isinstance(vary, Sequence):
        raise NeedlesimError(
            f"got {type(vary).__name__}; allowed: a mapping field -> distribution, or a list "
            "of 'KEY=DIST' texts",
            file="needlesim.sweep()",
            field="vary",
        )
    else:
        varies = list(vary)
    for name, value in (("sets", sets), ("record", record)):
        if isinstance(value, str) or not isinstance(value, Sequence):
            raise NeedlesimError(f"got {type(value).__name__}; allowed: a list",
                                 file="needlesim.sweep()", field=name)  # fmt: skip
    if out is not None:
        check_folder_arg("needlesim.sweep()", out)
    spec = sw.SweepSpec.build(base, list(sets), varies, runs, chunk_size, tuple(record))
    kw = dict(progress=progress, max_chunks=max_chunks, on_start=on_start,
              start_method=start_method)  # fmt: skip
    if out is None:
        with tempfile.TemporaryDirectory() as tmp:
            res = sw.run_sweep(spec, Path(tmp), workers, scheduler, plots=False, **kw)
        res.out = None
        return res
    return sw.run_sweep(spec, Path(out), workers, scheduler, plots=plots, **kw)


def plan(scenario, planner: str | None = None, seed: int | None = None):
    """Plan a planar scenario (one with a ``[planar]`` table) from its start, with the
    curvature its controller assumes (controller.kappa_nominal); returns a
    :class:`needlesim.planning.Plan`. ``planner`` defaults to planning.planner,
    ``seed`` to the scenario's seed; the budget is planning.max_expansions (with the
    wall-clock guard planning.time_limit), and the plan aims within
    planning.goal_tolerance of the target (as executed plans do)."""
    return plan_with_problem(scenario, planner, seed)[1]


def plan_with_problem(scenario, planner: str | None = None, seed: int | None = None):
    """:func:`plan`, with the planar problem it planned in: (problem, plan)."""
    from .controllers.plan_following import plan_within

    s = scenario if isinstance(scenario, scn.Scenario) else load(scenario)
    if planner is not None:  # the arguments are checked as the scenario's own fields
        scn._check_value("needlesim.plan()", "planner", scn.SCHEMA["planning"]["planner"],
                         planner)  # fmt: skip
    if seed is not None:
        seed = scn._check_value("needlesim.plan()", "seed", scn.SCHEMA[""]["seed"], seed)
    problem = planar_problem(s)
    name = planner or s["planning"]["planner"]
    return problem, plan_within(problem, name, s["seed"] if seed is None else seed,
                                s["planning"]["max_expansions"], s["planning"]["time_limit"],
                                s["planning"]["goal_tolerance"])  # fmt: skip


def planar_random(out: str | Path, seed: int = 0, count: int = 1, obstacles: int = 6
                  ) -> list[Path]:  # fmt: skip
    """``count`` random feasible planar scenarios (``needlesim planar-random``), seeds
    ``seed`` .. ``seed + count - 1``, each with ``obstacles`` discs and bars, written
    as out/random_<seed>.toml (each checked as a scenario before it appears, whole).
    Returns their paths; deterministic for a seed on any machine."""
    import tomllib

    from ._io import make_folder, write_atomic
    from .fields import Field
    from .planning.defaults import EXECUTION_TOML
    from .planning.random_scene import MAX_RANDOM_OBSTACLES, random_problem, to_toml

    where = "needlesim.planar_random()"
    check_folder_arg(where, out)
    seed_field = scn.SCHEMA[""]["seed"]
    first = scn._check_value(where, "seed", seed_field, seed)
    count = scn._check_value(where, "count", Field("int", 1, "Scenes.", lo=1, hi=1000), count)
    obstacles = scn._check_value(where, "obstacles", Field(
        "int", 6, "Obstacles per scene.", lo=0, hi=MAX_RANDOM_OBSTACLES), obstacles)  # fmt: skip
    scn._check_value(where, "seed", seed_field, first + count - 1)  # the last seed too
    folder = make_folder(out)
    paths = []
    for j in range(count):
        name = f"random_{first + j:04d}"
        try:
            problem = random_problem(first + j, n_obstacles=obstacles)
        except ValueError as exc:  # no feasible scene with these settings
            raise ScenarioError(f"{exc}; allowed: fewer obstacles or another seed", file=where,
                                field="obstacles") from None  # fmt: skip
        text = to_toml(problem, name, seed=first + j).rstrip() + "\n\n" + EXECUTION_TOML
        path = folder / f"{name}.toml"
        scn.validate(tomllib.loads(text), str(path))  # valid before it is written, whole
        write_atomic(path, text)
        paths.append(path)
    return paths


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
    assert env is not None  # (a scene.model names a scene)
    try:
        return problem_for(s, env.scene)
    finally:
        env.close()


def _headless_sinks(recording: bool, save: str | Path | None = None):
    """Rerun's flags for a library call: a file only (OUT/run.rrd, or ``save``), no
    viewer; None records nothing."""
    if not recording:
        return None
    import argparse

    return argparse.Namespace(headless=True, connect=False, serve=False, url=None,
                              save=None if save is None else str(save), stdout=False,
                              bind="127.0.0.1", web_port=9090)  # fmt: skip


def run(scenario, out: str | Path, *, recording: bool = True, trajectory_format: str = "csv",
        engine: str = "auto", sinks=None, progress=None, warn=None):  # fmt: skip
    """Simulate a scenario (a Scenario, bundled name or path) and write what ``needlesim
    run`` writes into ``out``: trajectory.csv (or .npz), summary.json (last), the kept
    frames, a planar run's plans.json, timings.json and plane.png, and with
    ``recording`` the Rerun file run.rrd (no viewer). Returns the
    :class:`needlesim.Result`. The rows computed before anything stops the run are
    written (its summary says why it stopped).

    Advanced: ``sinks``, Rerun's script flags (an argparse Namespace of
    :func:`needlesim.sink_args.add_sink_args`: a live viewer, --serve, --save) instead
    of ``recording``; ``progress(rows_done, rows_total)`` and ``warn(message)``
    callbacks (the command line's progress bar and viewer warnings)."""
    from .runner import run as _run
    from .simulation import ENGINES

    check_folder_arg("needlesim.run()", out)
    if engine not in ENGINES:  # (before the folder is made)
        raise ScenarioError(f"got {engine!r}; allowed: {', '.join(map(repr, ENGINES))}",
                            file="needlesim.run()", field="engine")  # fmt: skip
    s = scenario if isinstance(scenario, scn.Scenario) else scn.load_named(scenario)
    return _run(s, out, sinks=sinks if sinks is not None else _headless_sinks(recording),
                engine=engine, trajectory_format=trajectory_format, progress=progress,
                warn=warn)  # fmt: skip


def paper(out: str | Path, *, sweep: bool = False, recording: bool = True, sinks=None,
          warn=None) -> dict:  # fmt: skip
    """The paper's case (``needlesim paper``): both controllers run into out/baseline and
    out/adaptive, Figs. 2-4 as PNG, paper_table.md and analysis.md (with ``sweep``, the
    gain / eps sweep too). Returns {"results": {case: Result}, "summaries": {case:
    summary.json's dict}, "paths": {name: Path}}. ``sinks`` and ``warn`` as
    :func:`run`'s."""
    from . import paper_case as _paper

    check_folder_arg("needlesim.paper()", out)
    return _paper.run_case(Path(out), sinks if sinks is not None else _headless_sinks(recording),
                           warn=warn, do_sweep=sweep)  # fmt: skip


def compare(scenarios, planners=("rrt", "smr"), runs: int = 20, out: str | Path = "out/compare",
            *, workers: int = 1, scheduler: str | None = None, progress=None) -> dict:  # fmt: skip
    """Each planner ``runs`` times per planar scenario, executed in 3D under the scenario's
    uncertainty (``needlesim compare``); writes runs.csv, table.md, table.csv, plots/
    and recordings/ into ``out`` and returns {"rows", "table", "paths"}. ``workers``
    and ``scheduler`` as :func:`sweep`'s; ``progress(runs)`` as runs land."""
    from .planning import compare as _compare

    where = "needlesim.compare()"
    check_folder_arg(where, out)
    one = isinstance(scenarios, str | Path | scn.Scenario)
    if not one and not isinstance(scenarios, list | tuple):
        raise ScenarioError(f"got {scenarios!r:.80}; allowed: a planar scenario (a Scenario, "
                            "a bundled name or a path) or a list of them", file=where,
                            field="scenarios")  # fmt: skip
    names = [planners] if isinstance(planners, str) else planners
    if not isinstance(names, list | tuple) or not all(isinstance(p, str) for p in names):
        raise ScenarioError(f"got {planners!r:.80}; allowed: a planner name or a list of "
                            "them: 'rrt', 'smr', 'ompl'", file=where, field="planners")  # fmt: skip
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ScenarioError(f"got {runs!r:.80}; allowed: an integer >= 1", file=where,
                            field="runs")  # fmt: skip
    scens = [scenarios] if one else list(scenarios)
    return _compare.run(scens, list(names), runs, Path(out), workers, scheduler,
                        progress=progress)  # fmt: skip
