"""Random feasible planar scenes, and their scenario TOML text.

:func:`random_problem` draws discs and bars between an entry near the skin and a
target deep in a 150 mm square workspace and keeps the first draw whose start and
target are clear of the obstacles and that the RRT solves (so the target is
reachable by a curvature-feasible, collision-free plan). :func:`to_toml` writes a
scenario file holding it (the format of ``scenarios/planar/*.toml``).
"""

from __future__ import annotations

import math

import numpy as np

from needlesim.planning.problem import Circle, PlanarProblem, Rect

#: Obstacles of a random scene at most: discs of 6-15 mm and bars in a 150 mm square
#: leave no feasible path well before this (a draw then fails its max_tries).
MAX_RANDOM_OBSTACLES = 30


def random_problem(
    seed: int,
    kappa: float = 20.0,
    n_obstacles: int = 6,
    *,
    workspace: tuple = ((0.0, 0.0), (0.15, 0.15)),
    margin: float = 0.002,
    tolerance: float = 0.003,
    max_tries: int = 100,
    check_expansions: int = 10_000,
) -> PlanarProblem:
    """A random planar problem that the RRT (seed 0, check_expansions) solves.

    Deterministic for a seed, on any machine (the check's budget is counted). Obstacles:
    discs of radius 6-15 mm (60 %) or bars 6-40 mm long and 6-16 mm thick, horizontal
    or vertical, centred in the middle 60 % of the depth. Start: 5 mm deep, heading 0
    (along +z), y in the middle 60 %; target: 10-25 mm above the bottom. Coordinates are
    rounded to 0.1 mm. Raises ValueError if no draw in max_tries is feasible.
    """
    from needlesim.planning.rrt import plan_rrt

    if (
        isinstance(n_obstacles, bool)
        or not isinstance(n_obstacles, int)
        or not (0 <= n_obstacles <= MAX_RANDOM_OBSTACLES)
    ):
        raise ValueError(f"n_obstacles {n_obstacles!r}; allowed: 0 .. {MAX_RANDOM_OBSTACLES}")
    rng = np.random.default_rng(seed)
    (y0, z0), (y1, z1) = workspace
    W, H = y1 - y0, z1 - z0
    for _ in range(max_tries):
        obstacles = []
        for i in range(n_obstacles):
            cy = _mm(y0 + rng.uniform(0.05, 0.95) * W)
            cz = _mm(z0 + rng.uniform(0.2, 0.8) * H)
            if rng.random() < 0.6:
                obstacles.append(Circle((cy, cz), _mm(rng.uniform(0.006, 0.015)), f"disc_{i}"))
            else:
                along, thick = _mm(rng.uniform(0.003, 0.02)), _mm(rng.uniform(0.003, 0.008))
                hy, hz = (along, thick) if rng.random() < 0.5 else (thick, along)
                obstacles.append(Rect((cy - hy, cz - hz), (cy + hy, cz + hz), f"bar_{i}"))
        start = (_mm(y0 + rng.uniform(0.2, 0.8) * W), z0 + 0.005, 0.0)
        target = (_mm(y0 + rng.uniform(0.2, 0.8) * W), _mm(z1 - rng.uniform(0.01, 0.025)))
        p = PlanarProblem(
            obstacles=tuple(obstacles),
            workspace_min=(y0, z0),
            workspace_max=(y1, z1),
            start=start,
            target=target,
            tolerance=tolerance,
            margin=margin,
            kappa=kappa,
        )
        if p.infeasibility() is not None:
            continue
        if plan_rrt(p, seed=0, max_expansions=check_expansions).found:
            return p
    raise ValueError(f"no feasible random scene in {max_tries} draws (seed {seed})")


def _mm(v: float) -> float:
    """Rounded to 0.1 mm, so that the TOML text stays readable."""
    return round(float(v), 4)


def _num(v: float) -> str:
    return repr(float(v))


def _pair(v) -> str:
    return f"[{_num(v[0])}, {_num(v[1])}]"


def to_toml(problem: PlanarProblem, name: str, description: str = "", seed: int = 0) -> str:
    """Scenario TOML text for a planar problem (name, description, seed, [needle],
    [insertion], [initial], [planar]); reads back with PlanarProblem.from_table.

    The insertion length is twice the straight distance from start to target (at least
    0.2 m): more than a plan's length in these scenes. [initial] puts the needle at the
    start in the plane: alpha = -heading (needlesim.planning.problem docstring).
    """
    y, z, heading = problem.start
    dist = math.hypot(problem.target[0] - y, problem.target[1] - z)
    length = max(0.2, round(2.0 * dist, 3))
    desc = description or f"Random planar scene, {len(problem.obstacles)} obstacles."
    lines = [
        f"name = {_quote(name)}",
        f"description = {_quote(desc)}",
        f"seed = {int(seed)}",
        "",
        "[needle]",
        f"kappa = {_num(problem.kappa)}",
        "",
        "[insertion]",
        f"length = {_num(length)}",
        "speed = 1e-3",
        "",
        "# The planar start below: x = 0 (in the plane), beta = gamma = 0; alpha = -heading.",
        "[initial]",
        "x = 0.0",
        f"y = {_num(y)}",
        f"z = {_num(z)}",
        f"alpha = {_num(-heading if heading else 0.0)}",
        "",
        "[planar]",
        "obstacles = [",
    ]
    for o in problem.obstacles:
        nm = f", name = {_quote(o.name)}" if o.name else ""
        if isinstance(o, Circle):
            lines.append(
                f'  {{ shape = "circle", center = {_pair(o.center)}, '
                f"radius = {_num(o.radius)}{nm} }},"
            )
        else:
            lines.append(f'  {{ shape = "rect", min = {_pair(o.min)}, max = {_pair(o.max)}{nm} }},')
    lines += [
        "]",
        f"workspace = {{ min = {_pair(problem.workspace_min)}, "
        f"max = {_pair(problem.workspace_max)} }}",
        f"start = {{ y = {_num(y)}, z = {_num(z)}, heading = {_num(heading)} }}"
        "   # heading: angle from +z toward +y, rad",
        f"target = {{ y = {_num(problem.target[0])}, z = {_num(problem.target[1])}, "
        f"tolerance = {_num(problem.tolerance)} }}",
        f"margin = {_num(problem.margin)}",
        "",
    ]
    return "\n".join(lines)


def _quote(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'
