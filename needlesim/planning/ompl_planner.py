"""OMPL's geometric planners in a Dubins state space (optional: PyPI ``ompl`` 2.x).

The needle at full curvature is a Dubins car with turning radius 1 / kappa that only
drives forward. OMPL's SE(2) state (X, Y, yaw) is mapped to ours as X = z, Y = y,
yaw = heading: then dX/ds = cos(yaw) = dz/ds and dY/ds = sin(yaw) = dy/ds, and a
Dubins left turn (yaw increasing) is our direction +1, a right turn direction -1.

OMPL plans with our validity test on the states it interpolates along Dubins
curves, at arc-length spacing <= h = min(margin/4, 0.5 mm) (the motion validator's
resolution is set to h over the space's maximum extent): clearance >= margin + h/2
and inside the workspace shrunk by the sagitta, the same guard as the RRT's. The goal
is the disc of the tolerance around the target, with sampled goal states at the
target (headings uniform within +-pi/2 of the bearing from the start). The solution
path's waypoints are joined by shortest Dubins curves; OMPL's Python API gives only
their length, so each is recomputed here (the six words LSL, RSR, LSR, RSL, RLR,
LRL, the shortest whose exact end matches the next waypoint, its length checked
against OMPL's distance) and converted to segments: L and R are full-curvature arcs
(duty cycle 0) in direction +1 and -1, S is a straight segment (duty cycle 1). The
converted plan is checked again with our own arc checker.

Determinism: OMPL's RNG is seeded with seed + 1 (OMPL refuses 0) before the planner
is made, and the search is bounded by a count of the planner's iterations (a
termination condition that counts its own evaluations, one per iteration of OMPL's
RRT and RRT* loops), not by the wall clock: the same seed gives the same plan on any
machine and under any load, "rrtstar" (which improves until its budget ends)
included. ``time_limit`` (s) is a wall-clock guard only; a search it ends says so
(reason "time_limit").
"""

from __future__ import annotations

import math
import time

import numpy as np

from needlesim.errors import NeedlesimError
from needlesim.planning import geometry as geo
from needlesim.planning.plan import Plan, Segment, failed_plan, make_plan, merge_segments
from needlesim.planning.problem import Circle, PlanarProblem
from needlesim.planning.rrt import ArcChecker

INSTALL_HINT = "pip install needlesim[planning] (or: pip install ompl)"


def _import_ompl():
    try:
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou
    except ImportError as exc:
        raise NeedlesimError(
            f"the 'ompl' planner needs the ompl package ({exc.name or 'ompl'} not found); "
            f"allowed: {INSTALL_HINT}",
            field="planner",
        ) from None
    return ob, og, ou


def available() -> bool:
    """Whether ompl can be imported here."""
    try:
        _import_ompl()
    except NeedlesimError:
        return False
    return True


# ---------------------------------------------------------------------- Dubins words
def _mod2pi(a: float) -> float:
    """a in [0, 2 pi); within 1e-9 below 2 pi counts as 0 (a rounded -0 is not a loop)."""
    r = a - 2.0 * math.pi * math.floor(a / (2.0 * math.pi))
    return 0.0 if r > 2.0 * math.pi - 1e-9 else r


def _heading(v) -> float:
    """Heading (from +z toward +y) of a plane vector v = (y, z)."""
    return math.atan2(v[0], v[1])


def _normal(th: float) -> np.ndarray:
    """Unit normal toward increasing heading: d/dtheta of (sin, cos) = (cos, -sin)."""
    return np.array([math.cos(th), -math.sin(th)])


def _dubins_candidates(q0, q1, rho: float):
    """All six Dubins words from q0 to q1 as [(turn or 0, length m), ...] lists.

    Built geometrically from the turning circles' centres (a left turn L = direction +1
    has its centre at p + rho * normal), so that arc angles come from differences of
    headings and stay exact in the degenerate cases (a zero straight, coincident
    circles) where the closed forms in relative angles lose the branch.
    """
    p0, p1 = np.asarray(q0[:2], float), np.asarray(q1[:2], float)
    th0, th1 = float(q0[2]), float(q1[2])
    out = []
    for s0 in (1, -1):
        c0 = p0 + s0 * rho * _normal(th0)
        for s1 in (1, -1):
            c1 = p1 + s1 * rho * _normal(th1)
            v = c1 - c0
            D = float(np.hypot(*v))
            # C S C: straight tangent of heading psi and length ell.
            if s0 == s1:
                tangents = [(th0 if D < 1e-12 else _heading(v), D)]
            elif D >= 2 * rho:
                ell = math.sqrt(max(D * D - 4 * rho * rho, 0.0))
                tangents = [(_heading(v) + s0 * math.atan2(2 * rho, ell), ell)]
            else:
                tangents = []
            for psi, ell in tangents:
                out.append(
                    [
                        (s0, rho * _mod2pi(s0 * (psi - th0))),
                        (0, ell),
                        (s1, rho * _mod2pi(s1 * (th1 - psi))),
                    ]
                )
            # C C C (same outer turns, the middle one opposite).
            if s0 == s1 and 1e-12 < D < 4 * rho:
                h = math.sqrt(max(4 * rho * rho - 0.25 * D * D, 0.0))
                perp = np.array([v[1], -v[0]]) / D
                for sign in (1, -1):
                    c2 = 0.5 * (c0 + c1) + sign * h * perp
                    # At a junction of circles a (turn s) and b (turn -s): a - b = 2 rho s n.
                    n1 = (c0 - c2) / (2 * rho * s0)
                    n2 = (c2 - c1) / (2 * rho * -s1)
                    psi1 = math.atan2(-n1[1], n1[0])
                    psi2 = math.atan2(-n2[1], n2[0])
                    out.append(
                        [
                            (s0, rho * _mod2pi(s0 * (psi1 - th0))),
                            (-s0, rho * _mod2pi(-s0 * (psi2 - psi1))),
                            (s1, rho * _mod2pi(s1 * (th1 - psi2))),
                        ]
                    )
    return out


