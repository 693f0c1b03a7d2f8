"""Stochastic Motion Roadmap (Alterovitz, Simeon and Goldberg, RSS 2007), planar.

1. States. ``n_states`` planar states (y, z, heading) in the free workspace. The
   paper samples them uniformly; at the few thousand states that fit in 0.5 s a
   uniform sample of the 3D state space leaves ~7 mm and ~0.7 rad between
   neighbours, and snapping outcomes to such neighbours made the value function
   meaningless (we measured policies of "success probability 1" whose nominal path
   ran into the obstacle). So by default the states are sampled from the reachable
   set instead: the nodes of a Voronoi-biased forward exploration from the start
   (the RRT's tree, rrt.Tree, goal bias 0.2) whose every edge is one nominal action
   of length ``step``. ``reachable_fraction`` < 1 replaces the rest by uniform samples
   (position uniform in the free workspace, heading uniform in +-max_heading).
2. Actions: an insertion of ``step`` metres with bevel direction +1 / -1 and a duty
   cycle from ``duty_cycles`` (duty 1 is one straight action): nominal signed
   curvature direction * kappa * (1 - duty).
3. Motion uncertainty: each of ``n_outcomes`` sampled outcomes of an action perturbs
   the curvature and the length with independent Gaussians,

       k = k_nominal * (1 + SIGMA_CURVATURE_REL * e1) + SIGMA_CURVATURE_ABS * kappa * e2
       s = step * (1 + SIGMA_LENGTH_REL * e3),

   SIGMA_CURVATURE_REL = 0.15 (15 % of the commanded curvature: tissue
   inhomogeneity), SIGMA_CURVATURE_ABS = 0.03 (3 % of kappa on every action: the
   residual bending of a duty-cycled or straight insertion), SIGMA_LENGTH_REL = 0.03
   (3 % of the step: insertion slip).
4. Transitions. An outcome arc (exact, geometry.arc_end, sampled every
   ``roadmap_spacing``) that comes within the tolerance of the target before any
   invalid sample is a success (absorbing). One that leaves the workspace or comes
   closer than margin + h/2 to an obstacle is a failure (absorbing). Any other outcome
   moves to the state nearest its end under the metric
   |dp|^2 + heading_weight^2 |(cos, sin) dheading|^2 (scipy cKDTree on
   (y, z, w cos theta, w sin theta)); if that state is farther than ``snap_radius``
   the outcome counts as a failure too (the roadmap knows nothing there; this keeps
   the estimate pessimistic instead of letting outcomes jump across gaps).
   Probabilities are outcome frequencies.
5. Value iteration maximises the probability of reaching the target (a discount of
   0.999 only breaks ties toward shorter plans); ``success_probability`` is the
   undiscounted probability of that policy from the start (policy evaluation).

The plan is the policy's most likely path: from the start, the nominal arc of the
policy's action, which (an edge of the exploration) ends exactly on the next state,
until a nominal arc passes within the tolerance of the target; the last arc is cut at
its sample closest to the target. Those arcs were checked at h = min(margin/4, 0.5 mm)
with clearance >= margin + h/2, as in the RRT.

Limits. The per-step spread of the outcomes (a few tenths of a millimetre and a few
hundredths of a radian over 8 mm) is small against the roadmap's spacing, so most
outcomes snap back to the nominal next state: the probability mostly counts outcome
arcs that touch an obstacle's margin, step by step, and drift accumulated over many
steps is not represented. Deterministic per seed (numpy default_rng(seed)); nothing
is cached.
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from needlesim.planning import geometry as geo
from needlesim.planning.plan import Plan, Segment, failed_plan, make_plan, merge_segments
from needlesim.planning.problem import PlanarProblem
from needlesim.planning.rrt import ArcChecker, Tree, connection_segment

SIGMA_CURVATURE_REL = 0.15
SIGMA_CURVATURE_ABS = 0.03
SIGMA_LENGTH_REL = 0.03
#: Discount used only to break ties between equally likely plans toward shorter ones.
TIE_DISCOUNT = 0.999
_DEBUG = None


def plan_smr(
    problem: PlanarProblem,
    seed: int = 0,
    *,
    n_states: int = 2000,
    step: float = 0.008,
    n_outcomes: int = 8,
    duty_cycles: tuple = (0.0, 0.5, 1.0),
    heading_weight: float = 0.01,
    snap_radius: float = 0.001,
    reachable_fraction: float = 1.0,
    max_heading: float = 0.5 * math.pi,
    roadmap_spacing: float = 0.001,
    max_sweeps: int = 2000,
) -> Plan:
    """Plan with the Stochastic Motion Roadmap (module docstring); a Plan named "smr".

    n_states: roadmap size; step: action length (m); n_outcomes: sampled outcomes per
    state and action; heading_weight: metres per radian of heading in the metric;
    snap_radius: farthest an outcome may be from its roadmap state (metric, m);
    reachable_fraction: share of states from the forward exploration (the rest
    uniform); roadmap_spacing: collision-check spacing of the outcome arcs (m).
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    kappa = problem.kappa
    target = np.asarray(problem.target, float)
    tol = problem.tolerance
    lo = np.asarray(problem.workspace_min, float)
    hi = np.asarray(problem.workspace_max, float)

    # ---- 1. states: the start, the explored reachable set, uniform samples
    checker = ArcChecker(problem)
    n_reach = max(1, int(round(reachable_fraction * n_states)))
    explorer = Tree(problem, checker, duty_cycles, (step, step), 0.5 / kappa,
                    max_fails=3, capacity=n_reach + 1)
    while not explorer.full:
        q = target if rng.random() < 0.2 else rng.uniform(lo, hi)
        i = explorer.nearest(q)
        if i < 0:
            break
        explorer.expand(i, rng)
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
    child = {}
    for j in range(1, n_tree):
        key = (int(explorer.seg[j, 1]), float(explorer.seg[j, 2]))
        child[(int(explorer.parent[j]), controls.index(key))] = j

    # ---- 3-4. outcomes and transitions
    road = ArcChecker(problem, roadmap_spacing)
    n_pts = max(2, int(math.ceil(step * (1 + 4 * SIGMA_LENGTH_REL) / road.h)) + 1)
    frac = np.linspace(0.0, 1.0, n_pts)
    M = n_outcomes
    SUCCESS, FAIL = N, N + 1
    rows = np.repeat(np.arange(N), M)
    P_list = []
    for a in range(A):
        e = rng.standard_normal((N, M, 3))
        k = ctrl_k[a] * (1 + SIGMA_CURVATURE_REL * e[..., 0]) + (
            SIGMA_CURVATURE_ABS * kappa * e[..., 1]
        )
        s = step * (1 + SIGMA_LENGTH_REL * e[..., 2])
        pts = geo.arc_end(X[:, None, None, :], k[..., None], s[..., None] * frac)
        dest = _outcomes(pts.reshape(N * M, n_pts, 3), road, target, tol, kd, embed,
                         snap_radius, SUCCESS, FAIL)
        P_list.append(
            sparse.csr_matrix((np.full(N * M, 1.0 / M), (rows, dest)), shape=(N, N + 2))
        )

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
    P_pi = _policy_matrix(P_list, policy)
    Vp = np.zeros(N + 2)
    Vp[SUCCESS] = 1.0
    for _ in range(max_sweeps):
        new = P_pi @ Vp
        delta = np.max(np.abs(new - Vp[:N]))
        Vp[:N] = new
        if delta < 1e-9:
            break
    p_start = float(Vp[0])
    if _DEBUG is not None:
        _DEBUG.update(X=X, V=V, Vp=Vp, policy=policy)
    info = f"{N} states, {n_tree} explored"
    if p_start <= 0.0:
        return failed_plan(
            problem, "smr", "no_path", f"the roadmap ({info}) has no path to the target",
            time.perf_counter() - t0, success_probability=0.0,
        )

    # ---- the most likely path: nominal arcs along the policy, from the true state
    node, state = 0, X[0]
    segments: list[Segment] = []
    e_follow = rng.standard_normal((A, 4 * M, 3))
    for _ in range(N):
        pts, ok = checker.arcs(np.repeat(state[None], A, 0), ctrl_k, np.full(A, step))
        valid = _point_valid(checker, pts)
        valid[:, 0] = True
        dist = np.hypot(pts[..., 0] - target[0], pts[..., 1] - target[1])
        reach = np.where(np.cumprod(valid, axis=1).astype(bool) & (dist <= tol), dist, np.inf)
        if node >= 0 and np.isfinite(reach[policy[node]]).any():
            reach = reach[policy[node] : policy[node] + 1]
            offset = int(policy[node])
        else:
            offset = 0
        last = None
        if np.isfinite(reach).any():
            a, j = np.unravel_index(int(np.argmin(reach)), reach.shape)
            d, duty = controls[a + offset]
            if j > 0:
                last = Segment(step * j / (pts.shape[1] - 1), d, duty)
        elif float(problem.target_distance(state)) <= 2 * step:
            # Terminal step: the true state is up to snap_radius off the roadmap state
            # whose value said "reached", so steer the last arc exactly at the target.
            last = connection_segment(state, target, kappa, checker)
        if last is not None:
            segments.append(last)
            return make_plan(
                problem, "smr", merge_segments(segments), time.perf_counter() - t0,
                success_probability=p_start,
                message=f"policy success probability {p_start:.3f} ({info})",
            )
        # The policy at the true state: the action of highest expected value over
        # sampled outcomes binned as in the roadmap (ties: the nearest state's action).
        q = np.mean(V[_outcomes(
            _perturbed(state, ctrl_k, kappa, step, e_follow, frac).reshape(-1, n_pts, 3),
            road, target, tol, kd, embed, snap_radius, SUCCESS, FAIL,
        )].reshape(A, -1), axis=1)
        if node >= 0:
            q[policy[node]] += 1e-9
        q[~ok] = -np.inf
        a = int(np.argmax(q))
        if not q[a] > 0:
            break
        d, duty = controls[a]
        segments.append(Segment(step, d, duty))
        if _DEBUG is not None:
            _DEBUG.setdefault("trace", []).append((node, a, float(V[node]) if node >= 0 else None, float(np.min(dist))))
        # The next roadmap state as the transitions define it: the nearest one.
        state = pts[a, -1]
        dd, nn = kd.query(embed(state[None]))
        node = int(nn[0]) if dd[0] <= snap_radius else -1
    if _DEBUG is not None:
        _DEBUG.update(segments=segments)
    return failed_plan(
        problem, "smr", "no_path",
        f"the policy's most likely path is blocked after {len(segments)} steps "
        f"(success probability {p_start:.3f}, {info})",
        time.perf_counter() - t0, success_probability=p_start,
    )


