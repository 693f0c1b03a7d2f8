"""Rerun recording of a needle-steering run (issue 4).

The module turns a run result (a mapping of equal-length 1-D columns, one entry per
control step; see :data:`REQUIRED_COLUMNS`) into a Rerun recording, following the
patterns of Rerun's own example scripts: the same ``--headless --connect --serve --save``
flags, a hierarchy of entity paths, static data logged once, a blueprint declared in code.

Like every model and controller in needlesim it returns data and warnings and never
prints or exits; the CLI prints the warnings.

Typical use by the CLI::

    parser = argparse.ArgumentParser()
    recording.add_sink_args(parser)           # --headless --connect --serve --url --save --stdout
    args = parser.parse_args()
    rec = recording.Recorder.from_args(args, out_dir, camera_names=["us"])
    for w in rec.warnings: print(w)
    rec.log_scene(model, data)                # optional, static
    rec.log_result(columns, events=events, frames=frames)   # or log_chunk(...) per K steps
    for w in rec.close(): print(w)

Timelines
---------
``step`` (sequence): the control step. ``l`` (duration): the insertion length. Rerun
has no "length" index type, so ``l`` is logged as a duration with 1 s standing for 1 m:
the viewer shows 25 mm of insertion as ``25ms``. The nanosecond resolution of Rerun's
durations is 1 nm of insertion, far below anything the model resolves.

Entity paths (all below an optional ``prefix``, used to overlay several runs)
----------------------------------------------------------------------------------
``world``                                 static ViewCoordinates (x right, y forward, z down)
``world/tissue/<geom>``                   tissue layers from the MJCF model, translucent
``world/obstacles/<geom>``                obstacles (vessels, bones, organs)
``world/target`` or ``world/target/<geom>`` the target
``world/other/<geom>``                    geoms the classifier does not recognise
``world/needle/tip``                      Transform3D per step (+ static axes)
``world/needle/path``                     the inserted path: one 2-point segment per step
``world/needle/path_estimate``            the observer's path (x_hat, y, z), likewise
``world/planned/<name>``                  planned paths (:meth:`Recorder.log_planned_path`)
``plots/states/{x,beta,gamma}/{true,estimate}``  Scalars
``plots/curvature/{true,estimate}``       kappa and kappa_hat
``plots/control/u``                       spin input u (rad/m)
``plots/clearance/min``                   min_clearance (m), steps with nan skipped
``plots/layer``                           tissue layer index (when given)
``cameras/<camera>/image``, ``cameras/<camera>/image/tip``   imaging frames + detected tip
``events``                                TextLog

The path segments are logged per step (cost O(N), batched like the scalars) and the 3D
view of the blueprint shows every segment from the start of the run to the time cursor,
so scrubbing the time line grows the path. Opened without the blueprint, a viewer shows
the latest segment only.

The observer is reduced (model.md section 2): it estimates only x, beta and gamma.
The estimated path is therefore (x_hat, y, z): the true y and z with the estimated x.
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

try:  # The core's converter, once it is on main; the local copy below is identical.
    from needlesim.kinematics import rotation_from_euler as _rotation_from_euler_core
except ImportError:  # pragma: no cover - depends on the state of main
    _rotation_from_euler_core = None

APPLICATION_ID = "needlesim"
DEFAULT_GRPC_URL = "rerun+http://127.0.0.1:9876/proxy"
RRD_NAME = "run.rrd"

REQUIRED_COLUMNS = (
    "step", "l", "x", "y", "z", "alpha", "beta", "gamma",
    "u", "kappa", "kappa_hat", "x_hat", "beta_hat", "gamma_hat",
)  # fmt: skip
OPTIONAL_COLUMNS = ("layer", "min_clearance")

# (true column, estimate column or None, entity below plots/)
_STATE_SERIES = (
    ("x", "x_hat", "states/x"),
    ("beta", "beta_hat", "states/beta"),
    ("gamma", "gamma_hat", "states/gamma"),
    ("kappa", "kappa_hat", "curvature"),
)  # the legend names are the column names

_TRUE_COLOR = (31, 119, 180)
_ESTIMATE_COLOR = (255, 127, 14)
_CONTROL_COLOR = (44, 160, 44)
_CLEARANCE_COLOR = (214, 39, 40)
_PATH_COLOR = (230, 230, 230)
_PATH_ESTIMATE_COLOR = (255, 160, 40)
_PLANNED_COLOR = (80, 200, 255)


# --------------------------------------------------------------------------- helpers


def _rotation_from_euler(alpha, beta, gamma) -> np.ndarray:
    """R = Rx(alpha) Ry(beta) Rz(gamma), batched (N, 3, 3). Private; the core has one too."""
    if _rotation_from_euler_core is not None:
        return _rotation_from_euler_core(alpha, beta, gamma)
    a, b, g = (np.atleast_1d(np.asarray(v, float)) for v in (alpha, beta, gamma))
    ca, sa, cb, sb, cg, sg = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(g), np.sin(g)
    R = np.empty((a.shape[0], 3, 3))
    R[:, 0] = np.stack([cb * cg, -cb * sg, sb], axis=-1)
    R[:, 1] = np.stack([ca * sg + sa * sb * cg, ca * cg - sa * sb * sg, -sa * cb], axis=-1)
    R[:, 2] = np.stack([sa * sg - ca * sb * cg, sa * cg + ca * sb * sg, ca * cb], axis=-1)
    return R


def _quat_xyzw_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) -> unit quaternions (N, 4) in Rerun's (x, y, z, w) order."""
    from scipy.spatial.transform import Rotation

    # scipy's as_quat() is scalar-last (x, y, z, w), which is Rerun's order already.
    return Rotation.from_matrix(R).as_quat()


