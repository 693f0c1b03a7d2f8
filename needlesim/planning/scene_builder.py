"""Between planar problems and MuJoCo scenes: MJCF for a problem, and plane sections.

:func:`mjcf_from_problem` writes a scene with the conventions of ``models/`` (read by
``needlesim.scene.Scene``): it includes ``models/needle.xml`` and
``models/common/scene_defaults.xml`` by absolute path, one tissue layer
``tissue_planar`` spanning the workspace in y and z (and ``thickness`` either side of
the plane in x) with the curvature in its geom user data, one geom
``obstacle_<name>`` per obstacle (a circle is a cylinder normal to the plane, its
axis along world x; a rect is a box), the site ``target`` with the tolerance in its
user data, and the imaging cameras ``imaging_yz``, ``imaging_xz`` and ``overview``.

:func:`section_geom` is the other way: the cross-section of one MuJoCo geom with the
plane x = 0, from MuJoCo's own geom_type / geom_xpos / geom_xmat / geom_size:

- sphere: the circle of radius sqrt(r^2 - x^2) (exact);
- cylinder or capsule with its axis along world x: a circle (exact; a capsule cut
  through its cap gives the cap's smaller circle); along world y or z: the
  rectangle (exact for a cylinder, the bounding box of the stadium for a capsule);
- box aligned with the world axes (any signed permutation of them): the rectangle
  (exact);
- ellipsoid, any orientation: the section is an ellipse, computed exactly, returned
  as a circle if it is one and otherwise as its bounding rectangle (conservative);
- a box in any other orientation: the bounding rectangle of its section polygon,
  from the edges crossing the plane (conservative);
- a capsule in any other orientation: the exact bounding rectangle of its section
  (a union of discs along the axis); a cylinder: that of the capsule with the same
  radius and half-length, which contains it (conservative, loose by up to r along
  the axis);
- a mesh: its bounding box (geom_aabb) treated as a box as above (conservative).

"Conservative" means the returned shape contains the true section, so a plan that
clears it clears the geom. Planes, height fields and SDF geoms raise ModelError.
"""

from __future__ import annotations

import math
from xml.sax.saxutils import quoteattr

import mujoco
import numpy as np

from needlesim.errors import ModelError
from needlesim.planning.problem import Circle, PlanarProblem, Rect
from needlesim.scene import MODELS_DIR, OBSTACLE_PREFIX, TARGET_SITE, TISSUE_PREFIX

#: |cos| above 1 - AXIS_TOL counts as parallel, below AXIS_TOL as perpendicular.
AXIS_TOL = 1e-9

_G = mujoco.mjtGeom


# ---------------------------------------------------------------------- sections
def section_geom(gtype: int, pos, xmat, size, aabb=None, name: str = ""):
    """Cross-section of one geom with the plane x = 0: Circle, Rect or None (no section).

    gtype: mujoco.mjtGeom value; pos (3,) geom_xpos; xmat (9,) or (3, 3) geom_xmat
    (row-major rotation, columns are the geom's axes in world); size (3,) geom_size;
    aabb (6,) geom_aabb (local centre, half sizes), used for meshes only.
    """
    c = np.asarray(pos, dtype=float).reshape(3)
    R = np.asarray(xmat, dtype=float).reshape(3, 3)
    size = np.asarray(size, dtype=float).reshape(-1)
    gtype = int(gtype)
    if gtype == _G.mjGEOM_SPHERE:
        r = size[0]
        if abs(c[0]) >= r:
            return None
        return Circle((c[1], c[2]), math.sqrt(r * r - c[0] * c[0]), name)
    if gtype == _G.mjGEOM_ELLIPSOID:
        return _section_ellipsoid(c, R, size[:3], name)
    if gtype in (_G.mjGEOM_CYLINDER, _G.mjGEOM_CAPSULE):
        return _section_round(gtype == _G.mjGEOM_CAPSULE, c, R, size[0], size[1], name)
    if gtype == _G.mjGEOM_BOX:
        return _section_box(c, R, size[:3], name)
    if gtype == _G.mjGEOM_MESH and aabb is not None:
        aabb = np.asarray(aabb, dtype=float).reshape(6)
        return _section_box(c + R @ aabb[:3], R, aabb[3:], name)
    raise ModelError(
        f"obstacle geom type {mujoco.mjtGeom(gtype).name} has no planar section; allowed: "
        "sphere, capsule, cylinder, box, ellipsoid, mesh",
        field=OBSTACLE_PREFIX + name if name else None,
    )


