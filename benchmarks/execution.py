"""Planar plans executed in 3D with replanning, on the bundled planar suite.

For each planner and scene, N runs of `needlesim compare` (the scenario's own
uncertainty: 20 % curvature error, a 2 mm / 0.1 rad out-of-plane start, 0.1 rad of
roll, 0.4 mm image noise; the same draws for every planner): execution success (the
tip reaches the target within its tolerance without touching an obstacle), target
error, out-of-plane deviation, planning time per plan, replans. Baseline in the same
run: the plan executed with no replanning (the planner's first plan held to the end),
so the ratio says what replanning buys. The target is >= 90 % execution success.

    MUJOCO_GL=egl python benchmarks/execution.py [--runs 20] [--planners rrt,smr,ompl]
        [--duty-cycling spin|flip]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from _common import machine

import needlesim
from needlesim.planning import compare

SCENES = [n for n in needlesim.list_scenarios() if n.startswith("planar/")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--planners", default="rrt,smr,ompl")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--duty-cycling",
        choices=["spin", "flip"],
        default=None,
        help="planning.duty_cycling for every scene (default: each scene's own)",
    )
    args = ap.parse_args()
    planners = args.planners.split(",")
    print(machine())
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, over in (
            ("replanning every 10 mm", {}),
            ("no replanning (baseline)", {"planning.replan_interval": 0.0}),
        ):
            if args.duty_cycling:
                over = {**over, "planning.duty_cycling": args.duty_cycling}
            scens = [needlesim.load(n, over) for n in SCENES]
            t = time.perf_counter()
            res = compare.run(scens, planners, args.runs, Path(tmp) / label[:2],
                              workers=args.workers)  # fmt: skip
            wall = time.perf_counter() - t
            rows[label] = res["table"]
            print(f"\n## {label}: {args.runs} runs per scene and planner, {wall:.0f} s wall\n")
            print(compare.markdown(res["table"]))
    print("\n## execution success, replanning / no replanning\n")
    print("| scene | planner | with replanning | without | ratio |")
    print("|---|---|---|---|---|")
    for a, b in zip(*rows.values(), strict=True):
        ra, rb = a["execution_success_rate"], b["execution_success_rate"]
        ratio = f"{ra / rb:.2f}" if rb else "inf" if ra else "-"
        print(f"| {a['scenario']} | {a['planner']} | {ra:.2f} | {rb:.2f} | {ratio} |")


if __name__ == "__main__":
    main()
