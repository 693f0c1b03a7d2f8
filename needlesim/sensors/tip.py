"""The tip's true position plus Gaussian noise (imaging.mode = "none").

The noise of step k is draw k + 1 of each run's counter-based Philox stream
(:mod:`needlesim.noise`), coordinates 0, 1, 2 for x, y, z, of standard deviation
measurement.noise (m): the compiled kernel uses the same x draws, so the two drivers see
the same numbers.
"""

from __future__ import annotations

import numpy as np

from ..noise import NoiseStream
from .base import DelayedTip


class NoisyTip(DelayedTip):
    def __init__(self, batch):
        super().__init__(batch)
        self.noise = NoiseStream(batch.seeds, batch.noise)

    @classmethod
    def from_batch(cls, batch, env=None) -> NoisyTip:
        return cls(batch)

    def observe(self, k: int, seen: np.ndarray, active) -> np.ndarray:
        return seen + self.noise.at3(k + 1)