def _section_ellipsoid(c, R, a, name):
    # Points p with (p - c)^T M (p - c) <= 1, M = R diag(1/a^2) R^T. In the plane
    # p = (0, y, z): w = (y - cy, z - cz), quadratic in w, complete the square.
    M = R @ np.diag(1.0 / a**2) @ R.T
    mxx, mxw, Mw = M[0, 0], M[0, 1:], M[1:, 1:]
    cx = -c[0]  # x of the plane relative to the centre
    Minv = np.linalg.inv(Mw)
    w0 = -cx * (Minv @ mxw)
    rhs = 1.0 - mxx * cx * cx + cx * cx * float(mxw @ Minv @ mxw)
    if rhs <= 0:
        return None
    center = (c[1] + w0[0], c[2] + w0[1])
    lam = np.linalg.eigvalsh(Mw)
    if abs(lam[1] - lam[0]) <= 1e-12 * lam[1]:
        return Circle(center, math.sqrt(rhs / lam[0]), name)
    half = np.sqrt(rhs * np.diag(Minv))
    return Rect(
        (center[0] - half[0], center[1] - half[1]), (center[0] + half[0], center[1] + half[1]), name
    )


def _section_round(capsule, c, R, r, h, name):
    a = R[:, 2]  # the geom's axis in world
    if abs(a[0]) > 1.0 - AXIS_TOL:
        # Axis normal to the plane: centre where the axis crosses x = 0.
        t = -c[0] / a[0]
        reach = abs(t)
        center = (c[1] + t * a[1], c[2] + t * a[2])
        if reach <= h:
            return Circle(center, r, name)
        if capsule and reach < h + r:
            d = reach - h
            return Circle(center, math.sqrt(r * r - d * d), name)
        return None
    if abs(a[0]) < AXIS_TOL and max(abs(a[1]), abs(a[2])) > 1.0 - AXIS_TOL:
        # Axis in a plane x = const, along world y or z.
        if abs(c[0]) >= r:
            return None
        rho = math.sqrt(r * r - c[0] * c[0])
        along = h + (rho if capsule else 0.0)
        half = (along, rho) if abs(a[1]) > abs(a[2]) else (rho, along)
        return Rect((c[1] - half[0], c[2] - half[1]), (c[1] + half[0], c[2] + half[1]), name)
    # General orientation: a capsule's section is the union, over the axis points q with
    # |q_x| <= r, of the discs of radius sqrt(r^2 - q_x^2) about q's projection; its
    # bounding box is exact (below). A cylinder lies inside the capsule of the same r, h.
    return _capsule_bbox(c - h * a, c + h * a, r, name)


def _capsule_bbox(p0, p1, r, name):
    """Bounding box of the section of the capsule around segment p0-p1 (radius r) by x = 0.

    Per side, the largest of s * (p0_j + d_j t) + sqrt(r^2 - (p0_x + d_x t)^2) over t in
    [0, 1] with |x| <= r: a concave function, maximal at its stationary point
    u = x = sign(d_x) r b / sqrt(b^2 + d_x^2) (b = s d_j) if that is inside, else at an end.
    """
    d = p1 - p0
    x0, dx = p0[0], d[0]
    if abs(dx) > 0:
        t_lo, t_hi = sorted(((-r - x0) / dx, (r - x0) / dx))
        t_lo, t_hi = max(t_lo, 0.0), min(t_hi, 1.0)
    else:
        t_lo, t_hi = (0.0, 1.0) if abs(x0) < r else (1.0, 0.0)
    if t_lo > t_hi:
        return None
    bounds = []
    for j in (1, 2):
        for s in (1.0, -1.0):
            b = s * d[j]
            ts = [t_lo, t_hi]
            if abs(dx) > 0 and (b != 0 or dx != 0):
                u = math.copysign(1.0, dx) * r * b / math.hypot(b, dx)
                t = (u - x0) / dx
                if t_lo <= t <= t_hi:
                    ts.append(t)
            best = max(
                s * (p0[j] + d[j] * t) + math.sqrt(max(r * r - (x0 + dx * t) ** 2, 0.0)) for t in ts
            )
            bounds.append(s * best)
    (yhi, ylo), (zhi, zlo) = bounds[:2], bounds[2:]
    if not (ylo < yhi and zlo < zhi):
        return None
    return Rect((ylo, zlo), (yhi, zhi), name)


