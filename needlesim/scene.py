"""The MuJoCo scene: needle tip and shaft, tissue layers, obstacles, target.

The scene is kinematic. The core integrates the needle (model.md section 1) and
writes the tip pose here; MuJoCo holds the geometry and answers the geometric
questions (which tissue layer holds a point, how far the tip is from each obstacle)
with its own distance queries.

Model conventions read by this module (see models/README.md):

- body ``needle_tip`` (mocap) with site ``tip_site`` and geom ``needle_tip_marker``;
- body ``needle_probe`` (mocap) with a tiny sphere geom ``needle_probe_point``, the
  query point for :meth:`Scene.layer_at` and :meth:`Scene.clearances`;
- bodies ``needle_shaft_NN`` (mocap), one capsule each, the visible shaft;
- tissue layers: geoms named ``tissue_<layer>``; ``geom user[0]`` is the needle's
  curvature kappa in that tissue (1/m). Where layers overlap, the one declared last
  (highest geom id) wins, so an inclusion is declared after the tissue around it;
- obstacles: geoms named ``obstacle_<name>``;
- target (optional): site ``target``; ``site user[0]`` is the tolerance (m).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from needlesim._data import data_dir
from needlesim.errors import ModelError

#: The bundled ``models/`` folder (package data, or the source checkout's).
MODELS_DIR = data_dir("models")

TIP_BODY = "needle_tip"
TIP_SITE = "tip_site"
TIP_GEOM = "needle_tip_marker"
PROBE_BODY = "needle_probe"
PROBE_GEOM = "needle_probe_point"
SHAFT_PREFIX = "needle_shaft_"
TISSUE_PREFIX = "tissue_"
OBSTACLE_PREFIX = "obstacle_"
TARGET_SITE = "target"

#: mj_geomDistance returns this when geoms are farther apart; larger than any scene (m).
DISTMAX = 10.0
#: A point within this distance of a layer's surface counts as inside it (m), so that the
#: shared face of two stacked layers belongs to one of them (the last declared) rather
#: than to neither. Far below any physical scale in the scene.
LAYER_EPS = 1e-9
#: Where unused shaft segments are parked (m): above the skin, outside every camera view.
SHAFT_PARK = np.array([0.0, 0.0, -1.0])


def target_site(model, data) -> tuple[np.ndarray, float] | None:
    """The ``target`` site's world position (m) and its tolerance, ``site user[0]`` (m; 0
    when the model declares no site user data), or None without a target site."""
    t = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, TARGET_SITE)
    if t < 0:
        return None
    tol = float(model.site_user[t, 0]) if model.nuser_site >= 1 else 0.0
    return data.site_xpos[t].copy(), tol


@dataclass(frozen=True)
class Probe:
    """What the scene says about one tip position (see :meth:`Scene.probe`).

    layer : index into ``layer_names``, -1 outside all tissue.
    kappa : curvature of that layer, 1/m (NaN outside tissue).
    clearances : (n_obstacles,) signed distance to each obstacle surface, m.
    target_error : distance to the target, m (None without a target).
    events : "left_tissue", "hit_obstacle:<name>", "target_reached", in this order.
    """

    layer: int
    kappa: float
    clearances: np.ndarray
    target_error: float | None
    events: list[str]


def resolve_model_path(name: str | Path, scenario_file: str | Path | None = None) -> Path:
    """Find an MJCF file named in a scenario.

    An absolute path is used as is. A relative one is looked up first beside the
    scenario file (if given), then in the repository ``models/`` folder.
    Raises ModelError naming the file and the places tried if none exists.
    """
    name = Path(name)
    candidates = []
    if name.is_absolute():
        candidates.append(name)
    else:
        if scenario_file is not None:
            candidates.append(Path(scenario_file).resolve().parent / name)
        candidates.append(MODELS_DIR / name)
        candidates.append(MODELS_DIR / name.name)
    for c in candidates:
        if c.is_file():
            return c
    tried = ", ".join(str(c) for c in dict.fromkeys(candidates))
    raise ModelError(f"model file not found; tried: {tried}", file=str(name))


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0].strip() if text else type(exc).__name__


class Scene:
    """A compiled needle scene and the geometric queries the closed loop needs.

    Build with :meth:`from_file`. Attributes:

    model, data : mujoco.MjModel, mujoco.MjData
    layer_names : list[str], tissue layers without the ``tissue_`` prefix, model order
    layer_kappa : (n_layers,) array, needle curvature per layer (1/m)
    obstacle_names : list[str], without the ``obstacle_`` prefix
    target_pos : (3,) array or None, target position (m)
    target_tolerance : float or None, radius within which the target counts as reached (m)
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, file: str = "<model>"):
        self.model = model
        self.data = data
        self.file = file
        m = model

        def need(objtype, name, what):
            i = mujoco.mj_name2id(m, objtype, name)
            if i < 0:
                raise ModelError(f"no {what} named '{name}'; required by needlesim", file=file)
            return i

        self._tip_body = need(mujoco.mjtObj.mjOBJ_BODY, TIP_BODY, "body")
        self._probe_body = need(mujoco.mjtObj.mjOBJ_BODY, PROBE_BODY, "body")
        for b, nm in ((self._tip_body, TIP_BODY), (self._probe_body, PROBE_BODY)):
            if m.body_mocapid[b] < 0:
                raise ModelError(f"body '{nm}' must be a mocap body", file=file)
        self._tip_mocap = int(m.body_mocapid[self._tip_body])
        self._probe_mocap = int(m.body_mocapid[self._probe_body])
        self.tip_site = need(mujoco.mjtObj.mjOBJ_SITE, TIP_SITE, "site")
        self.tip_geom = need(mujoco.mjtObj.mjOBJ_GEOM, TIP_GEOM, "geom")
        self._probe_geom = need(mujoco.mjtObj.mjOBJ_GEOM, PROBE_GEOM, "geom")
        if m.geom_type[self._probe_geom] != mujoco.mjtGeom.mjGEOM_SPHERE:
            raise ModelError(f"geom '{PROBE_GEOM}' must be a sphere", file=file)
        # Distances are reported to the probe's centre: add its radius back.
        self._probe_r = float(m.geom_size[self._probe_geom, 0])

        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(m.ngeom)]
        self._layer_geoms = np.array(
            [g for g, n in enumerate(names) if n.startswith(TISSUE_PREFIX)], dtype=int
        )
        if self._layer_geoms.size == 0:
            raise ModelError(
                f"no tissue layer; allowed: geoms named '{TISSUE_PREFIX}<layer>'", file=file
            )
        if m.nuser_geom < 1:
            raise ModelError(
                'tissue layers carry no curvature; allowed: <size nuser_geom="1"/> and '
                'user="kappa" (1/m) on each tissue geom',
                file=file,
            )
        self.layer_names = [names[g][len(TISSUE_PREFIX) :] for g in self._layer_geoms]
        self.layer_kappa = np.array(m.geom_user[self._layer_geoms, 0], dtype=float)
        for nm, k in zip(self.layer_names, self.layer_kappa, strict=True):
            if not (np.isfinite(k) and k > 0):
                raise ModelError(
                    f"kappa {k} 1/m; allowed: finite and > 0 (geom user[0])",
                    file=file,
                    field=TISSUE_PREFIX + nm,
                )
        self._obstacle_geoms = np.array(
            [g for g, n in enumerate(names) if n.startswith(OBSTACLE_PREFIX)], dtype=int
        )
        self.obstacle_names = [names[g][len(OBSTACLE_PREFIX) :] for g in self._obstacle_geoms]

        target = target_site(m, data)
        if target is not None:
            pos, tol = target
            if not (np.isfinite(tol) and tol > 0):
                raise ModelError(
                    f"target tolerance {tol} m; allowed: > 0 in site user[0] "
                    '(needs <size nuser_site="1"/>)',
                    file=file,
                    field=TARGET_SITE,
                )
            self.target_pos: np.ndarray | None = pos
            self.target_tolerance: float | None = tol
        else:
            self.target_pos = None
            self.target_tolerance = None

        shaft_bodies = []
        for b in range(m.nbody):
            n = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or ""
            if n.startswith(SHAFT_PREFIX) and m.body_mocapid[b] >= 0 and m.body_geomnum[b] == 1:
                shaft_bodies.append(b)
        self._shaft_mocap = np.array([m.body_mocapid[b] for b in shaft_bodies], dtype=int)
        seg_geoms = [int(m.body_geomadr[b]) for b in shaft_bodies]
        # Capsule half-length is size[1]; every segment has the same length (needle.xml).
        self.shaft_segment_length = float(2 * m.geom_size[seg_geoms[0], 1]) if seg_geoms else 0.0

        self.camera_names = [
            mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in range(m.ncam)
        ]

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_file(cls, path: str | Path) -> Scene:
        """Load and check an MJCF scene.

        Raises ModelError (one line naming the file) if the file is missing, malformed,
        does not compile, makes MuJoCo warn on compile or on the first mj_forward, or lacks
        a required element (needle tip mocap body, tissue layer with kappa, ...).
        """
        path = Path(path)
        if not path.is_file():
            raise ModelError("model file not found", file=str(path))
        _check_referenced_files(path)
        return cls._checked(lambda: mujoco.MjModel.from_xml_path(str(path)), str(path))

    @classmethod
    def from_xml_string(cls, xml: str, file: str = "<generated scene>") -> Scene:
        """The same checks as :meth:`from_file` on MJCF text (e.g. a planar scene)."""
        return cls._checked(lambda: mujoco.MjModel.from_xml_string(xml), file)

    @classmethod
    def _checked(cls, load, file: str) -> Scene:
        warnings: list[str] = []
        previous = mujoco.get_mju_user_warning()
        mujoco.set_mju_user_warning(lambda msg: warnings.append(str(msg)))
        try:
            try:
                model = load()
            except Exception as exc:  # MuJoCo raises ValueError with a multi-line reason
                raise ModelError(f"does not compile: {_first_line(exc)}", file=file) from None
            data = mujoco.MjData(model)
            # mj_forward plus the state checks mj_step would run around it (which raise
            # the BADQPOS / BADQVEL / BADQACC warning counters), but without stepping.
            mujoco.mj_checkPos(model, data)
            mujoco.mj_checkVel(model, data)
            mujoco.mj_forward(model, data)
            mujoco.mj_checkAcc(model, data)
        finally:
            mujoco.set_mju_user_warning(previous)
        counted = [
            mujoco.mjtWarning(i).name
            for i in range(int(mujoco.mjtWarning.mjNWARNING))
            if data.warning[i].number > 0
        ]
        if warnings or counted:
            reason = _first_line(Exception(warnings[0])) if warnings else ", ".join(counted)
            raise ModelError(f"MuJoCo warning on compile/forward: {reason}", file=file)
        return cls(model, data, file=file)

    # ------------------------------------------------------------------ needle
    def set_tip_pose(self, quat: np.ndarray, p: np.ndarray) -> None:
        """Place the needle tip: unit quaternion (w, x, y, z) (MuJoCo's order, as the
        kinematics carries it) and position p (3,), m, world frame.

        The scene is the one owner of the tip's mocap body. Runs mj_kinematics, the
        cheapest call that updates geom and site poses (no dynamics, no time step).
        """
        self.data.mocap_quat[self._tip_mocap] = np.asarray(quat, dtype=float).reshape(4)
        self.data.mocap_pos[self._tip_mocap] = np.asarray(p, dtype=float).reshape(3)
        mujoco.mj_kinematics(self.model, self.data)

    def move_tip(self, p: np.ndarray) -> None:
        """Move the tip to p (3,) keeping its orientation (render-mode imaging)."""
        p = np.asarray(p, dtype=float).reshape(3)
        if not np.array_equal(self.data.mocap_pos[self._tip_mocap], p):
            self.data.mocap_pos[self._tip_mocap] = p
            mujoco.mj_kinematics(self.model, self.data)

    def set_shaft(self, path: np.ndarray) -> None:
        """Lay the visible shaft along the inserted path, path (K, 3), entry first, tip last.

        Segments (fixed length, see ``shaft_segment_length``) are placed from the tip back:
        segment k ends on the path at arc length S - k L and lies along the chord to the
        path point at max(S - (k+1) L, 0). The last segment may stick out behind the entry
        point, like the needle outside the skin. Segments with nothing to cover are parked
        at z = -1 m. A path longer than the pool shows only its last n_segments * L.
        """
        path = np.asarray(path, dtype=float).reshape(-1, 3)
        n = self._shaft_mocap.size
        L = self.shaft_segment_length
        pos = np.tile(SHAFT_PARK, (n, 1))
        quat = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        if path.shape[0] >= 2 and n > 0:
            ds = np.linalg.norm(np.diff(path, axis=0), axis=1)
            keep = np.concatenate([[True], ds > 0])
            path = path[keep]
            s = np.concatenate([[0.0], np.cumsum(ds[ds > 0])])
            if s[-1] > 0:
                s_end = s[-1] - L * np.arange(n)
                used = s_end > 0
                s_end = s_end[used]
                s_start = np.maximum(s_end - L, 0.0)
                a = np.stack([np.interp(s_start, s, path[:, j]) for j in range(3)], axis=1)
                b = np.stack([np.interp(s_end, s, path[:, j]) for j in range(3)], axis=1)
                d = b - a
                d /= np.linalg.norm(d, axis=1, keepdims=True)
                pos[used] = b - 0.5 * L * d
                # Quaternion (w, x, y, z) turning the capsule's z axis onto d:
                # half-way formula q = (1 + z.d, z x d) normalised; d = -z needs any
                # axis perpendicular to z.
                q = np.stack([1.0 + d[:, 2], -d[:, 1], d[:, 0], np.zeros(len(d))], axis=1)
                flip = q[:, 0] < 1e-9
                q[flip] = [0.0, 1.0, 0.0, 0.0]
                quat[used] = q / np.linalg.norm(q, axis=1, keepdims=True)
        self.data.mocap_pos[self._shaft_mocap] = pos
        self.data.mocap_quat[self._shaft_mocap] = quat
        mujoco.mj_kinematics(self.model, self.data)

    @property
    def tip_pos(self) -> np.ndarray:
        """Current tip position (3,) as MuJoCo has it (site ``tip_site``)."""
        return self.data.site_xpos[self.tip_site].copy()

    # ------------------------------------------------------------------ queries
    def _place_probe(self, p) -> None:
        p = np.asarray(p, dtype=float).reshape(3)
        # The probe's body has identity orientation and its geom sits at the body origin, so
        # mj_kinematics would set exactly geom_xpos = mocap_pos; writing both directly is
        # that update without re-running kinematics for the whole model on every query.
        self.data.mocap_pos[self._probe_mocap] = p
        self.data.geom_xpos[self._probe_geom] = p

    def _distance(self, geom: int) -> float:
        # Signed surface distance probe-to-geom (negative = penetration), plus the probe
        # radius: the signed distance of the probe's centre to the geom's surface.
        m, d = self.model, self.data
        return mujoco.mj_geomDistance(m, d, self._probe_geom, int(geom), DISTMAX, None) + (
            self._probe_r
        )

    def layer_at(self, p) -> int:
        """Index into ``layer_names`` of the tissue layer holding p (3,), -1 outside all.

        Uses MuJoCo's mj_geomDistance from a point probe to each layer geom (inside means
        signed distance <= LAYER_EPS). Overlaps: the last declared layer wins.
        """
        self._place_probe(p)
        return self._layer_of_probe()

    def _layer_of_probe(self) -> int:
        for i in range(self._layer_geoms.size - 1, -1, -1):
            if self._distance(self._layer_geoms[i]) <= LAYER_EPS:
                return i
        return -1

    def kappa_at(self, p) -> float:
        """Needle curvature (1/m) in the layer holding p; NaN outside all tissue.

        NaN always comes with ``layer_at(p) == -1`` and the event ``left_tissue``, which
        the runner stops on; it is never returned for a point inside tissue.
        """
        i = self.layer_at(p)
        return float(self.layer_kappa[i]) if i >= 0 else float("nan")

    def clearances(self, p) -> np.ndarray:
        """Signed distance (m) from point p to each obstacle surface, negative inside.

        Shape (n_obstacles,), order of ``obstacle_names``; from mj_geomDistance (exact for
        sphere, capsule, box; ellipsoids and meshes go through MuJoCo's convex solver).
        inf for an obstacle farther than DISTMAX (MuJoCo stops measuring there: its cap
        is not a distance).
        """
        self._place_probe(p)
        return self._clearances()

    def _clearances(self) -> np.ndarray:
        clear = np.array([self._distance(g) for g in self._obstacle_geoms], dtype=float)
        clear[clear >= DISTMAX + self._probe_r] = np.inf
        return clear

    def target_error(self, p) -> float | None:
        """Distance (m) from p to the target, None if the scene has no target."""
        if self.target_pos is None:
            return None
        return float(np.linalg.norm(np.asarray(p, dtype=float).reshape(3) - self.target_pos))

    def probe(self, p) -> Probe:
        """Every geometric fact the loop needs at tip position p, from one pass of
        distance queries: layer, clearances, target error and the events they raise."""
        self._place_probe(p)
        layer = self._layer_of_probe()
        clear = self._clearances()
        err = self.target_error(p)
        events = ["left_tissue"] if layer < 0 else []
        events += [f"hit_obstacle:{n}" for n, c in zip(self.obstacle_names, clear, strict=True)
                   if c <= 0.0]  # fmt: skip
        if err is not None and err <= self.target_tolerance:
            events.append("target_reached")
        kappa = float(self.layer_kappa[layer]) if layer >= 0 else float("nan")
        return Probe(layer, kappa, clear, err, events)

    def events(self, p) -> list[str]:
        """Events at tip position p, in this order: ``left_tissue``, ``hit_obstacle:<name>``
        (tip point on or inside the obstacle), ``target_reached`` (within the tolerance).
        """
        return self.probe(p).events


