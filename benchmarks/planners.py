"""Planar planners on the bundled planar scenes: planning time and success over seeds.

Run: .venv/bin/python benchmarks/planners.py [--seeds 20] [--random 20]

For each planner ("rrt", "smr", and "ompl" if the ompl package is installed) and each
scene in scenarios/planar/, plans from seeds 0..N-1 with the planner's defaults (a
budget of 25,000 expansions, counted, the same for every planner) and reports the
median and 90th percentile of the planning time and the success rate: a plan counts
as a success if it is found and ``validate_plan`` finds nothing wrong with it
(collision-free with the margin,
curvature-feasible, heading-continuous, inside the workspace, ending within the
tolerance). ``--random N`` adds a row per planner over N random scenes
(random_scene.random_problem(seed), one plan each). Targets: median < 0.5 s,
success >= 95 %. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import platform
import tomllib
from pathlib import Path

import numpy as np

from needlesim.planning import PlanarProblem, plan, validate_plan
from needlesim.planning.ompl_planner import available as ompl_available
from needlesim.planning.random_scene import random_problem

PLANAR_DIR = Path(__file__).resolve().parent.parent / "scenarios" / "planar"
TARGET_MEDIAN_S = 0.5
TARGET_SUCCESS = 0.95


def load(path: Path) -> PlanarProblem:
    raw = tomllib.loads(path.read_text())
    return PlanarProblem.from_table(raw["planar"], raw["needle"]["kappa"], str(path))


def measure(planner: str, cases) -> dict:
    times, ok, extra = [], 0, []
    for problem, seed in cases:
        r = plan(problem, planner, seed)
        times.append(r.planning_time_s)
        if r.found and not validate_plan(problem, r):
            ok += 1
            extra.append((r.length, len(r.segments), r.success_probability))
    t = np.array(times)
    return {
        "n": len(cases),
        "median": float(np.median(t)),
        "p90": float(np.percentile(t, 90)),
        "success": ok / len(cases),
        "length": float(np.median([e[0] for e in extra])) if extra else float("nan"),
        "segments": float(np.median([e[1] for e in extra])) if extra else float("nan"),
        "p_smr": (
            float(np.median([e[2] for e in extra])) if extra and extra[0][2] is not None else None
        ),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--random", type=int, default=0, help="also N random scenes")
    args = ap.parse_args()
    planners = ["rrt", "smr"] + (["ompl"] if ompl_available() else [])
    scenes = {p.stem: load(p) for p in sorted(PLANAR_DIR.glob("*.toml"))}
    rows = []
    for planner in planners:
        for name, problem in scenes.items():
            cases = [(problem, s) for s in range(args.seeds)]
            rows.append((planner, name, measure(planner, cases)))
        if args.random:
            cases = [(random_problem(s), 0) for s in range(args.random)]
            rows.append((planner, f"random x{args.random}", measure(planner, cases)))
    print(
        f"Planar planners, {args.seeds} seeds per scene; Python {platform.python_version()}, "
        f"{platform.machine()}. Targets: median < {TARGET_MEDIAN_S} s, success >= "
        f"{TARGET_SUCCESS:.0%}.\n"
    )
    print(
        "| planner | scene | median time (s) | p90 time (s) | success | meets targets "
        "| median length (m) | median segments | median SMR probability |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for planner, name, m in rows:
        meets = m["median"] < TARGET_MEDIAN_S and m["success"] >= TARGET_SUCCESS
        p = "" if m["p_smr"] is None else f"{m['p_smr']:.2f}"
        print(
            f"| {planner} | {name} | {m['median']:.3f} | {m['p90']:.3f} | "
            f"{m['success']:.0%} ({round(m['success'] * m['n'])}/{m['n']}) | "
            f"{'yes' if meets else 'NO'} | {m['length']:.3f} | {m['segments']:.0f} | {p} |"
        )


if __name__ == "__main__":
    main()
