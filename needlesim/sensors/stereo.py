"""Stereo imaging (imaging.mode = "analytic" or "render"): the tip triangulated from the
two imaging cameras of the scene (:class:`needlesim.imaging.Imager`: projected with
pixel noise, or rendered and segmented), delayed by imaging.latency."""

from __future__ import annotations

import numpy as np

from ..errors import ScenarioError
from .base import DelayedTip


class StereoImaging(DelayedTip):
    cameras = True

    def __init__(self, batch, imager):
        super().__init__(batch)
        self.imager = imager

    @classmethod
    def from_batch(cls, batch, env) -> StereoImaging:
        imager = getattr(env, "imaging", None)
        if imager is None:
            raise ScenarioError(
                "imaging needs the cameras of a scene; allowed: scene.model or a [planar] table",
                file=batch.scenarios[0].path,
                field="imaging.mode",
            )
        return cls(batch, imager)

    @classmethod
    def check(cls, s, file: str) -> None:
        if s["measurement"]["noise"] > 0:
            raise ScenarioError(
                "with imaging the noise is imaging.pixel_noise; allowed: 0",
                file=file,
                field="measurement.noise",
            )

    def observe(self, k: int, seen: np.ndarray, active) -> np.ndarray:
        return self.imager.measure(seen[0])[0][None, :]  # a scene runs one run at a time