def dubins_segments(q0, q1, kappa: float, tol: float = 1e-7) -> list[Segment]:
    """Segments of the shortest forward Dubins curve from q0 to q1, states (y, z, heading).

    Every candidate word is propagated exactly and kept only if it ends on q1 (to tol,
    m and rad). Raises ValueError if none does.
    """
    rho = 1.0 / kappa
    best, best_len = None, math.inf
    for word in _dubins_candidates(q0, q1, rho):
        segs = [
            Segment(length, 1, 1.0) if turn == 0 else Segment(length, turn, 0.0)
            for turn, length in word
            if length > 0
        ]
        end = geo.path_end(q0, segs, kappa)
        err = max(
            abs(end[0] - q1[0]), abs(end[1] - q1[1]), abs(float(geo.wrap_angle(end[2] - q1[2])))
        )
        total = sum(length for _, length in word)
        if err <= tol and total < best_len - 1e-12:
            best, best_len = segs, total
    if best is None:
        raise ValueError(f"no Dubins word joins {tuple(q0)} to {tuple(q1)}")
    return best


# ---------------------------------------------------------------------- planner
def plan_ompl(
    problem: PlanarProblem,
    seed: int = 0,
    *,
    max_expansions: int = 25_000,
    time_limit: float = 60.0,
    planner: str = "rrt",
    goal_bias: float = 0.2,
    range: float = 0.03,  # noqa: A002 (OMPL's name for the extension distance)
    simplify: bool = True,
) -> Plan:
    """Plan with OMPL in a Dubins space of radius 1/kappa; a Plan named "ompl".

    max_expansions: the planner's iterations at most, each one extension tried (reason
    "budget" when they run out); time_limit (s): a wall-clock guard (reason
    "time_limit"). planner: "rrt" (og.RRT, stops at the first exact solution) or
    "rrtstar" (og.RRTstar, uses the whole budget). range: OMPL's maximum extension (m).
    simplify: reduce the path's vertices with OMPL's PathSimplifier (fixed number of
    steps, seeded).
    Raises NeedlesimError if ompl is not installed.
    """
    ob, og, ou = _import_ompl()
    if planner not in ("rrt", "rrtstar"):
        raise NeedlesimError(f"got {planner!r}; allowed: rrt, rrtstar", field="ompl.planner")
    t0 = time.perf_counter()
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LogLevel.LOG_NONE)  # planners return data, they do not log
    try:
        count = _Budget(max_expansions, time_limit, t0)
        result = _solve(problem, seed, ob, og, ou, count, planner, goal_bias, range, simplify)
    finally:
        ou.setLogLevel(level)
    if result is None:
        if count.timed_out:
            reason, why = "time_limit", (f"the wall-clock guard of {time_limit:g} s ended the "
                                         f"search after {count.n} iterations")  # fmt: skip
        else:
            reason, why = "budget", f"no exact solution within {max_expansions} iterations"
        return failed_plan(problem, "ompl", reason, f"OMPL {planner}: {why}",
                           time.perf_counter() - t0)  # fmt: skip
    path, ompl_lengths = result
    segments: list[Segment] = []
    for q0, q1, length in zip(path[:-1], path[1:], ompl_lengths, strict=True):
        piece = dubins_segments(q0, q1, problem.kappa)
        ours = sum(s.length for s in piece)
        if abs(ours - length) > 1e-9 + 1e-7 * length:
            return failed_plan(
                problem,
                "ompl",
                "no_path",
                f"a Dubins curve converted to {ours:.9g} m where OMPL has {length:.9g} m",
                time.perf_counter() - t0,
            )
        segments += piece
    segments = list(merge_segments(segments))
    checker = ArcChecker(problem)
    state = np.asarray(problem.start, float)
    for s in segments:
        _, ok = checker.arcs(
            state[None], np.array([s.curvature(problem.kappa)]), np.array([s.length])
        )
        if not ok[0]:
            return failed_plan(
                problem,
                "ompl",
                "no_path",
                "OMPL's solution fails our own arc check after conversion to segments",
                time.perf_counter() - t0,
            )
        state = geo.arc_end(state, s.curvature(problem.kappa), s.length)
    return make_plan(
        problem,
        "ompl",
        segments,
        time.perf_counter() - t0,
        message=f"OMPL {planner}: {len(path)} waypoints after {count.n} iterations",
    )


