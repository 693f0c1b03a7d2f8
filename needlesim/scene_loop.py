"""The closed loop inside a MuJoCo scene: the :class:`needlesim.sim.Environment` of a scene.

Each step writes the kinematic model's tip pose to the needle's mocap body, takes
the true curvature from the tissue layer that holds the tip (a MuJoCo distance
query), records the clearance to every obstacle (``mj_geomDistance``) and raises
the events that stop a run: the tip leaves the tissue, touches an obstacle, or
reaches the target within its tolerance. With imaging on, the measurement is the
tip triangulated from the two imaging cameras (analytic projection or rendered
and segmented images).
"""

from __future__ import annotations

import numpy as np

from . import kinematics as kin
from .errors import ModelError
from .imaging import Imager
from .scene import Scene, resolve_model_path
from .sim import Environment


class SceneEnvironment(Environment):
    """A MuJoCo scene around N needles (the scene's MjData is shared; runs are queried in turn).

    Parameters
    ----------
    scene : the loaded scene.
    imager : an :class:`Imager` when the measurement comes from imaging, else None.
    frame_steps : control steps at which to keep the imaging cameras' frames (run 0).
    """

    extra_columns = ("layer", "min_clearance")

    def __init__(
        self,
        scene: Scene,
        n: int,
        imager: Imager | None = None,
        imaging_measures: bool = False,
        frame_steps: set[int] | frozenset[int] = frozenset(),
    ):
        self.scene = scene
        self.n = n
        self.imager = imager
        self.imaging_measures = imaging_measures and imager is not None
        self.frame_steps = set(frame_steps)
        self.frames: list[tuple[int, str, np.ndarray, np.ndarray]] = []
        self.path: list[np.ndarray] = []  # run 0's inserted path, for the visible shaft
        self._kappa = np.full(n, np.nan)
        self._layer = np.full(n, -1)
        self.min_clearance = np.full(n, np.inf)
        self.target_error = np.full(n, np.nan)

    def kappa(self, quat, p, active):
        for i in np.flatnonzero(active):
            self._layer[i] = self.scene.layer_at(p[i])
            self._kappa[i] = (
                self.scene.layer_kappa[self._layer[i]] if self._layer[i] >= 0 else np.nan
            )
        # Outside the tissue kappa is NaN for one row only: observe() raises
        # 'left_tissue' on the same step and the run stops before kappa is used.
        return self._kappa

    def observe(self, step, quat, p, active):
        R = kin.rotation_from_quat(quat)
        clearance = np.full(self.n, np.nan)
        events = []
        for i in np.flatnonzero(active):
            if i == 0:
                self.scene.set_tip_pose(R[0], p[0])
                self.path.append(p[0].copy())
            c = self.scene.clearances(p[i])
            clearance[i] = c.min() if c.size else np.inf
            self.min_clearance[i] = min(self.min_clearance[i], clearance[i])
            err = self.scene.target_error(p[i])
            if err is not None:
                self.target_error[i] = err
            events.extend((i, e) for e in self.scene.events(p[i]))
        if step in self.frame_steps and self.imager is not None and active[0]:
            self.scene.set_shaft(np.array(self.path))
            self.frames.extend((step, *f) for f in self.imager.frame(p[0]))
        layer = np.where(active, self._layer, -1).astype(float)
        return {"layer": layer, "min_clearance": clearance}, events

    def measure(self, p_delayed: np.ndarray, active: np.ndarray) -> np.ndarray | None:
        """Measured tip positions (N, 3) from imaging, or None without imaging."""
        if not self.imaging_measures:
            return None
        out = np.full((self.n, 3), np.nan)
        for i in np.flatnonzero(active):
            out[i] = self.imager.measure(p_delayed[i])[0]
        return out

    def summary(self) -> dict[str, np.ndarray]:
        return {"min_clearance": self.min_clearance, "target_error": self.target_error}


def environment_for(scenario, n: int, steps: int) -> SceneEnvironment | None:
    """Build the scene environment a scenario names (None if it names no scene)."""
    name = scenario["scene"]["model"]
    if not name:
        return None
    try:
        scene = Scene.from_file(resolve_model_path(name, scenario.path))
    except ModelError as exc:  # say which scenario field named the model
        raise ModelError(str(exc), file=scenario.path, field="scene.model") from None
    im = scenario["imaging"]
    imager = None
    if im["mode"] != "none" or im["save_frames"] > 0:
        # The pixel noise has its own stream, derived from the scenario seed.
        imager = Imager(
            scene,
            mode="render" if im["mode"] == "render" else "analytic",
            width=im["width"],
            height=im["height"],
            pixel_noise_px=im["pixel_noise"],
            rng=np.random.default_rng([scenario["seed"], 1]),
        )
    k = im["save_frames"]
    frame_steps = set(np.linspace(0, steps, k).round().astype(int).tolist()) if k else set()
    return SceneEnvironment(scene, n, imager, im["mode"] != "none", frame_steps)