def _perturbed(state, ctrl_k, kappa, step, e, frac):
    """Samples (A, M, P, 3) of the outcome arcs of every action from one state."""
    k = ctrl_k[:, None] * (1 + SIGMA_CURVATURE_REL * e[..., 0]) + (
        SIGMA_CURVATURE_ABS * kappa * e[..., 1]
    )
    s = step * (1 + SIGMA_LENGTH_REL * e[..., 2])
    return geo.arc_end(np.asarray(state)[None, None, None, :], k[..., None], s[..., None] * frac)


def _outcomes(flat, road, target, tol, kd, embed, snap_radius, SUCCESS, FAIL):
    """Destination of each outcome arc (B, P, 3): SUCCESS, FAIL or a state index."""
    n = flat.shape[1]
    valid = _point_valid(road, flat)
    valid[:, 0] = True
    bad = ~valid
    hit = np.hypot(flat[..., 0] - target[0], flat[..., 1] - target[1]) <= tol
    first_hit = np.where(hit.any(axis=1), hit.argmax(axis=1), n)
    first_bad = np.where(bad.any(axis=1), bad.argmax(axis=1), n)
    dest = np.full(flat.shape[0], FAIL, dtype=int)
    dest[first_hit < first_bad] = SUCCESS
    rest = (first_hit >= first_bad) & (first_bad == n)
    if rest.any():
        dist, nearest = kd.query(embed(flat[rest, -1, :]))
        dest[rest] = np.where(dist <= snap_radius, nearest, FAIL)
    return dest


def _point_valid(checker: ArcChecker, pts: np.ndarray) -> np.ndarray:
    """(B, n, 3) -> (B, n) whether each point is inside the shrunk workspace and clear."""
    q = pts[..., :2]
    ok = np.all((q >= checker.lo) & (q <= checker.hi), axis=-1)
    if checker.problem.obstacles:
        ok &= checker.problem.clearance(q) >= checker.guard
    return ok


def _policy_matrix(P_list, policy) -> sparse.csr_matrix:
    """The transition matrix of a policy: row i is row i of P_policy[i]."""
    M = None
    for a, P in enumerate(P_list):
        part = sparse.diags((policy == a).astype(float)) @ P
        M = part if M is None else M + part
    return M.tocsr()
