"""Environments: what surrounds the tip. The loop asks one question per step.

``query(k, quat, pos, active) -> Query``: the true curvature at each tip, the extra
trajectory columns and the events that stop a run, from one pass of geometry. An
environment may also hold cameras (``imaging``, which the stereo sensor measures
with: :mod:`needlesim.sensors`), keep imaging ``frames`` and the
inserted ``path``, and add summary fields (``target_error``, ``min_clearance``).
``stopped(k, stopping)`` is told the runs (a boolean mask) that stop at step k, after
that step's query (the imaging environment keeps a frame there).
``compiled`` tells the driver that the kernel can run it (homogeneous tissue: the
curvature is a per-run constant, nothing else happens).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Query(NamedTuple):
    kappa: np.ndarray  # (N,) 1/m
    columns: dict[str, np.ndarray]  # extra columns, (N,) each
    events: list[tuple[int, str]]  # (run, event)


class Homogeneous:
    """Homogeneous tissue of curvature ``kappa`` (N,), no obstacles, no target."""

    compiled = True
    extra_columns: tuple[str, ...] = ()
    imaging = None  # no cameras (a scene's environment has them)

    def __init__(self, kappa: np.ndarray):
        self.kappa = np.asarray(kappa, float)
        self.frames: list = []
        self.path = None

    def query(self, k, quat, pos, active) -> Query:
        return Query(self.kappa, {}, [])

    def stopped(self, k: int, stopping: np.ndarray) -> None:
        pass

    def summary(self) -> dict[str, np.ndarray]:
        n = self.kappa.shape[0]
        return {"target_error": np.full(n, np.nan), "min_clearance": np.full(n, np.nan)}

    def close(self) -> None:
        pass
