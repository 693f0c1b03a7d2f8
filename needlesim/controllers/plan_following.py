"""Executing a planar plan in the 3D closed loop, with replanning (Reed et al. 2011).

The plan (:class:`needlesim.planning.Plan`) sets, along the insertion, the in-plane
bevel direction and the duty cycle; the scenario's plane controller (Kallem-Cowan,
adaptive, or the law fed by the EKF) regulates the out-of-plane state about that
bevel, every control step (1 mm by default in the planar scenarios). Every
``planning.replan_interval`` of insertion the planner plans again from the current
estimate of the tip's planar pose and with the curvature the controller uses, except
over the plan's last interval (its final approach, where a new plan could only be a
detour); a failed replan is retried every step. The first plan, made before the needle
moves, gets up to FIRST_PLAN_ATTEMPTS tries with new seeds.

The bevel, per plan segment:

- direction -1 (heading decreasing): gamma about 0; direction +1: gamma about pi.
  A change of direction is a bevel flip at ``planning.spin_rate`` that mirrors the
  roll (g -> pi - g, see :meth:`PlanFollowing._start_flip`), then the controller
  regulates about the new bevel (its signed curvature changes sign, see
  :mod:`needlesim.controllers.kallem_cowan`);
- duty cycle d, ``planning.duty_cycling = "spin"`` (Minhas et al. 2007): in each cycle
  of ``planning.cycle_length`` the needle spins for the first d of it, n whole turns,
  n = round(spin_rate d L / 2 pi), at the rate 2 pi n / (d L) (within a factor 2 of
  ``planning.spin_rate``), and holds the bevel for the rest, for an effective
  curvature of about kappa (1 - d). A spin shorter than half a turn at spin_rate
  (n = 0) is not made: d is quantised. d = 1 spins throughout (a straight path);
- ``"flip"``: each cycle holds the plan's bevel over a and the other one over b with a
  flip between (:meth:`PlanFollowing._flip_layout`), also kappa (1 - d); the plane
  controller acts in every hold, so it keeps its authority out of the plane at any d.

The spinning itself is simulated (the plant steps along the real helix).

Every plan aims within ``planning.goal_tolerance`` of the target (1 mm; the target's own
tolerance if nothing reaches that), so the execution's errors stay inside the target's
tolerance. The estimate of the planar pose (y, z, heading) at a replan: the estimator's own pose
when it has one (the EKF); otherwise the measured tip position and a heading from
the plan corrected by the measured chord since the last replan (the chord of an arc
points along its middle, so heading = planned heading + measured chord angle -
planned chord angle).
"""

from __future__ import annotations

import math

import numpy as np

from ..control import regulation_frame
from ..planning import PlanarProblem, plan
from ..planning.geometry import arc_end
from ..planning.plan import PATH_SPACING, PlanAt, PlanAttempt

TWO_PI = 2.0 * math.pi
#: (|x| m, |beta| rad) beyond which duty-cycle spins wait (see PlanFollowing.begin).
OFF_PLANE = (1e-3, 0.03)
#: Clearance beyond the margin (m) the plan must keep over the next replan interval for
#: the out-of-plane rule to apply.
CLEAR_AHEAD = 5e-3
#: Planning attempts (new seeds) for the first plan, made before the needle moves.
FIRST_PLAN_ATTEMPTS = 4
_EPS = 1e-12


def plan_within(problem: PlanarProblem, planner: str, seed: int, max_expansions: int,
                time_limit: float, goal_tolerance: float | None = None):  # fmt: skip
    """Plan with a budget of ``max_expansions`` tree expansions per planner call (the
    same unit for every planner, so the same seed gives the same plan on any machine)
    and a wall-clock guard of ``time_limit`` s, aiming within ``goal_tolerance`` (m) of
    the target when given (it keeps the execution's own errors inside the target's
    tolerance), and within the target's tolerance if no plan reaches that (a second
    call, with the same budget and seed)."""
    from dataclasses import replace

    opts = {"max_expansions": int(max_expansions), "time_limit": float(time_limit)}
    if goal_tolerance is not None and goal_tolerance < problem.tolerance:
        tight = plan(replace(problem, tolerance=goal_tolerance), planner, seed=seed, **opts)
        if tight.found or tight.reason == "time_limit":
            return tight
    return plan(problem, planner, seed=seed, **opts)


