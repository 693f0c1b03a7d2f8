"""``needlesim.simulate``: scenarios in, :class:`~needlesim.loop.result.Result` out.

The one run path. A list of scenarios is grouped into batches by their structure
(:func:`needlesim.loop.batch.structure`); each batch gets its parts (environment,
estimator, controller) from its scenarios and runs on the compiled kernel when the
estimator and the controller have a compiled form (whole in homogeneous tissue, one
step per call with a Python environment such as a scene), else on the per-step
driver. Run i's numbers do not depend on the list it came in: its noise is a
counter-based stream keyed by its own seed.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import overload

import numpy as np

from . import controllers, estimators
from .errors import NeedlesimError
from .loop import compose
from .loop.accuracy import check_dopri_stiffness, check_rk4_step
from .loop.batch import Batch, group, runs_alone
from .loop.columns import COLUMNS, INTEGER_COLUMNS
from .loop.drivers import (
    Output,
    RowsCallback,
    StopFlag,
    run_kernel,
    run_kernel_per_step,
)
from .loop.environment import Homogeneous
from .loop.result import Event, Result, States, Summary
from .loop.steps import run_steps
from .scenario import Scenario

ENGINES = ("auto", "kernel", "steps")
#: What the drivers use of an environment (needlesim.loop.environment.Homogeneous has it).
#: (Subclass Homogeneous for the defaults; ``imaging`` and ``path`` are optional.)
ENVIRONMENT = ("compiled", "extra_columns", "query", "stopped", "summary", "close", "frames")


def _environment_for(scenario, steps: int):
    """The scenario's MuJoCo scene environment, or None (homogeneous tissue)."""
    from .scene_loop import environment_for

    return environment_for(scenario, steps)


def engines_for(scenario) -> list[str]:
    """The engines that can run a scenario: "kernel" (high-gain or no observer, no
    latency, not planar; in a scene only the sampled mode, the kernel's step body called
    once per step), "steps" (the sampled mode)."""
    b = Batch.from_scenarios([scenario])
    out = []
    if _kernel_mode(b, _PYTHON_ENV if runs_alone(scenario) else None):
        out.append("kernel")
    if b.mode == "sampled":
        out.append("steps")
    return out


class _PythonEnvironment:
    compiled = False


_PYTHON_ENV = _PythonEnvironment()


def _kernel_mode(b: Batch, env) -> str | None:
    """How the kernel can run the batch: "whole" (homogeneous tissue), "per_step" (a
    Python environment such as a scene, in the sampled mode: its step body called once
    per control step) or None (it lacks a part)."""
    if not _kernel_parts(b):
        return None
    if env is None or env.compiled:
        return "whole"
    return "per_step" if b.mode == "sampled" else None


def _kernel_parts(b: Batch) -> bool:
    """Whether the kernel has the batch's estimator and controller (and no latency, no
    planar plan)."""
    return (
        compose.parts(b) is not None
        and b.latency_steps == 0
        and bool(np.all(b.col("controller.direction") == -1))  # the kernel: gamma about 0
        and not b.scenarios[0]["planar"]
    )


@overload
def simulate(  # type: ignore[overload-overlap]  # (a str is a Sequence too)
    scenarios: Scenario | str | Path,
    *,
    record: bool | Sequence[int] = True,
    on_rows: RowsCallback | None = None,
    chunk: int = 256,
    engine: str = "auto",
    threads: int = 1,
    interrupt: str = "raise",
    environment=None,
) -> Result: ...


@overload
def simulate(
    scenarios: Sequence[Scenario | str | Path],
    *,
    record: bool | Sequence[int] = True,
    on_rows: RowsCallback | None = None,
    chunk: int = 256,
    engine: str = "auto",
    threads: int = 1,
    interrupt: str = "raise",
    environment=None,
) -> list[Result]: ...


