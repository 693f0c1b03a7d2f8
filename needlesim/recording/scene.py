"""Static scene: the MJCF model's geoms as Rerun primitives, classified by name."""

from __future__ import annotations

import numpy as np
import rerun as rr

# Name prefixes -> category, tried in order; the first match wins. Adapt here when the
# scene's naming changes. Matching is case-insensitive. None means "not drawn": the
# needle's own geoms (the recording draws the needle from the run's columns).
GEOM_CATEGORY_PREFIXES: tuple[tuple[str, str | None], ...] = (
    ("needle", None),
    ("target", "target"),
    ("tissue", "tissue"),
    ("layer", "tissue"),
    ("skin", "tissue"),
    ("obstacle", "obstacles"),
    ("vessel", "obstacles"),
    ("bone", "obstacles"),
    ("organ", "obstacles"),
)
# MuJoCo geom/site group -> category, used when the name says nothing. These are the
# groups of models/README.md: 0 needle (also MuJoCo's default, so not mapped),
# 1 tissue, 2 obstacles and target, 4 needle sites, 5 the probe.
GEOM_CATEGORY_GROUPS: dict[int, str | None] = {1: "tissue", 2: "obstacles", 4: None, 5: None}


def classify_geom(name: str, group: int = 0) -> str | None:
    """Category of a geom or site: 'tissue', 'obstacles', 'target', 'other', or None.

    By name prefix first (:data:`GEOM_CATEGORY_PREFIXES`: ``tissue_*``, ``layer_*``,
    ``obstacle_*``, ``vessel_*``, ``bone_*``, ``organ_*``, ``target*``; ``needle*`` is not
    drawn), then by MuJoCo group (:data:`GEOM_CATEGORY_GROUPS`), else 'other'. None means
    the element is not drawn.
    """
    low = (name or "").lower()
    for prefix, category in GEOM_CATEGORY_PREFIXES:
        if low.startswith(prefix):
            return category
    return GEOM_CATEGORY_GROUPS.get(int(group), "other")


def _color(rgba, matid: int, mat_rgba, category: str | None) -> np.ndarray:
    rgba = np.array(rgba, float)
    if matid >= 0 and np.allclose(rgba, [0.5, 0.5, 0.5, 1.0]):
        rgba = np.array(mat_rgba[matid], float)  # MuJoCo draws the material's colour
    if category == "tissue":
        rgba[3] = min(rgba[3], 0.25)  # translucent, so the needle inside stays visible
    return np.round(np.clip(rgba, 0, 1) * 255).astype(np.uint8)


def _primitive(gtype: int, size, center, xmat9, color, category, plane_half_size: float):
    """One MuJoCo primitive as a Rerun archetype, or None for a type we cannot draw."""
    import mujoco

    G = mujoco.mjtGeom
    size = np.asarray(size, float)
    center = np.asarray(center, float)
    xmat = np.asarray(xmat9, float).reshape(3, 3)  # MuJoCo's xmat is row-major
    quat_wxyz = np.empty(4)
    mujoco.mju_mat2Quat(quat_wxyz, np.asarray(xmat9, float).reshape(9))
    # MuJoCo quaternions are (w, x, y, z); Rerun's are (x, y, z, w).
    quat = rr.Quaternion(xyzw=[*quat_wxyz[1:], quat_wxyz[0]])
    fill = (
        rr.components.FillMode.TransparentFillMajorWireframe
        if category == "tissue"
        else rr.components.FillMode.Solid
    )
    common = dict(quaternions=[quat], colors=[color], fill_mode=fill)
    if gtype == G.mjGEOM_BOX:
        return rr.Boxes3D(half_sizes=[size], centers=[center], **common)
    if gtype == G.mjGEOM_PLANE:
        hx = size[0] if size[0] > 0 else plane_half_size
        hy = size[1] if size[1] > 0 else plane_half_size
        return rr.Boxes3D(half_sizes=[[hx, hy, 0.0]], centers=[center], **common)
    if gtype == G.mjGEOM_SPHERE:
        return rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], centers=[center], **common)
    if gtype == G.mjGEOM_ELLIPSOID:
        return rr.Ellipsoids3D(half_sizes=[size], centers=[center], **common)
    if gtype == G.mjGEOM_CYLINDER:
        return rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], centers=[center], **common)
    if gtype == G.mjGEOM_CAPSULE:
        # Rerun's capsule runs from its translation along +z for `length`; MuJoCo's is
        # centred on the geom position with half-length size[1] along the geom's z axis.
        start = center - xmat[:, 2] * size[1]
        return rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], translations=[start], **common)
    return None


