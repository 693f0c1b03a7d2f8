"""One scenario to files: what ``needlesim run`` does, as a function.

:func:`run` loads nothing and prints nothing: it simulates a scenario through
:func:`needlesim.simulate`, writes ``trajectory.csv`` (or ``.npz``), ``summary.json``
and the kept imaging frames (:meth:`needlesim.Result.save`) and, given Rerun sink
flags, a Rerun recording streamed live as the run goes. Whatever stops the run (an
event, Ctrl-C in "stop" mode, a viewer that goes away), the rows computed so far are
written.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ._io import deferred_interrupt, folder_lock, make_folder, write_atomic
from .loop.result import Result, trajectory_path
from .simulation import simulate


def run(scenario, out: str | Path, *, sinks=None, warn: Callable[[str], None] | None = None,
        engine: str = "auto", interrupt: str = "stop",
        progress: Callable[[int, int], None] | None = None,
        trajectory_format: str = "csv") -> Result:  # fmt: skip
    """Simulate ``scenario`` and write its files into ``out``; returns the Result.

    ``sinks``: parsed Rerun flags (:func:`needlesim.recording.add_sink_args`) to record
    the run (``out/run.rrd`` by default) and stream it live; None records nothing.
    ``warn`` is called with each viewer warning (an unreachable viewer never stops a run).
    ``progress`` is called as ``progress(rows_done, rows_total)`` as rows are computed,
    where they are streamed anyway (a recording, or a scene's per-step loop); a run of
    the compiled kernel without a recording, a few ms, reports nothing.
    ``trajectory_format``: "csv" (trajectory.csv) or "npz" (trajectory.npz), see
    :meth:`needlesim.Result.save`.
    """
    trajectory_path(out, trajectory_format)  # an unknown format fails before the run
    out = make_folder(out)
    with folder_lock(out):  # a second process writing to out is refused
        # An earlier run's summary.json must not stand beside this run's files, not even
        # while this one computes (written last, it marks a finished run).
        (out / "summary.json").unlink(missing_ok=True)
        return _run(scenario, out, sinks, warn or (lambda _message: None), engine, interrupt,
                    progress, trajectory_format)  # fmt: skip


def _run(scenario, out: Path, sinks, warn, engine: str, interrupt: str, progress,
         trajectory_format: str) -> Result:  # fmt: skip
    from .loop.batch import Batch
    from .scene_loop import environment_for  # MuJoCo comes in for a scene only

    steps = Batch.from_scenarios([scenario]).steps
    env = environment_for(scenario, steps)
    rec = on_rows = None
    try:
        if sinks is not None:
            from . import recording

            cams = env.camera_names if env is not None else []
            rec = recording.Recorder.from_args(
                sinks, out, camera_names=cams, recording_name=scenario["name"]
            )
            for w in rec.warnings:
                warn(w)
            if env is not None:
                rec.log_scene(env.scene.model, env.scene.data)
            on_rows = _Throttled(rec.log_chunk)
        stream = on_rows
        if progress is not None and (on_rows is not None or env is not None):

            def stream(start, stop, cols):
                if on_rows is not None:
                    on_rows(start, stop, cols)
                progress(stop, steps + 1)

        result = simulate(scenario, on_rows=stream, interrupt=interrupt, engine=engine,
                          environment=env)  # fmt: skip
        if on_rows is not None:
            on_rows.flush()  # every row before the frames and events that refer to them
        with deferred_interrupt():  # the results and the recording's end, whole
            done_rec, done_env, rec, env = rec, env, None, None  # _finish closes them
            _finish(out, scenario, result, done_rec, done_env, on_rows, warn,
                    trajectory_format)  # fmt: skip
            # The last references to the recording go here, so that Rerun's stream is
            # torn down (its __del__) while a Ctrl-C is deferred, not later at a random
            # moment where a KeyboardInterrupt inside __del__ is printed as ignored.
            del done_rec, done_env
            on_rows = stream = None
    finally:  # what was computed stays in the file, whatever stopped the run
        _close(rec, env, on_rows, warn)
    return result


def _finish(out, scenario, result, rec, env, on_rows, warn, trajectory_format) -> None:
    """Write the results, log the events, frames and plans, close the recording."""
    try:
        if result.plans:  # before summary.json, which is written last: it marks a whole run
            write_plans(out, scenario, result)
        result.save(out, trajectory_format)
        if rec is not None:
            rec.log_events([(e.step, e.l, e.event) for e in result.summary.events])
            if result.frames:
                rec.log_frames(result.frames)
            for j, (l, p) in enumerate(result.plans):
                from .planning.report import plan_points_3d

                pts = plan_points_3d(p)
                if j == 0:
                    rec.log_planned_path("initial", pts)
                rec.log_planned_path("current", pts, l=l)
    finally:
        _close(rec, env, on_rows, warn)


def _close(rec, env, on_rows, warn) -> None:
    if env is not None:
        env.close()
    if rec is not None:
        try:
            on_rows.flush()
        finally:
            for w in rec.close():
                warn(w)


def write_plans(out: Path, scenario, result: Result) -> None:
    """A planar run's plans: plans.json (each plan with the l at which it starts; no
    timing, so a rerun writes the same bytes), timings.json (every planning attempt:
    l, found, reason and its wall time) and plane.png (the plans and the executed path
    in the insertion plane)."""
    import json

    from .planning import problem_for
    from .planning.report import plan_json, plane_figure
    from .plots import plane_paths

    data = [{"l": float(l), **plan_json(p)} for l, p in result.plans]
    write_atomic(Path(out) / "plans.json", json.dumps(data, indent=2) + "\n")
    timings = {"plan_attempts": [a._asdict() for a in result.plan_attempts]}
    write_atomic(Path(out) / "timings.json", json.dumps(timings, indent=2) + "\n")
    paths, executed = plane_paths(result)
    plane_figure(problem_for(scenario), paths, Path(out) / "plane.png",
                 title=f"{scenario['name']}: {result.summary.stopped_reason}",
                 executed=executed)  # fmt: skip


class _Throttled:
    """Forward rows to the recorder at most every ``period`` s of wall time.

    A live viewer needs a few updates a second, not one per chunk of rows; every send
    costs a fixed few ms, which would dominate a run of a few ms (the kernel).
    """

    def __init__(self, log_chunk, period: float = 0.25):
        self.log_chunk, self.period = log_chunk, period
        self.pending: list[dict] = []
        self.last = time.monotonic()

    def __call__(self, start, stop, cols) -> None:
        self.pending.append({k: np.array(v) for k, v in cols.items()})
        if time.monotonic() - self.last >= self.period:
            self.flush()

    def flush(self) -> None:
        if self.pending:
            rows = {k: np.concatenate([p[k] for p in self.pending]) for k in self.pending[0]}
            self.log_chunk(rows)
            self.pending = []  # only once sent: a failed send can be flushed again
        self.last = time.monotonic()