def simulate(
    scenarios: Scenario | str | Path | Sequence[Scenario | str | Path],
    *,
    record: bool | Sequence[int] = True,
    on_rows: RowsCallback | None = None,
    chunk: int = 256,
    engine: str = "auto",
    threads: int = 1,
    interrupt: str = "raise",
    environment=None,
) -> Result | list[Result]:
    """Run the closed loop of one scenario, or of each scenario of a list.

    Parameters
    ----------
    scenarios : a :class:`Scenario`, a bundled name or a .toml path (returns one
        :class:`Result`), or a list or tuple of them (returns a list, in order).
    record : keep every trajectory (True), none (False: only summaries, what a large
        sweep wants) or those of the listed indices.
    on_rows : called as ``on_rows(start, stop, columns)`` with the first run's new rows,
        about every ``chunk`` rows (live streaming).
    engine : "auto" (the compiled kernel where it covers the case, else the per-step
        driver), "kernel" or "steps" to force one. They give the same numbers.
    threads : kernel only: spread the runs over this many threads; the numbers do not
        depend on it. Keep 1 inside worker processes.
    interrupt : what Ctrl-C does: "raise" (default) lets it propagate; "stop" ends the
        runs on a finished row with stopped_reason "interrupted" and returns them.
    environment : a prebuilt environment (see :mod:`needlesim.loop.environment`) for
        scenarios of one batch, e.g. a scene the caller has already logged to a
        recording, or a custom one; built from the scenarios by default.
    """
    single, scens = _scenarios_of(scenarios)
    _check_choice("interrupt", interrupt, ("raise", "stop"))
    _check_choice("engine", engine, ENGINES)
    _check_int("threads", threads, 1, 1024, "1 to 1024 (numba's threads; at most ~cores)")
    _check_int("chunk", chunk, 1, 10**9, "1 to 1e9 rows")
    if environment is not None and not all(hasattr(environment, m) for m in ENVIRONMENT):
        _api_error("environment", environment, "None or an environment with "
                   f"{', '.join(ENVIRONMENT)} (needlesim.loop.environment)")  # fmt: skip
    if on_rows is not None and not callable(on_rows):
        _api_error("on_rows", on_rows, "None or a function on_rows(start, stop, columns)")
    batches = group(scens)
    if environment is not None and len(batches) != 1:
        _api_error("environment", environment, "an environment for scenarios of one batch "
                   "(one structure)")  # fmt: skip
    if record is True:
        keep = set(range(len(scens)))
    elif record is False:
        keep = set()
    else:
        keep = _record_indices(record, len(scens))
    out: list[Result | None] = [None] * len(scens)
    with StopFlag(interrupt == "stop") as stop:
        for members in batches:
            b = Batch.from_scenarios([scens[i] for i in members])
            rec_idx = [j for j, i in enumerate(members) if i in keep]
            rows_cb = on_rows if members[0] == 0 else None
            env = environment or _environment_for(b.scenarios[0], b.steps)
            try:
                res = _run_batch(b, env, rec_idx, rows_cb, chunk, engine, threads, stop)
            finally:
                if env is not None and environment is None:
                    env.close()
            for j, i in enumerate(members):
                out[i] = res[j]
            if stop.raised:  # later batches are not started
                break
    done = [r if r is not None else _not_run(scens[i]) for i, r in enumerate(out)]
    return done[0] if single else done


def _api_error(field: str, got, allowed: str):
    shown = repr(got)
    shown = shown if len(shown) <= 80 else shown[:77] + "..."
    raise NeedlesimError(f"got {shown}; allowed: {allowed}", file="needlesim.simulate()",
                         field=field)  # fmt: skip


def _check_choice(field: str, value, allowed: tuple) -> None:
    if not isinstance(value, str) or value not in allowed:
        _api_error(field, value, "one of " + ", ".join(repr(a) for a in allowed))


