"""The schema's sections of the world around the loop: scene, imaging, planning,
uncertainty and summary."""

from __future__ import annotations

from ..fields import Field, _c, _f, _registered
from .bounds import _WHY_KAPPA, _WHY_LENGTH, _WHY_SPIN, _WHY_TISSUE, MAX_STEPS, PI_2  # noqa: F401

WORLD: dict[str, dict[str, Field]] = {
    "scene": {
        "model": Field(
            "str",
            "",
            "MJCF scene (relative to the scenario file or models/); "
            "empty: homogeneous tissue of needle.kappa, no obstacles.",
        ),
    },
    "imaging": {
        "mode": Field(
            "str",
            "none",
            "The sensor, a name in needlesim.sensors.REGISTRY: 'none' (true position plus "
            "measurement.noise), 'analytic' (projected into both imaging cameras of a "
            "scene, pixel noise, triangulated) or 'render' (rendered, segmented, "
            "triangulated).",
            choices=_registered("sensors"),
        ),
        "pixel_noise": _f(
            0.0,
            "Standard deviation of the pixel noise on u and v, px.",
            lo=0.0,
            hi=100.0,
            why="100 px: beyond it the tip is not found in the image",
        ),
        "latency": _f(
            0.0,
            "Image latency, s: the controller sees the tip as it was "
            "latency * speed of insertion earlier.",
            lo=0.0,
            hi=60.0,
            why="60 s: a minute between image and control",
        ),
        "width": Field(
            "int",
            640,
            "Imaging camera width, px.",
            lo=16,
            hi=1920,
            why="16 px to full HD: MuJoCo's offscreen buffer",
        ),
        "height": Field(
            "int",
            480,
            "Imaging camera height, px.",
            lo=16,
            hi=1440,
            why="16 px to full HD: MuJoCo's offscreen buffer",
        ),
        "save_frames": Field(
            "int",
            0,
            "Imaging frames to save as PNG (evenly spread over the run) to OUT/frames/.",
            lo=0,
            hi=100,
            why="100 PNGs: enough to page through, bounded in disk",
        ),
    },
    "planning": {
        "planner": _c(
            "rrt",
            "Planner of a planar scenario (one with a [planar] table): 'rrt' (kinodynamic "
            "RRT over exact arcs), 'smr' (Stochastic Motion Roadmap), 'ompl' (OMPL, optional).",
            "rrt",
            "smr",
            "ompl",
        ),
        "replan_interval": _f(
            0.01,
            "Insertion length between replans from the current estimate, m (0: never).",
            lo=0.0,
            hi=10.0,
            why=_WHY_LENGTH,
        ),
        "max_expansions": Field(
            "int",
            25_000,
            "Planning budget of each planner call, in expansions (arcs tried from a tree "
            "node: an RRT iteration or an SMR exploration step tries one per control, 5 by "
            "default; an OMPL iteration one), so the same seed gives the same plan on any "
            "machine and under any load.",
            lo=1,
            hi=10_000_000,
            why="1e7 expansions: hours of planning per plan",
        ),
        "time_limit": _f(
            60.0,
            "Wall-clock guard of each planner call, s: a search it ends says so (reason "
            "'time_limit'), and only then does the plan depend on the machine.",
            lo=0.0,
            lo_open=True,
            hi=3600.0,
            why="an hour per plan",
        ),
        "on_no_plan": _c(
            "stop",
            "What a run does when its first plan is not found: 'stop' (stopped_reason "
            "'no_plan', nothing inserted) or 'straight' (insert straight ahead, replanning "
            "every replan_interval).",
            "stop",
            "straight",
        ),
        "goal_tolerance": _f(
            0.001,
            "A plan aims within this of the target, m (the target's own tolerance if no "
            "plan reaches that): room for the execution's errors.",
            lo=0.0,
            lo_open=True,
            hi=0.1,
            why="10 cm: beyond any target",
        ),
        "cycle_length": _f(
            0.002,
            "Duty-cycled insertion: length of one cycle, m (Minhas et al. 2007).",
            lo=0.0,
            lo_open=True,
            hi=0.1,
            why="10 cm: a duty cycle is a few mm",
        ),
        "duty_cycling": _c(
            "spin",
            "How a duty cycle d is made: 'spin' (Minhas et al. 2007: each cycle spins whole "
            "turns for a fraction d of it and holds the bevel for the rest) or 'flip' (each "
            "cycle holds the plan's bevel for a fraction 1 - d/2 and the other bevel for d/2, "
            "with a bevel flip between: the plane controller acts throughout). Either gives "
            "an effective curvature of about kappa (1 - d).",
            "spin",
            "flip",
        ),
        "spin_rate": _f(
            25133.0,
            "Duty-cycled insertion and bevel flips: spin rate while spinning, rad/m (4 turns "
            "per mm; each cycle spins whole turns, at a rate within a factor 2 of this).",
            lo=0.0,
            lo_open=True,
            hi=1e6,
            why=_WHY_SPIN,
        ),
    },
    "uncertainty": {
        "kappa_error": _f(
            0.0,
            "needlesim compare: relative error of the curvature the planner and the "
            "controller assume (controller.kappa_nominal = needle.kappa (1 +/- e)).",
            lo=0.0,
            hi=0.9,
            why="0.9: a curvature off by more than 90 % leaves nothing to plan with",
        ),
        "x0": _f(
            0.0,
            "needlesim compare: out-of-plane start offset |x(0)|, m.",
            lo=0.0,
            hi=0.1,
            why=_WHY_TISSUE,
        ),
        "beta0": _f(
            0.0,
            "needlesim compare: out-of-plane start angle |beta(0)|, rad.",
            lo=0.0,
            hi=1.0,
            why="1 rad: near the Euler singularity at pi/2",
        ),
        "gamma0": _f(
            0.0,
            "needlesim compare: bevel roll error |gamma(0)|, rad.",
            lo=0.0,
            hi=1.0,
            why="1 rad: near the law's singularity at pi/2",
        ),
    },
    "summary": {
        "settle_x_tol": _f(
            5e-4,
            "Settled when |x| stays below this, m ...",
            lo=0.0,
            lo_open=True,
            hi=1.0,
            why="1 m: beyond any tissue volume's size",
        ),
        "settle_angle_tol": _f(
            0.05,
            "... and |beta|, |gamma| stay below this, rad.",
            lo=0.0,
            lo_open=True,
            hi=3.2,
            why="pi: every angle is within it",
        ),
        "settle_hold": _f(
            0.01,
            "... and the test held over at least this length at the end of the run, m "
            "(a run that only dips inside the tolerance on its last rows is not settled).",
            lo=0.0,
            hi=10.0,
            why=_WHY_LENGTH,
        ),
    },
}
