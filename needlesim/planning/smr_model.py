"""The Stochastic Motion Roadmap's transition model (:mod:`needlesim.planning.smr`): where
each outcome arc of an action ends (success, failure or a roadmap state), which nominal
arcs reach the target, and a policy's transition matrix."""

from __future__ import annotations

import numpy as np
from scipy import sparse

from needlesim.planning import geometry as geo


def outcomes(
    rows,
    k,
    s,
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
    nominal,
):
    """Destination of each outcome arc: SUCCESS, FAIL or a state index.

    Outcome b is the arc of curvature k[b] and length s[b] from state X[rows[b]].
    Its samples (at fractions frac of s) are made and checked only where needed: near
    an obstacle or the workspace edge (s beyond the state's free radius) or the
    target. nominal (B,): the state the action's nominal arc ends on (-1 if none); an
    outcome within nominal_radius of it is binned there, any other to its nearest state
    if that is within snap_radius, else to FAIL.
    """
    B, n = rows.size, frac.size
    ends = geo.arc_end(X[rows], k, s)
    first_hit = np.full(B, n)
    first_bad = np.full(B, n)
    start_to_target = np.hypot(X[rows, 0] - target[0], X[rows, 1] - target[1])
    need = (free_X[rows] < s) | (start_to_target <= s + tol)
    if need.any():
        idx = rows[need]
        pts = geo.arc_end(X[idx][:, None, :], k[need, None], s[need, None] * frac)
        valid = road.point_valid(pts, s[need], free_X[idx])
        valid[:, 0] = True
        hit = np.hypot(pts[..., 0] - target[0], pts[..., 1] - target[1]) <= tol
        first_hit[need] = np.where(hit.any(axis=1), hit.argmax(axis=1), n)
        first_bad[need] = np.where(valid.all(axis=1), n, (~valid).argmax(axis=1))
    dest = np.full(B, FAIL, dtype=int)
    dest[first_hit < first_bad] = SUCCESS
    rest = (first_hit >= first_bad) & (first_bad == n)
    if rest.any():
        e = embed(ends[rest])
        dist, nearest = kd.query(e)
        nom = nominal[rest]
        has = nom >= 0
        d_nom = np.full(nom.shape, np.inf)
        d_nom[has] = np.linalg.norm(e[has] - embed(X[nom[has]]), axis=1)
        use_nom = d_nom <= nominal_radius
        dest[rest] = np.where(use_nom, nom, np.where(dist <= snap_radius, nearest, FAIL))
    return dest


def nominal_hits(X, k, step, checker, target, tol) -> np.ndarray:
    """(N,) whether the nominal arc (curvature k, length step) from each state passes
    within tol of the target before any invalid sample."""
    out = np.zeros(X.shape[0], dtype=bool)
    near = np.flatnonzero(np.hypot(X[:, 0] - target[0], X[:, 1] - target[1]) <= step + tol)
    if near.size:
        pts, _ = checker.arcs(X[near], np.full(near.size, k), np.full(near.size, step))
        valid = checker.point_valid(pts, np.full(near.size, step))
        valid[:, 0] = True
        inside = np.cumprod(valid, axis=1).astype(bool)
        hit = np.hypot(pts[..., 0] - target[0], pts[..., 1] - target[1]) <= tol
        out[near] = np.any(inside & hit, axis=1)
    return out


def policy_matrix(P_list, policy) -> sparse.csr_matrix:
    """The transition matrix of a policy: row i is row i of P_policy[i]."""
    M = None
    for a, P in enumerate(P_list):
        part = sparse.diags((policy == a).astype(float)) @ P
        M = part if M is None else M + part
    return M.tocsr()
