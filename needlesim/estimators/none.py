"""No observer: the whole state is measured (measurement.type = "state", validation)."""

from __future__ import annotations

import numpy as np

from ..control import trig
from ..loop.kernel import EST_NONE
from .base import EstimatorBase


class FullStateEstimator(EstimatorBase):
    """The estimate is the measured x (with its noise) and the true angles."""

    kernel_code = EST_NONE

    def __init__(self, n: int):
        self.n = n
        self._t = np.full((n, 5), np.nan)

    @classmethod
    def from_batch(cls, batch):
        return cls(batch.n)

    def initial(self, m) -> None:
        self.update(m, np.ones(self.n, bool))

    def update(self, m, active) -> None:
        self._t = trig(np.column_stack([m.position[:, 0], m.angles[:, 1:]]))

    def estimate(self, th) -> np.ndarray:
        return self._t

    def predict(self, u, h, active, spin=False) -> None:
        pass
