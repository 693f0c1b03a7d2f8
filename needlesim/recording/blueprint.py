"""The default viewer layout, declared in code."""

from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb


def _join(*parts: str) -> str:
    return "/".join(p.strip("/") for p in parts if p and p.strip("/"))


def make_blueprint(
    prefixes: Sequence[str] = ("",),
    *,
    camera_names: Sequence[str] = (),
    with_clearance: bool = True,
    with_events: bool = True,
) -> rrb.Blueprint:
    """The default layout: 3D view (+ camera views, events) left, plots right.

    ``with_events``: the Events panel (a run's recorder adds it when its first event
    is logged, so a run without events does not give it space).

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
