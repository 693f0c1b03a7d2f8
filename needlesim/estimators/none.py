"""No observer: the whole state is measured (measurement.type = "state", validation)."""

from __future__ import annotations

import numpy as np

from .._parts import pack_nothing
from ..control import trig
from ..errors import ScenarioError
from .base import EstimatorBase, EstimatorKernel


class FullStateEstimator(EstimatorBase):
    """The estimate is the measured x (with its noise) and the true angles."""

    #: the measured x and the true angles (the defaults), no state of its own
    kernel = EstimatorKernel(nx=0, columns=(), pack=pack_nothing)
    measurements = ("state",)
    needs = "the whole state"
    latency_ok = False  # latency delays a position measurement

    @classmethod
    def check(cls, s, file: str) -> None:
        m = s["measurement"]["type"]
        if m != "state":
            from .base import _names

            raise ScenarioError(
                f"measurement.type {m!r} needs an observer; allowed: "
                f"{_names(lambda c: m in c.measurements)}",
                file=file,
                field="observer.type",
            )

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
