"""Plans: segments of constant curvature, the predicted path, and a plan checker.

A segment is an arc of length ``length`` (m) with bevel ``direction`` +1 / -1 and
duty cycle ``duty_cycle`` d in [0, 1]: signed curvature direction * kappa * (1 - d),
d = 1 being a straight line (the needle spun continuously). Direction +1 turns from
+z toward +y (increasing heading).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from needlesim.planning import geometry as geo
from needlesim.planning.problem import PlanarProblem

#: Reason codes of a plan that was not found (Plan.reason).
REASONS = (
    "budget",  # the search's iteration (expansion) budget ran out
    "time_limit",  # the wall-clock guard ended the search (a result of the machine's load)
    "no_path",
    "target_in_obstacle",
    "target_outside_workspace",
    "start_in_obstacle",
    "start_outside_workspace",
)


class PlanAttempt(NamedTuple):
    """One planning attempt of an executed run: at insertion ``l`` (m), whether a plan
    was found, why not (a :data:`REASONS` code, None if found), and the wall time it
    took (s: a timing, the one field that two identical runs do not share)."""

    l: float
    found: bool
    reason: str | None
    planning_time_s: float


#: Spacing of the predicted path stored in a Plan (m).
PATH_SPACING = 5e-4


@dataclass(frozen=True)
class Segment:
    """One constant-curvature piece: length (m) > 0, direction +1 / -1, duty_cycle in [0, 1]."""

    length: float
    direction: int
    duty_cycle: float

    def curvature(self, kappa: float) -> float:
        """Signed curvature direction * kappa * (1 - duty_cycle) (1/m)."""
        return float(geo.segment_curvature(self.direction, self.duty_cycle, kappa))

    def to_dict(self) -> dict:
        return {
            "length": float(self.length),
            "direction": int(self.direction),
            "duty_cycle": float(self.duty_cycle),
        }


@dataclass(frozen=True, eq=False)
class Plan:
    """What a planner returns.

    planner : name ("rrt", "smr", "ompl")
    found : whether the segments reach the target region
    reason : None if found, else one of REASONS; message : a human sentence
    planning_time_s : wall time of the planner (s): a timing, the one field that differs
        between two identical calls
    kappa : the needle curvature planned with (1/m)
    segments : tuple of Segment, from the start
    path : (M, 3) predicted (y, z, heading) along the segments, start first
    predicted_target_error : distance of the path's end from the target (m)
    min_clearance : smallest obstacle clearance on the sampled path (m; inf if none)
    success_probability : the SMR's probability of reaching the target; None otherwise
    """

    planner: str
    found: bool
    reason: str | None
    planning_time_s: float
    kappa: float
    segments: tuple = ()
    path: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    predicted_target_error: float = math.inf
    min_clearance: float = math.inf
    success_probability: float | None = None
    message: str = ""

    @property
    def length(self) -> float:
        """Total insertion length of the plan (m)."""
        return float(sum(s.length for s in self.segments))

    def to_dict(self) -> dict:
        """JSON-ready dict (floats; inf clearance becomes None)."""

        def num(v):
            return None if v is None or not math.isfinite(v) else float(v)

        return {
            "planner": self.planner,
            "found": bool(self.found),
            "reason": self.reason,
            "message": self.message,
            "planning_time_s": float(self.planning_time_s),
            "kappa": float(self.kappa),
            "segments": [s.to_dict() for s in self.segments],
            "predicted_target_error": num(self.predicted_target_error),
            "min_clearance": num(self.min_clearance),
            "success_probability": num(self.success_probability),
        }


def merge_segments(segments, tol: float = 1e-12) -> tuple[Segment, ...]:
    """Join consecutive segments of equal curvature (straight ones whatever their direction)."""
    out: list[Segment] = []
    for s in segments:
        if s.length <= 0:
            continue
        if out:
            p = out[-1]
            same_duty = abs(p.duty_cycle - s.duty_cycle) <= tol
            if same_duty and (p.direction == s.direction or abs(1.0 - s.duty_cycle) <= tol):
                out[-1] = Segment(p.length + s.length, p.direction, p.duty_cycle)
                continue
        out.append(s)
    return tuple(out)


def make_plan(
    problem: PlanarProblem,
    planner: str,
    segments,
    planning_time_s: float,
    success_probability: float | None = None,
    message: str = "",
) -> Plan:
    """A found plan: its predicted path, target error and clearance from the segments."""
    segments = tuple(segments)
    path = geo.sample_path(problem.start, segments, problem.kappa, PATH_SPACING)
    err = float(problem.target_distance(path[-1]))
    clear = float(np.min(problem.clearance(path))) if path.size else math.inf
    return Plan(
        planner=planner,
        found=True,
        reason=None,
        planning_time_s=float(planning_time_s),
        kappa=float(problem.kappa),
        segments=segments,
        path=path,
        predicted_target_error=err,
        min_clearance=clear,
        success_probability=success_probability,
        message=message or f"reaches the target {err * 1e3:.3g} mm off in {len(segments)} segments",
    )


def failed_plan(
    problem: PlanarProblem,
    planner: str,
    reason: str,
    message: str,
    planning_time_s: float,
    success_probability: float | None = None,
) -> Plan:
    """A plan that was not found: no segments, the path is the start alone."""
    if reason not in REASONS:
        raise ValueError(f"reason {reason!r}; allowed: {', '.join(REASONS)}")
    start = np.asarray(problem.start, dtype=float).reshape(1, 3)
    return Plan(
        planner=planner,
        found=False,
        reason=reason,
        planning_time_s=float(planning_time_s),
        kappa=float(problem.kappa),
        segments=(),
        path=start,
        predicted_target_error=float(problem.target_distance(start[0])),
        min_clearance=float(problem.clearance(start[0])),
        success_probability=success_probability,
        message=message,
    )


def validate_plan(problem: PlanarProblem, plan: Plan, spacing: float | None = None) -> list[str]:
    """Violations of a plan against its problem, as sentences; empty if none.

    Checks every segment (length > 0, direction +1 / -1, duty cycle in [0, 1], so the
    curvature bound |k| <= problem.kappa holds, and plan.kappa <= problem.kappa); that
    plan.path starts at the start, has a continuous heading (each step turns by at most
    kappa times its length) and matches the path the segments predict; and, on the
    path re-sampled from the segments at ``spacing`` (default min(margin/8, 0.1 mm)),
    the clearance (>= margin) and the workspace (inside the box). A found plan must end
    within the tolerance of the target.
    """
    out: list[str] = []
    k = problem.kappa
    if plan.kappa > k * (1 + 1e-12):
        out.append(f"curvature bound exceeded: plan kappa {plan.kappa} > needle kappa {k}")
    for i, s in enumerate(plan.segments):
        if not (math.isfinite(s.length) and s.length > 0):
            out.append(f"segment {i}: length {s.length}; allowed: > 0")
        if s.direction not in (1, -1):
            out.append(f"segment {i}: direction {s.direction}; allowed: +1 or -1")
        if not (0.0 <= s.duty_cycle <= 1.0):
            out.append(f"curvature bound exceeded: segment {i} duty cycle {s.duty_cycle}")
    if out:
        return out
    path = np.asarray(plan.path, dtype=float)
    if path.ndim != 2 or path.shape[1] != 3 or path.shape[0] < 1:
        return [f"path shape {path.shape}; allowed: (M, 3)"]
    if np.max(np.abs(path[0] - np.asarray(problem.start))) > 1e-12:
        out.append(f"path starts at {path[0]}, not at the start {problem.start}")
    step = np.diff(path, axis=0)
    ds = np.hypot(step[:, 0], step[:, 1])
    if path.shape[0] > 1:
        # Along an arc the chord is shorter than the arc: arc / chord = u / sin(u) with
        # u = half the turn <= 1 + u^2 / 5, u ~ k ds / 2; (k ds)^2 / 10 bounds it loosely.
        jump = np.abs(step[:, 2]) - k * ds * (1 + (k * ds) ** 2 / 10) - 1e-12
        if np.any(jump > 0):
            i = int(np.argmax(jump))
            out.append(
                f"discontinuous heading: row {i} to {i + 1} turns {step[i, 2]:.4g} rad "
                f"over {ds[i]:.4g} m"
            )
    predicted = geo.sample_path(problem.start, plan.segments, k, PATH_SPACING)
    if plan.found and (predicted.shape != path.shape or np.max(np.abs(predicted - path)) > 1e-9):
        out.append("path differs from the path its segments predict")
    h = spacing or min(problem.margin / 8, 1e-4) or 1e-4
    fine = geo.sample_path(problem.start, plan.segments, k, h)
    c = problem.clearance(fine)
    if np.any(c < problem.margin - 1e-12):
        i = int(np.argmin(c))
        out.append(
            f"collision within margin: clearance {c[i]:.4g} m < {problem.margin} m at "
            f"(y, z) = ({fine[i, 0]:.4g}, {fine[i, 1]:.4g})"
        )
    inside = problem.in_workspace(fine, inset=-1e-12)
    if not np.all(inside):
        i = int(np.argmin(inside))
        out.append(f"leaves workspace at (y, z) = ({fine[i, 0]:.4g}, {fine[i, 1]:.4g})")
    if plan.found:
        err = float(problem.target_distance(fine[-1]))
        if err > problem.tolerance * (1 + 1e-9):
            out.append(f"misses the target: ends {err:.4g} m away, tolerance {problem.tolerance}")
    return out


class PlanAt(NamedTuple):
    """One plan of an executed run (``Result.plans``): the insertion ``l`` (m) from which
    it is followed, and the :class:`Plan`."""

    l: float
    plan: Plan
