"""Stochastic Motion Roadmap (Alterovitz, Simeon and Goldberg, RSS 2007), planar.

1. Roadmap: ``n_states`` states (y, z, heading) sampled uniformly in the free
   workspace (clearance >= margin) with headings in [-max_heading, max_heading], plus
   the start as state 0.
2. Actions: an insertion of ``step`` metres with a bevel direction +1 / -1 and a duty
   cycle from ``duty_cycles`` (duty 1 is a single straight action), nominal signed
   curvature direction * kappa * (1 - duty).
3. Motion uncertainty: each of ``n_outcomes`` sampled outcomes of an action perturbs
   the curvature and the length with independent Gaussians,

       k = k_nominal * (1 + SIGMA_CURVATURE_REL * e1) + SIGMA_CURVATURE_ABS * kappa * e2
       s = step * (1 + SIGMA_LENGTH_REL * e3),

   SIGMA_CURVATURE_REL = 0.15 (15 % of the commanded curvature: tissue
   inhomogeneity), SIGMA_CURVATURE_ABS = 0.03 (3 % of kappa on every action, the
   residual bending of a duty-cycled or straight insertion) and SIGMA_LENGTH_REL =
   0.03 (3 % of the step: insertion slip).
4. Transitions: an outcome arc (exact, geometry.arc_end) sampled every ~1 mm that
   comes within the tolerance of the target is a success (absorbing); one that
   leaves the workspace or comes closer than margin + h/2 to an obstacle is a failure
   (absorbing; that guard keeps the continuous arc outside the margin, see geometry);
   any other outcome moves to the roadmap state nearest its end under the weighted
   metric |dp|^2 + heading_weight^2 |(cos, sin) dheading|^2 (a scipy cKDTree on
   (y, z, w cos theta, w sin theta)). Probabilities are the outcome frequencies.
5. Value iteration maximises the probability of success (discount 0.999 only to
   break ties toward shorter plans); the reported ``success_probability`` is the
   undiscounted probability of that policy from the start state (policy evaluation).

The plan returned is the policy's most likely path: from the start, the nominal
(unperturbed) arc of the action the policy gives the roadmap state nearest the
current state, repeated until an arc passes within the tolerance of the target (the
last arc is cut at its sample closest to the target). Those nominal arcs are checked
at spacing h = min(margin/4, 0.5 mm) with clearance >= margin + h/2, like the RRT's.
Deterministic per seed (numpy default_rng(seed)); nothing is cached.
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
from needlesim.planning.rrt import ArcChecker

SIGMA_CURVATURE_REL = 0.15
SIGMA_CURVATURE_ABS = 0.03
SIGMA_LENGTH_REL = 0.03
#: Discount used only to break ties between equally likely plans toward shorter ones.
TIE_DISCOUNT = 0.999


def plan_smr(
    problem: PlanarProblem,
    seed: int = 0,
    *,
    n_states: int = 2000,
    step: float = 0.008,
    n_outcomes: int = 8,
    duty_cycles: tuple = (0.0, 0.5, 1.0),
    heading_weight: float = 0.01,
    max_heading: float = 0.5 * math.pi,
    roadmap_spacing: float = 0.001,
    max_sweeps: int = 2000,
) -> Plan:
    """Plan with the Stochastic Motion Roadmap (module docstring); a Plan named "smr".

    n_states: roadmap size; step: action length (m); n_outcomes: sampled outcomes per
    state and action; heading_weight: metres per radian of heading in the metric;
    roadmap_spacing: collision-check spacing of the outcome arcs (m).
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    kappa = problem.kappa
    target = np.asarray(problem.target, float)
    tol = problem.tolerance

    # ---- 1. states
    lo = np.asarray(problem.workspace_min, float)
    hi = np.asarray(problem.workspace_max, float)
    pos = np.empty((0, 2))
    while pos.shape[0] < n_states:
        cand = rng.uniform(lo, hi, size=(2 * n_states, 2))
        cand = cand[problem.clearance(cand) >= problem.margin]
        pos = np.concatenate([pos, cand])
    pos = pos[:n_states]
    heading = rng.uniform(-max_heading, max_heading, size=n_states)
    X = np.concatenate([np.asarray(problem.start, float)[None], np.column_stack([pos, heading])])
    N = X.shape[0]
    w = float(heading_weight)

    def embed(S):
        return np.column_stack([S[..., 0], S[..., 1], w * np.cos(S[..., 2]), w * np.sin(S[..., 2])])

    tree = cKDTree(embed(X))

    # ---- 2. actions
    controls = []
    for d in duty_cycles:
        d = float(d)
        controls += [(1, d)] if d >= 1.0 else [(1, d), (-1, d)]
    A = len(controls)
    ctrl_k = np.array([geo.segment_curvature(c[0], c[1], kappa) for c in controls])

    # ---- 3-4. outcomes and transitions
    road = ArcChecker(problem, roadmap_spacing)
    n_pts = max(2, int(math.ceil(step * (1 + 4 * SIGMA_LENGTH_REL) / road.h)) + 1)
    frac = np.linspace(0.0, 1.0, n_pts)
    M = n_outcomes
    SUCCESS, FAIL = N, N + 1
    P_list = []
    for a in range(A):
        e = rng.standard_normal((N, M, 3))
        k = ctrl_k[a] * (1 + SIGMA_CURVATURE_REL * e[..., 0]) + SIGMA_CURVATURE_ABS * kappa * e[..., 1]
        s = step * (1 + SIGMA_LENGTH_REL * e[..., 2])
        pts = geo.arc_end(X[:, None, None, :], k[..., None], s[..., None] * frac)  # (N, M, P, 3)
        flat = pts.reshape(N * M, n_pts, 3)
        ok = road.valid_points(flat)
        dist = np.hypot(flat[:, :, 0] - target[0], flat[:, :, 1] - target[1])
        # Success if the arc reaches the target region before any invalid point: the
        # needle stops there. Checked per sample in order along the arc.
        hit = dist <= tol
        first_hit = np.where(hit.any(axis=1), hit.argmax(axis=1), n_pts)
        bad = ~_point_valid(road, flat)
        bad[:, 0] = False
        first_bad = np.where(bad.any(axis=1), bad.argmax(axis=1), n_pts)
        success = first_hit < first_bad
        fail = ~success & ~ok
        dest = np.full(N * M, -1, dtype=int)
        dest[success] = SUCCESS
        dest[fail] = FAIL
        rest = dest < 0
        if rest.any():
            _, nearest = tree.query(embed(flat[rest, -1, :]))
            dest[rest] = nearest
        rows = np.repeat(np.arange(N), M)
        P_list.append(
            sparse.csr_matrix((np.full(N * M, 1.0 / M), (rows, dest)), shape=(N, N + 2))
        )

    # ---- 5. value iteration (with a tie-breaking discount), then policy evaluation
    V = np.zeros(N + 2)
    V[SUCCESS] = 1.0
    for _ in range(max_sweeps):
        Q = np.stack([P @ V for P in P_list])  # (A, N)
        new = TIE_DISCOUNT * Q.max(axis=0)
        delta = np.max(np.abs(new - V[:N]))
        V[:N] = new
        if delta < 1e-7:
            break
    Q = np.stack([P @ V for P in P_list])
    policy = np.argmax(Q, axis=0)
    P_pi = sparse.vstack([P_list[policy[i]][i] for i in range(1)])  # placeholder, replaced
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
    if p_start <= 0.0:
        return failed_plan(
            problem, "smr", "no_path",
            f"the roadmap ({N} states) has no path to the target", time.perf_counter() - t0,
            success_probability=0.0,
        )

    # ---- the policy's most likely path, by nominal arcs
    checker = ArcChecker(problem)
    state = np.asarray(problem.start, float)
    node = 0
    segments: list[Segment] = []
    lo_len = geo.planning_spacing(problem.margin)
    max_steps = int(4 * np.hypot(*(hi - lo)) / step) + 1
    for _ in range(max_steps):
        a = int(policy[node])
        d, duty = controls[a]
        pts, ok = checker.arcs(state[None], np.array([ctrl_k[a]]), np.array([step]))
        pts = pts[0]
        dist = np.hypot(pts[:, 0] - target[0], pts[:, 1] - target[1])
        bad = ~_point_valid(checker, pts[None])[0]
        bad[0] = False
        first_bad = int(bad.argmax()) if bad.any() else pts.shape[0]
        hits = np.flatnonzero(dist[:first_bad] <= tol)
        if hits.size:
            # Stop where the arc is closest to the target inside the valid part.
            j = int(np.argmin(np.where(dist[:first_bad] <= tol, dist[:first_bad], np.inf)))
            if j > 0:
                segments.append(Segment(step * j / (pts.shape[0] - 1), d, duty))
            return make_plan(
                problem, "smr", merge_segments(segments), time.perf_counter() - t0,
                success_probability=p_start,
                message=f"policy success probability {p_start:.3f} ({N} states)",
            )
        if not ok[0]:
            break
        segments.append(Segment(step, d, duty))
        state = pts[-1]
        if step < lo_len:
            break
        _, node = tree.query(embed(state[None]))
        node = int(node[0])
    return failed_plan(
        problem, "smr", "no_path",
        f"the policy's nominal path fails after {len(segments)} steps although its success "
        f"probability in the roadmap is {p_start:.3f}",
        time.perf_counter() - t0, success_probability=p_start,
    )


def _point_valid(checker: ArcChecker, pts: np.ndarray) -> np.ndarray:
    """(B, n, 3) -> (B, n) whether each point is inside the shrunk workspace and clear."""
    q = pts[..., :2]
    ok = np.all((q >= checker.lo) & (q <= checker.hi), axis=-1)
    if checker.problem.obstacles:
        ok &= checker.problem.clearance(q) >= checker.guard
    return ok


def _policy_matrix(P_list, policy) -> sparse.csr_matrix:
    """Rows of P_a chosen by the policy, one per state."""
    N = policy.size
    out = P_list[0].tolil(copy=True) if False else None  # noqa: F841 (readability below)
    rows = []
    for a, P in enumerate(P_list):
        mask = sparse.diags((policy == a).astype(float))
        rows.append(mask @ P)
    M = rows[0]
    for R in rows[1:]:
        M = M + R
    return M.tocsr()[:N]
