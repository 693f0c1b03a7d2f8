"""``needlesim compare``: planners executed in 3D under each scenario's uncertainty.

Each (scenario, planner) pair is a Monte Carlo sweep through the one run path
(:mod:`needlesim.sweeps`: chunks, workers or Dask, resume). Run i of every
planner of a scenario sees the same draws: a seed and, from ``[uncertainty]``, the
sign of the curvature error (controller.kappa_nominal = needle.kappa (1 +/- e), what
the planner and the controller assume), of the out-of-plane start offset x(0) and
angle beta(0), and of the bevel roll error gamma(0); the image noise is
``measurement.noise``. The comparison is paired.

Files (in ``out``): runs.csv (one row per run, with ``scenario`` and ``planner``),
table.md and table.csv (per scenario and planner, :func:`aggregate`), plots/*.png (the
plans and executed paths of run 0 of each planner, in the plane),
recordings/<scenario>.rrd (the same in 3D, the planners overlaid), and
sweeps/<scenario>/<planner>/ (each sweep's own files).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from .. import sweeps as mc
from .._io import atomic_open, folder_lock, make_folder, write_atomic
from ..errors import ScenarioError
from ..scenario import load_named as load

WHERE = "needlesim.compare()"  # what an argument's error names as its file

#: The columns of table.csv, in order.
TABLE_COLUMNS = (
    "scenario",
    "planner",
    "runs",
    "plan_success_rate",
    "execution_success_rate",
    "target_error_median_mm",
    "target_error_p90_mm",
    "max_abs_x_max_mm",
    "rms_x_median_mm",
    "min_clearance_mm",
    "path_length_median_m",
    "planning_time_median_ms",
    "replans_per_run",
)


def uncertainty_varies(s) -> list[tuple[str, mc.Choice]]:
    """The varied fields of a scenario's [uncertainty]: a random sign per run, as
    (field, :class:`needlesim.sweeps.Choice`) pairs."""
    u, ini = s["uncertainty"], s["initial"]
    out = []
    k = s["needle"]["kappa"]
    if u["kappa_error"] > 0:
        e = u["kappa_error"]
        out.append(("controller.kappa_nominal", mc.Choice(k * (1 - e), k * (1 + e))))
    for field, key in (("x", "x0"), ("beta", "beta0"), ("gamma", "gamma0")):
        if u[key] > 0:
            c = ini[field]
            out.append((f"initial.{field}", mc.Choice(c - u[key], c + u[key])))
    return out


def _name(s) -> str:
    return str(s["name"])


def run(scenarios, planners: list[str], runs: int, out: Path, workers: int = 1,
        scheduler: str | None = None, chunk_size: int = 10, progress=None) -> dict:  # fmt: skip
    """Run every (scenario, planner) sweep into ``out``; returns {"rows": [...],
    "table": [...], "paths": {...}}. ``scenarios``: Scenarios, names or paths."""
    out = Path(out)
    if not scenarios:  # empty tables would look like a comparison
        raise ScenarioError("got none; allowed: one or more planar scenarios", file=WHERE,
                            field="scenarios")  # fmt: skip
    scens = [s if hasattr(s, "to_dict") else load(s) for s in scenarios]
    for s in scens:
        if not s["planar"]:
            raise ScenarioError("has no [planar] table; allowed: planar scenarios",
                                file=s.path, field="planar")  # fmt: skip
    allowed = ("rrt", "smr", "ompl")
    if not planners:
        raise ScenarioError(f"got none; allowed: one or more of {', '.join(allowed)}",
                            file=WHERE, field="planners")  # fmt: skip
    for p in planners:
        if p not in allowed:
            raise ScenarioError(f"got {p!r}; allowed: {', '.join(allowed)}", file=WHERE,
                                field="planners")  # fmt: skip
    if len(set(planners)) < len(planners):  # each would be counted twice in the table
        raise ScenarioError(f"got {', '.join(planners)}; allowed: each planner once",
                            file=WHERE, field="planners")  # fmt: skip
    names = [_name(s) for s in scens]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:  # their rows and folders would mix under one name
        raise ScenarioError(f"scenario name {twice[0]!r} given twice; allowed: each scenario "
                            "once, with names of their own", file=scens[0].path,
                            field="name")  # fmt: skip
    mc.check_workers(workers, WHERE)
    # one compare writes a folder at a time: two would mix their rows in table.md
    with folder_lock(make_folder(out)):
        rows: list[dict] = []
        for s in scens:
            vary = uncertainty_varies(s)
            for planner in planners:
                spec = mc.SweepSpec.build(s, [f"planning.planner={planner}"], vary, runs,
                                          chunk_size, (0,))  # fmt: skip
                where = out / "sweeps" / _name(s) / planner
                res = mc.run_sweep(spec, where, workers, scheduler, progress=progress)
                table = res.table if res.table is not None else mc.read_table(where / "runs.csv")
                for i in range(len(table["run"])):
                    row = {"scenario": _name(s), "planner": planner}
                    row.update({k: _cell(v[i]) for k, v in table.items()})
                    rows.append(row)
        paths = write(out, rows)
        paths.update(_pictures(out, scens, planners, runs, vary_of=uncertainty_varies))
    return {"rows": rows, "table": aggregate(rows), "paths": paths}


def _cell(v):
    return v.item() if isinstance(v, np.generic) else v


def _f(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _q(x, q) -> float:
    x = np.asarray([v for v in x if math.isfinite(v)], float)
    return float(np.quantile(x, q)) if x.size else math.nan


def aggregate(rows: list[dict]) -> list[dict]:
    """Per (scenario, planner): success rates of the plan and of its 3D execution,
    target error (median, 90th percentile, mm), max |x| over the runs and the median
    RMS |x| (mm), the smallest clearance (mm), the median executed length (m), the
    median planning time (ms) and the mean number of replans per run."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["planner"]), []).append(r)
    out = []
    for (scen, planner), rs in groups.items():
        col = {k: [_f(r[k]) for r in rs] for k in rs[0] if k not in ("scenario", "planner")}
        out.append({
            "scenario": scen,
            "planner": planner,
            "runs": len(rs),
            "plan_success_rate": float(np.mean([bool(r["plan_found"]) for r in rs])),
            "execution_success_rate": float(np.mean([bool(r["success"]) for r in rs])),
            "target_error_median_mm": _q(col["target_error"], 0.5) * 1e3,
            "target_error_p90_mm": _q(col["target_error"], 0.9) * 1e3,
            "max_abs_x_max_mm": float(np.nanmax(col["max_abs_x"])) * 1e3,
            "rms_x_median_mm": _q(col["rms_x"], 0.5) * 1e3,
            "min_clearance_mm": float(np.nanmin(col["min_clearance"])) * 1e3,
            "path_length_median_m": _q(col["path_length"], 0.5),
            "planning_time_median_ms": _q(col["planning_time_ms"], 0.5),
            "replans_per_run": float(np.mean(col["replans"])),
        })  # fmt: skip
    return out


