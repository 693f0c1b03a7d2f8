"""Static scene: the MJCF model's geoms as Rerun primitives, classified by name."""

from __future__ import annotations

import numpy as np
import rerun as rr

# Name prefixes -> category, tried in order; the first match wins. Adapt here when the
# scene's naming changes. Matching is case-insensitive on the geom name.
GEOM_CATEGORY_PREFIXES: tuple[tuple[str, str], ...] = (
    ("target", "target"),
    ("tissue", "tissue"),
    ("layer", "tissue"),
    ("skin", "tissue"),
    ("obstacle", "obstacles"),
    ("vessel", "obstacles"),
    ("bone", "obstacles"),
    ("organ", "obstacles"),
)
# MuJoCo geom group -> category, used when the name says nothing (empty by default:
# the scene engineer may decide e.g. {1: "tissue", 2: "obstacles"}).
GEOM_CATEGORY_GROUPS: dict[int, str] = {}


def classify_geom(name: str, group: int = 0) -> str:
    """Category of a geom: 'tissue', 'obstacles', 'target' or 'other'.

    By name prefix first (:data:`GEOM_CATEGORY_PREFIXES`: ``tissue_*``, ``layer_*``,
    ``obstacle_*``, ``vessel_*``, ``bone_*``, ``organ_*``, ``target*``), then by MuJoCo geom
    group (:data:`GEOM_CATEGORY_GROUPS`), else 'other'.
    """
    low = (name or "").lower()
    for prefix, category in GEOM_CATEGORY_PREFIXES:
        if low.startswith(prefix):
            return category
    return GEOM_CATEGORY_GROUPS.get(int(group), "other")


def _geom_color(model, i: int, category: str) -> np.ndarray:
    rgba = np.array(model.geom_rgba[i], float)
    matid = int(model.geom_matid[i])
    if matid >= 0 and np.allclose(rgba, [0.5, 0.5, 0.5, 1.0]):
        rgba = np.array(model.mat_rgba[matid], float)  # MuJoCo draws the material's colour
    if category == "tissue":
        rgba[3] = min(rgba[3], 0.25)  # translucent, so the needle inside stays visible
    return np.round(np.clip(rgba, 0, 1) * 255).astype(np.uint8)


def scene_archetypes(model, data=None, *, plane_half_size: float = 0.1):
    """Rerun archetypes for the model's geoms: list of (category, name, archetype), skipped.

    Poses are the world poses in ``data`` (geom_xpos / geom_xmat, i.e. after mj_forward);
    with ``data=None`` a fresh MjData is forwarded. Boxes, spheres, ellipsoids, capsules,
    cylinders and planes are drawn; a plane with size 0 (infinite) is drawn
    ``plane_half_size`` (m) wide. Other geom types (meshes, height fields, SDFs) are
    returned in ``skipped`` as "name (type)".
    """
    import mujoco

    if data is None:
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
    G = mujoco.mjtGeom
    out, skipped = [], []
    for i in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) or f"geom_{i}"
        category = classify_geom(name, int(model.geom_group[i]))
        gtype = int(model.geom_type[i])
        size = np.array(model.geom_size[i], float)
        center = np.array(data.geom_xpos[i], float)
        xmat = np.array(data.geom_xmat[i], float).reshape(3, 3)  # row-major 3x3
        quat_wxyz = np.empty(4)
        mujoco.mju_mat2Quat(quat_wxyz, data.geom_xmat[i])
        # MuJoCo quaternions are (w, x, y, z); Rerun's are (x, y, z, w).
        quat = rr.Quaternion(xyzw=[*quat_wxyz[1:], quat_wxyz[0]])
        color = _geom_color(model, i, category)
        fill = (
            rr.components.FillMode.TransparentFillMajorWireframe
            if category == "tissue"
            else rr.components.FillMode.Solid
        )
        common = dict(quaternions=[quat], colors=[color], fill_mode=fill)
        if gtype == G.mjGEOM_BOX:
            arch = rr.Boxes3D(half_sizes=[size], centers=[center], **common)
        elif gtype == G.mjGEOM_PLANE:
            hx = size[0] if size[0] > 0 else plane_half_size
            hy = size[1] if size[1] > 0 else plane_half_size
            arch = rr.Boxes3D(half_sizes=[[hx, hy, 0.0]], centers=[center], **common)
        elif gtype == G.mjGEOM_SPHERE:
            arch = rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], centers=[center], **common)
        elif gtype == G.mjGEOM_ELLIPSOID:
            arch = rr.Ellipsoids3D(half_sizes=[size], centers=[center], **common)
        elif gtype == G.mjGEOM_CYLINDER:
            arch = rr.Cylinders3D(
                lengths=[2 * size[1]], radii=[size[0]], centers=[center], **common
            )
        elif gtype == G.mjGEOM_CAPSULE:
            # Rerun's capsule runs from its translation along +z for `length`; MuJoCo's is
            # centred on the geom position with half-length size[1] along the geom's z axis.
            start = center - xmat[:, 2] * size[1]
            arch = rr.Capsules3D(
                lengths=[2 * size[1]], radii=[size[0]], translations=[start], **common
            )
        else:
            skipped.append(f"{name} ({G(gtype).name})")
            continue
        out.append((category, name, arch))
    return out, skipped
