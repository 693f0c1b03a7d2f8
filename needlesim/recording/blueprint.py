"""The default viewer layout, declared in code."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import rerun.blueprint as rrb


def _join(*parts: str) -> str:
    return "/".join(p.strip("/") for p in parts if p and p.strip("/"))


#: Direction from the scene's centre to the 3D view's eye: from the +x side, a little
#: above the skin (z points down into the tissue) and ahead of the entry, so the
#: needle's plane (x = 0, the y-z plane) is seen nearly face-on and in depth.
EYE_DIRECTION = np.array([1.0, 0.25, -0.3]) / np.linalg.norm([1.0, 0.25, -0.3])
#: Eye distance over the framed box's half-diagonal, chosen by looking at the default
#: layout's 3D view (about 2:1): the tissue fills it with a small margin.
EYE_DISTANCE = 1.8


def eye_for(bounds) -> rrb.EyeControls3D:
    """An orbital eye framing the box ``bounds`` = (lo, hi) (m), z down."""
    lo, hi = (np.asarray(b, float) for b in bounds)
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
    return rrb.EyeControls3D(
        position=centre + EYE_DISTANCE * radius * EYE_DIRECTION,
        look_target=centre,
        eye_up=[0.0, 0.0, -1.0],
    )


def make_blueprint(
    prefixes: Sequence[str] = ("",),
    *,
    camera_names: Sequence[str] = (),
    with_clearance: bool = True,
    with_events: bool = True,
    frame=None,
) -> rrb.Blueprint:
    """The default layout: 3D view (+ camera views, events) left, plots right.

    ``with_events``: the Events panel (a run's recorder adds it when its first event
    is logged, so a run without events does not give it space). ``frame``: (lo, hi) of
    the box the 3D view frames (the tissue and the target); None lets the viewer frame
    what it has.

    Units: x and the clearance are plotted in mm, angles in rad, curvature in 1/m.
    The plots' horizontal axis is the insertion length ``l``, a Rerun duration with
    1 s standing for 1 m: its "ms" are mm, which the view names say.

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
        # A scene shared by overlaid runs is logged once at /world.
        contents=sorted({f"/{_join(p, 'world')}/**" for p in (*prefixes, "")}),
        time_ranges=upto_cursor,
        eye_controls=None if frame is None else eye_for(frame),
    )
    left: list = [view3d]
    if camera_names:
        cams = [
            rrb.Spatial2DView(name=f"Camera {c}", origin=f"/{_join(prefixes[0], 'cameras', c)}")
            for c in camera_names
        ]
        left.append(rrb.Horizontal(*cams))
    if with_events:
        left.append(rrb.TextLogView(name="Events", contents=paths("events")))
    shares = ([3, 2] if camera_names else [4])[: len(left)]
    if with_events:
        shares.append(1)

    def ts(name: str, sub: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(
            name=name,
            origin="/",
            contents=paths(_join("plots", sub)),
            plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.RightTop),
        )

    along = " against l (axis: ms = mm)"
    states = rrb.Vertical(
        ts("x (mm), true and estimate," + along, "states/x"),
        ts("β (rad), true and estimate", "states/beta"),
        ts("γ (rad), true and estimate", "states/gamma"),
        name="States with estimates",
    )
    curvature = ts("κ (1/m), true and estimate", "curvature")
    control_views = [ts("u (rad/m)", "control")]
    if with_clearance:
        control_views.append(ts("min clearance (mm)", "clearance"))
    control = rrb.Vertical(*control_views, name="Control")
    right = rrb.Vertical(states, curvature, control, row_shares=[3, 1, len(control_views)])
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(*left, row_shares=shares), right, column_shares=[3, 2]),
        rrb.TimePanel(timeline="l", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )
