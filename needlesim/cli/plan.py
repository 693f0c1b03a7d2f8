"""``needlesim plan``: plan a planar scenario; plan.json, path.csv, plan.png, a recording."""

from __future__ import annotations

from pathlib import Path

from .. import api
from .._io import folder_lock, make_folder
from .common import default_out, fmt, load_scenario, recording_args, set_arg, warn


def add_parser(sub) -> None:
    p = sub.add_parser("plan", help="plan a planar scenario: plan.json, path.csv, plan.png")
    p.add_argument("scenario", help="a planar scenario (e.g. planar/target_behind)")
    p.add_argument("--planner", choices=("rrt", "smr", "ompl"),
                   help="default: the scenario's planning.planner")  # fmt: skip
    p.add_argument("--seed", type=int, help="default: the scenario's seed")
    set_arg(p)
    p.add_argument("--out", help="results folder (default: out/<scenario>)")
    p.add_argument("--no-recording", action="store_true", help="write no Rerun recording")
    recording_args(p)
    p.set_defaults(func=command)


def command(args) -> int:
    scen = load_scenario(args.scenario, args.set)
    problem, p = api.plan_with_problem(scen, args.planner, args.seed)  # (checks them first)
    out = make_folder(Path(args.out) if args.out else default_out(args.scenario))
    with folder_lock(out):  # a second process writing to out is refused
        paths = _write(args, scen, out, problem, p)
    what = "found" if p.found else f"not found ({p.reason}: {p.message})"
    print(f"{paths['json']}: {p.planner} {what} in {p.planning_time_s * 1e3:.1f} ms, "
          f"{len(p.segments)} segments, predicted target error "
          f"{fmt(p.predicted_target_error * 1e3, ' mm')}")  # fmt: skip
    return 0 if p.found else 1


def _write(args, scen, out: Path, problem, p) -> dict:
    """plan.json, path.csv, plan.png, timings.json; run.rrd unless --no-recording."""
    from ..planning.report import plan_points_3d, write_plan

    paths = write_plan(out, problem, p)
    if not args.no_recording:
        from .. import recording
        from ..scene_loop import environment_for

        env = environment_for(scen, 1)
        try:
            rec = recording.Recorder.from_args(args, out, recording_name=f"{scen['name']} plan")
            for w in rec.warnings:
                warn(w)
            rec.log_scene(env.scene.model, env.scene.data)
            rec.log_planned_path("plan", plan_points_3d(p))
            for w in rec.close():
                warn(w)
        finally:
            env.close()
    return paths
