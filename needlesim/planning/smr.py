"""Stochastic Motion Roadmap (Alterovitz, Simeon and Goldberg, RSS 2007), planar.

1. States. ``n_states`` planar states (y, z, heading) in the free workspace, plus the
   start. The paper samples them uniformly; at the ~2000 states that fit in 0.5 s a
   uniform sample of the 3D state space leaves ~7 mm and ~0.7 rad between
   neighbours, and binning outcomes to such neighbours made the value function
   meaningless (we measured policies of "success probability 1" whose path ran into
   the obstacle). So by default the states are sampled from the reachable set: the
   nodes of a Voronoi-biased forward exploration from the start (rrt.Tree, goal bias
   0.2) whose every edge is one nominal action of length ``step``; it goes on past
   ``n_states`` (up to ``max_states_factor`` times) until one of its arcs has passed
   through the target region or one of its states can aim at the target (step 2).
   ``reachable_fraction`` < 1 replaces that share of the states by uniform samples
   (position uniform in the free workspace, heading uniform in +-max_heading), as in
   the paper.
2. Actions: an insertion of ``step`` metres with bevel direction +1 / -1 and a duty
   cycle from ``duty_cycles`` (duty 1 is one straight action): nominal signed
   curvature direction * kappa * (1 - duty). Plus, at states within ``aim_range``
   steps of the target, aiming: the exact arc tangent to the heading through the
   target (rrt.connection_segment, a continuous duty cycle), if it is clear.
3. Motion uncertainty: each of ``n_outcomes`` sampled outcomes of an action perturbs
   the curvature and the length with independent Gaussians,

       k = k_nominal * (1 + SIGMA_CURVATURE_REL * e1) + SIGMA_CURVATURE_ABS * kappa * e2
       s = step * (1 + SIGMA_LENGTH_REL * e3),

   SIGMA_CURVATURE_REL = 0.15 (15 % of the commanded curvature: tissue
   inhomogeneity), SIGMA_CURVATURE_ABS = 0.03 (3 % of kappa on every action: the
   residual bending of a duty-cycled or straight insertion), SIGMA_LENGTH_REL = 0.03
   (3 % of the step: insertion slip). Over 8 mm that spreads the end of an arc by
   about 0.1 mm sideways, 0.25 mm along and 0.025 rad.
4. Transitions. Outcome arcs are exact (geometry.arc_end), sampled every
   ``roadmap_spacing`` h. One that comes within the tolerance of the target before
   any invalid sample is a success (absorbing); one that leaves the workspace or comes
   closer than margin + h/2 to an obstacle is a failure (absorbing; the guard makes
   the continuous arc keep the margin). Any other outcome is binned: to the action's
   nominal successor (the exploration's edge ends exactly on a state) if within
   ``nominal_radius``, else to the nearest state under the metric
   |dp|^2 + heading_weight^2 |(cos, sin) dheading|^2 (scipy cKDTree on
   (y, z, w cos theta, w sin theta)) if within ``snap_radius``, else to failure (the
   roadmap knows nothing there: pessimistic rather than letting outcomes jump). At an
   explored state, an action whose nominal arc is not an edge of the exploration is
   not offered (its outcomes fail unless they reach the target): binning it to
   neighbouring states would let the policy take steps no plan can execute.
   Probabilities are outcome frequencies.
5. Value iteration maximises the probability of reaching the target (a discount of
   0.999 only breaks ties toward shorter plans); ``success_probability`` is the
   undiscounted probability of that policy from the start (policy evaluation).

The plan is the most likely executable path to the target: among runs of nominal
arcs along the exploration's edges (each ends exactly on the next state) ending in
a nominal arc through the target region or in aiming, the one with the largest
product of the probabilities of staying on the nominal successor at each step and of
reaching the target at the end, by one backward dynamic programme over the tree
(children come after their parents). It is the policy's most likely path where the
policy's own nominal successors lead to the target; it differs where the policy
counts on outcomes binned to other states. If the roadmap has no such path (its only
routes too tight for the outcomes), the exploration grows by another ``n_states``
states and the roadmap is rebuilt, up to ``max_states_factor`` times the states.
Every arc is checked at spacing h with clearance >= margin + h/2.

Limits. success_probability is the roadmap's estimate for its feedback policy: it
depends on the binning (radii above) and represents drift accumulated over many
steps only as far as outcomes are binned away from the nominal successor. The
planner does not check it by simulation. Deterministic per seed (numpy
default_rng(seed)); nothing is cached. The budget is counted: the exploration makes at
most ``max_expansions`` expansions (arcs tried from a node, one per control per
exploration step: the RRT's unit, so the planners' budgets are equal in kind), and
``time_limit`` (s) is only a wall-clock guard (a plan it ends says so: reason
"time_limit").
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from needlesim.planning.plan import Plan, Segment, failed_plan, make_plan, merge_segments
from needlesim.planning.problem import PlanarProblem
from needlesim.planning.rrt import ArcChecker, Tree, connection_segment
from needlesim.planning.smr_model import nominal_hits, outcomes, policy_matrix

SIGMA_CURVATURE_REL = 0.15
SIGMA_CURVATURE_ABS = 0.03
SIGMA_LENGTH_REL = 0.03
#: Discount used only to break ties between equally likely plans toward shorter ones.
TIE_DISCOUNT = 0.999


def plan_smr(
    problem: PlanarProblem,
    seed: int = 0,
    *,
    n_states: int = 1500,
    step: float = 0.008,
    n_outcomes: int = 8,
    duty_cycles: tuple = (0.0, 0.5, 1.0),
    heading_weight: float = 0.01,
    snap_radius: float = 0.001,
    nominal_radius: float = 0.0003,
    reachable_fraction: float = 1.0,
    max_states_factor: int = 3,
    goal_bias: float = 0.2,
    aim_range: float = 4.0,
    max_heading: float = 0.5 * math.pi,
    roadmap_spacing: float = 0.001,
    max_sweeps: int = 2000,
    max_expansions: int = 25_000,
    time_limit: float = 60.0,
) -> Plan:
    """Plan with the Stochastic Motion Roadmap (module docstring); a Plan named "smr".

    n_states: roadmap size; step: action length (m); n_outcomes: sampled outcomes per
    state and action; heading_weight: metres per radian of heading in the metric;
    nominal_radius, snap_radius: binning radii (metric, m; step 4 of the module
    docstring); reachable_fraction: share of states from the forward exploration (the
    rest uniform); roadmap_spacing: collision-check spacing h of every arc (m);
    max_expansions: the exploration's arcs tried at most, one per control per step
    (reason "budget" when the roadmap has no path by then); time_limit: a wall-clock
    guard, s.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    kappa = problem.kappa
    target = np.asarray(problem.target, float)
    tol = problem.tolerance
    lo = np.asarray(problem.workspace_min, float)
    hi = np.asarray(problem.workspace_max, float)

    # ---- 1. states: the start, the explored reachable set, uniform samples
    # One checker for the exploration, the outcomes and the plan, so that an edge the
    # roadmap trusts is an arc the plan can run (spacing h, clearance >= margin + h/2).
    checker = road = ArcChecker(problem, roadmap_spacing)
    n_reach = max(1, int(round(reachable_fraction * n_states)))
    explorer = Tree(
        problem,
        checker,
        duty_cycles,
        (step, step),
        0.5 / kappa,
        max_fails=3,
        capacity=max_states_factor * (n_reach + 1),
    )

    spent = [0, False]  # expansions made; whether the wall-clock guard ended the search

    def out_of_budget() -> bool:
        if time.perf_counter() - t0 > time_limit:
            spent[1] = True
        return spent[1] or spent[0] >= max_expansions

    def explore(until: int) -> None:
        # Grow to `until` nodes, and on until an arc has passed through the target region
        # or a node can aim at the target (while there is room, a live node and budget).
        reached = False
        while not explorer.full and (explorer.n < until or not reached):
            if out_of_budget():
                return
            spent[0] += explorer.A  # one arc tried per control
            q = target if rng.random() < goal_bias else rng.uniform(lo, hi)
            i = explorer.nearest(q)
            if i < 0:
                return
            added, pts, _ = explorer.expand(i, rng)
            if added.size and not reached:
                reached = bool(np.any(problem.target_distance(pts) <= tol)) or any(
                    connection_segment(explorer.nodes[j], target, kappa, checker) is not None
                    for j in added
                    if problem.target_distance(explorer.nodes[j]) <= aim_range * step
                )

    def roadmap():
        # Steps 1 (uniform states) to 5 and the path's dynamic programme, on the tree so far.
        n_tree = explorer.n
        n_uniform = max(0, n_states + 1 - n_tree)
        pos = np.empty((0, 2))
        while pos.shape[0] < n_uniform:
            cand = rng.uniform(lo, hi, size=(2 * n_uniform + 8, 2))
            pos = np.concatenate([pos, cand[problem.clearance(cand) >= problem.margin]])
        heading = rng.uniform(-max_heading, max_heading, size=n_uniform)
        X = np.concatenate([explorer.nodes[:n_tree], np.column_stack([pos[:n_uniform], heading])])
        N = X.shape[0]
        w = float(heading_weight)

        def embed(S):
            return np.column_stack([S[:, 0], S[:, 1], w * np.cos(S[:, 2]), w * np.sin(S[:, 2])])

        kd = cKDTree(embed(X))
        # Children of the exploration: (node, action) -> the state its nominal arc ends on.
        controls = list(zip(explorer.dir.tolist(), explorer.duty.tolist(), strict=True))
        ctrl_k = explorer.k
        A = len(controls)
        child = np.full((N, A), -1, dtype=int)
        for j in range(1, n_tree):
            key = (int(explorer.seg[j, 1]), float(explorer.seg[j, 2]))
            child[int(explorer.parent[j]), controls.index(key)] = j

        # The aiming action: the exact arc through the target, where it is short and clear.
        aim_seg: dict[int, Segment] = {}
        for i in np.flatnonzero(problem.target_distance(X) <= aim_range * step):
            seg = connection_segment(X[i], target, kappa, checker)
            if seg is not None:
                aim_seg[int(i)] = seg

        # ---- 3-4. outcomes and transitions
        has_child = np.ones((N, A), dtype=bool)  # uniform states: every action offered
        has_child[:n_tree] = child[:n_tree] >= 0
        n_pts = max(2, int(math.ceil(step * (1 + 4 * SIGMA_LENGTH_REL) / road.h)) + 1)
        frac = np.linspace(0.0, 1.0, n_pts)
        M = n_outcomes
        SUCCESS, FAIL = N, N + 1
        rows = np.repeat(np.arange(N), M)
        free_X = road.free_radius(X)  # arcs shorter than this from a state are valid
        P_list = []
        nominal_hit = []  # per action: (N,) whether its nominal arc passes through the target
        success_frac = []  # per action: (N,) share of outcomes reaching the target
        stay_frac = []  # per action: (N,) share of outcomes binned to the nominal successor
        for a in range(A):
            e = rng.standard_normal((N, M, 3))
            k = ctrl_k[a] * (1 + SIGMA_CURVATURE_REL * e[..., 0]) + (
                SIGMA_CURVATURE_ABS * kappa * e[..., 1]
            )
            s = step * (1 + SIGMA_LENGTH_REL * e[..., 2])
            dest = outcomes(
                rows,
                k.ravel(),
                s.ravel(),
                X,
                free_X,
                road,
                frac,
                target,
                tol,
                kd,
                embed,
                snap_radius,
                nominal_radius,
                SUCCESS,
                FAIL,
                np.repeat(child[:, a], M),
            )
            # At an explored state an action is offered only if its nominal arc is an edge
            # of the exploration or passes through the target region: otherwise binning its
            # outcomes to neighbouring states would let the policy take steps no plan can
            # execute.
            nominal_hit.append(nominal_hits(X, ctrl_k[a], step, checker, target, tol))
            blocked = np.repeat(~has_child[:, a] & ~nominal_hit[a], M)
            dest = np.where(blocked, FAIL, dest)
            D = dest.reshape(N, M)
            success_frac.append(np.mean(D == SUCCESS, axis=1))
            stay_frac.append(np.mean(D == child[:, a, None], axis=1))
            P_list.append(
                sparse.csr_matrix((np.full(N * M, 1.0 / M), (rows, dest)), shape=(N, N + 2))
            )

        # Outcomes of aiming: the perturbed aimed arc, run 20 % past its nominal length (the
        # insertion stops once the tip is in the region); success if it passes through the
        # target region before any invalid sample, failure otherwise.
        aim_rows = np.array(sorted(aim_seg), dtype=int)
        dest = np.full(N * M, FAIL, dtype=int)
        if aim_rows.size:
            ka = np.array([aim_seg[i].curvature(kappa) for i in aim_rows])
            sa = 1.2 * np.array([aim_seg[i].length for i in aim_rows])
            e = rng.standard_normal((aim_rows.size, M, 3))
            k = ka[:, None] * (1 + SIGMA_CURVATURE_REL * e[..., 0]) + (
                SIGMA_CURVATURE_ABS * kappa * e[..., 1]
            )
            sl = sa[:, None] * (1 + SIGMA_LENGTH_REL * e[..., 2])
            n_aim = max(2, int(math.ceil(float(sl.max()) / road.h)) + 1)
            d_aim = outcomes(
                np.repeat(aim_rows, M),
                k.ravel(),
                sl.ravel(),
                X,
                free_X,
                road,
                np.linspace(0.0, 1.0, n_aim),
                target,
                tol,
                kd,
                embed,
                snap_radius,
                nominal_radius,
                SUCCESS,
                FAIL,
                np.full(aim_rows.size * M, -1),
            )
            d_aim = np.where(d_aim == SUCCESS, SUCCESS, FAIL)
            dest[(aim_rows[:, None] * M + np.arange(M)).ravel()] = d_aim
        success_frac.append(np.mean(dest.reshape(N, M) == SUCCESS, axis=1))
        P_list.append(sparse.csr_matrix((np.full(N * M, 1.0 / M), (rows, dest)), shape=(N, N + 2)))
        AIM = A

        # ---- 5. value iteration (tie-breaking discount), then policy evaluation
        V = np.zeros(N + 2)
        V[SUCCESS] = 1.0
        for _ in range(max_sweeps):
            new = TIE_DISCOUNT * np.max([P @ V for P in P_list], axis=0)
            delta = np.max(np.abs(new - V[:N]))
            V[:N] = new
            if delta < 1e-9:
                break
        policy = np.argmax([P @ V for P in P_list], axis=0)
        P_pi = policy_matrix(P_list, policy)
        Vp = np.zeros(N + 2)
        Vp[SUCCESS] = 1.0
        for _ in range(max_sweeps):
            new = P_pi @ Vp
            delta = np.max(np.abs(new - Vp[:N]))
            Vp[:N] = new
            if delta < 1e-9:
                break
        p_start = float(Vp[0])
        info = f"{N} states, {n_tree} explored in {spent[0]} expansions"
        # ---- the most likely executable path, by dynamic programming over the tree
        # W[i]: the largest probability, over runs of nominal arcs from state i along the
        # exploration's edges, of staying on the nominal successor at every step (outcomes
        # binned to it) and then reaching the target (a nominal arc through the region, or
        # aiming). Children come after their parents, so one backward sweep solves it.
        W = np.zeros(n_tree)
        choice = np.full(n_tree, -1)
        for i in range(n_tree - 1, -1, -1):
            best, arg = 0.0, -1
            for a in range(A):
                if nominal_hit[a][i]:
                    w = success_frac[a][i]
                elif child[i, a] >= 0:
                    w = stay_frac[a][i] * W[child[i, a]]
                else:
                    continue
                if w > best:
                    best, arg = w, a
            if i in aim_seg and success_frac[AIM][i] > best:
                best, arg = success_frac[AIM][i], AIM
            W[i], choice[i] = best, arg
        return p_start, W, choice, X, child, aim_seg, nominal_hit, controls, ctrl_k, AIM, info

    # A roadmap with no executable way to the target (its only routes too tight for
    # the outcomes) is grown by another n_states states, while there is room.
    until = n_reach + 1
    while True:
        explore(until)
        p_start, W, choice, X, child, aim_seg, nominal_hit, controls, ctrl_k, AIM, info = roadmap()
        if W[0] > 0.0 or explorer.full or explorer.nearest(target) < 0 or out_of_budget():
            break
        until = explorer.n + n_reach

    if W[0] <= 0.0:
        reason, why = "no_path", ""
        if spent[1]:
            reason, why = "time_limit", f"; the wall-clock guard of {time_limit:g} s ended it"
        elif spent[0] >= max_expansions and not explorer.full:
            reason, why = "budget", f" within the budget of {max_expansions} expansions"
        return failed_plan(
            problem,
            "smr",
            reason,
            f"the roadmap ({info}) has no executable path to the target{why} "
            f"(policy success probability {p_start:.3f})",
            time.perf_counter() - t0,
            success_probability=p_start,
        )
    node = 0
    segments: list[Segment] = []
    while True:
        a = int(choice[node])
        if a == AIM:
            segments.append(aim_seg[node])
            break
        d, duty = controls[a]
        if nominal_hit[a][node]:
            pts, _ = checker.arcs(X[node][None], ctrl_k[a : a + 1], np.array([step]))
            dist = np.hypot(pts[0, :, 0] - target[0], pts[0, :, 1] - target[1])
            j = int(np.argmax(dist <= tol))  # the first sample in the region
            segments.append(Segment(step * j / (pts.shape[1] - 1), d, duty))
            break
        segments.append(Segment(step, d, duty))
        node = int(child[node, a])
    return make_plan(
        problem,
        "smr",
        merge_segments(segments),
        time.perf_counter() - t0,
        success_probability=p_start,
        message=f"policy success probability {p_start:.3f}, nominal path {W[0]:.3f} ({info})",
    )
