"""What a sensor is: the interface the drivers call, and the delay every sensor shares.

At each control step k the drivers call ``measure(k, pos, angles, active)`` with the
true tip positions (N, 3, m) and angles (N, 3, rad) of the N runs of a batch, and hand
the :class:`Measurement` to the estimator. ``imaging.mode`` chooses the sensor
(:data:`needlesim.registry.SENSORS`); a class's ``check`` says what it needs of the
scenario.
"""

from __future__ import annotations

from collections import deque
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from .._parts import Part


class Measurement(NamedTuple):
    """position : (N, 3) measured tip position, m. angles : (N, 3) the true (alpha,
    beta, gamma), rad, when the whole state is measured (measurement.type = "state"),
    else None."""

    position: np.ndarray
    angles: np.ndarray | None


@runtime_checkable
class Sensor(Part, Protocol):
    """What is measured of the N runs of a batch, and when."""

    #: Whether it measures through the scene's imaging cameras (then the scenario needs
    #: a scene and the sampled mode, and the environment builds the cameras).
    cameras: bool

    @classmethod
    def from_batch(cls, batch, env) -> Sensor:
        """The sensor of a batch, in its environment (which holds a scene's cameras)."""
        ...

    def measure(self, k: int, pos: np.ndarray, angles: np.ndarray, active) -> Measurement:
        """Step k's measurement of the runs of ``active``."""
        ...


class DelayedTip:
    """The tip as it was ``imaging.latency`` (in whole control steps) earlier, held at the
    entry point before the first delayed frame, observed by :meth:`observe`; a frame in
    which the tip is not found (NaN) keeps the previous measurement. The whole state
    (the true angles too) with measurement.type = "state"."""

    cameras = False

    def __init__(self, batch):
        self.latency = batch.latency_steps
        self.state = batch.measurement == "state"
        self.history: deque[np.ndarray] = deque(maxlen=self.latency + 1)
        self.last = batch.q0[:, :3].copy()

    @classmethod
    def check(cls, s, file: str) -> None:
        pass

    def observe(self, k: int, seen: np.ndarray, active) -> np.ndarray:
        """(N, 3) the measured position of the (delayed) true tip ``seen``."""
        raise NotImplementedError

    def measure(self, k: int, pos: np.ndarray, angles: np.ndarray, active) -> Measurement:
        self.history.append(pos.copy())
        seen = self.history[0]  # latency steps ago, or the oldest kept
        y = self.observe(k, seen, active)
        y = np.where(np.isfinite(y), y, self.last)
        self.last = y
        return Measurement(y, angles if self.state else None)
