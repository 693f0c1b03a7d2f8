"""``needlesim run``: one scenario headless, its results and its recording."""

from __future__ import annotations

import signal
import sys
from pathlib import Path

from .. import api
from .common import (
    Progress,
    default_out,
    fmt,
    load_scenario,
    recording_args,
    set_arg,
    warn,
)


def add_parser(sub) -> None:
    p = sub.add_parser("run", help="run one scenario headless")
    p.add_argument("scenario", help="a scenario file, or the name of a bundled one")
    set_arg(p, "controller.adaptation_gain=0.1")
    p.add_argument("--out", help="results folder (default: out/<scenario>)")
    p.add_argument(
        "--no-recording",
        action="store_true",
        help="write no Rerun recording (the CSV and JSON are the same)",
    )
    p.add_argument(
        "--trajectory-format",
        choices=["csv", "npz"],
        default="csv",
        help="trajectory.csv (default), or trajectory.npz: the same columns as numpy "
        "arrays, bit for bit, ~20x faster to write (numpy.load reads it)",
    )
    recording_args(p)
    p.set_defaults(func=command)


def command(args) -> int:
    out = Path(args.out) if args.out else default_out(args.scenario)
    sinks = None if args.no_recording else args
    scen = load_scenario(args.scenario, args.set)
    render_note(scen)
    bar: list[Progress] = []

    def progress(done: int, total: int) -> None:  # rows done: a long run's steps so far
        if not bar:
            bar.append(Progress(total, unit="step", quiet_s=RUN_PROGRESS_AFTER_S))
        bar[0].update(done - bar[0].n)

    try:
        result = api.run(scen, out, recording=sinks is not None, sinks=sinks, warn=warn,
                         progress=progress, trajectory_format=args.trajectory_format)  # fmt: skip
        if getattr(args, "whole_process", False):  # the results are whole: a Ctrl-C now
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # would only cut the line below
    except KeyboardInterrupt:
        for b in bar:  # (before the line below; closing twice is a no-op)
            b.close()
        if (out / "summary.json").exists():  # removed at the start, written last
            print(f"needlesim: interrupted after the run ended; its results in {out} are "
                  "complete", file=sys.stderr)  # fmt: skip
            return 130
        raise
    finally:  # (the bar ends before any line that follows it, an error's included)
        for b in bar:
            b.close()
    summary = result.summary.to_dict()
    if result.plans:  # a planar run: how the plan went
        err, clear, xm = summary["target_error"], summary["min_clearance"], summary["max_abs"]["x"]
        first = result.plans[0][1]
        timed = sum(a.reason == "time_limit" for a in result.plan_attempts)
        notes = "" if first.found else f", no first plan ({first.reason}: {first.message})"
        if timed:
            notes += (f", {timed} planning attempts ended by the wall-clock guard "
                      "planning.time_limit (their plans depend on the machine)")  # fmt: skip
        print(
            f"{out}: {summary['stopped_reason']} at l = {fmt(summary['final_l'], ' m')}, "
            f"target error {fmt(None if err is None else err * 1e3, ' mm')}, "
            f"min clearance {fmt(None if clear is None else clear * 1e3, ' mm')}, "
            f"{len(result.plans) - 1} replans, "
            f"max |x| {fmt(None if xm is None else xm * 1e3, ' mm')}{notes}"
        )
    else:
        scene = "".join(  # a scene's target and obstacles, where it has them
            f", {label} {summary[key] * 1e3:.3g} mm"
            for key, label in (("target_error", "target error"), ("min_clearance", "min clearance"))
            if summary.get(key) is not None
        )
        print(
            f"{out}: {summary['stopped_reason']} at l = {fmt(summary['final_l'], ' m')}, "
            f"settled {fmt(summary['settle_length'], ' m', 'never')}, "
            f"final kappa_hat {fmt(summary['final_kappa_hat'], ' 1/m')}{scene}"
        )
    if summary["stopped_reason"] == "interrupted":
        print(f"needlesim: interrupted; the rows computed so far are in {out}", file=sys.stderr)
        return 130
    if summary["stopped_reason"] == "no_plan":
        print(
            f"needlesim: no first plan was found, so nothing was inserted; allowed: a larger "
            f"planning.max_expansions (now {scen['planning']['max_expansions']}), another "
            "seed or planner, or planning.on_no_plan = 'straight' to insert straight ahead",
            file=sys.stderr,
        )
        return 1
    if summary["stopped_reason"] == "integration_stalled":
        print(
            f"needlesim: the integrator stalled (its step underflowed or it took "
            f"{max_steps():,} steps); the rows computed so far are in {out}; allowed: a "
            "larger measurement.atol or rtol (an observer eps of a few um needs atol >= "
            "~1e-7), measurement.integrator = 'rodas4' for a stiff loop, or measurement.mode "
            "= 'sampled'",
            file=sys.stderr,
        )
        return 1
    return 0


#: A run streaming its rows (a recording, or a scene) shows its progress once it has
#: taken this long (s): a bar on a terminal, a line in a log.
RUN_PROGRESS_AFTER_S = 2.0


def max_steps() -> int:
    from ..loop.integrators import DP_MAX_STEPS

    return DP_MAX_STEPS


#: A render-mode control step (both cameras rendered and segmented) on this project's
#: 2-core CPU machine: about a fixed part plus a part per megapixel of one camera
#: (measured on obstacles_ekf: 24 ms at 640 x 480, 207 ms at 1920 x 1440; the renders
#: draw no shadows, see imaging.Imager.render).
RENDER_S_PER_STEP = (0.001, 0.075)


def render_note(scen) -> None:
    """Render mode renders two camera images per control step: say how long it will take
    before starting, when that is more than a few seconds."""
    im = scen["imaging"]
    if not scen["scene"]["model"] or im["mode"] != "render":
        return
    from ..loop.batch import Batch

    steps = Batch.from_scenarios([scen]).steps + 1
    t = steps * (RENDER_S_PER_STEP[0] + RENDER_S_PER_STEP[1] * im["width"] * im["height"] / 1e6)
    if t > 5.0:
        print(f"needlesim: note: render mode renders 2 camera images of {im['width']} x "
              f"{im['height']} px at each of {steps} control steps: about {t:.0f} s on a "
              "2-core CPU (imaging.mode = 'analytic' projects instead)",
              file=sys.stderr)  # fmt: skip
