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

The budget is counted in expansions (``max_expansions``): one expansion is one arc
tried from a node, the unit every planner here counts (an RRT iteration tries one arc
per control, so it costs as many expansions as there are controls; an SMR exploration
step the same; an OMPL iteration one). So the same problem and seed give the same plan
on any machine and under any load (numpy default_rng(seed)). ``time_limit`` (s) is only a
guard against a search that would run for far too long: when it ends a search, the
plan says so (reason "time_limit"), and the result then depends on the machine.
"""

from __future__ import annotations

import math
import time

import numpy as np

from needlesim.planning import geometry as geo
from needlesim.planning.plan import Plan, Segment, failed_plan, make_plan, merge_segments
from needlesim.planning.problem import PlanarProblem


class ArcChecker:
    """Vectorised validity of arcs for one problem (margin guard, workspace inset).

    An arc is valid if every sample after its first, at spacing h, has clearance >=
    margin + h/2 + extra and lies in the workspace shrunk by the sagitta kappa h^2 / 8.
    """

    def __init__(self, problem: PlanarProblem, spacing: float | None = None, extra: float = 0.0):
        self.problem = problem
        self.h = float(spacing or geo.planning_spacing(problem.margin))
        self.guard = problem.margin + geo.clearance_bound(self.h) + extra
        self.inset = geo.sagitta(problem.kappa, self.h)
        self.lo = np.asarray(problem.workspace_min, float) + self.inset
        self.hi = np.asarray(problem.workspace_max, float) - self.inset

    def free_radius(self, points: np.ndarray) -> np.ndarray:
        """(..., >=2) -> how far each point can move and stay valid (m; < 0: invalid).

        The smaller of clearance - guard and the distance to the shrunk workspace's
        sides; both are 1-Lipschitz, so every point within that distance is valid.
        """
        q = np.asarray(points, float)[..., :2]
        r = np.minimum(np.min(q - self.lo, axis=-1), np.min(self.hi - q, axis=-1))
        if self.problem.obstacles:
            r = np.minimum(r, self.problem.clearance(q) - self.guard)
        return r

    def point_valid(self, pts: np.ndarray, reach=None, free0=None) -> np.ndarray:
        """pts (B, n, 3) -> (B, n) whether each sample is in the shrunk box and clear.

        reach (B,), optional: an upper bound on the distance of a row's samples from its
        first (an arc's length); rows whose first sample has a free radius >= reach are
        valid throughout without testing the others. free0 (B,): those free radii if
        known (else computed).
        """
        return self.check(pts, reach, free0)[0]

    def check(self, pts: np.ndarray, reach=None, free0=None):
        """(point validity (B, n) as point_valid, a lower bound (B,) on the free radius
        of each row's last sample)."""
        B, n = pts.shape[:2]
        ok = np.ones((B, n), dtype=bool)
        if reach is None:
            todo = np.ones(B, dtype=bool)
            free_end = np.full(B, -np.inf)
        else:
            reach = np.broadcast_to(np.asarray(reach, float), (B,))
            if free0 is None:
                free0 = self.free_radius(pts[:, 0])
            todo = free0 < reach
            free_end = free0 - reach  # Lipschitz: the end is within reach of the start
        if todo.any():
            q = pts[todo, :, :2]
            v = np.all((q >= self.lo) & (q <= self.hi), axis=-1)
            end = q[:, -1]
            fe = np.minimum(np.min(end - self.lo, axis=-1), np.min(self.hi - end, axis=-1))
            if self.problem.obstacles:
                c = self.problem.clearance(q)
                v &= c >= self.guard
                fe = np.minimum(fe, c[:, -1] - self.guard)
            ok[todo] = v
            free_end[todo] = fe
        return ok, free_end

    def valid_points(self, pts: np.ndarray, reach=None) -> np.ndarray:
        """pts (B, n, 3) -> (B,) whether every sample after the first is valid."""
        return self.point_valid(pts, reach)[:, 1:].all(axis=1)

    def arcs(self, states, curvatures, lengths, free0=None, with_free=False):
        """Sample B arcs of the same length at spacing <= h: (pts (B, n, 3), valid (B,)),
        and with_free, the lower bounds on the free radius at their ends (check)."""
        lengths = np.asarray(lengths, float)
        L = float(np.max(lengths))
        n = max(2, int(math.ceil(L / self.h - 1e-9)) + 1)
        pts = geo.arc_points(states, curvatures, lengths, n)
        valid, free_end = self.check(pts, lengths, free0)
        ok = valid[:, 1:].all(axis=1)
        return (pts, ok, free_end) if with_free else (pts, ok)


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
    return Segment(float(s), direction, float(duty))


def controls_of(duty_cycles, kappa):
    """(direction, duty) pairs: both directions per duty cycle, one straight control for 1."""
    controls = []
    for d in duty_cycles:
        d = float(d)
        if not 0.0 <= d <= 1.0:
            raise ValueError(f"duty cycle {d}; allowed: [0, 1]")
        controls += [(1, d)] if d >= 1.0 else [(1, d), (-1, d)]
    direction = np.array([c[0] for c in controls], dtype=int)
    duty = np.array([c[1] for c in controls], dtype=float)
    return direction, duty, geo.segment_curvature(direction, duty, kappa)


class Tree:
    """A tree of planar states grown by exact arcs (the RRT's, reused by the SMR sampler).

    Each expansion takes the node nearest a sample point under the metric
    distance + heading_weight * |bearing of the point off the node's heading| and adds
    the collision-free ends of every control at one random length. An expanded node
    is not expanded again; one whose every control collides ``max_fails`` times is
    dropped from the search (it is pressed against an obstacle or the workspace edge).
    """

    def __init__(
        self, problem, checker, duty_cycles, length_range, heading_weight, max_fails, capacity
    ):
        self.problem = problem
        self.checker = checker
        self.dir, self.duty, self.k = controls_of(duty_cycles, problem.kappa)
        self.A = self.k.size
        self.length_range = length_range
        self.w = heading_weight
        self.max_fails = max_fails
        cap = capacity + self.A + 1
        self.nodes = np.empty((cap, 3))
        self.sin = np.empty(cap)
        self.cos = np.empty(cap)
        self.parent = np.full(cap, -1, dtype=int)
        self.seg = np.zeros((cap, 3))  # (length, direction, duty) of the edge into the node
        self.fails = np.zeros(cap, dtype=int)
        self.dead = np.zeros(cap)  # +inf: left out of the nearest-node search
        self.free = np.zeros(cap)  # lower bound on each node's free radius (ArcChecker)
        self.capacity = capacity
        self.n = 0
        start = np.asarray(problem.start, float)[None]
        self._add(start, -1, 0.0, [0], [0.0], checker.free_radius(start))

    def _add(self, states, parent, length, direction, duty, free):
        m = states.shape[0]
        new = slice(self.n, self.n + m)
        self.nodes[new] = states
        self.free[new] = free
        self.sin[new], self.cos[new] = np.sin(states[:, 2]), np.cos(states[:, 2])
        self.parent[new] = parent
        self.seg[new, 0], self.seg[new, 1], self.seg[new, 2] = length, direction, duty
        self.n += m

    @property
    def full(self) -> bool:
        return self.n >= self.capacity

    def nearest(self, q) -> int:
        """Index of the node nearest q (2,) under the metric; -1 if every node is dead."""
        n = self.n
        dy, dz = q[0] - self.nodes[:n, 0], q[1] - self.nodes[:n, 1]
        s, c = self.sin[:n], self.cos[:n]
        bearing = np.arctan2(dy * c - dz * s, dy * s + dz * c)
        metric = np.hypot(dy, dz) + self.w * np.abs(bearing) + self.dead[:n]
        i = int(np.argmin(metric))
        return i if math.isfinite(metric[i]) else -1

    def expand(self, i: int, rng) -> tuple[np.ndarray, np.ndarray, float]:
        """Expand node i: (indices of the new nodes, their arcs' samples (m, P, 3), length)."""
        if self.full:
            raise ValueError(f"tree full ({self.capacity} nodes)")
        L = rng.uniform(*self.length_range)
        pts, ok, free_end = self.checker.arcs(
            np.repeat(self.nodes[i][None], self.A, 0),
            self.k,
            np.full(self.A, L),
            free0=np.full(self.A, self.free[i]),
            with_free=True,
        )
        if not ok.any():
            self.fails[i] += 1
            if self.fails[i] >= self.max_fails:
                self.dead[i] = np.inf
            return np.zeros(0, dtype=int), pts[:0], L
        self.dead[i] = np.inf  # every child of i at this length is in the tree now
        first = self.n
        self._add(pts[ok, -1, :], i, L, self.dir[ok], self.duty[ok], free_end[ok])
        return np.arange(first, self.n), pts[ok], L

    def branch(self, i: int) -> list[Segment]:
        """Segments from the root to node i."""
        out = []
        while i > 0:
            length, direction, duty = self.seg[i]
            out.append(Segment(float(length), int(direction), float(duty)))
            i = self.parent[i]
        return out[::-1]


def plan_rrt(
    problem: PlanarProblem,
    seed: int = 0,
    *,
    max_expansions: int = 25_000,
    time_limit: float = 60.0,
    goal_bias: float = 0.2,
    duty_cycles: tuple = (0.0, 0.5, 1.0),
    length_range: tuple = (0.005, 0.02),
    heading_weight: float | None = None,
    goal_connect: bool = True,
    max_fails: int = 3,
    spacing: float | None = None,
) -> Plan:
    """Plan with the kinodynamic RRT (module docstring). Returns a Plan named "rrt".

    max_expansions bounds the search: arcs tried, one per control per iteration (reason
    "budget" when it runs out); time_limit (s)
    is a wall-clock guard only (reason "time_limit"). A tree that cannot grow (every
    node dead: the start boxed in by obstacles or the workspace) gives "no_path".
    heading_weight (m/rad) weighs the bearing in the nearest-node metric, default
    0.5/kappa. max_fails: failed expansions before a node is dropped. spacing:
    collision-check spacing (m), default min(margin/4, 0.5 mm).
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
    tree = Tree(
        problem,
        checker,
        duty_cycles,
        length_range,
        w,
        max_fails,
        capacity=min(max_expansions + 6, 1 << 20),
    )
    max_iterations = max_expansions // tree.A  # every iteration tries each control once

    def finish(segments: list[Segment], iters: int) -> Plan:
        segments = shortcut(problem, segments, checker) if goal_connect else segments
        return make_plan(
            problem,
            "rrt",
            merge_segments(segments),
            time.perf_counter() - t0,
            message=f"found after {iters} iterations, {tree.n} nodes",
        )

    if goal_connect:
        c = connection_segment(tree.nodes[0], target, kappa, checker)
        if c is not None:
            return finish([c], 0)

    it = 0
    reason = "budget"
    while it < max_iterations:
        if tree.full:
            reason = "tree_full"
            break
        if time.perf_counter() - t0 > time_limit:
            reason = "time_limit"
            break
        it += 1
        q = target if rng.random() < goal_bias else rng.uniform(lo, hi)
        i = tree.nearest(q)
        if i < 0:
            reason = "dead"
            break
        added, pts, L = tree.expand(i, rng)
        if added.size == 0:
            continue
        # A new segment may pass through the target region itself.
        dist = np.hypot(pts[..., 0] - target[0], pts[..., 1] - target[1])
        b, j = np.unravel_index(int(np.argmin(dist)), dist.shape)
        if dist[b, j] <= tol and j > 0:
            node = added[b]
            last = Segment(
                L * j / (pts.shape[1] - 1), int(tree.seg[node, 1]), float(tree.seg[node, 2])
            )
            return finish(tree.branch(i) + [last], it)
        if goal_connect:
            for node in added:
                cs = connection_segment(tree.nodes[node], target, kappa, checker)
                if cs is not None:
                    return finish(tree.branch(node) + [cs], it)

    code, why = {
        "budget": ("budget", f"no path within the budget of {max_expansions} expansions "
                   f"({it} iterations of {tree.A} controls)"),
        "time_limit": ("time_limit", f"the wall-clock guard of {time_limit:g} s ended the "
                       f"search after {it} iterations"),
        "tree_full": ("budget", f"the tree is full ({tree.capacity} nodes, its capacity for "
                      f"this budget) after {it} iterations"),
        "dead": ("no_path", f"the tree cannot grow after {it} iterations: every node's "
                 "expansions collide"
                 + (" (the start is boxed in by obstacles or the workspace)" if tree.n == 1
                    else " (every reachable state was expanded without reaching the target)")),
    }[reason]  # fmt: skip
    return failed_plan(problem, "rrt", code, f"{why} ({tree.n} nodes)",
                       time.perf_counter() - t0)  # fmt: skip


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