def scene_archetypes(model, data=None, *, plane_half_size: float = 0.1):
    """Rerun archetypes for the model's geoms and sites: ([(category, name, arch)], skipped).

    Poses are the world poses in ``data`` (geom_xpos / geom_xmat, i.e. after mj_forward);
    with ``data=None`` a fresh MjData is forwarded. Boxes, spheres, ellipsoids, capsules,
    cylinders and planes are drawn; a plane with size 0 (infinite) is drawn
    ``plane_half_size`` (m) wide. Geoms :func:`classify_geom` maps to None (the needle)
    are left out; sites only when their name or group says what they are (the scene's
    target is a site). Other geom types (meshes, height fields, SDFs) are returned in
    ``skipped`` as "name (type)".
    """
    import mujoco

    if data is None:
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
    out, skipped = [], []
    # Geoms and sites carry the same fields under their own prefixes.
    for obj, n, prefix in (
        (mujoco.mjtObj.mjOBJ_GEOM, model.ngeom, "geom"),
        (mujoco.mjtObj.mjOBJ_SITE, model.nsite, "site"),
    ):
        for i in range(n):
            name = mujoco.mj_id2name(model, obj, i) or ""
            category = classify_geom(name or f"geom_{i}", int(getattr(model, f"{prefix}_group")[i]))
            if prefix == "geom":
                name = name or f"geom_{i}"
                if category is None:
                    continue
            elif not name or category in (None, "other"):
                continue  # unnamed or unknown sites are markers, not scene objects
            color = _color(
                getattr(model, f"{prefix}_rgba")[i],
                int(getattr(model, f"{prefix}_matid")[i]),
                model.mat_rgba,
                category,
            )
            gtype = int(getattr(model, f"{prefix}_type")[i])
            arch = _primitive(
                gtype,
                getattr(model, f"{prefix}_size")[i],
                getattr(data, f"{prefix}_xpos")[i],
                getattr(data, f"{prefix}_xmat")[i],
                color,
                category,
                plane_half_size,
            )
            if arch is None:
                skipped.append(f"{name} ({mujoco.mjtGeom(gtype).name})")
                continue
            out.append((category, name, arch))
    return out, skipped


def scene_bounds(model, data) -> tuple[np.ndarray, np.ndarray] | None:
    """(lo, hi) corners (m) of a box holding the tissue geoms and the target: what the
    3D view frames. A box counts by its extent, other geoms by their bounding sphere
    (MuJoCo's ``geom_rbound``); infinite planes (rbound 0) do not count. None when
    there is nothing to frame."""
    import mujoco

    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for i in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) or f"geom_{i}"
        r = float(model.geom_rbound[i])
        if classify_geom(name, int(model.geom_group[i])) != "tissue" or r <= 0:
            continue
        if model.geom_type[i] == mujoco.mjtGeom.mjGEOM_BOX:  # its exact world extent
            ext = np.abs(data.geom_xmat[i].reshape(3, 3)) @ model.geom_size[i]
        else:
            ext = np.full(3, r)
        lo = np.minimum(lo, data.geom_xpos[i] - ext)
        hi = np.maximum(hi, data.geom_xpos[i] + ext)
    from ..scene import target_site  # (MuJoCo: a scene is being drawn)

    target = target_site(model, data)
    if target is not None:
        lo, hi = np.minimum(lo, target[0]), np.maximum(hi, target[0])
    return (lo, hi) if np.isfinite(lo).all() else None


def target_tolerance(model, data) -> tuple[np.ndarray, float] | None:
    """The target site's position (m) and tolerance (m) when it has one to draw, or None."""
    from ..scene import target_site

    target = target_site(model, data)
    return target if target is not None and target[1] > 0 else None


def log_model(stream, path_of, model, data=None):
    """An MJCF model's geoms, static, in the world frame (``path_of(*parts)``: the
    entity path under the recording's prefix), with the target's tolerance ball.
    Returns (names of geoms not drawn, the scene's bounds or None)."""
    if data is None:
        import mujoco

        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
    parts, skipped = scene_archetypes(model, data)
    for category, name, arch in parts:
        if category == "target" and name.lower() == "target":
            path = path_of("world/target")
        else:
            path = path_of("world", category, name)
        stream.log(path, arch, static=True)
    tol = target_tolerance(model, data)
    if tol is not None:  # the ball within which the target counts as reached
        stream.log(
            path_of("world/target/tolerance"),
            rr.Ellipsoids3D(
                centers=[tol[0]], half_sizes=[[tol[1]] * 3], colors=[(60, 220, 90, 70)],
                labels=[f"target ± {tol[1] * 1e3:g} mm"], show_labels=True,
                fill_mode=rr.components.FillMode.TransparentFillMajorWireframe,
            ),
            static=True,
        )  # fmt: skip
    return skipped, scene_bounds(model, data)