def _section_box(c, R, half, name):
    absR = np.abs(R)
    aligned = np.all((absR < AXIS_TOL) | (absR > 1.0 - AXIS_TOL))
    if aligned:
        hw = absR @ half  # half extents along the world axes
        if abs(c[0]) >= hw[0]:
            return None
        return Rect((c[1] - hw[1], c[2] - hw[2]), (c[1] + hw[1], c[2] + hw[2]), name)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    verts = c + (signs * half) @ R.T
    pts = [v for v in verts if v[0] == 0.0]
    for i in range(8):
        for j in range(i + 1, 8):
            if np.sum(signs[i] != signs[j]) != 1:
                continue
            xi, xj = verts[i][0], verts[j][0]
            if xi * xj < 0:
                t = xi / (xi - xj)
                pts.append(verts[i] + t * (verts[j] - verts[i]))
    if not pts:
        return None
    pts = np.array(pts)
    return Rect(tuple(pts[:, 1:].min(axis=0)), tuple(pts[:, 1:].max(axis=0)), name)


def _named_geoms(model, prefix):
    out = []
    for g in range(model.ngeom):
        n = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if n.startswith(prefix):
            out.append((g, n[len(prefix) :]))
    return out


def _section_of(model, data, g, name):
    return section_geom(
        model.geom_type[g],
        data.geom_xpos[g],
        data.geom_xmat[g],
        model.geom_size[g],
        model.geom_aabb[g],
        name,
    )


def problem_from_scene(model, data, start, target=None, tolerance: float | None = None,
                       margin: float = 0.002, kappa: float | None = None,
                       workspace=None) -> PlanarProblem:  # fmt: skip
    """The cross-sections of a MuJoCo scene's obstacles with the plane x = 0.

    model, data: a compiled scene after mj_forward (geom_xpos / geom_xmat are read).
    Obstacles are the geoms named ``obstacle_<name>`` (as needlesim.scene reads them),
    sectioned from MuJoCo's own geom_type, geom_xpos, geom_xmat and geom_size
    (:func:`needlesim.planning.scene_builder.section_geom` documents every case).
    start: (y, z, heading). target, tolerance: default to the scene's ``target`` site
    (its y, z and site user[0]). kappa: defaults to the curvature of the tissue layer
    holding the start (geom user[0] of the ``tissue_*`` geoms). workspace:
    ((ymin, zmin), (ymax, zmax)); defaults to the bounding box of the tissue layers'
    cross-sections. Raises ModelError for what the scene cannot supply.
    """
    obstacles = []
    for g, name in _named_geoms(model, OBSTACLE_PREFIX):
        s = _section_of(model, data, g, name)
        if s is not None:
            obstacles.append(s)

    start = tuple(float(v) for v in start)
    if len(start) != 3:
        raise ModelError(f"got start {start}; allowed: (y, z, heading)", field="start")
    layers = []
    for g, name in _named_geoms(model, TISSUE_PREFIX):
        s = _section_of(model, data, g, name)
        if s is not None:
            k = float(model.geom_user[g, 0]) if model.nuser_geom >= 1 else float("nan")
            layers.append((s, k))
    if workspace is None:
        if not layers:
            raise ModelError(
                "no tissue layer crosses the plane x = 0; allowed: a tissue_* geom "
                "there, or pass workspace"
            )
        lo = np.min([_bbox(s)[0] for s, _ in layers], axis=0)
        hi = np.max([_bbox(s)[1] for s, _ in layers], axis=0)
        workspace = (tuple(lo), tuple(hi))
    if kappa is None:
        holding = [k for s, k in layers if float(s.distance(np.array(start[:2]))) <= 1e-9]
        if not holding:
            raise ModelError("the start is in no tissue layer; allowed: pass kappa")
        kappa = holding[-1]  # the last declared layer wins, as in needlesim.scene
        if not (np.isfinite(kappa) and kappa > 0):
            raise ModelError(f"tissue kappa {kappa}; allowed: > 0 in geom user[0]")
    if target is None or tolerance is None:
        t = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, TARGET_SITE)
        if t < 0:
            raise ModelError(f"no site '{TARGET_SITE}'; allowed: pass target and tolerance")
        if target is None:
            target = (float(data.site_xpos[t, 1]), float(data.site_xpos[t, 2]))
        if tolerance is None:
            tolerance = float(model.site_user[t, 0]) if model.nuser_site >= 1 else 0.0
    return PlanarProblem(
        obstacles=tuple(obstacles),
        workspace_min=tuple(workspace[0]),
        workspace_max=tuple(workspace[1]),
        start=start,
        target=tuple(target),
        tolerance=float(tolerance),
        margin=float(margin),
        kappa=float(kappa),
    )


