"""What is measured, and when: the tip position with noise, latency and imaging.

:class:`Sensor` gives, at control step k, the tip as it was ``latency_steps`` earlier
(held at the entry point before the first delayed frame), measured by the
environment's imaging when it has it, or as the true position plus Gaussian noise.
The noise of step k is draw k + 1 of each run's counter-based Philox stream
(:mod:`needlesim.noise`), coordinates 0, 1, 2 for x, y, z: the compiled kernel uses
the same x draws, so the two drivers see the same numbers. A frame in which the tip
is not found (NaN) keeps the previous measurement.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from .noise import NoiseStream


class Measurement(NamedTuple):
    """position : (N, 3) measured tip position, m. angles : (N, 3) the true (alpha,
    beta, gamma), rad, when the whole state is measured (measurement.type = "state"),
    else None."""

    position: np.ndarray
    angles: np.ndarray | None


class Sensor:
    def __init__(
        self,
        batch,
        imager: Callable[[np.ndarray, np.ndarray], np.ndarray | None] | None = None,
    ):
        self.noise = NoiseStream(batch.seeds, batch.noise)
        self.latency = batch.latency_steps
        self.state = batch.measurement == "state"
        self.imager = imager
        self.history: deque[np.ndarray] = deque(maxlen=self.latency + 1)
        self.last = batch.q0[:, :3].copy()

    def measure(self, k: int, pos: np.ndarray, angles: np.ndarray, active) -> Measurement:
        self.history.append(pos.copy())
        seen = self.history[0]  # latency steps ago, or the oldest kept
        imaged = self.imager(seen, active) if self.imager is not None else None
        y = seen + self.noise.at3(k + 1) if imaged is None else imaged
        y = np.where(np.isfinite(y), y, self.last)
        self.last = y
        return Measurement(y, angles if self.state else None)