def write(out: Path, rows: list[dict]) -> dict[str, Path]:
    """runs.csv, table.csv and table.md."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {"runs": out / "runs.csv", "table_csv": out / "table.csv", "table_md": out / "table.md"}
    keys = list(rows[0]) if rows else ["scenario", "planner"]
    with atomic_open(paths["runs"], newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(keys)
        for r in rows:
            w.writerow([mc.format_cell(r[k]) for k in keys])
    table = aggregate(rows)
    with atomic_open(paths["table_csv"], newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(TABLE_COLUMNS)
        for t in table:
            w.writerow([mc.format_cell(t[k]) for k in TABLE_COLUMNS])
    write_atomic(paths["table_md"], markdown(table) + "\n")
    return paths


def read_runs(path: Path) -> list[dict]:
    """runs.csv back as rows of Python values (numbers as float, flags as bool)."""
    with open(path, newline="") as fh:
        rd = csv.DictReader(fh)
        return [{k: _parse(v) for k, v in r.items()} for r in rd]


def _parse(v: str):
    if v in ("True", "False"):
        return v == "True"
    try:
        return float(v)
    except ValueError:
        return v


def markdown(table: list[dict]) -> str:
    head = (
        "| scenario | planner | runs | plan ok | 3D ok | target err median / p90 (mm) | "
        "max / RMS x (mm) | min clearance (mm) | length (m) | plan time (ms) | replans |"
    )
    lines = [head, "|" + "---|" * 11]
    for t in table:
        lines.append(
            f"| {t['scenario']} | {t['planner']} | {t['runs']} | {t['plan_success_rate']:.2f} | "
            f"{t['execution_success_rate']:.2f} | {t['target_error_median_mm']:.2f} / "
            f"{t['target_error_p90_mm']:.2f} | {t['max_abs_x_max_mm']:.2f} / "
            f"{t['rms_x_median_mm']:.2f} | {t['min_clearance_mm']:.2f} | "
            f"{t['path_length_median_m']:.3f} | {t['planning_time_median_ms']:.1f} | "
            f"{t['replans_per_run']:.1f} |"
        )
    return "\n".join(lines)


def _pictures(out: Path, scens, planners, runs, vary_of) -> dict[str, Path]:
    """Run 0 of each planner again (the same numbers as its row): its plans and
    executed path in the plane (plots/<scenario>.png) and in 3D, the planners overlaid
    (recordings/<scenario>.rrd)."""
    import argparse

    from .. import recording
    from ..recording.blueprint import make_blueprint
    from ..recording.scene import scene_bounds
    from ..recording.sinks import open_stream
    from ..scene_loop import environment_for
    from ..simulation import simulate
    from . import problem_for
    from .report import plan_points_3d, plane_figure

    (out / "plots").mkdir(parents=True, exist_ok=True)
    (out / "recordings").mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    colors = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40)]
    for s in scens:
        rrd = out / "recordings" / f"{_name(s)}.rrd"
        prefixes = [f"runs/{p}" for p in planners]
        runs0 = []  # run 0 of each planner
        for planner in planners:
            spec = mc.SweepSpec.build(s, [f"planning.planner={planner}"], vary_of(s), runs)
            runs0.append(mc.build_scenarios(spec, [0])[0][0])
        env = environment_for(runs0[0], 1)  # the scene the planners share, drawn once
        try:  # the 3D view frames its tissue and target from the start
            frame = scene_bounds(env.scene.model, env.scene.data)
            bp = make_blueprint(prefixes, with_clearance=True, frame=frame)
            sinks = argparse.Namespace(save=str(rrd), headless=True)
            stream, _, _ = open_stream(sinks, None, blueprint=bp)
        except BaseException:
            env.close()
            raise
        stream.send_recording_name(f"needlesim compare: {_name(s)}")
        planned, executed = [], []
        try:
            try:
                recording.Recorder(stream).log_scene(env.scene.model, env.scene.data)
            finally:
                env.close()
            for j, (planner, s0) in enumerate(zip(planners, runs0, strict=True)):
                r = simulate(s0)
                planned.append((f"{planner}: plan", r.plans[0][1].path))
                executed.append((f"{planner}: executed", np.column_stack([r["y"], r["z"]])))
                sub = recording.Recorder(stream, prefix=prefixes[j], color=colors[j % 4],
                                         name=planner)  # fmt: skip
                sub.log_result(r.columns, events=[(e.step, e.l, e.event) for e in
                                                  r.summary.events])  # fmt: skip
                for k, (l, p) in enumerate(r.plans):
                    if k == 0:
                        sub.log_planned_path("initial", plan_points_3d(p))
                    sub.log_planned_path("current", plan_points_3d(p), l=l)
        finally:
            recording.close_stream(stream)
        png = out / "plots" / f"{_name(s)}.png"
        plane_figure(problem_for(s), planned, png, title=f"{_name(s)}: run 0",
                     executed=executed)  # fmt: skip
        paths[f"plot_{_name(s)}"] = png
        paths[f"recording_{_name(s)}"] = rrd
    return paths