def _join(*parts: str) -> str:
    return "/".join(p.strip("/") for p in parts if p and p.strip("/"))


def _as_columns(columns: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    missing = [k for k in REQUIRED_COLUMNS if k not in columns]
    if missing:
        raise ValueError(f"columns: missing {missing}; required: {list(REQUIRED_COLUMNS)}")
    out = {k: np.asarray(v).reshape(-1) for k, v in columns.items()}
    n = out["step"].shape[0]
    bad = [k for k, v in out.items() if v.shape[0] != n]
    if bad:
        raise ValueError(f"columns: {bad} do not have the length of 'step' ({n})")
    return out


# --------------------------------------------------------------------------- sinks


def add_sink_args(parser: argparse.ArgumentParser) -> None:
    """Add Rerun's standard script flags to ``parser`` (wraps :func:`rr.script_add_args`).

    Adds ``--headless`` (no viewer), ``--connect`` (stream to a running viewer, at ``--url``
    or the default ``rerun+http://127.0.0.1:9876/proxy``), ``--serve`` (host gRPC + a web
    viewer), ``--url URL``, ``--save PATH`` (the .rrd path instead of ``DIR/run.rrd``) and
    ``--stdout`` (not supported by needlesim: gives a warning).
    """
    rr.script_add_args(parser)


def _grpc_reachable(url: str, timeout: float = 0.5) -> str | None:
    """None if something accepts TCP connections at the URL's host:port, else the reason.

    Rerun's GrpcSink never fails to construct: it retries in the background, blocks
    ``set_sinks`` for ~5 s and raises only on flush. Probing first gives a prompt warning.
    """
    parsed = urlparse(url)
    if parsed.scheme not in ("rerun", "rerun+http", "rerun+https") or parsed.path != "/proxy":
        return f"not a Rerun gRPC URL (want rerun+http://HOST:PORT/proxy): {url}"
    host = parsed.hostname or "127.0.0.1"
    port = parsed.port or (443 if parsed.scheme == "rerun+https" else 9876)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return None
    except OSError as exc:
        return f"nobody listens at {host}:{port} ({exc.strerror or exc})"


def _display_available() -> bool:
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def open_stream(
    args: argparse.Namespace | None,
    out_dir: str | os.PathLike | None,
    *,
    application_id: str = APPLICATION_ID,
    recording_id: str | None = None,
    blueprint: rrb.Blueprint | None = None,
) -> tuple[rr.RecordingStream, Path | None, list[str]]:
    """Open a recording stream with the sinks the flags ask for.

    The file is always written when there is a path for it: ``--save PATH`` or else
    ``out_dir/run.rrd``. A viewer is added beside it: ``--connect`` (at ``--url``),
    ``--serve`` (gRPC server + web viewer) or, unless ``--headless``, a spawned viewer
    (only when a display is available). A viewer that cannot be reached gives a warning
    and the file is still written; this function never raises for a viewer problem.

    Returns (stream, rrd path or None, warnings).
    """
    warnings: list[str] = []
    get = (lambda k, d=None: getattr(args, k, d)) if args is not None else (lambda k, d=None: d)
    rec = rr.RecordingStream(application_id, recording_id=recording_id)

    rrd: Path | None = None
    if get("save"):
        rrd = Path(get("save"))
    elif out_dir is not None:
        rrd = Path(out_dir) / RRD_NAME
    sinks: list = []
    if rrd is not None:
        rrd.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(rrd)))

    if get("stdout"):
        warnings.append("rerun: --stdout is not supported by needlesim; use --save or --connect")
    if get("serve"):
        try:
            server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=9876)
            sinks.append(server)
            rec.set_sinks(*sinks, default_blueprint=blueprint)
            rr.serve_web_viewer(open_browser=True, connect_to=DEFAULT_GRPC_URL)
            return rec, rrd, warnings
        except Exception as exc:  # noqa: BLE001 - a viewer problem must never stop a run
            sinks = sinks[:-1]
            warnings.append(f"rerun: could not serve a web viewer ({exc}); writing {rrd} only")
    elif get("connect") or get("url"):
        url = get("url") or DEFAULT_GRPC_URL
        reason = _grpc_reachable(url)
        if reason is None:
            sinks.append(rr.GrpcSink(url))
        else:
            warnings.append(f"rerun: no viewer at {url}: {reason}; writing {rrd} only")
    elif not get("headless", args is None) and args is not None:
        if not _display_available():
            warnings.append(
                f"rerun: no display to spawn a viewer on; writing {rrd} only (--headless silences this)"
            )
        else:
            try:
                rr.spawn(port=9876, connect=False, hide_welcome_screen=True)
                sinks.append(rr.GrpcSink(DEFAULT_GRPC_URL))
            except Exception as exc:  # noqa: BLE001
                warnings.append(f"rerun: could not spawn a viewer ({exc}); writing {rrd} only")
    if not sinks:
        warnings.append("rerun: no file and no viewer; the recording goes nowhere")
        rec.memory_recording()  # keep the stream valid; the data is discarded with it
    else:
        rec.set_sinks(*sinks, default_blueprint=blueprint)
    return rec, rrd, warnings