def _bbox(s):
    if isinstance(s, Circle):
        c = np.array(s.center)
        return c - s.radius, c + s.radius
    return np.array(s.min), np.array(s.max)


# ---------------------------------------------------------------------- MJCF
def _f(v: float) -> str:
    return repr(float(v))  # shortest repr that reads back to the same double


def _v(*vals) -> str:
    return " ".join(_f(v) for v in vals)


def mjcf_from_problem(
    problem: PlanarProblem,
    kappa: float | None = None,
    *,
    thickness: float = 0.03,
    model_name: str = "planar_scene",
    cameras: bool = True,
) -> str:
    """An MJCF scene (XML string) with the problem's geometry, for needlesim.scene.Scene.

    kappa: the tissue's curvature (1/m), default problem.kappa. thickness: how far the
    tissue and the obstacles extend either side of the plane x = 0 (m). Compiles with
    ``mujoco.MjModel.from_xml_string``; the models folder is included by absolute path.
    """
    k = float(problem.kappa if kappa is None else kappa)
    if not (math.isfinite(k) and k > 0):
        raise ValueError(f"kappa {k}; allowed: > 0 (1/m)")
    t = float(thickness)
    lo = np.asarray(problem.workspace_min, float)
    hi = np.asarray(problem.workspace_max, float)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    extent = float(2 * np.max(half))
    lines = [
        f"<mujoco model={quoteattr(model_name)}>",
        f"  <include file={quoteattr(str(MODELS_DIR / 'needle.xml'))}/>",
        f"  <include file={quoteattr(str(MODELS_DIR / 'common' / 'scene_defaults.xml'))}/>",
        f'  <statistic center="{_v(0, *mid)}" extent="{_f(extent)}"/>',
        "  <worldbody>",
        f'    <light name="light_top" pos="{_v(0, mid[0], -1.5)}" dir="0 0 1" directional="true"/>',
        f'    <geom name="tissue_planar" class="tissue" pos="{_v(0, *mid)}" '
        f'size="{_v(t, *half)}" material="gel" user="{_f(k)}"/>',
    ]
    used = set()
    for i, o in enumerate(problem.obstacles):
        base = name = o.name or f"{'circle' if isinstance(o, Circle) else 'rect'}_{i}"
        j = i
        while name in used:  # MuJoCo refuses two geoms of one name (a, a_2, a: a_3)
            j += 1
            name = f"{base}_{j}"
        used.add(name)
        if isinstance(o, Circle):
            y, z = o.center
            lines.append(
                f'    <geom name={quoteattr(OBSTACLE_PREFIX + name)} class="obstacle" '
                f'type="cylinder" fromto="{_v(-t, y, z, t, y, z)}" size="{_f(o.radius)}" '
                'material="vessel"/>'
            )
        else:
            c = 0.5 * (np.array(o.min) + np.array(o.max))
            h = 0.5 * (np.array(o.max) - np.array(o.min))
            lines.append(
                f'    <geom name={quoteattr(OBSTACLE_PREFIX + name)} class="obstacle" '
                f'type="box" pos="{_v(0, *c)}" size="{_v(t, *h)}" material="bone"/>'
            )
    ty, tz = problem.target
    tol = problem.tolerance
    lines.append(
        f'    <site name="{TARGET_SITE}" class="target" pos="{_v(0, ty, tz)}" '
        f'size="{_f(tol)}" user="{_f(tol)}"/>'
    )
    if cameras:
        # Imaging pair about 0.8-0.9 m from the workspace centre, as in models/ (fovy in
        # degrees); imaging_yz looks along -x (image right = -y, up = -z).
        lines += [
            f'    <camera name="imaging_yz" pos="{_v(0.8, *mid)}" xyaxes="0 -1 0 0 0 -1" '
            'fovy="34"/>',
            f'    <camera name="imaging_xz" pos="{_v(0, mid[0] - 0.9, mid[1])}" '
            'xyaxes="-1 0 0 0 0 -1" fovy="28"/>',
            f'    <camera name="overview" pos="{_v(0.7, mid[0] - 0.7, -0.3)}" '
            'xyaxes="-0.651 -0.759 0 -0.333 0.285 -0.899" fovy="40"/>',
        ]
    lines += ["  </worldbody>", "</mujoco>", ""]
    return "\n".join(lines)