class PlanFollowing:
    """The plan-following controller of one run (planar scenarios run alone): the
    scenario's controller (``base``) holds the plane about the plan's bevel."""

    kernel = None
    estimates_kappa = False

    @classmethod
    def from_batch(cls, batch, env=None) -> PlanFollowing:
        """The plan follower of a planar batch (one run), over the controller its
        scenario names; ``env``: the scene environment (for a scene.model's obstacles)."""
        from ..planning import problem_for
        from ..registry import CONTROLLERS

        s = batch.scenarios[0]
        base = CONTROLLERS[batch.controller].from_batch(batch)
        scene = env.scene if (env is not None and s["scene"]["model"]) else None
        return cls(base, problem_for(s, scene), s["planning"], s["seed"])

    @classmethod
    def check(cls, s, file: str) -> None:
        """Nothing beyond what the [planar] table and the base controller check."""

    def __init__(self, base, problem: PlanarProblem, cfg, seed: int):
        self.base = base
        self.problem = problem
        self.planner = cfg["planner"]
        self.interval = cfg["replan_interval"]
        self.budget = cfg["max_expansions"]
        self.time_limit = cfg["time_limit"]
        self.on_no_plan = cfg["on_no_plan"]
        self._events: list[tuple[int, str]] = []
        self.goal_tolerance = cfg["goal_tolerance"]
        self.cycle = cfg["cycle_length"]
        self.spin_rate = cfg["spin_rate"]
        self.flipping = cfg["duty_cycling"] == "flip"
        self.seed = int(seed)
        self.plans: list[tuple[float, object]] = []  # (l at which it starts, Plan)
        self.attempts: list[PlanAttempt] = []
        self.sign = 1.0  # the bevel held: +1 gamma about 0, -1 about pi
        self._gen_sign = 1.0  # the same, as far as the pieces generated so far go
        self.spin_left = 0.0  # rad still to spin of the spin in progress
        self.spin_now = 0.0  # its rate, rad/m
        self.flip_to = None  # the bevel sign a flip in progress ends in
        self._phase_seg = None  # (plan, segment) whose duty cycles run
        self._off_plane = False  # the estimate is off the plane: hold, do not spin
        self._phase0 = 0.0  # insertion length at which they started
        self._l0 = 0.0  # insertion length at which the current plan starts
        self._anchor = None  # (l, measured y, z, planned y, z) at the last (re)plan
        self._cyc = None  # 'flip' duty cycling: the cycle in progress (see _flip_cycle)
        self._g = 0.0  # the estimated roll about the held bevel, predicted along the step

    @property
    def n(self) -> int:
        return self.base.n

    # ---- planning ----------------------------------------------------------------
    def _plan_from(self, l: float, start, kappa: float) -> None:
        from dataclasses import replace

        prob = replace(self.problem, start=tuple(float(v) for v in start), kappa=float(kappa))
        p = plan_within(prob, self.planner, self.seed + len(self.attempts), self.budget,
                        self.time_limit, self.goal_tolerance)  # fmt: skip
        self.attempts.append(PlanAttempt(float(l), p.found, p.reason, p.planning_time_s))
        if self.plans and self.plans[-1][0] == l and not self._current().found:
            self.plans.pop()  # a retry before the needle moves replaces the failed attempt
        if p.found or not self.plans:
            self.plans.append(PlanAt(l, p))
            self._l0 = l

    def _current(self):
        return self.plans[-1][1]

    def _clear_ahead(self, l: float) -> float:
        """Smallest obstacle clearance beyond the margin of the current plan's path over
        the next replan interval (inf without a found plan)."""
        p = self._current()
        if not p.found or not len(p.path):
            return math.inf
        s = np.arange(len(p.path)) * PATH_SPACING + self._l0  # the path's l, 0.5 mm apart
        ahead = (s >= l - 1e-9) & (s <= l + max(self.interval, 0.01))
        if not ahead.any():
            return math.inf
        return float(np.min(self.problem.clearance(p.path[ahead]))) - self.problem.margin

    def _remaining(self, l: float) -> float:
        """Length of the current plan still ahead at l (inf without a found plan)."""
        p = self._current()
        if not p.found:
            return math.inf
        return self._l0 + sum(sg.length for sg in p.segments) - l

    def _segment_at(self, l: float):
        """(segment, its start l, its end l, (plan, index)) of the current plan at
        insertion l; past the plan's end its last segment goes on."""
        p = self._current()
        s0 = self._l0
        segs = p.segments
        plan_id = len(self.plans)
        if not segs:
            return None, s0, math.inf, None
        for i, seg in enumerate(segs):
            if l < s0 + seg.length - _EPS:
                return seg, s0, s0 + seg.length, (plan_id, i)
            s0 += seg.length
        last = segs[-1]
        return last, s0 - last.length, math.inf, (plan_id, len(segs))

    def _planned_pose(self, l: float):
        """(y, z, heading) the current plan predicts at insertion l."""
        p = self._current()
        state = np.array(p.path[0]) if len(p.path) else np.array(self.problem.start, float)
        s = l - self._l0
        for seg in p.segments:
            step = min(s, seg.length)
            state = arc_end(state, seg.curvature(p.kappa), step)
            s -= step
            if s <= 0:
                break
        if s > 0 and p.segments:
            state = arc_end(state, p.segments[-1].curvature(p.kappa), s)
        return np.asarray(state, float).reshape(3)

    def _estimated_pose(self, l, m, est):
        pose = est.pose()
        if pose is not None:  # the EKF: (x, y, z, alpha, beta, gamma); heading = -alpha
            return np.array([pose[0, 1], pose[0, 2], -pose[0, 3]])
        y, z = m.position[0, 1], m.position[0, 2]
        plan_now = self._planned_pose(l)
        if self._anchor is None:
            return np.array([y, z, plan_now[2]])
        _, y0, z0, py0, pz0 = self._anchor
        chord_meas = math.atan2(y - y0, z - z0)
        if not self._current().found:  # no plan: the needle went straight
            return np.array([y, z, chord_meas])
        chord_plan = math.atan2(plan_now[0] - py0, plan_now[1] - pz0)
        return np.array([y, z, plan_now[2] + chord_meas - chord_plan])

    # ---- the controller interface ------------------------------------------------
    def begin(self, k, l, m, est) -> None:
        # Out-of-plane error first: while the estimate is off the plane by more than
        # OFF_PLANE (x m, beta rad), duty-cycle spins are not started, so the plane
        # controller has the needle's full bending to bring it back; replanning absorbs
        # the in-plane difference.
        t = est.estimate(self.bevel_sign() * self.kappa_value(est.kappa_hat()))
        x_hat, sin_b = float(t[0, 0]), float(t[0, 1])
        r = regulation_frame(t, self.bevel_sign())
        self._g = math.atan2(float(r[0, 3]), float(r[0, 4]))
        off = abs(x_hat) > OFF_PLANE[0] or abs(sin_b) > math.sin(OFF_PLANE[1])
        kappa = float(np.asarray(self.kappa_value(est.kappa_hat()))[0])
        # ... but only where the plan ahead is clear of obstacles by CLEAR_AHEAD more than
        # the margin: near an obstacle the plan's in-plane curvature matters more.
        self._off_plane = off and self.plans and self._clear_ahead(l) > CLEAR_AHEAD
        if k == 0:  # before the insertion starts: time to try again with new seeds
            for _ in range(FIRST_PLAN_ATTEMPTS):
                self._plan_from(l, self.problem.start, kappa)
                if self._current().found:
                    break
            if not self._current().found and self.on_no_plan == "stop":
                self._events.append((0, "no_plan"))  # the run stops: no blind insertion
        elif (
            self.interval > 0
            and l - self.plans[-1][0] >= self.interval - 1e-9
            and self._remaining(l) >= self.interval
        ):  # the last interval of a plan is its final approach: no replan there
            self._plan_from(l, self._estimated_pose(l, m, est), kappa)
        else:
            return
        planned = self._planned_pose(l)
        self._anchor = (l, m.position[0, 1], m.position[0, 2], planned[0], planned[1])

    def bevel_sign(self) -> np.ndarray:
        return np.full(self.n, self.sign)

    def kappa_value(self, kappa_hat):
        return self.base.kappa_value(kappa_hat)

    def initial(self, t, th_s) -> None:
        self.base.initial(t, th_s)

    def command(self, t, th_s) -> np.ndarray:
        return self.base.command(t, th_s)

    def advance(self, t, th_s, u, h, active, spin=False) -> None:
        self.base.advance(t, th_s, u, h, active, spin)

    def record(self) -> np.ndarray:
        return self.base.record()

    def events(self) -> list[tuple[int, str]]:
        """This step's events [(run, text)] (a first plan not found: "no_plan"), once."""
        out, self._events = self._events, []
        return out

    def report(self) -> dict:
        return {"plans": list(self.plans), "plan_attempts": list(self.attempts),
                "planar_problem": self.problem}  # fmt: skip

    def pieces(self, l: float, h: float, u: np.ndarray) -> list:
        """Split [l, l + h] where the bevel spins: a flip when the plan's direction
        changes, the spinning part of each duty cycle. A started spin always completes
        (whole turns, or pi for a flip), whatever the plan does meanwhile, so the bevel
        ends where it should; a duty cycle starts only where its spin fits in the
        segment. The first held part takes the law's u of the step; a held part after a
        spin takes None: the loop then applies the law to the estimate predicted to the
        end of the spin (the step's u was computed for the bevel before it)."""
        out = []
        pos, end = l, l + h
        u_hold = u
        while pos < end - _EPS:
            if self.spin_left > 0:  # finish the spin in progress
                rate = abs(self.spin_now)
                piece = min(end - pos, self.spin_left / rate)
                self.spin_left -= piece * rate
                pos += piece
                u_hold = None  # the law acts again on the state after the spin
                done = self.spin_left <= 1e-9 * rate
                flips = done and self.flip_to is not None
                out.append((piece, np.full(self.n, self.spin_now), True, flips))
                if done:
                    self.spin_left = 0.0
                    if flips:  # the loop calls flip() after this piece
                        self._gen_sign, self.flip_to = self.flip_to, None
                        self._g = -self._g  # mirrored about the out-of-plane direction
                    self._phase0 = pos if self._phase_seg is None else self._phase0
                continue
            seg, seg_l0, seg_l1, ident = self._segment_at(pos)
            no_plan = seg is None or not self._current().found
            if self.flipping and no_plan:  # straight until a plan: alternate the bevels
                want, d, seg_l1 = self._gen_sign, 1.0, math.inf
                if ident != self._phase_seg:
                    self._phase_seg, self._cyc = ident, None
            elif not self.flipping and (
                no_plan or (seg.duty_cycle >= 1.0 and not math.isfinite(seg_l1))
            ):
                # No plan yet (or straight past the plan's end): go straight, spinning
                # whole turns cycle by cycle, until a replan finds one.
                turns = max(1, round(self.spin_rate * self.cycle / TWO_PI))
                self.spin_left, self.spin_now = TWO_PI * turns, TWO_PI * turns / self.cycle
                continue
            else:
                if ident != self._phase_seg:  # a new segment (or plan): cycles start here
                    self._phase_seg, self._phase0, self._cyc = ident, pos, None
                want, d = self._want(seg), float(seg.duty_cycle)
            if self.flipping and self._cyc is not None:  # a flip cycle in progress
                stop = self._flip_cycle(pos, end, want)
                if stop is not None:
                    pos, u_hold = self._hold(out, pos, stop, u_hold)
                continue
            if want != self._gen_sign:  # a bevel flip, then hold the other bevel
                self._start_flip(want)
                self._phase_seg = None  # the cycles start after the flip
                continue
            if self.flipping:
                self._cyc = self._flip_layout(d, pos, seg_l1 - pos)
                if self._cyc is None:  # d too small to flip for: hold (d quantised)
                    pos, u_hold = self._hold(out, pos, min(end, seg_l1), u_hold)
                continue
            stop = min(end, seg_l1)
            spin_len = (seg_l1 - pos if d >= 1.0 else d * self.cycle) if d > 0 else 0.0
            turns = round(self.spin_rate * spin_len / TWO_PI) if math.isfinite(spin_len) else 0
            c = (pos - self._phase0) % self.cycle if d < 1.0 else 0.0
            if self.cycle - c < 1e-12:  # on a cycle boundary, up to rounding
                c = 0.0
            waits = self._off_plane and d < 1.0  # a straight segment spins regardless
            if turns >= 1 and c < 1e-12 and pos + spin_len <= seg_l1 + 1e-9 and not waits:
                self.spin_left, self.spin_now = TWO_PI * turns, TWO_PI * turns / spin_len
                continue
            # hold until the next cycle starts (or the segment ends): a spin shorter
            # than half a turn at spin_rate (turns = 0) is not made, d is quantised.
            if 0.0 < d < 1.0:
                stop = min(stop, pos + self.cycle - c)
            pos, u_hold = self._hold(out, pos, stop, u_hold)
        return out or [(h, u, False, False)]

    def _hold(self, out: list, pos: float, stop: float, u_hold):
        """Append a held piece [pos, stop] (the roll predicted along it where its u is
        known); the new position and the u of a later held piece (the same)."""
        out.append((stop - pos, u_hold, False, False))
        if u_hold is not None:
            self._g += float(u_hold[0]) * (stop - pos)
        return max(stop, pos + _EPS), u_hold

    def _start_flip(self, to: float) -> None:
        """A bevel flip that mirrors the roll about the out-of-plane direction: from the
        estimated roll g about the held bevel to pi - g (about the new bevel, -g),
        turning by pi - 2|g| through +-pi/2 on g's side. The in-plane bending reverses
        and the out-of-plane bending (kappa cos b sin g, the plane controller's w3) is
        the same before, during and after it, so the flip does not disturb the plane
        controller. A turn by exactly pi would reverse that too (w3 -> -w3 at every
        flip: with flips every cycle the controller would never build up its
        correction). |g| is taken at most pi/4."""
        g = min(abs(self._g), math.pi / 4)
        side = 1.0 if self._g >= 0 else -1.0
        self.spin_left = math.pi - 2.0 * g
        self.spin_now, self.flip_to = side * self.spin_rate, to

    @staticmethod
    def _want(seg) -> float:
        """The bevel sign a segment holds: direction +1 (heading increasing) is gamma
        about pi (sign -1), direction -1 gamma about 0 (sign +1)."""
        return -1.0 if seg.direction > 0 else 1.0

    def _flip_layout(self, d: float, l: float, room: float):
        """'flip' duty cycling: the cycle starting at l (room: m of segment left), as
        a dict. Hold the plan's bevel over a, flip, hold the other bevel over b, flip
        back. A flip bends out of the plane, not in it (its in-plane bending, cos g
        over [g, pi - g], averages to zero), so a - b = L (1 - d) and a + b = L - 2 f
        (f = pi / spin_rate, a flip's length at most) give kappa (1 - d) over the
        cycle's length L. L is the cycle length, longer where d is small (so that
        b >= f), the whole rest of the segment where less than two cycles are left;
        None (hold) where b would be shorter than f."""
        f = math.pi / self.spin_rate
        if d <= 0.0:
            return None
        L = max(self.cycle, 4.0 * f / d)
        if room < 2.0 * L:
            L = room
        b = (L * d - 2.0 * f) / 2.0
        if b < f - 1e-12:
            return None
        return {"a_end": l + L - 2.0 * f - b, "b": b, "b_end": None}

    def _flip_cycle(self, pos: float, end: float, want: float):
        """Advance the flip cycle in progress at pos: the end of a hold to append, or
        None when a flip was started or the cycle is over (the caller goes on)."""
        c = self._cyc
        if self._gen_sign == want:
            if c["b_end"] is not None:  # back on the plan's bevel: the cycle is over
                self._cyc = None
                return None
            if pos < c["a_end"] - 1e-12:
                return min(end, c["a_end"])
            self._start_flip(-want)
            return None
        if c["b_end"] is None:  # the first flip is done: hold the other bevel over b
            c["b_end"] = pos + c["b"]
        if pos < c["b_end"] - 1e-12:
            return min(end, c["b_end"])
        self._start_flip(want)
        return None

    def flip(self, mask) -> None:
        """A bevel flip just completed: hold the other bevel from now on."""
        self.sign = -self.sign
        self.base.flip(mask)