# --------------------------------------------------------------------------- scene


# Name prefixes -> category, tried in order; the first match wins. Adapt here when the
# scene's naming changes. Matching is case-insensitive on the geom name.
GEOM_CATEGORY_PREFIXES: tuple[tuple[str, str], ...] = (
    ("target", "target"),
    ("tissue", "tissue"),
    ("layer", "tissue"),
    ("skin", "tissue"),
    ("obstacle", "obstacles"),
    ("vessel", "obstacles"),
    ("bone", "obstacles"),
    ("organ", "obstacles"),
)
# MuJoCo geom group -> category, used when the name says nothing (empty by default:
# the scene engineer may decide e.g. {1: "tissue", 2: "obstacles"}).
GEOM_CATEGORY_GROUPS: dict[int, str] = {}


def classify_geom(name: str, group: int = 0) -> str:
    """Category of a geom: 'tissue', 'obstacles', 'target' or 'other'.

    By name prefix first (:data:`GEOM_CATEGORY_PREFIXES`: ``tissue_*``, ``layer_*``,
    ``obstacle_*``, ``vessel_*``, ``bone_*``, ``organ_*``, ``target*``), then by MuJoCo geom
    group (:data:`GEOM_CATEGORY_GROUPS`), else 'other'.
    """
    low = (name or "").lower()
    for prefix, category in GEOM_CATEGORY_PREFIXES:
        if low.startswith(prefix):
            return category
    return GEOM_CATEGORY_GROUPS.get(int(group), "other")


def _geom_color(model, i: int, category: str) -> np.ndarray:
    rgba = np.array(model.geom_rgba[i], float)
    matid = int(model.geom_matid[i])
    if matid >= 0 and np.allclose(rgba, [0.5, 0.5, 0.5, 1.0]):
        rgba = np.array(model.mat_rgba[matid], float)  # MuJoCo draws the material's colour
    if category == "tissue":
        rgba[3] = min(rgba[3], 0.25)  # translucent, so the needle inside stays visible
    return np.round(np.clip(rgba, 0, 1) * 255).astype(np.uint8)


