"""The closed loop inside a MuJoCo scene: the environment of a scene scenario.

Each step writes the tip pose (the kinematics' own quaternion) to the needle's mocap
body, and one pass of MuJoCo distance queries (:meth:`needlesim.scene.Scene.probe`)
gives the true curvature (the tissue layer holding the tip), the clearance to every
obstacle and the events that stop a run: the tip leaves the tissue, touches an
obstacle, or reaches the target within its tolerance. With imaging on, the
measurement is the tip triangulated from the two imaging cameras (analytic
projection, or rendered and segmented images). A scene runs one run at a time.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .errors import ModelError
from .loop.environment import Query

if TYPE_CHECKING:  # MuJoCo comes in with a scene only (a homogeneous run never loads it)
    from .imaging import Imager
    from .scene import Scene


class SceneEnvironment:
    """A MuJoCo scene around one needle.

    Parameters
    ----------
    scene : the loaded scene.
    imager : an :class:`Imager` when the scenario images, else None.
    imaging_measures : the measurement comes from imaging (imaging.mode != "none").
    frame_steps : control steps at which to keep the imaging cameras' frames.
    """

    compiled = False
    extra_columns = ("layer", "min_clearance")

    def __init__(self, scene: Scene, imager: Imager | None = None,
                 imaging_measures: bool = False, frame_steps=frozenset()):  # fmt: skip
        self.scene = scene
        self._imager = imager
        #: the cameras that measure the tip (the stereo sensor's), None without imaging
        self.imaging = imager if imaging_measures else None
        self.frame_steps = set(frame_steps)
        self.frames: list[tuple[int, str, np.ndarray, np.ndarray]] = []
        self._path: list[np.ndarray] = []
        self.min_clearance = np.full(1, np.inf)
        self.target_error = np.full(1, np.nan)  # closest approach to the target, m

    @property
    def path(self) -> np.ndarray:
        """(M, 3) the inserted tip path so far, m."""
        return np.array(self._path).reshape(-1, 3)

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self._imager.cameras] if self._imager is not None else []

    def query(self, k, quat, pos, active) -> Query:
        if not active[0]:
            return Query(
                np.full(1, np.nan),
                {"layer": np.full(1, -1.0), "min_clearance": np.full(1, np.nan)},
                [],
            )
        p = pos[0]
        self.scene.set_tip_pose(quat[0], p)
        self._path.append(p.copy())
        pr = self.scene.probe(p)
        clearance = pr.clearances.min() if pr.clearances.size else np.inf
        self.min_clearance[0] = min(self.min_clearance[0], clearance)
        events = [e for e in pr.events if e != "target_reached"]
        if pr.target_error is not None:
            # The target is reached when the tip, within the tolerance, stops getting
            # closer: the run stops one row past its closest approach, which is the
            # target error (not the first row inside the tolerance).
            best = self.target_error[0]
            inside = "target_reached" in pr.events or best <= self.scene.target_tolerance
            if inside and pr.target_error >= best:
                events.append("target_reached")
            self.target_error[0] = np.fmin(best, pr.target_error)
        if k in self.frame_steps:
            self._keep_frame(k, p)
        # Outside the tissue kappa is NaN for one row only: the event 'left_tissue'
        # stops the run on the same step, before kappa is used.
        cols = {"layer": np.array([float(pr.layer)]), "min_clearance": np.array([clearance])}
        return Query(np.array([pr.kappa]), cols, [(0, e) for e in events])

    def _keep_frame(self, k: int, p: np.ndarray) -> None:
        if self._imager is not None and (not self.frames or self.frames[-1][0] != k):
            self.scene.set_shaft(self.path)
            self.frames.extend((k, *f) for f in self._imager.frame(p))

    def stopped(self, k: int, stopping: np.ndarray) -> None:
        """A run that stops early (an event, a non-finite state, Ctrl-C) keeps a frame of
        its last pose too: the evenly spread frame steps would leave a stale last one."""
        if self.frame_steps and stopping[0] and self._path:
            self._keep_frame(k, self._path[-1])

    def summary(self) -> dict[str, np.ndarray]:
        return {
            "min_clearance": self.min_clearance.copy(),
            "target_error": self.target_error.copy(),
        }

    def close(self) -> None:
        if self._imager is not None:
            self._imager.close()


def environment_for(scenario, steps: int) -> SceneEnvironment | None:
    """The scene environment a scenario names (None if it names none): its MJCF
    ``scene.model``, or for a planar scenario the scene built from its [planar] table
    (cylinders and boxes for its circles and rects, its target, tissue of needle.kappa),
    so 3D execution, clearance and events use the geometry the planner saw."""
    name = scenario["scene"]["model"]
    if not name and not scenario["planar"]:
        return None
    from .imaging import Imager
    from .scene import Scene, resolve_model_path

    try:
        if name:
            scene = Scene.from_file(resolve_model_path(name, scenario.path))
        else:
            from .planning import problem_for
            from .planning.scene_builder import mjcf_from_problem

            xml = mjcf_from_problem(problem_for(scenario), kappa=scenario["needle"]["kappa"])
            scene = Scene.from_xml_string(xml, file=f"{scenario.path} [planar]")
    except ModelError as exc:  # say which scenario field named the model
        raise ModelError(str(exc), file=scenario.path, field="scene.model") from None
    im = scenario["imaging"]
    from .registry import SENSORS

    cameras = SENSORS[im["mode"]].cameras  # the sensor measures through the cameras
    imager = None
    if cameras or im["save_frames"] > 0:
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
    return SceneEnvironment(scene, imager, cameras, frame_steps)
