"""The planar planning problem: obstacles, workspace, start, target, margin, curvature.

Plane coordinates are (y, z) in the insertion plane x = 0 (CONVENTIONS.md); the
start heading is the angle from +z toward +y (rad). A problem comes from a
scenario's ``[planar]`` table (:meth:`PlanarProblem.from_table`) or from the
cross-sections of a MuJoCo scene's obstacles with the plane x = 0
(:func:`needlesim.planning.scene_builder.problem_from_scene`).

In the 3D needle state of ``needlesim.kinematics`` (R = Rx(alpha) Ry(beta) Rz(gamma),
needle axis = R e3) a needle in the plane has beta = 0 and tip axis
(0, -sin alpha, cos alpha), so heading = -alpha; with gamma = 0 the bevel turns it
toward decreasing heading (planar direction -1), with gamma = pi toward increasing
heading (direction +1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from needlesim.errors import ScenarioError
from needlesim.fields import real_number, shown
from needlesim.planning import geometry as geo


@dataclass(frozen=True)
class Circle:
    """A disc obstacle: center (y, z) (m), radius (m) > 0."""

    center: tuple[float, float]
    radius: float
    name: str = ""

    def __post_init__(self):
        object.__setattr__(self, "center", (float(self.center[0]), float(self.center[1])))
        object.__setattr__(self, "radius", float(self.radius))

    def distance(self, points) -> np.ndarray:
        """Signed distance (m) from points (..., 2) to the disc, negative inside."""
        return geo.circle_distance(points, [self.center], [self.radius])[..., 0]


@dataclass(frozen=True)
class Rect:
    """An axis-aligned rectangle obstacle: min (y, z) and max (y, z) corners (m)."""

    min: tuple[float, float]
    max: tuple[float, float]
    name: str = ""

    def __post_init__(self):
        object.__setattr__(self, "min", (float(self.min[0]), float(self.min[1])))
        object.__setattr__(self, "max", (float(self.max[0]), float(self.max[1])))

    def distance(self, points) -> np.ndarray:
        """Signed distance (m) from points (..., 2) to the rectangle, negative inside."""
        return geo.rect_distance(points, [self.min], [self.max])[..., 0]


Obstacle = Circle | Rect


@dataclass(frozen=True)
class PlanarProblem:
    """A planar needle-steering problem in the plane x = 0, SI units.

    obstacles : tuple of Circle / Rect
    workspace_min, workspace_max : (y, z) corners of the box the needle must stay in (m)
    start : (y, z, heading) (m, m, rad), heading from +z toward +y
    target : (y, z) (m)
    tolerance : radius around the target that counts as reached (m), > 0
    margin : clearance every plan must keep from every obstacle (m), >= 0
    kappa : the needle's full curvature (1/m), > 0
    """

    obstacles: tuple = ()
    workspace_min: tuple[float, float] = (0.0, 0.0)
    workspace_max: tuple[float, float] = (0.15, 0.15)
    start: tuple[float, float, float] = (0.075, 0.0, 0.0)
    target: tuple[float, float] = (0.075, 0.13)
    tolerance: float = 0.003
    margin: float = 0.002
    kappa: float = 20.0

    def __post_init__(self):
        # Normalise to tuples of floats so that problems compare, hash and print alike
        # whether built from lists, arrays or tuples.
        def fl(v):
            return tuple(float(x) for x in v)

        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        object.__setattr__(self, "workspace_min", fl(self.workspace_min))
        object.__setattr__(self, "workspace_max", fl(self.workspace_max))
        object.__setattr__(self, "start", fl(self.start))
        object.__setattr__(self, "target", fl(self.target))
        for name in ("tolerance", "margin", "kappa"):
            object.__setattr__(self, name, float(getattr(self, name)))

    # ------------------------------------------------------------ geometry
    @cached_property
    def _arrays(self):
        circles = [o for o in self.obstacles if isinstance(o, Circle)]
        rects = [o for o in self.obstacles if isinstance(o, Rect)]
        cc = np.array([c.center for c in circles], dtype=float).reshape(-1, 2)
        cr = np.array([c.radius for c in circles], dtype=float)
        rlo = np.array([r.min for r in rects], dtype=float).reshape(-1, 2)
        rhi = np.array([r.max for r in rects], dtype=float).reshape(-1, 2)
        return cc, cr, rlo, rhi

    def obstacle_distances(self, points) -> np.ndarray:
        """Signed distance (m) from points (..., 2) to each obstacle: (..., n_obstacles).

        Columns are the circles first, then the rects, each in declaration order.
        """
        cc, cr, rlo, rhi = self._arrays
        p = geo.as_points(points)
        parts = []
        if cr.size:
            parts.append(geo.circle_distance(p, cc, cr))
        if rlo.size:
            parts.append(geo.rect_distance(p, rlo, rhi))
        if not parts:
            return np.zeros(p.shape[:-1] + (0,))
        return np.concatenate(parts, axis=-1)

    def clearance(self, points) -> np.ndarray:
        """Signed distance (m) from points (..., >=2) to the nearest obstacle; inf if none.

        Only the first two columns (y, z) are read, so (..., 3) states can be passed.
        """
        cc, cr, rlo, rhi = self._arrays
        p = geo.as_points(points)
        out = np.full(p.shape[:-1], np.inf)
        if cr.size:
            out = np.minimum(out, geo.circle_distance(p, cc, cr).min(axis=-1))
        if rlo.size:
            out = np.minimum(out, geo.rect_distance(p, rlo, rhi).min(axis=-1))
        return out

    def in_workspace(self, points, inset: float = 0.0) -> np.ndarray:
        """Whether points (..., >=2) lie in the workspace box shrunk by inset (m) on each side."""
        p = geo.as_points(points)
        lo = np.asarray(self.workspace_min, dtype=float) + inset
        hi = np.asarray(self.workspace_max, dtype=float) - inset
        return np.all((p >= lo) & (p <= hi), axis=-1)

    def target_distance(self, points) -> np.ndarray:
        """Distance (m) from points (..., >=2) to the target."""
        d = geo.as_points(points) - np.asarray(self.target, dtype=float)
        return np.hypot(d[..., 0], d[..., 1])

    def infeasibility(self) -> tuple[str, str] | None:
        """(reason, sentence) if no plan can exist by construction, else None.

        Reasons: ``start_outside_workspace``, ``target_outside_workspace``,
        ``start_in_obstacle`` and ``target_in_obstacle`` (closer than the margin to an
        obstacle, or inside one).
        """
        s = np.asarray(self.start[:2], dtype=float)
        t = np.asarray(self.target, dtype=float)
        if not bool(self.in_workspace(s)):
            return "start_outside_workspace", f"the start {tuple(s)} is outside the workspace"
        if not bool(self.in_workspace(t)):
            return "target_outside_workspace", f"the target {tuple(t)} is outside the workspace"
        cs = float(self.clearance(s))
        if cs < self.margin:
            return (
                "start_in_obstacle",
                f"the start is {cs:.4g} m from an obstacle, less than the margin {self.margin} m",
            )
        ct = float(self.clearance(t))
        if ct < self.margin:
            return (
                "target_in_obstacle",
                f"the target is {ct:.4g} m from an obstacle, less than the margin {self.margin} m",
            )
        return None

    # ------------------------------------------------------------ from a [planar] table
    @classmethod
    def from_table(cls, table: dict, kappa: float, file: str = "<planar>") -> PlanarProblem:
        """Build from a scenario's ``[planar]`` table (SI units, plane coordinates (y, z)).

        Keys: ``obstacles`` (list of ``{shape = "circle", center = [y, z], radius}`` or
        ``{shape = "rect", min = [y, z], max = [y, z]}``, each with an optional ``name``;
        default none), ``workspace = {min = [y, z], max = [y, z]}`` (required),
        ``start = {y, z, heading}`` (y, z required; heading defaults to 0 rad, along +z),
        ``target = {y, z, tolerance}`` (all required), ``margin`` (m, default 0.002).
        kappa is the needle's curvature (``needle.kappa``).

        Raises ScenarioError naming the file and the field (e.g.
        ``planar.obstacles[2].radius``) with "got X; allowed: ..." on unknown keys, wrong
        types, a radius <= 0, a rect or workspace with min > max, a start or target
        outside the workspace, a start or target inside an obstacle or within the margin
        of one, a tolerance <= 0 or a margin < 0.
        """
        return _TableParser(file).parse(table, kappa)


# ---------------------------------------------------------------------- parsing
#: Obstacles of a [planar] table at most: 20,000 took a minute to draw in plan.png alone.
MAX_OBSTACLES = 500


class _TableParser:
    def __init__(self, file: str):
        self.file = file

    def fail(self, field: str, got: Any, allowed: str):
        raise ScenarioError(f"got {shown(got)}; allowed: {allowed}", file=self.file,
                            field=field)  # fmt: skip

    def table(self, v: Any, field: str, keys: set[str], required: set[str]) -> dict:
        if not isinstance(v, dict):
            self.fail(field, v, f"a table with keys {', '.join(sorted(keys))}")
        for k in v:
            if k not in keys:
                self.fail(f"{field}.{k}", k, f"keys {', '.join(sorted(keys))}")
        for k in sorted(required):
            if k not in v:
                self.fail(f"{field}.{k}", "nothing", "a value (required)")
        return v

    def number(self, v: Any, field: str, allowed: str = "a finite number") -> float:
        f = real_number(v)
        if f is None or not math.isfinite(f):
            self.fail(field, v, allowed)
        return f

    def pair(self, v: Any, field: str) -> tuple[float, float]:
        xs = [real_number(x) for x in v] if isinstance(v, list | tuple) else []
        if len(xs) != 2 or not all(x is not None and math.isfinite(x) for x in xs):
            self.fail(field, v, "[y, z], two finite numbers (m)")
        return xs[0], xs[1]

    def parse(self, t: Any, kappa: Any) -> PlanarProblem:
        f = "planar"
        t = self.table(
            t,
            f,
            {"obstacles", "workspace", "start", "target", "margin"},
            {"workspace", "start", "target"},
        )
        k = self.number(kappa, "needle.kappa", "> 0 (1/m)")
        if k <= 0:
            self.fail("needle.kappa", kappa, "> 0 (1/m)")

        ws = self.table(t["workspace"], f"{f}.workspace", {"min", "max"}, {"min", "max"})
        wmin = self.pair(ws["min"], f"{f}.workspace.min")
        wmax = self.pair(ws["max"], f"{f}.workspace.max")
        for i, axis in enumerate("yz"):
            if not wmin[i] < wmax[i]:
                self.fail(f"{f}.workspace.max", list(wmax), f"max {axis} > min {axis} = {wmin[i]}")

        obstacles = []
        raw = t.get("obstacles", [])
        if not isinstance(raw, list):
            self.fail(f"{f}.obstacles", raw, "a list of obstacle tables")
        if len(raw) > MAX_OBSTACLES:
            self.fail(f"{f}.obstacles", f"{len(raw):,} obstacles",
                      f"at most {MAX_OBSTACLES} (each is a MuJoCo geom, a distance "
                      "column of every collision check and a patch of plan.png)")  # fmt: skip
        names: dict[str, int] = {}
        for i, o in enumerate(raw):
            of = f"{f}.obstacles[{i}]"
            if not isinstance(o, dict):
                self.fail(of, o, 'a table {shape = "circle" | "rect", ...}')
            shape = o.get("shape")
            if shape == "circle":
                o = self.table(o, of, {"shape", "center", "radius", "name"}, {"center", "radius"})
                c = self.pair(o["center"], f"{of}.center")
                r = self.number(o["radius"], f"{of}.radius", "> 0 (m)")
                if r <= 0:
                    self.fail(f"{of}.radius", o["radius"], "> 0 (m)")
                obstacles.append(Circle(c, r, self.name(o, of)))
            elif shape == "rect":
                o = self.table(o, of, {"shape", "min", "max", "name"}, {"min", "max"})
                lo = self.pair(o["min"], f"{of}.min")
                hi = self.pair(o["max"], f"{of}.max")
                for j, axis in enumerate("yz"):
                    if not lo[j] < hi[j]:  # (a zero-size box does not compile in MuJoCo)
                        self.fail(f"{of}.max", list(hi), f"max {axis} > min {axis} = {lo[j]}")
                obstacles.append(Rect(lo, hi, self.name(o, of)))
            else:
                self.fail(f"{of}.shape", shape, '"circle" or "rect"')
            nm = obstacles[-1].name
            if nm and nm in names:  # the scene's geom names, the clearance's labels
                self.fail(f"{of}.name", nm, f"a name of its own (obstacles[{names[nm]}] "
                          "has it)")  # fmt: skip
            names[nm] = i

        st = self.table(t["start"], f"{f}.start", {"y", "z", "heading"}, {"y", "z"})
        start = (
            self.number(st["y"], f"{f}.start.y"),
            self.number(st["z"], f"{f}.start.z"),
            self.number(st.get("heading", 0.0), f"{f}.start.heading", "a finite angle (rad)"),
        )
        tg = self.table(
            t["target"], f"{f}.target", {"y", "z", "tolerance"}, {"y", "z", "tolerance"}
        )
        target = (self.number(tg["y"], f"{f}.target.y"), self.number(tg["z"], f"{f}.target.z"))
        tol = self.number(tg["tolerance"], f"{f}.target.tolerance", "> 0 (m)")
        if tol <= 0:
            self.fail(f"{f}.target.tolerance", tg["tolerance"], "> 0 (m)")
        margin = self.number(t.get("margin", 0.002), f"{f}.margin", ">= 0 (m)")
        if margin < 0:
            self.fail(f"{f}.margin", t["margin"], ">= 0 (m)")

        p = PlanarProblem(tuple(obstacles), wmin, wmax, start, target, tol, margin, k)
        box = f"inside the workspace y in [{wmin[0]}, {wmax[0]}], z in [{wmin[1]}, {wmax[1]}]"
        if not bool(p.in_workspace(start)):
            self.fail(f"{f}.start", [start[0], start[1]], box)
        if not bool(p.in_workspace(target)):
            self.fail(f"{f}.target", list(target), box)
        for field_, pt in ((f"{f}.start", start[:2]), (f"{f}.target", target)):
            d = p.obstacle_distances(np.asarray(pt))
            if d.size and d.min() < margin:
                j = int(np.argmin(d))
                where = "inside" if d[j] < 0 else f"{d[j]:.4g} m from"
                self.fail(
                    field_,
                    list(pt),
                    f"at least the margin {margin} m from every obstacle "
                    f"({where} obstacle {_label(p, j)})",
                )
        gap = math.hypot(target[0] - start[0], target[1] - start[1])
        if gap <= tol:  # reached before the first step: nothing to plan or steer
            self.fail(f"{f}.target.tolerance", tg["tolerance"],
                      f"less than the start's distance to the target, {gap:.4g} m (the "
                      "start is within it: there is nothing to plan)")  # fmt: skip
        return p

    def name(self, o: dict, field: str) -> str:
        n = o.get("name", "")
        if not isinstance(n, str):
            self.fail(f"{field}.name", n, "a string")
        return n


def _label(p: PlanarProblem, column: int) -> str:
    """Name an obstacle by its column in obstacle_distances (circles first, then rects)."""
    circles = [i for i, o in enumerate(p.obstacles) if isinstance(o, Circle)]
    rects = [i for i, o in enumerate(p.obstacles) if isinstance(o, Rect)]
    i = (circles + rects)[column]
    nm = p.obstacles[i].name
    return f"planar.obstacles[{i}]" + (f" '{nm}'" if nm else "")