def scene_archetypes(model, data=None, *, plane_half_size: float = 0.1):
    """Rerun archetypes for the model's geoms: list of (category, name, archetype), skipped.

    Poses are the world poses in ``data`` (geom_xpos / geom_xmat, i.e. after mj_forward);
    with ``data=None`` a fresh MjData is forwarded. Boxes, spheres, ellipsoids, capsules,
    cylinders and planes are drawn; a plane with size 0 (infinite) is drawn
    ``plane_half_size`` (m) wide. Other geom types (meshes, height fields, SDFs) are
    returned in ``skipped`` as "name (type)".
    """
    import mujoco

    if data is None:
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
    G = mujoco.mjtGeom
    out, skipped = [], []
    for i in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) or f"geom_{i}"
        category = classify_geom(name, int(model.geom_group[i]))
        gtype = int(model.geom_type[i])
        size = np.array(model.geom_size[i], float)
        center = np.array(data.geom_xpos[i], float)
        xmat = np.array(data.geom_xmat[i], float).reshape(3, 3)  # row-major 3x3
        quat_wxyz = np.empty(4)
        mujoco.mju_mat2Quat(quat_wxyz, data.geom_xmat[i])
        # MuJoCo quaternions are (w, x, y, z); Rerun's are (x, y, z, w).
        quat = rr.Quaternion(xyzw=[*quat_wxyz[1:], quat_wxyz[0]])
        color = _geom_color(model, i, category)
        fill = (
            rr.components.FillMode.TransparentFillMajorWireframe
            if category == "tissue"
            else rr.components.FillMode.Solid
        )
        common = dict(quaternions=[quat], colors=[color], fill_mode=fill)
        if gtype == G.mjGEOM_BOX:
            arch = rr.Boxes3D(half_sizes=[size], centers=[center], **common)
        elif gtype == G.mjGEOM_PLANE:
            hx = size[0] if size[0] > 0 else plane_half_size
            hy = size[1] if size[1] > 0 else plane_half_size
            arch = rr.Boxes3D(half_sizes=[[hx, hy, 0.0]], centers=[center], **common)
        elif gtype == G.mjGEOM_SPHERE:
            arch = rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], centers=[center], **common)
        elif gtype == G.mjGEOM_ELLIPSOID:
            arch = rr.Ellipsoids3D(half_sizes=[size], centers=[center], **common)
        elif gtype == G.mjGEOM_CYLINDER:
            arch = rr.Cylinders3D(
                lengths=[2 * size[1]], radii=[size[0]], centers=[center], **common
            )
        elif gtype == G.mjGEOM_CAPSULE:
            # Rerun's capsule runs from its translation along +z for `length`; MuJoCo's is
            # centred on the geom position with half-length size[1] along the geom's z axis.
            start = center - xmat[:, 2] * size[1]
            arch = rr.Capsules3D(
                lengths=[2 * size[1]], radii=[size[0]], translations=[start], **common
            )
        else:
            skipped.append(f"{name} ({G(gtype).name})")
            continue
        out.append((category, name, arch))
    return out, skipped


# --------------------------------------------------------------------------- blueprint


