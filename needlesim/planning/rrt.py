"""Kinodynamic goal-biased RRT over exact constant-curvature arcs.

The tree grows in the planar state space (y, z, heading). Each iteration samples a
point of the workspace (the target with probability ``goal_bias``), picks the node
nearest to it under a metric that adds to the distance the bearing of the point off
the node's heading (a needle only moves forward), draws a segment length uniformly
in ``length_range`` and tries every control: both bevel directions at each duty
cycle in ``duty_cycles`` (duty 1 is one straight control). Arcs are extended in
closed form (geometry.arc_end) and checked, all controls at once with numpy, at
arc-length spacing h = min(margin/4, 0.5 mm) against clearance >= margin + h/2 and
the workspace shrunk by the arc's sagitta, which guarantees the continuous arc keeps
the margin and stays inside (geometry module docstring). The collision-free end
nearest to the sample is added.

After every new node a goal connection is tried: the one arc tangent to the node's
heading that passes exactly through the target, if its curvature is within kappa
(direction = its sign, duty cycle = 1 - |k| / kappa) and it is collision-free. A
segment that passes within the tolerance of the target also ends the search,
truncated at its closest sample. The path found is then shortcut (the earliest node
on it with a collision-free goal connection takes over) and consecutive equal
segments are merged.

Deterministic for a seed (numpy default_rng(seed)) as long as the time budget does
not run out; the search stops at ``time_budget`` seconds or ``max_iterations``.
"""

from __future__ import annotations

import math
import time

import numpy as np

from needlesim.planning import geometry as geo
from needlesim.planning.plan import Plan, Segment, failed_plan, make_plan, merge_segments
from needlesim.planning.problem import PlanarProblem


class ArcChecker:
    """Vectorised validity of arcs for one problem (margin guard, workspace inset)."""

    def __init__(self, problem: PlanarProblem, spacing: float | None = None):
        self.problem = problem
        self.h = float(spacing or geo.planning_spacing(problem.margin))
        self.guard = problem.margin + geo.clearance_bound(self.h)
        self.inset = geo.sagitta(problem.kappa, self.h)
        self.lo = np.asarray(problem.workspace_min, float) + self.inset
        self.hi = np.asarray(problem.workspace_max, float) - self.inset

    def valid_points(self, pts: np.ndarray) -> np.ndarray:
        """pts (B, n, 3) -> (B,) whether every point after the first is valid."""
        q = pts[:, 1:, :2]
        ok = np.all((q >= self.lo) & (q <= self.hi), axis=(1, 2))
        if ok.any() and self.problem.obstacles:
            c = self.problem.clearance(q[ok])
            ok[ok] = np.all(c >= self.guard, axis=1)
        return ok

    def arcs(self, states, curvatures, lengths) -> tuple[np.ndarray, np.ndarray]:
        """Sample B arcs of the same length at spacing <= h: (pts (B, n, 3), valid (B,))."""
        L = float(np.max(lengths))
        n = max(2, int(math.ceil(L / self.h - 1e-9)) + 1)
        pts = geo.arc_points(states, curvatures, lengths, n)
        return pts, self.valid_points(pts)


def connect_arc(state, target, kappa: float) -> tuple[float, float] | None:
    """(signed curvature, length) of the arc tangent at state through target, or None.

    None if the target is not ahead (more than a half turn) or needs |k| > kappa.
    """
    y, z, th = state
    dy, dz = target[0] - y, target[1] - z
    f = dy * math.sin(th) + dz * math.cos(th)  # along the heading
    lat = dy * math.cos(th) - dz * math.sin(th)  # toward increasing heading
    d2 = f * f + lat * lat
    if d2 <= 0:
        return None
    k = 2.0 * lat / d2
    if abs(k) > kappa * (1 + 1e-12):
        return None
    phi = 2.0 * math.atan2(lat, f)  # heading change along the arc
    if abs(phi) >= math.pi:
        return None
    s = math.sqrt(d2) if abs(k) < 1e-12 else phi / k
    return min(max(k, -kappa), kappa), s


def connection_segment(state, target, kappa, checker: ArcChecker) -> Segment | None:
    """A collision-free Segment from state exactly through target, or None."""
    arc = connect_arc(state, target, kappa)
    if arc is None:
        return None
    k, s = arc
    if s <= 0:
        return None
    _, ok = checker.arcs(np.asarray(state, float)[None], np.array([k]), np.array([s]))
    if not ok[0]:
        return None
    direction = 1 if k >= 0 else -1
    duty = min(max(1.0 - abs(k) / kappa, 0.0), 1.0)
    return Segment(s, direction, duty)