def _check_int(field: str, value, lo: int, hi: int, allowed: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not lo <= value <= hi:
        _api_error(field, value, allowed)


def _scenarios_of(scenarios) -> tuple[bool, list[Scenario]]:
    """(one scenario given, the list): a Scenario, a bundled name or a path (loaded as
    :func:`needlesim.load` does), or a list or tuple of them."""

    def one(s, where: str) -> Scenario:
        if isinstance(s, Scenario):
            return s
        if isinstance(s, str | os.PathLike):
            from .scenario import load_named

            return load_named(s)
        _api_error(where, s, "a Scenario (needlesim.load), a bundled name or a .toml path, "
                   "or a list of them")  # fmt: skip
        raise AssertionError  # (unreachable: _api_error raises)

    if isinstance(scenarios, Scenario | str | os.PathLike):
        return True, [one(scenarios, "scenarios")]
    if not isinstance(scenarios, list | tuple):
        _api_error("scenarios", scenarios, "a Scenario, a bundled name or a .toml path, or "
                   "a list or tuple of them")  # fmt: skip
    if not scenarios:
        _api_error("scenarios", scenarios, "at least one scenario")
    return False, [one(s, f"scenarios[{i}]") for i, s in enumerate(scenarios)]


def _record_indices(record, n: int) -> set[int]:
    allowed = f"True, False or a list of run indices in [0, {n - 1}]"
    if not isinstance(record, list | tuple | range | np.ndarray):
        _api_error("record", record, allowed)
    out = set()
    for i in record:
        if isinstance(i, bool) or not isinstance(i, int | np.integer) or not 0 <= i < n:
            _api_error("record", record, allowed)
        out.add(int(i))
    return out


def _run_batch(b: Batch, env, rec_idx, on_rows, chunk, engine, threads, stop) -> list[Result]:
    env = env if env is not None else Homogeneous(b.params.kappa)
    if b.mode == "continuous" and b.integrator == "rk4":
        check_rk4_step(b)
    elif b.mode == "continuous" and b.integrator == "dopri5":
        check_dopri_stiffness(b)
    mode = _kernel_mode(b, env)
    compiled, per_step = mode == "whole", mode == "per_step"
    if engine == "steps" and b.mode == "continuous":
        raise ValueError("the per-step driver runs the sampled mode; the kernel the continuous")
    if b.mode == "continuous" and not compiled:
        raise NeedlesimError(
            "the continuous mode runs on the compiled kernel only (homogeneous tissue, "
            "high-gain or no observer, no latency); allowed: measurement.mode 'sampled'",
            file=b.scenarios[0].path,
            field="measurement.mode",
        )
    if engine == "kernel" and not (compiled or per_step):
        raise ValueError("engine='kernel' needs the high-gain or no observer, no latency "
                         "and no planar plan; allowed here: engine 'auto' or 'steps'")  # fmt: skip
    # (the kernel needs only the parts' compiled functions: their Python objects are not built)
    if compiled and engine != "steps" or b.mode == "continuous":
        o = run_kernel(b, compose.parts(b), rec_idx, on_rows, chunk, threads, stop)
        o.env_summary = env.summary()
    elif engine in ("auto", "kernel") and per_step:
        o = run_kernel_per_step(b, env, compose.parts(b), rec_idx, on_rows, chunk, stop)
    else:
        est, ctrl = estimators.build(b), controllers.build(b, env)
        o = run_steps(b, env, est, ctrl, rec_idx, on_rows, chunk, stop)
    return _results(b, o, env)


def _results(b: Batch, o: Output, env) -> list[Result]:
    settle = b.settle_length(o.stats)
    M = o.stats
    nan_free = ~o.non_finite & np.isfinite(M.final[:, :3]).all(1)
    nan = np.full(b.n, np.nan)
    rms = np.sqrt(M.sumsq[:, :3] / np.maximum(M.sumsq[:, 3:], 1.0))
    # every per-run number as Python floats in one pass (tolist), not one float() each
    cols_f = np.column_stack([settle, M.final[:, 3], o.kappa_std, M.saturated, M.final_l,
                              o.env_summary.get("target_error", nan),
                              o.env_summary.get("min_clearance", nan)]).tolist()  # fmt: skip
    max_abs, final_abs = M.max_abs.tolist(), np.abs(M.final[:, :3]).tolist()
    rms, nan_free = rms.tolist(), nan_free.tolist()
    results = []
    for i, s in enumerate(b.scenarios):
        settle_i, khat, kstd, sat, final_l, target_error, min_clearance = cols_f[i]
        summary = Summary(
            settle_length=settle_i,
            max_abs=States(*max_abs[i]),
            final_abs=States(*final_abs[i]),
            rms=States(*rms[i]),
            final_kappa_hat=khat,
            final_kappa_hat_std=kstd,
            saturated_length=sat,
            nan_free=nan_free[i],
            stopped_reason=o.reasons[i],
            final_l=final_l,
            target_error=target_error,
            min_clearance=min_clearance,
            events=tuple(Event(k, l, t) for k, l, t in o.events[i]),
        )
        cols = None
        if o.slot[i] >= 0:  # views of the driver's rows, which it hands over (no copy)
            end = int(o.stop_index[i]) + 1
            j = o.slot[i]
            cols = {nm: o.rec[c, j, :end] for c, nm in enumerate(COLUMNS)}
            cols.update({nm: v[j, :end] for nm, v in o.extra.items()})
            for nm in INTEGER_COLUMNS:  # (the driver's rows are floats; these count)
                v = cols.get(nm)
                if v is not None and np.isfinite(v).all():
                    cols[nm] = v.astype(np.int64)
        path = env.path if (i == 0 and getattr(env, "path", None) is not None) else None
        results.append(Result(s, summary, cols, list(env.frames) if i == 0 else [], path,
                              plans=o.report.get("plans", []),
                              plan_attempts=o.report.get("plan_attempts", []),
                              planar_problem=o.report.get("planar_problem")))  # fmt: skip
    return results


def _not_run(s: Scenario) -> Result:
    nan3 = States(np.nan, np.nan, np.nan)
    summary = Summary(np.nan, nan3, nan3, nan3, np.nan, np.nan, 0.0, True, "interrupted", 0.0,
                      np.nan, np.nan)  # fmt: skip
    return Result(s, summary, None)