def make_blueprint(
    prefixes: Sequence[str] = ("",),
    *,
    camera_names: Sequence[str] = (),
    with_clearance: bool = True,
) -> rrb.Blueprint:
    """The default layout: 3D view (+ camera views, events) left, plots right.

    ``prefixes`` are the entity roots of the runs shown together (``""`` for a single run,
    ``runs/<name>`` for an overlay); every plot overlays the same series of every run.
    The 3D view shows each path from the start of the run up to the time cursor.
    """

    def paths(sub: str) -> list[str]:
        return [f"/{_join(p, sub)}/**" for p in prefixes]

    upto_cursor = [
        rrb.VisibleTimeRange(
            tl,
            start=rrb.TimeRangeBoundary.infinite(),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        )
        for tl in ("step", "l")
    ]
    view3d = rrb.Spatial3DView(
        name="Needle in tissue",
        origin="/",
        contents=[f"/{_join(p, 'world')}/**" for p in prefixes],
        time_ranges=upto_cursor,
    )
    left: list = [view3d]
    if camera_names:
        cams = [
            rrb.Spatial2DView(name=f"Camera {c}", origin=f"/{_join(prefixes[0], 'cameras', c)}")
            for c in camera_names
        ]
        left.append(rrb.Horizontal(*cams))
    left.append(rrb.TextLogView(name="Events", contents=paths("events").copy() or None))
    shares = [3, 2, 1] if camera_names else [4, 1]

    def ts(name: str, sub: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(name=name, origin="/", contents=paths(_join("plots", sub)))

    states = rrb.Vertical(
        ts("x (m): true / estimate", "states/x"),
        ts("beta (rad): true / estimate", "states/beta"),
        ts("gamma (rad): true / estimate", "states/gamma"),
        name="States with estimates",
    )
    curvature = ts("kappa (1/m): true / estimate", "curvature")
    control_views = [ts("u (rad/m)", "control")]
    if with_clearance:
        control_views.append(ts("min clearance (m)", "clearance"))
    control = rrb.Vertical(*control_views, name="Control")
    right = rrb.Vertical(states, curvature, control, row_shares=[3, 1, len(control_views)])
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(*left, row_shares=shares), right, column_shares=[3, 2]),
        rrb.TimePanel(timeline="l", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


# --------------------------------------------------------------------------- recorder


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
        self._last_point_hat: np.ndarray | None = None
        self._l_by_step: dict[int, float] = {}
        self._static_done = False
        self._tip_axis_length = tip_axis_length
        self._path_radius = path_radius
        self._cameras: list[str] = []
        self._blueprint_kwargs: dict | None = None

    # ----- construction

    @classmethod
    def from_args(
        cls,
        args: argparse.Namespace | None,
        out_dir: str | os.PathLike | None,
        *,
        camera_names: Sequence[str] = (),
        with_clearance: bool = True,
        recording_id: str | None = None,
        recording_name: str | None = None,
        batched: bool = True,
    ) -> Recorder:
        """Open the sinks the flags ask for (:func:`open_stream`) and send the blueprint.

        ``recorder.warnings`` holds the viewer warnings for the CLI to print;
        ``recorder.rrd_path`` the file written (None if none).
        """
        bp_kwargs = dict(camera_names=list(camera_names), with_clearance=with_clearance)
        stream, rrd, warnings = open_stream(
            args, out_dir, recording_id=recording_id, blueprint=make_blueprint(**bp_kwargs)
        )
        self = cls(stream, batched=batched)
        self.rrd_path = rrd
        self.warnings = warnings
        self._cameras = list(camera_names)
        self._blueprint_kwargs = bp_kwargs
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
        log(self._p("world"), rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True)
        log(self._p("world/needle/tip"), rr.TransformAxes3D(self._tip_axis_length), static=True)
        path_color = self._color or _PATH_COLOR
        for sub, color in (("path", path_color), ("path_estimate", _PATH_ESTIMATE_COLOR)):
            log(
                self._p("world/needle", sub),
                rr.LineStrips3D.from_fields(radii=[self._path_radius], colors=[color]),
                static=True,
            )
        tag = f" ({self._name})" if self._name else ""
        true_color = self._color or _TRUE_COLOR
        for true, est, sub in _STATE_SERIES:
            log(self._p("plots", sub, "true"),
                rr.SeriesLines(colors=[true_color], names=[f"{true}{tag}"]), static=True)
            log(self._p("plots", sub, "estimate"),
                rr.SeriesLines(colors=[_ESTIMATE_COLOR], names=[f"{est}{tag}"], widths=[1.5]),
                static=True)  # fmt: skip
        log(self._p("plots/control/u"),
            rr.SeriesLines(colors=[self._color or _CONTROL_COLOR], names=[f"u{tag}"]), static=True)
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
        parts, skipped = scene_archetypes(model, data)
        for category, name, arch in parts:
            if category == "target" and name.lower() == "target":
                path = self._p("world/target")
            else:
                path = self._p("world", category, name)
            self.stream.log(path, arch, static=True)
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
        ``events`` (step, text) and ``frames`` (step, camera, HxWx3 uint8, tip (u, v) or
        None) that belong to these or earlier steps. Logging a run in chunks gives the
        same recording as :meth:`log_result` on the whole run.
        """
        self._log_static()
        c = _as_columns(columns)
        n = c["step"].shape[0]
        if n:
            steps = c["step"].astype(np.int64)
            ls = c["l"].astype(float)
            self._l_by_step.update(zip(steps.tolist(), ls.tolist(), strict=True))
            self._log_pose_and_paths(c, steps, ls)
            for true, est, sub in _STATE_SERIES:
                self._series(self._p("plots", sub, "true"), steps, ls, c[true])
                self._series(self._p("plots", sub, "estimate"), steps, ls, c[est])
            self._series(self._p("plots/control/u"), steps, ls, c["u"])
            if "min_clearance" in c:
                v = c["min_clearance"].astype(float)
                ok = np.isfinite(v)
                if ok.any():
                    self._series(self._p("plots/clearance/min"), steps[ok], ls[ok], v[ok])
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
        p = np.column_stack([c["x"], c["y"], c["z"]]).astype(float)
        R = _rotation_from_euler(c["alpha"], c["beta"], c["gamma"])
        q = _quat_xyzw_from_matrix(R)
        self._rows(
            self._p("world/needle/tip"), steps, ls,
            lambda: rr.Transform3D.columns(translation=p, quaternion=q),
            lambda: (rr.Transform3D(translation=pi, quaternion=qi) for pi, qi in zip(p, q)),
        )  # fmt: skip
        p_hat = np.column_stack([c["x_hat"], c["y"], c["z"]]).astype(float)
        for sub, pts, attr in (("path", p, "_last_point"), ("path_estimate", p_hat, "_last_point_hat")):
            prev = getattr(self, attr)
            start = np.vstack([pts[:1] if prev is None else prev[None], pts[:-1]])
            seg = np.stack([start, pts], axis=1)  # (n, 2, 3): segment from the previous step
            setattr(self, attr, pts[-1].copy())
            self._rows(
                self._p("world/needle", sub), steps, ls,
                lambda seg=seg: rr.LineStrips3D.columns(strips=seg),
                lambda seg=seg: (rr.LineStrips3D.from_fields(strips=[s]) for s in seg),
            )  # fmt: skip

    def _set_time_of(self, step: int) -> None:
        self.stream.set_time("step", sequence=int(step))
        if int(step) in self._l_by_step:
            self.stream.set_time("l", duration=self._l_by_step[int(step)])

    def _log_events(self, events: list[tuple[int, str]]) -> None:
        if not events:
            return
        steps = np.array([int(s) for s, _ in events], np.int64)
        texts = [str(t) for _, t in events]
        known = [s in self._l_by_step for s in steps.tolist()]
        if all(known):
            ls = np.array([self._l_by_step[s] for s in steps.tolist()])
            self.stream.send_columns(
                self._p("events"),
                indexes=[rr.TimeColumn("step", sequence=steps), rr.TimeColumn("l", duration=ls)],
                columns=rr.TextLog.columns(text=texts, level=["INFO"] * len(texts)),
            )
        else:  # an event before any step was logged: only its step is known
            for s, t in zip(steps.tolist(), texts, strict=True):
                self._set_time_of(s)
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
            pts = np.zeros((0, 2)) if tip is None else np.asarray(tip, float).reshape(1, 2)
            # An empty batch clears the previous detection when the tip was not found.
            self.stream.log(_join(base, "tip"), rr.Points2D(pts, radii=[3.0], colors=[(255, 0, 0)]))
        if new_camera and self._blueprint_kwargs is not None:
            self._blueprint_kwargs["camera_names"] = list(self._cameras)
            self.stream.send_blueprint(make_blueprint(**self._blueprint_kwargs))

    # ----- end

    def close(self) -> list[str]:
        """Flush and close every sink. Returns warnings (a viewer that went away)."""
        notes: list[str] = []
        try:
            self.stream.flush(timeout_sec=10.0)
        except Exception as exc:  # noqa: BLE001 - a viewer problem must never stop a run
            notes.append(f"rerun: flushing to the viewer failed ({exc}); the file is complete")
        self.stream.disconnect()
        self.warnings.extend(notes)
        return notes
