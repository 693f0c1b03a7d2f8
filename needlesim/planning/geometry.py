"""Planar geometry of the planners: exact arcs, sampled paths, signed distances.

Plane coordinates are (y, z) in the insertion plane x = 0; a planar state is
(y, z, heading) with the heading theta measured from +z toward +y (rad):

    dy/ds = sin(theta),   dz/ds = cos(theta),   dtheta/ds = k

for an arc of signed curvature k (1/m); k > 0 turns from +z toward +y. Arcs are
extended in closed form (never by small integration steps):

    theta(s) = theta0 + k s
    y(s) = y0 + s * sinc(k s / 2) * sin(theta0 + k s / 2)
    z(s) = z0 + s * sinc(k s / 2) * cos(theta0 + k s / 2)

(the chord of length 2 sin(k s / 2) / k along the mean heading), with
sinc(u) = sin(u)/u, which is smooth through k = 0 (a straight line).

Clearance of a path is computed on points sampled along it at arc-length spacing
h. Signed distance to an obstacle is 1-Lipschitz and the straight-line distance
between two points of a path is at most the arc length between them, so the true
minimum clearance of the continuous path is at least the sampled minimum minus
h/2 (:func:`clearance_bound`). The planners sample at h <= margin/4 and demand a
sampled clearance >= margin + h/2, which guarantees the continuous path keeps the
margin. The same argument bounds how far a path can bulge out of the (convex)
workspace box between two samples inside it: by the arc's sagitta k h^2 / 8
(:func:`sagitta`); the planners shrink the box by that much.

Everything is vectorised with numpy; arrays of states have shape (..., 3).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

#: Default arc-length spacing of sampled paths when the margin gives no scale (m).
DEFAULT_SPACING = 5e-4


def _sinc(u: np.ndarray) -> np.ndarray:
    """sin(u)/u, 1 at u = 0 (numpy's sinc is sin(pi x)/(pi x))."""
    return np.sinc(np.asarray(u, dtype=float) / np.pi)


def arc_end(state, curvature, s) -> np.ndarray:
    """State after an exact arc: (y, z, heading) advanced by arc length s (m).

    state (..., 3), curvature (1/m) and s broadcastable against state[..., 0].
    Returns (..., 3); the heading is not wrapped, so it stays continuous along a path.
    """
    state = np.asarray(state, dtype=float)
    k = np.asarray(curvature, dtype=float)
    s = np.asarray(s, dtype=float)
    y0, z0, th0 = state[..., 0], state[..., 1], state[..., 2]
    half = 0.5 * k * s
    chord = s * _sinc(half)
    mid = th0 + half
    return np.stack([y0 + chord * np.sin(mid), z0 + chord * np.cos(mid), th0 + 2.0 * half], axis=-1)


def arc_points(state, curvature, s, n: int) -> np.ndarray:
    """n >= 2 states equally spaced in arc length on one arc, both ends included.

    state (B, 3), curvature (B,), s (B,) -> (B, n, 3).
    """
    state = np.atleast_2d(np.asarray(state, dtype=float))
    frac = np.linspace(0.0, 1.0, int(n))
    k = np.asarray(curvature, dtype=float).reshape(-1, 1)
    s = np.asarray(s, dtype=float).reshape(-1, 1) * frac
    return arc_end(state[:, None, :], k, s)


def segment_curvature(direction, duty_cycle, kappa) -> np.ndarray:
    """Signed curvature direction * kappa * (1 - duty_cycle) (1/m)."""
    return np.asarray(direction, float) * float(kappa) * (1.0 - np.asarray(duty_cycle, float))


def _segment_tuple(seg) -> tuple[float, float, float]:
    if hasattr(seg, "length"):
        return float(seg.length), float(seg.direction), float(seg.duty_cycle)
    length, direction, duty = seg
    return float(length), float(direction), float(duty)


def sample_path(start, segments: Iterable, kappa: float, ds: float) -> np.ndarray:
    """Sample the path of a plan: (M, 3) states (y, z, heading), start included.

    segments: Segment objects or (length, direction, duty_cycle) tuples. Each segment
    is cut into ceil(length / ds) equal pieces (spacing <= ds) and its end state is
    exactly arc_end of its start; consecutive segments share their junction row once.
    """
    if ds <= 0:
        raise ValueError(f"ds {ds}; allowed: > 0")
    state = np.asarray(start, dtype=float).reshape(3)
    rows = [state[None, :]]
    for seg in segments:
        length, direction, duty = _segment_tuple(seg)
        if length <= 0:
            continue
        n = max(1, int(np.ceil(length / ds - 1e-9)))
        k = float(segment_curvature(direction, duty, kappa))
        pts = arc_points(state, np.array([k]), np.array([length]), n + 1)[0]
        rows.append(pts[1:])
        state = pts[-1]
    return np.concatenate(rows, axis=0)


def path_end(start, segments: Iterable, kappa: float) -> np.ndarray:
    """The end state (3,) of a sequence of segments, exact."""
    state = np.asarray(start, dtype=float).reshape(3)
    for seg in segments:
        length, direction, duty = _segment_tuple(seg)
        state = arc_end(state, segment_curvature(direction, duty, kappa), length)
    return state


# ---------------------------------------------------------------- signed distances
def circle_distance(points, centers, radii) -> np.ndarray:
    """Signed distance (m) from points (..., 2) to circles: (..., K), negative inside.

    centers (K, 2), radii (K,).
    """
    p = np.asarray(points, dtype=float)
    c = np.asarray(centers, dtype=float).reshape(-1, 2)
    r = np.asarray(radii, dtype=float).reshape(-1)
    dy = p[..., 0, None] - c[:, 0]
    dz = p[..., 1, None] - c[:, 1]
    return np.sqrt(dy * dy + dz * dz) - r


def rect_distance(points, mins, maxs) -> np.ndarray:
    """Signed distance (m) from points (..., 2) to axis-aligned rects: (..., K).

    mins, maxs (K, 2) corners. Exact Euclidean distance outside, minus the distance to
    the nearest side inside.
    """
    p = np.asarray(points, dtype=float)
    lo = np.asarray(mins, dtype=float).reshape(-1, 2)
    hi = np.asarray(maxs, dtype=float).reshape(-1, 2)
    center, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    qy = np.abs(p[..., 0, None] - center[:, 0]) - half[:, 0]
    qz = np.abs(p[..., 1, None] - center[:, 1]) - half[:, 1]
    oy, oz = np.maximum(qy, 0.0), np.maximum(qz, 0.0)
    return np.sqrt(oy * oy + oz * oz) + np.minimum(np.maximum(qy, qz), 0.0)


def clearance_bound(spacing: float) -> float:
    """How much the continuous path's clearance can be below the sampled minimum (m)."""
    return 0.5 * float(spacing)


def sagitta(kappa: float, spacing: float) -> float:
    """Largest distance (m) of an arc of curvature <= kappa from its chord of length spacing."""
    return float(kappa) * float(spacing) ** 2 / 8.0


def planning_spacing(margin: float) -> float:
    """Sampling spacing the planners use for collision checks: min(margin/4, 0.5 mm)."""
    return min(margin / 4.0, DEFAULT_SPACING) if margin > 0 else DEFAULT_SPACING / 4.0


def wrap_angle(a) -> np.ndarray:
    """Angle(s) wrapped to (-pi, pi] (:func:`needlesim.kinematics.wrap`)."""
    from needlesim.kinematics import wrap

    return wrap(a)


def as_points(points: Sequence | np.ndarray) -> np.ndarray:
    """(..., >=2) array of plane points (y, z, ...) -> its (..., 2) view."""
    return np.asarray(points, dtype=float)[..., :2]
