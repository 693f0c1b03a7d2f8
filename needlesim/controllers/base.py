"""What a controller is: the interface the drivers call, and defaults for the rest.

Over the N runs of a batch (arrays of N rows), at each control step k the drivers call,
in this order: ``begin``, ``events``, ``kappa_value``, ``bevel_sign``, (``initial`` at
k = 0), ``command``; then over the step ``pieces`` and, per piece, ``advance`` (and
``flip`` after a piece that ends a bevel flip). :class:`Controller` is the interface a
new controller implements (checked structurally, ``isinstance(c, Controller)``);
:class:`ControllerBase` gives the parts that most controllers leave as they are.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .._jit import jit as njit
from .._parts import Part

_hook = njit(cache=True, error_model="numpy", inline="always")


@_hook
def no_consts(p):
    """No constants: the empty tuple."""
    return ()


@_hook
def no_law(x, sb, cb, sg, cg, th, c):
    """No spin at all."""
    return 0.0


@_hook
def no_start(z, x, sb, cb, sg, th, c):
    """No state to start."""


@_hook
def no_rates(s, o, x, sb, cb, sg, cg, th, u, c, outs, r):
    """No continuous state."""


@_hook
def no_sampled(x, sb, cb, sg, cg, th, z, u, c, h):
    """No state: th as it is."""
    return th


@_hook
def no_projection(th, c):
    """th as it is."""
    return th


@dataclass(frozen=True)
class ControllerKernel:
    """A controller's compiled functions, composed into the kernel with an estimator's
    (:class:`needlesim.estimators.base.EstimatorKernel`, which says how constants are
    packed). th is the run's curvature value (controller.kappa_nominal at the start).

    With ``adapts``, th is a state: the first of the controller's states in the loop's
    state s (offset o), its ``nx`` other states after it; without, th is held. Its
    functions (numba-compiled; ``inline="always"`` for the ones called per evaluation):

    - ``law(x, sb, cb, sg, cg, th, c) -> u``: the spin input from the estimate;
    - ``start(z, x, sb, cb, sg, th, c)``: its states z (nx,) at step 0 from the estimate;
    - ``rates(s, o, x, sb, cb, sg, cg, th, u, c, outs, r)``: d/dl of th (with
      ``adapts``) and of its states into outs[r, o:...];
    - ``sampled(x, sb, cb, sg, cg, th, z, u, c, h) -> th``: one sampled step of length
      h, z in place;
    - ``project(th, c) -> th``: th back into its bounds after a continuous step.

    ``columns``: the trajectory's columns its nx states are recorded in (th is the
    kappa_hat column).
    """

    nx: int
    columns: tuple[str, ...]
    pack: Callable[[Any], np.ndarray]
    adapts: bool = False
    consts: Any = no_consts
    law: Any = no_law
    start: Any = no_start
    rates: Any = no_rates
    sampled: Any = no_sampled
    project: Any = no_projection

    def hooks(self) -> dict[str, Any]:
        """Its compiled functions by the names the composed kernel gives them."""
        names = ("consts", "law", "start", "rates", "sampled", "project")
        return {f"ctrl_{k}": getattr(self, k) for k in names}


#: One piece of a control step: (length m, u rad/m or None, the bevel spins over it, a
#: bevel flip ends with it). None: the law on the estimate predicted to the piece's start.
Piece = tuple[float, "np.ndarray | None", bool, bool]


@runtime_checkable
class Controller(Part, Protocol):
    """The spin command from the estimate, for the N runs of a batch."""

    #: Its compiled functions (:class:`ControllerKernel`), or None (the per-step driver).
    kernel: ControllerKernel | None
    #: Whether it estimates the curvature itself (an estimator that does is refused).
    estimates_kappa: bool

    @classmethod
    def from_batch(cls, batch) -> Controller:
        """The controller of a batch (:class:`needlesim.loop.batch.Batch`)."""
        ...

    def begin(self, k: int, l: float, measurement, estimator) -> None:
        """The start of step k at insertion l (m): e.g. a replan."""

    def events(self) -> list[tuple[int, str]]:
        """Events of this step that stop a run: [(run index, text)], each once."""
        ...

    def bevel_sign(self) -> np.ndarray:
        """(N,) +1 to regulate gamma about 0, -1 about pi (the signed curvature's sign)."""
        ...

    def kappa_value(self, kappa_hat: np.ndarray | None) -> np.ndarray:
        """(N,) the curvature th (1/m) the law uses this step, given the estimator's own
        estimate (None if it has none)."""
        ...

    def initial(self, t: np.ndarray, th_s: np.ndarray) -> None:
        """Step 0, with the first estimate t (N, 5: x, sin b, cos b, sin g, cos g)."""

    def command(self, t: np.ndarray, th_s: np.ndarray) -> np.ndarray:
        """(N,) the spin input u, rad/m."""
        ...

    def pieces(self, l: float, h: float, u: np.ndarray) -> list[Piece]:
        """How the step [l, l + h] is applied: one piece (h, u, False, False) unless the
        bevel spins over part of it."""
        ...

    def advance(self, t, th_s, u, h: float, active: np.ndarray, spin: bool = False) -> None:
        """The controller's own states over a piece of length h (m)."""

    def flip(self, mask: np.ndarray) -> None:
        """A bevel flip just completed on the runs of ``mask``."""

    def record(self) -> np.ndarray:
        """(N, 3) its internal states for the trajectory (zeta_1..3; NaN if none)."""
        ...

    def report(self) -> dict[str, Any]:
        """What it adds to a run's result (e.g. the plans)."""
        ...


class ControllerBase:
    """Defaults for a controller whose only law is :meth:`command`: no states, no
    events, the bevel held by ``controller.direction``, u held over each step; and
    what it requires of the scenario (:meth:`check`: nothing)."""

    kernel: ControllerKernel | None = None
    #: Whether it estimates the curvature itself (an estimator that does is then refused).
    estimates_kappa: bool = False
    #: The fields of the controller section it reads beyond the common ones (see
    #: :mod:`needlesim.fields`).
    OPTIONS: dict = {}

    @classmethod
    def check(cls, s, file: str) -> None:
        """Raise a one-line :class:`needlesim.ScenarioError` where the scenario ``s``
        does not give this controller what it needs."""

    def __init__(self, n: int, direction=-1):
        self.n = n
        self.sign = -np.broadcast_to(np.asarray(direction, float), (n,)).copy()

    def begin(self, k, l, m, est) -> None:
        pass

    def events(self) -> list[tuple[int, str]]:
        return []

    def bevel_sign(self) -> np.ndarray:
        """+1: regulate gamma about 0 (direction -1); -1: about pi (direction +1)."""
        return self.sign

    def initial(self, t, th_s) -> None:
        pass

    def pieces(self, l: float, h: float, u: np.ndarray) -> list[Piece]:
        return [(h, u, False, False)]

    def flip(self, mask) -> None:
        pass

    def advance(self, t, th_s, u, h, active, spin=False) -> None:
        pass

    def record(self) -> np.ndarray:
        return np.full((self.n, 3), np.nan)

    def report(self) -> dict[str, Any]:
        return {}


def check_initial_kappa(s, file: str, what: str) -> None:
    """controller.kappa_nominal, the initial curvature estimate (``what`` names whose),
    must lie in the projection bounds [kappa_min, kappa_max]."""
    c = s["controller"]
    if not c["kappa_min"] <= c["kappa_nominal"] <= c["kappa_max"]:
        from ..errors import ScenarioError

        raise ScenarioError(
            f"{what} {c['kappa_nominal']:g} lies outside "
            f"[kappa_min, kappa_max] = [{c['kappa_min']:g}, {c['kappa_max']:g}]",
            file=file,
            field="controller.kappa_nominal",
        )
