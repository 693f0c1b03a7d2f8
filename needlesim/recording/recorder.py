"""The Recorder: logs a run result (all at once or chunk by chunk) to a Rerun stream."""

from __future__ import annotations

import argparse
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
import rerun as rr

from needlesim.kinematics import quat_from_euler

from .blueprint import _join, make_blueprint
from .scene import log_model
from .sinks import STUCK, close_stream, file_may_be_cut, open_stream
from .style import (
    _CLEARANCE_COLOR,
    _CONTROL_COLOR,
    _ESTIMATE_COLOR,
    _PATH_COLOR,
    _PATH_ESTIMATE_COLOR,
    _PLANNED_COLOR,
    _STATE_SERIES,
    _TRUE_COLOR,
    BEAD_SPACING,
    CLEARANCE_SCALE,
    _as_columns,
    _lighter,
)


class Recorder:
    """Writes one run (or one of several overlaid runs, see ``prefix``) to a Rerun stream.

    Parameters
    ----------
    stream : rr.RecordingStream
        Where to log (see :func:`open_stream` / :meth:`from_args`).
    prefix : str
        Entity root, ``""`` for a single run, ``runs/<name>`` when overlaying runs.
    batched : bool
        True: time series go out with ``rr.send_columns`` (one call per entity and chunk).
        False: one ``rr.log`` per entity and step (same data; kept to measure the cost).
    tip_axis_length : float
        Length (m) of the drawn tip axes.
    path_radius : float
        Radius (m) of the drawn path lines.
    color : RGB or None
        Overrides the true-series and path colour (to tell overlaid runs apart).
    """

    def __init__(
        self,
        stream: rr.RecordingStream,
        *,
        prefix: str = "",
        batched: bool = True,
        tip_axis_length: float = 0.005,
        path_radius: float = 0.0004,
        color: tuple[int, int, int] | None = None,
        name: str | None = None,
    ) -> None:
        self.stream = stream
        self.prefix = prefix
        self.batched = batched
        self.rrd_path: Path | None = None
        self.warnings: list[str] = []
        self._color = color
        self._name = name
        self._last_point: np.ndarray | None = None
        self._last_bead = -1.0  # index of the last bead of the estimated path (l / spacing)
        self._l_by_step: dict[int, float] = {}
        self._static_done = False
        self._tip_axis_length = tip_axis_length
        self._path_radius = path_radius
        self._cameras: list[str] = []
        self._blueprint_kwargs: dict | None = None
        self._clearance_auto = False

    # ----- construction

    @classmethod
    def from_args(
        cls,
        args: argparse.Namespace | None,
        out_dir: str | os.PathLike | None,
        *,
        camera_names: Sequence[str] = (),
        with_clearance: bool | None = None,
        recording_id: str | None = None,
        recording_name: str | None = None,
        batched: bool = True,
    ) -> Recorder:
        """Open the sinks the flags ask for (:func:`open_stream`) and send the blueprint.

        ``camera_names``: imaging cameras to give a 2D view (cameras first seen in
        ``frames`` are added then). ``with_clearance``: show the clearance plot; None
        adds it when the first finite ``min_clearance`` arrives.
        ``recorder.warnings`` holds the viewer warnings for the CLI to print;
        ``recorder.rrd_path`` the file written (None if none).
        """
        bp_kwargs = dict(camera_names=list(camera_names), with_clearance=bool(with_clearance),
                         with_events=False)  # fmt: skip
        stream, rrd, warnings = open_stream(
            args, out_dir, recording_id=recording_id, blueprint=make_blueprint(**bp_kwargs)
        )
        self = cls(stream, batched=batched)
        self.rrd_path = rrd
        self.warnings = warnings
        self._cameras = list(camera_names)
        self._blueprint_kwargs = bp_kwargs
        self._clearance_auto = with_clearance is None
        if recording_name:
            stream.send_recording_name(recording_name)
        return self

    def _p(self, *parts: str) -> str:
        return _join(self.prefix, *parts)

    # ----- static data

    def _log_static(self) -> None:
        if self._static_done:
            return
        self._static_done = True
        log = self.stream.log
        # z down: the needle enters along +z into the tissue below the skin (z = 0).
        # Logged at the root: the blueprint's 3D view has origin "/" (to overlay runs).
        log("/", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True)
        log(self._p("world/needle/tip"), rr.TransformAxes3D(self._tip_axis_length), static=True)
        path_color = self._color or _PATH_COLOR
        est_path_color = _PATH_ESTIMATE_COLOR if self._color is None else _lighter(self._color)
        # The true path a line, the estimate beads on it every BEAD_SPACING of insertion
        # (two lines at one radius z-fought into stripes wherever they agree).
        log(
            self._p("world/needle/path"),
            rr.LineStrips3D.from_fields(radii=[self._path_radius], colors=[path_color]),
            static=True,
        )
        log(
            self._p("world/needle/path_estimate"),
            rr.Points3D.from_fields(radii=[2.0 * self._path_radius], colors=[est_path_color]),
            static=True,
        )
        tag = f" ({self._name})" if self._name else ""
        true_color = self._color or _TRUE_COLOR
        # Overlaid runs: each run's estimates in a lighter shade of its colour.
        est_color = _ESTIMATE_COLOR if self._color is None else _lighter(self._color)
        for true, est, sub, _ in _STATE_SERIES:
            log(
                self._p("plots", sub, "true"),
                rr.SeriesLines(colors=[true_color], names=[f"{true}{tag}"]),
                static=True,
            )
            log(self._p("plots", sub, "estimate"),
                rr.SeriesLines(colors=[est_color], names=[f"{est}{tag}"], widths=[1.5]),
                static=True)  # fmt: skip
        log(
            self._p("plots/control/u"),
            rr.SeriesLines(colors=[self._color or _CONTROL_COLOR], names=[f"u{tag}"]),
            static=True,
        )
        log(self._p("plots/clearance/min"),
            rr.SeriesLines(colors=[self._color or _CLEARANCE_COLOR], names=[f"clearance{tag}"]),
            static=True)  # fmt: skip
        log(self._p("plots/layer"), rr.SeriesPoints(names=[f"layer{tag}"], marker_sizes=[1.5]),
            static=True)  # fmt: skip

    def log_scene(self, model, data=None) -> list[str]:
        """Log the MJCF model's geoms once, static, in the world frame.

        Returns the names of geoms that could not be drawn (also added to ``warnings``).
        """
        self._log_static()
        skipped, bounds = log_model(self.stream, self._p, model, data)
        if bounds is not None and self._blueprint_kwargs is not None:
            self._blueprint_kwargs["frame"] = bounds  # frame the tissue and the target
            self.stream.send_blueprint(make_blueprint(**self._blueprint_kwargs))
        notes = [f"rerun: geom not drawn: {s}" for s in skipped]
        self.warnings.extend(notes)
        return notes

    def log_planned_path(
        self, name: str, points, *, step: int | None = None, l: float | None = None
    ) -> None:
        """Log a planned path (points (M, 3), m) at ``world/planned/<name>``.

        Static when neither ``step`` nor ``l`` is given, else at that time (a replanned
        path replaces the previous one from then on).
        """
        pts = np.asarray(points, float).reshape(-1, 3)
        arch = rr.LineStrips3D([pts], radii=[self._path_radius], colors=[_PLANNED_COLOR])
        path = self._p("world/planned", name)
        if step is None and l is None:
            self.stream.log(path, arch, static=True)
            return
        if step is not None:
            self.stream.set_time("step", sequence=int(step))
        if l is not None:
            self.stream.set_time("l", duration=float(l))
        self.stream.log(path, arch)

    # ----- time-varying data

    def _series(self, path: str, steps, ls, values) -> None:
        """One scalar series: send_columns (batched) or one rr.log per step."""
        values = np.asarray(values, float)
        if self.batched:
            self.stream.send_columns(
                path,
                indexes=[rr.TimeColumn("step", sequence=steps), rr.TimeColumn("l", duration=ls)],
                columns=rr.Scalars.columns(scalars=values),
            )
        else:
            for s, li, v in zip(steps.tolist(), ls.tolist(), values.tolist(), strict=True):
                self.stream.set_time("step", sequence=s)
                self.stream.set_time("l", duration=li)
                self.stream.log(path, rr.Scalars(v))

    def _rows(self, path: str, steps, ls, column_list, archetypes) -> None:
        """Non-scalar per-step data: send_columns (batched) or rr.log per step."""
        if self.batched:
            self.stream.send_columns(
                path,
                indexes=[rr.TimeColumn("step", sequence=steps), rr.TimeColumn("l", duration=ls)],
                columns=column_list(),
            )
        else:
            for s, li, arch in zip(steps.tolist(), ls.tolist(), archetypes(), strict=True):
                self.stream.set_time("step", sequence=s)
                self.stream.set_time("l", duration=li)
                self.stream.log(path, arch)

    def log_chunk(
        self,
        columns: Mapping[str, np.ndarray],
        *,
        events: Iterable[tuple[int, str]] = (),
        frames: Iterable[tuple] = (),
    ) -> None:
        """Log a slice of consecutive steps (e.g. the last K steps of a live run).

        ``columns`` as in :data:`REQUIRED_COLUMNS` (+ optional ``layer``, ``min_clearance``);
        ``events`` (step, text) or (step, l, text) and ``frames`` (step, camera, HxWx3
        uint8, tip (u, v) or None) that belong to these or earlier steps. Logging a run
        in chunks gives the same recording as :meth:`log_result` on the whole run.
        """
        self._log_static()
        c = _as_columns(columns)
        # Rows past a run's stop are NaN in the core's arrays: they have no time to log at.
        timed = np.isfinite(c["step"].astype(float)) & np.isfinite(c["l"].astype(float))
        if not timed.all():
            c = {k: v[timed] for k, v in c.items()}
        n = c["step"].shape[0]
        if n:
            steps = c["step"].astype(np.int64)
            ls = c["l"].astype(float)
            self._l_by_step.update(zip(steps.tolist(), ls.tolist(), strict=True))
            self._log_pose_and_paths(c, steps, ls)
            for true, est, sub, scale in _STATE_SERIES:
                self._series(self._p("plots", sub, "true"), steps, ls, scale * c[true])
                self._series(self._p("plots", sub, "estimate"), steps, ls, scale * c[est])
            self._series(self._p("plots/control/u"), steps, ls, c["u"])
            if "min_clearance" in c:
                v = c["min_clearance"].astype(float)
                ok = np.isfinite(v)
                if ok.any():
                    self._series(self._p("plots/clearance/min"), steps[ok], ls[ok],
                                 CLEARANCE_SCALE * v[ok])  # fmt: skip
                    self._show_clearance()
            if "layer" in c:
                self._series(self._p("plots/layer"), steps, ls, c["layer"])
        self._log_events(list(events))
        self._log_frames(list(frames))

    def log_result(
        self,
        columns: Mapping[str, np.ndarray],
        *,
        events: Iterable[tuple[int, str]] = (),
        frames: Iterable[tuple] = (),
    ) -> None:
        """Log a whole run at once (same recording as logging it chunk by chunk)."""
        self.log_chunk(columns, events=events, frames=frames)

    def _log_pose_and_paths(self, c, steps, ls) -> None:
        pose = np.column_stack([c[k] for k in ("x", "y", "z", "alpha", "beta", "gamma")])
        ok = np.isfinite(pose).all(axis=1) & np.isfinite(c["x_hat"].astype(float))
        if not ok.any():
            return
        if not ok.all():  # a diverged run: draw the pose and paths up to where they exist
            c = {k: v[ok] for k, v in c.items()}
            steps, ls = steps[ok], ls[ok]
        p = np.column_stack([c["x"], c["y"], c["z"]]).astype(float)
        # The core's quaternion is MuJoCo's (w, x, y, z); Rerun's is (x, y, z, w).
        q = quat_from_euler(c["alpha"], c["beta"], c["gamma"])[:, [1, 2, 3, 0]]

        def tip_rows():
            for pi, qi in zip(p, q, strict=True):
                yield rr.Transform3D(translation=pi, quaternion=qi)

        tip_columns = lambda: rr.Transform3D.columns(translation=p, quaternion=q)  # noqa: E731
        self._rows(self._p("world/needle/tip"), steps, ls, tip_columns, tip_rows)
        prev = self._last_point
        start = np.vstack([p[:1] if prev is None else prev[None], p[:-1]])
        seg = np.stack([start, p], axis=1)  # (n, 2, 3): segment from the previous step
        self._last_point = p[-1].copy()
        self._rows(
            self._p("world/needle/path"), steps, ls,
            lambda: rr.LineStrips3D.columns(strips=seg),
            lambda: (rr.LineStrips3D.from_fields(strips=[s]) for s in seg),
        )  # fmt: skip
        # The estimate (x_hat, y, z): a bead at the first row of each BEAD_SPACING of l.
        bead = np.floor(np.asarray(ls, float) / BEAD_SPACING)
        keep = bead != np.concatenate([[self._last_bead], bead[:-1]])
        if keep.any():
            self._last_bead = float(bead[-1])
            pts = np.column_stack([c["x_hat"], c["y"], c["z"]]).astype(float)[keep]
            self._rows(
                self._p("world/needle/path_estimate"), steps[keep], ls[keep],
                lambda: rr.Points3D.columns(positions=pts),
                lambda: (rr.Points3D(positions=[x]) for x in pts),
            )  # fmt: skip

    def log_events(self, events: Iterable[tuple]) -> None:
        """Log events, (step, text) or (step, l, text), as TextLog entries at ``events``."""
        self._log_static()
        self._log_events(list(events))

    def log_frames(self, frames: Iterable[tuple]) -> None:
        """Log imaging frames (step, camera, HxWx3 uint8, tip (u, v) or None)."""
        self._log_static()
        self._log_frames(list(frames))

    def _set_time_of(self, step: int) -> None:
        self.stream.reset_time()  # no stale l from an earlier row
        self.stream.set_time("step", sequence=int(step))
        if int(step) in self._l_by_step:
            self.stream.set_time("l", duration=self._l_by_step[int(step)])

    def _log_events(self, events: list[tuple[int, str]]) -> None:
        if not events:
            return
        if self._blueprint_kwargs is not None and not self._blueprint_kwargs["with_events"]:
            self._blueprint_kwargs["with_events"] = True  # the Events panel, now it has some
            self.stream.send_blueprint(make_blueprint(**self._blueprint_kwargs))
        # (step, text) as in the contract, or (step, l, text) as the core's RunResult has.
        steps = np.array([int(e[0]) for e in events], np.int64)
        texts = [str(e[-1]) for e in events]
        known = [s in self._l_by_step for s in steps.tolist()]
        if all(known):
            ls = np.array([self._l_by_step[s] for s in steps.tolist()])
            self.stream.send_columns(
                self._p("events"),
                indexes=[rr.TimeColumn("step", sequence=steps), rr.TimeColumn("l", duration=ls)],
                columns=rr.TextLog.columns(text=texts, level=["INFO"] * len(texts)),
            )
        else:  # a step not logged (yet): its l from the event itself, if it has one
            for e, s, t in zip(events, steps.tolist(), texts, strict=True):
                self.stream.reset_time()
                self.stream.set_time("step", sequence=s)
                if s in self._l_by_step or len(e) == 3:
                    li = self._l_by_step.get(s, e[1] if len(e) == 3 else None)
                    self.stream.set_time("l", duration=float(li))
                self.stream.log(self._p("events"), rr.TextLog(t, level="INFO"))

    def _log_frames(self, frames: list[tuple]) -> None:
        new_camera = False
        for step, camera, image, tip in frames:
            cam = str(camera)
            if cam not in self._cameras:
                self._cameras.append(cam)
                new_camera = True
            self._set_time_of(step)
            base = self._p("cameras", cam, "image")
            self.stream.log(base, rr.Image(np.asarray(image)))
            # Pixel coordinates as in needlesim.imaging and in Rerun: u right, v down, the
            # centre of pixel (row i, column j) at (j + 0.5, i + 0.5). A tip not found
            # (None, or NaN pixels) is an empty batch: it clears the previous detection.
            uv = None if tip is None else np.asarray(tip, float).reshape(-1)[:2]
            found = uv is not None and uv.size == 2 and np.isfinite(uv).all()
            pts = uv.reshape(1, 2) if found else np.zeros((0, 2))
            self.stream.log(_join(base, "tip"), rr.Points2D(pts, radii=[3.0], colors=[(255, 0, 0)]))
        if new_camera and self._blueprint_kwargs is not None:
            self._blueprint_kwargs["camera_names"] = list(self._cameras)
            self.stream.send_blueprint(make_blueprint(**self._blueprint_kwargs))

    def _show_clearance(self) -> None:
        """with_clearance=None: add the clearance plot once clearance data arrives."""
        if self._clearance_auto and self._blueprint_kwargs is not None:
            self._clearance_auto = False
            self._blueprint_kwargs["with_clearance"] = True
            self.stream.send_blueprint(make_blueprint(**self._blueprint_kwargs))

    # ----- end

    def close(self) -> list[str]:
        """Flush and close every sink. Returns warnings (a viewer that went away)."""
        stuck = len(STUCK)
        notes = close_stream(self.stream)
        if notes and self.rrd_path is not None:
            # a viewer that went away leaves the file whole; a stuck sink, a file writer
            # that died, or a file with no room left (a full disk, ulimit -f) may not
            died = any("File-writer" in n for n in notes)
            whole = len(STUCK) == stuck and not died and not file_may_be_cut(self.rrd_path)
            done = "is complete" if whole else "may be incomplete"
            notes = [f"{n}; {self.rrd_path} {done}" for n in notes]
        self.warnings.extend(notes)
        return notes