#: The <compiler> attribute that names each asset's folder (else assetdir, else the
#: model's own folder).
_ASSET_DIRS = {"mesh": "meshdir", "hfield": "meshdir", "skin": "meshdir",
               "texture": "texturedir"}  # fmt: skip


def _check_referenced_files(main: Path) -> None:
    """Every file an MJCF model names (``<include file>``, an asset's ``file``) that
    exists must be a regular file: MuJoCo reading a FIFO or a device blocks forever, in
    silence. Included files are checked in turn; what does not parse, or is missing,
    is left to MuJoCo's own one-line error."""
    import stat
    import xml.etree.ElementTree as ET

    root_dir = main.parent
    todo, seen = [main], set()
    while todo and len(seen) < 256:
        f = todo.pop()
        if f in seen:
            continue
        seen.add(f)
        try:
            tree = ET.parse(f)
        except (ET.ParseError, OSError):
            continue
        compiler = tree.getroot().find("compiler")
        for el in tree.iter():
            name = el.get("file")
            if not name:
                continue
            base = root_dir
            if compiler is not None and el.tag in _ASSET_DIRS:
                sub = compiler.get(_ASSET_DIRS[el.tag]) or compiler.get("assetdir")
                base = root_dir / sub if sub else root_dir
            cand = Path(name) if Path(name).is_absolute() else base / name
            try:
                mode = cand.stat().st_mode
            except (OSError, ValueError):
                continue
            if not stat.S_ISREG(mode):
                raise ModelError(f"<{el.tag} file={name!r}> is not a regular file (a FIFO, a "
                                 "device or a folder, which MuJoCo would block on or misread); "
                                 "allowed: a regular file", file=str(main))  # fmt: skip
            if el.tag == "include":
                todo.append(cand)