def plan_rrt(
    problem: PlanarProblem,
    seed: int = 0,
    *,
    time_budget: float = 0.5,
    max_iterations: int = 50_000,
    goal_bias: float = 0.2,
    duty_cycles: tuple = (0.0, 0.5, 1.0),
    length_range: tuple = (0.005, 0.02),
    heading_weight: float | None = None,
    goal_connect: bool = True,
    max_fails: int = 3,
    expand_all: bool = True,
    spacing: float | None = None,
) -> Plan:
    """Plan with the kinodynamic RRT (module docstring). Returns a Plan named "rrt".

    time_budget (s) and max_iterations bound the search; a search that runs out gives
    found False and reason "time_budget". heading_weight (m/rad) weighs the bearing in
    the nearest-node metric, default 0.5/kappa. spacing: collision-check spacing (m).
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    kappa = problem.kappa
    checker = ArcChecker(problem, spacing)
    target = np.asarray(problem.target, float)
    tol = problem.tolerance
    w = 0.5 / kappa if heading_weight is None else float(heading_weight)
    lo = np.asarray(problem.workspace_min, float)
    hi = np.asarray(problem.workspace_max, float)

    controls = []
    for d in duty_cycles:
        d = float(d)
        controls += [(1, d)] if d >= 1.0 else [(1, d), (-1, d)]
    ctrl_dir = np.array([c[0] for c in controls], dtype=int)
    ctrl_duty = np.array([c[1] for c in controls], dtype=float)
    ctrl_k = geo.segment_curvature(ctrl_dir, ctrl_duty, kappa)
    A = len(controls)

    cap = max_iterations * (A if expand_all else 1) + 1
    cap = min(cap, 1 << 20)
    nodes = np.empty((cap, 3))
    sin_h = np.empty(cap)  # sin and cos of the node headings, for the metric
    cos_h = np.empty(cap)
    parent = np.full(cap, -1, dtype=int)
    seg = np.zeros((cap, 3))  # (length, direction, duty) of the segment into the node
    fails = np.zeros(cap, dtype=int)
    dead = np.zeros(cap)  # +inf for nodes left out of the nearest-node search
    nodes[0] = problem.start
    sin_h[0], cos_h[0] = math.sin(problem.start[2]), math.cos(problem.start[2])
    n = 1

    def branch(i: int) -> list[Segment]:
        out = []
        while i > 0:
            length, direction, duty = seg[i]
            out.append(Segment(float(length), int(direction), float(duty)))
            i = parent[i]
        return out[::-1]

    def finish(segments: list[Segment], iters: int) -> Plan:
        segments = shortcut(problem, segments, checker) if goal_connect else segments
        return make_plan(
            problem, "rrt", merge_segments(segments), time.perf_counter() - t0,
            message=f"found after {iters} iterations, {n} nodes",
        )

    if goal_connect:
        c = connection_segment(nodes[0], target, kappa, checker)
        if c is not None:
            return finish([c], 0)

    it = 0
    while it < max_iterations and n + A <= cap:
        it += 1
        if time.perf_counter() - t0 > time_budget:
            break
        q = target if rng.random() < goal_bias else rng.uniform(lo, hi)
        dy, dz = q[0] - nodes[:n, 0], q[1] - nodes[:n, 1]
        s, c = sin_h[:n], cos_h[:n]
        bearing = np.arctan2(dy * c - dz * s, dy * s + dz * c)
        metric = np.hypot(dy, dz) + w * np.abs(bearing) + dead[:n]
        i = int(np.argmin(metric))
        if not math.isfinite(metric[i]):
            break  # every node is dead
        L = rng.uniform(*length_range)
        pts, ok = checker.arcs(np.repeat(nodes[i][None], A, 0), ctrl_k, np.full(A, L))
        if not ok.any():
            # A node that cannot be extended is usually pressed against an obstacle or
            # the workspace edge; after a few failures it is left out of the search.
            fails[i] += 1
            if fails[i] >= max_fails:
                dead[i] = np.inf
            continue
        if expand_all:
            added = np.flatnonzero(ok)
        else:
            ends = pts[:, -1, :]
            ey, ez = q[0] - ends[:, 0], q[1] - ends[:, 1]
            es, ec = np.sin(ends[:, 2]), np.cos(ends[:, 2])
            em = np.hypot(ey, ez) + w * np.abs(np.arctan2(ey * ec - ez * es, ey * es + ez * ec))
            em[~ok] = np.inf
            added = np.array([int(np.argmin(em))])
        m = added.size
        new = slice(n, n + m)
        nodes[new] = pts[added, -1, :]
        sin_h[new], cos_h[new] = np.sin(nodes[new, 2]), np.cos(nodes[new, 2])
        parent[new] = i
        seg[new, 0], seg[new, 1], seg[new, 2] = L, ctrl_dir[added], ctrl_duty[added]
        if expand_all:
            dead[i] = np.inf  # every child of i is in the tree already (for this length)
        n += m
        # A new segment may pass through the target region itself.
        dist = np.hypot(pts[added, :, 0] - target[0], pts[added, :, 1] - target[1])
        b, j = np.unravel_index(int(np.argmin(dist)), dist.shape)
        if dist[b, j] <= tol and j > 0:
            a = added[b]
            last = Segment(L * j / (pts.shape[1] - 1), int(ctrl_dir[a]), float(ctrl_duty[a]))
            return finish(branch(i) + [last], it)
        if goal_connect:
            for node in range(n - m, n):
                cs = connection_segment(nodes[node], target, kappa, checker)
                if cs is not None:
                    return finish(branch(node) + [cs], it)

    return failed_plan(
        problem, "rrt", "time_budget",
        f"no path within the search budget ({time_budget} s or {max_iterations} iterations; "
        f"{n} nodes)",
        time.perf_counter() - t0,
    )


def shortcut(problem: PlanarProblem, segments: list[Segment], checker: ArcChecker):
    """Replace the tail of a path by a goal connection from the earliest node that has one."""
    state = np.asarray(problem.start, float)
    target = np.asarray(problem.target, float)
    for i in range(len(segments)):
        c = connection_segment(state, target, problem.kappa, checker)
        if c is not None:
            return list(segments[:i]) + [c]
        s = segments[i]
        state = geo.arc_end(state, s.curvature(problem.kappa), s.length)
    return list(segments)