class _Budget:
    """OMPL's termination condition as a count: called once per planner iteration, it
    says stop after ``limit`` calls, or when the wall clock passes the guard."""

    def __init__(self, limit: int, time_limit: float, t0: float):
        self.limit, self.time_limit, self.t0 = int(limit), float(time_limit), t0
        self.n = 0
        self.timed_out = False

    def __call__(self) -> bool:
        if time.perf_counter() - self.t0 > self.time_limit:
            self.timed_out = True
            return True
        if self.n >= self.limit:
            return True
        self.n += 1
        return False


def _solve(problem, seed, ob, og, ou, budget, planner, goal_bias, rng_range, simplify):
    """Run OMPL: (waypoints [(y, z, heading)], OMPL's Dubins length between each), or None."""
    ou.RNG.setSeed(int(seed) + 1)
    kappa = problem.kappa
    checker = ArcChecker(problem)
    lo, hi, guard = checker.lo, checker.hi, checker.guard
    circles = [
        (o.center[0], o.center[1], o.radius) for o in problem.obstacles if isinstance(o, Circle)
    ]
    rects = [(*o.min, *o.max) for o in problem.obstacles if not isinstance(o, Circle)]

    def valid(state) -> bool:
        z, y = state.getX(), state.getY()
        if not (lo[0] <= y <= hi[0] and lo[1] <= z <= hi[1]):
            return False
        for cy, cz, r in circles:
            if math.hypot(y - cy, z - cz) - r < guard:
                return False
        for y0, z0, y1, z1 in rects:
            qy = max(y0 - y, 0.0, y - y1)
            qz = max(z0 - z, 0.0, z - z1)
            if qy == 0.0 and qz == 0.0:
                return False  # inside
            if math.hypot(qy, qz) < guard:
                return False
        return True

    space = ob.DubinsStateSpace(1.0 / kappa, False)
    bounds = ob.RealVectorBounds(2)
    bounds.setLow(0, float(problem.workspace_min[1]))  # X = z
    bounds.setHigh(0, float(problem.workspace_max[1]))
    bounds.setLow(1, float(problem.workspace_min[0]))  # Y = y
    bounds.setHigh(1, float(problem.workspace_max[0]))
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    si.setStateValidityChecker(valid)
    si.setup()
    si.setStateValidityCheckingResolution(checker.h / si.getMaximumExtent())
    si.setup()

    ty, tz = problem.target
    sy, sz, sh = problem.start
    bearing = math.atan2(ty - sy, tz - sz)
    tol = problem.tolerance
    goal_rng = ou.RNG(int(seed) + 2)

    class TargetDisc(ob.GoalSampleableRegion):
        def __init__(self, si):
            super().__init__(si)
            self.setThreshold(tol)

        def distanceGoal(self, state):  # noqa: N802 (OMPL's name)
            return math.hypot(state.getY() - ty, state.getX() - tz)

        def sampleGoal(self, state):  # noqa: N802
            state.setX(tz)
            state.setY(ty)
            state.setYaw(bearing + goal_rng.uniformReal(-0.5 * math.pi, 0.5 * math.pi))

        def maxSampleCount(self):  # noqa: N802
            return 1 << 30

    start = si.allocState()
    start.setX(sz)
    start.setY(sy)
    start.setYaw(sh)
    pdef = ob.ProblemDefinition(si)
    pdef.addStartState(start)
    goal = TargetDisc(si)
    pdef.setGoal(goal)
    counted = ob.PlannerTerminationCondition(budget)
    if planner == "rrt":
        pl = og.RRT(si)
        ptc = ob.plannerOrTerminationCondition(
            counted, ob.exactSolnPlannerTerminationCondition(pdef)
        )
    else:
        pl = og.RRTstar(si)
        ptc = counted
    pl.setGoalBias(goal_bias)
    pl.setRange(rng_range)
    pl.setProblemDefinition(pdef)
    pl.setup()
    status = pl.solve(ptc)
    if status.getStatus() != ob.PlannerStatus.PlannerStatusType.EXACT_SOLUTION:
        return None
    path = pdef.getSolutionPath()
    if simplify:
        og.PathSimplifier(si, goal).reduceVertices(path, 50, 10)
    states = [path.getState(i) for i in range(path.getStateCount())]
    lengths = [space.distance(a, b) for a, b in zip(states[:-1], states[1:], strict=True)]
    return [(q.getY(), q.getX(), q.getYaw()) for q in states], lengths
