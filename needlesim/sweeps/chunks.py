"""One chunk of a sweep: its runs simulated, their rows (runs.csv's columns)."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from ..simulation import simulate
from .sampling import build_scenarios
from .spec import SweepSpec

SUMMARY_COLUMNS = (
    "settle_length",
    "settled",
    "max_abs_x",
    "max_abs_beta",
    "max_abs_gamma",
    "final_abs_x",
    "final_abs_beta",
    "final_abs_gamma",
    "kappa",
    "final_kappa_hat",
    "kappa_hat_error",
    "final_kappa_hat_std",
    "saturated_length",
    "nan_free",
    "stopped_reason",
    "final_l",
    "target_error",
    "min_clearance",
    "success",
)
#: Extra columns of a planar scenario's runs (a plan executed in 3D with replanning).
PLANAR_COLUMNS = (
    "plan_found",
    "plan_success_probability",
    "predicted_target_error",
    "planning_time_ms",  # median over every planning attempt of the run
    "replans",
    "failed_plans",
    "time_limited_plans",  # attempts the wall-clock guard ended (0 unless the machine stalls)
    "rms_x",
    "path_length",
)
#: Columns that measure wall time: the only ones a rerun of the same run may change.
WALL_CLOCK_COLUMNS = ("planning_time_ms",)
SUCCESS_RULE = (
    "completed the insertion or reached the scene's target (stopped_reason = completed "
    "or target_reached), nan_free, and settled "
    "(settle_length defined: |x| <= summary.settle_x_tol and |beta|, |gamma| <= "
    "summary.settle_angle_tol from then to the end); a planar scenario's run "
    "(a plan executed with replanning) succeeds when it reaches the target "
    "(stopped_reason = target_reached) and stays nan_free"
)


def run_chunk(spec: SweepSpec, c: int, values: dict[str, list]) -> tuple[str, dict]:
    """Simulate chunk c; return its rows as CSV text (header included) and the
    trajectories {run: columns} of the runs of ``spec.record`` in this chunk.

    The chunk's scenarios go through :func:`needlesim.simulate` as one list (it groups
    them by structure), so run i here is exactly ``needlesim run`` of run i, a scene
    scenario included."""
    runs = list(spec.chunk_runs(c))
    scenarios, seeds = build_scenarios(spec, runs, values)
    keep = [pos for pos, i in enumerate(runs) if i in spec.record]
    results = simulate(scenarios, record=keep)
    trajectories = {runs[pos]: results[pos].columns for pos in keep}
    columns = summary_columns(spec)
    header = ["run", "seed", *[v.key for v in spec.varies], *columns]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for pos, i in enumerate(runs):
        r = summary_row(results[pos])
        w.writerow(
            [i, int(seeds[pos])]
            + [_cell(values[v.key][pos]) for v in spec.varies]
            + [format_cell(r[k]) for k in columns]
        )
    return buf.getvalue(), trajectories


def summary_columns(spec) -> tuple[str, ...]:
    """runs.csv's summary columns: :data:`SUMMARY_COLUMNS`, and for a planar scenario
    :data:`PLANAR_COLUMNS` too."""
    return SUMMARY_COLUMNS + (PLANAR_COLUMNS if spec.base["planar"] else ())


def summary_row(result) -> dict:
    """One run's row of runs.csv (the columns of :func:`summary_columns`)."""
    sm = result.summary
    plans = [p for _, p in result.plans]
    attempts = result.plan_attempts
    kappa = float(result.scenario["needle"]["kappa"])
    row = dict(
        settle_length=sm.settle_length,
        settled=sm.settled,
        kappa=kappa,
        final_kappa_hat=sm.final_kappa_hat,
        kappa_hat_error=sm.final_kappa_hat - kappa,
        final_kappa_hat_std=sm.final_kappa_hat_std,
        saturated_length=sm.saturated_length,
        nan_free=sm.nan_free,
        stopped_reason=sm.stopped_reason,
        final_l=sm.final_l,
        target_error=sm.target_error,
        min_clearance=sm.min_clearance,
        success=is_success(sm, bool(result.scenario["planar"])),
    )
    if plans:
        first = plans[0]
        times = [a.planning_time_s for a in attempts] or [p.planning_time_s for p in plans]
        row.update(
            plan_found=bool(first.found),
            plan_success_probability=(
                math.nan if first.success_probability is None else float(first.success_probability)
            ),  # fmt: skip
            predicted_target_error=float(first.predicted_target_error),
            planning_time_ms=float(np.median(times) * 1e3),
            replans=len(plans) - 1,
            failed_plans=sum(not a.found for a in attempts),
            time_limited_plans=sum(a.reason == "time_limit" for a in attempts),
            rms_x=sm.rms[0],
            path_length=sm.final_l,
        )
    for k, name in enumerate(("x", "beta", "gamma")):
        row[f"max_abs_{name}"] = sm.max_abs[k]
        row[f"final_abs_{name}"] = sm.final_abs[k]
    return row


def is_success(sm, planar: bool = False) -> bool:
    """See :data:`SUCCESS_RULE`; a planar run succeeds when it reaches the target."""
    if planar:
        return sm.stopped_reason == "target_reached" and sm.nan_free
    ok_stop = sm.stopped_reason == "completed" or sm.stopped_reason == "target_reached"
    return ok_stop and sm.nan_free and sm.settled


def _cell(v):
    if isinstance(v, list):
        return json.dumps(v)
    return v


def format_cell(v):
    """A number as runs.csv writes it."""
    if isinstance(v, float):
        return repr(v)  # round-trips exactly; nan stays 'nan'
    return v


def _chunk_task(spec: SweepSpec, c: int, values: dict[str, list]) -> tuple[int, str, dict]:
    return c, *run_chunk(spec, c, values)


def _chunk_path(out: Path, c: int) -> Path:
    return out / "chunks" / f"chunk_{c:06d}.csv"
