"""A batch: N scenarios that share their structure, as arrays with a leading run axis.

What a batch's runs must share is defined here once (:func:`structure`); everything
else (true kappa, initial pose, gains, eps, noise, seed, ...) may differ per run.
:func:`needlesim.simulate` groups any list of scenarios by :func:`structure`, so any
field may vary across a sweep.

The numbers travel to the compiled code in three typed bundles (numba accepts
namedtuples of arrays): :class:`Params` (constant per run), :class:`State` (what a
step advances) and :class:`Stats` (the streaming summary).
"""

from __future__ import annotations

import functools
import math
from collections import namedtuple
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .. import control as ctl
from ..errors import ScenarioError
from ..scenario import split_field

# |u| counts as saturated when it is within this fraction of u_max: the law clips
# exactly to u_max, so any tolerance far above rounding and far below 1 works.
SAT_REL = 1e-9

#: Per-run constants, each (N,) or (N, 3) / (N, 3, 3).
Params = namedtuple(
    "Params",
    [
        "kappa",  # (N,) true curvature of homogeneous tissue, 1/m
        "gains",  # (N, 3) k1, k2, k3 of v = -k . w
        "u_max",  # (N,) |u| bound, rad/m
        "u_sat",  # (N,) |u| from which a step counts as saturated
        "sb_max",  # (N,) sin(beta_max)
        "sg_max",  # (N,) sin(gamma_max)
        "c_min",  # (N,) cos(beta_max) cos(gamma_max)
        "gam",  # (N,) adaptation gain Gamma
        "lam",  # (N, 3) diagonal of Lambda, 1/m
        "P",  # (N, 3, 3) Lyapunov matrix
        "kmin",  # (N,) projection bounds of kappa_hat, 1/m
        "kmax",
        "settle_x_tol",  # (N,) m
        "settle_angle_tol",  # (N,) rad
        "rtol",  # (N,) Dormand-Prince relative tolerance (continuous mode)
        "atol",  # (N,) and absolute tolerance, in each state component's unit
    ],
)
#: What a step advances, per run.
State = namedtuple(
    "State",
    [
        "quat", "pos",  # (N, 4), (N, 3) sampled mode: the exact plant
        # at the current row: q (N, 6), the estimator's states xe (N, est_nx), the
        # curvature value th (N,), the controller's other states xc (N, ctrl_nx)
        "q", "xe", "th", "xc",
        # continuous mode, error-controlled: the integrator's state (N, NX) at dp_l (N,),
        # its next step dp_h; the last step's start dp_y0, length dp_hl, stages dp_k
        # (N, 7, NX), whose rows 0..3 hold its dense output's coefficients once it is
        # accepted (for the rows inside it); NX: the kernel's layout
        # (:class:`needlesim.loop.compose.Layout`)
        "dp_y", "dp_l", "dp_h", "dp_y0", "dp_hl", "dp_k",
        "dp_n",  # (N,) steps taken; -1: stalled (DP_MAX_STEPS or the step underflowed)
    ],
)  # fmt: skip
#: The streaming summary, per run (see :func:`needlesim.core.summarise`).
Stats = namedtuple("Stats", ["max_abs", "final", "last_bad_l", "final_l", "saturated", "sumsq"])


def control_step(s) -> float:
    """Control step of a scenario, m: speed / rate (sampled), or the spacing of the output
    rows (continuous; with integrator rk4 also its step)."""
    m = s["measurement"]
    return s["insertion"]["speed"] / m["rate"] if m["mode"] == "sampled" else m["step"]


def latency_steps(s) -> int:
    """Image latency in control steps (the latency in s times speed, over the step)."""
    return round(s["imaging"]["latency"] * s["insertion"]["speed"] / control_step(s))


#: The fields whose values set a batch's structure; they must be equal across a batch.
STRUCTURE_FIELDS = (
    "controller.type",
    "observer.type",
    "measurement.type",
    "measurement.mode",
    "measurement.integrator",
    "insertion.length",
)


def runs_alone(s) -> bool:
    """A scene or planar scenario runs in a batch of its own (see :func:`structure`)."""
    return bool(s["scene"]["model"] or s["planar"])


def _column(scenarios, dotted: str) -> np.ndarray:
    section, key = split_field(dotted)  # (once, not per run: a batch reads ~20 fields)
    if section:
        return np.array([s[section][key] for s in scenarios], dtype=float)
    return np.array([s[key] for s in scenarios], dtype=float)


def structure(s, index: int = 0) -> tuple:
    """What runs of one batch must share. A scene or planar scenario runs in a batch of
    its own (``index`` tells runs apart): its environment and planner are Python code
    queried per run, so batching buys nothing, and each run keeps its own imaging noise
    stream."""
    key = tuple(s.get_field(f) for f in STRUCTURE_FIELDS) + (control_step(s), latency_steps(s))
    return key + (("alone", index),) if runs_alone(s) else key


def group(scenarios: Sequence) -> list[list[int]]:
    """Indices of ``scenarios`` grouped into batches by :func:`structure`, in order."""
    if len(scenarios) == 1:  # (one run: one batch, nothing to compare)
        return [[0]]
    groups: dict[tuple, list[int]] = {}
    for i, s in enumerate(scenarios):
        groups.setdefault(structure(s, i), []).append(i)
    return list(groups.values())


@dataclass
class Batch:
    """N runs of one structure. Build with :meth:`from_scenarios`."""

    scenarios: list
    controller: str
    observer: str
    measurement: str
    mode: str
    integrator: str
    length: float
    dl: float
    latency_steps: int
    q0: np.ndarray  # (N, 6) x, y, z, alpha, beta, gamma
    kappa_nominal: np.ndarray  # (N,) 1/m
    noise: np.ndarray  # (N,) m
    seeds: np.ndarray  # (N,) int
    settle_hold: np.ndarray  # (N,) m
    params: Params

    @property
    def n(self) -> int:
        return len(self.scenarios)

    @property
    def steps(self) -> int:
        """Number of control steps; the last one may be shorter so the run ends at length."""
        return max(1, math.ceil(self.length / self.dl - 1e-9))

    @functools.cached_property
    def lengths(self) -> np.ndarray:
        """Insertion length at each row 0..K; the last step may be shorter. (Computed
        once: a batch's dl and length do not change.)"""
        return np.minimum(np.arange(self.steps + 1) * self.dl, self.length)

    @property
    def short_last_step(self) -> bool:
        """Whether the final step differs from dl by more than rounding (1e-9 relative)."""
        ls = self.lengths
        return self.steps >= 1 and abs((ls[-1] - ls[-2]) - self.dl) > 1e-9 * self.dl

    def col(self, dotted: str) -> np.ndarray:
        """One numeric field of every run, (N,) or (N, 3) for list fields."""
        return _column(self.scenarios, dotted)

    @classmethod
    def from_scenarios(cls, scenarios: Sequence) -> Batch:
        scenarios = list(scenarios)
        s0 = scenarios[0]
        key0 = structure(s0) if len(scenarios) > 1 else None
        for i, s in enumerate(scenarios[1:], 1):
            if structure(s, i if runs_alone(s) else 0) != key0:
                diff = [f for f in STRUCTURE_FIELDS if s.get_field(f) != s0.get_field(f)]
                what = ", ".join(diff) or "the control step, latency steps or scene"
                raise ScenarioError(
                    f"differs from the batch's first run ({what}); allowed: runs of one "
                    "structure in a batch (needlesim.simulate groups a list by itself)",
                    file=s.path,
                    field=diff[0] if diff else None,
                )

        def col(dotted):
            return _column(scenarios, dotted)

        dl = control_step(s0)
        q0 = np.array([[s["initial"][k] for k in ("x", "y", "z", "alpha", "beta", "gamma")]
                       for s in scenarios], dtype=float)  # fmt: skip
        beta_max, gamma_max, u_max = (
            col(f"controller.{k}") for k in ("beta_max", "gamma_max", "u_max")
        )
        ap = ctl.AdaptiveParams.build(
            col("controller.adaptation_gain"), col("controller.lambda_poles"), col("controller.q"),
            col("controller.kappa_min"), col("controller.kappa_max"),
        )  # fmt: skip
        b = cls(
            scenarios=scenarios,
            controller=s0["controller"]["type"],
            observer=s0["observer"]["type"],
            measurement=s0["measurement"]["type"],
            mode=s0["measurement"]["mode"],
            integrator=s0["measurement"]["integrator"],
            length=s0["insertion"]["length"],
            dl=dl,
            latency_steps=latency_steps(s0),
            q0=q0,
            kappa_nominal=col("controller.kappa_nominal"),
            noise=col("measurement.noise"),
            seeds=np.array([s["seed"] for s in scenarios], dtype=np.int64),
            settle_hold=col("summary.settle_hold"),
            params=None,  # set below, once the lengths are known
        )
        c = np.ascontiguousarray
        b.params = Params(
            kappa=col("needle.kappa"),
            gains=np.array([ctl.gains_from_poles(s["controller"]["poles"]) for s in scenarios]),
            u_max=u_max,
            u_sat=u_max * (1.0 - SAT_REL),
            sb_max=np.sin(beta_max),
            sg_max=np.sin(gamma_max),
            c_min=np.cos(beta_max) * np.cos(gamma_max),
            gam=ap.gamma,
            lam=c(ap.lam),
            P=c(ap.P),
            kmin=ap.kappa_min,
            kmax=ap.kappa_max,
            settle_x_tol=col("summary.settle_x_tol"),
            settle_angle_tol=col("summary.settle_angle_tol"),
            rtol=col("measurement.rtol"),
            atol=col("measurement.atol"),
        )  # fmt: skip
        return b

    def initial_state(self, layout=None) -> State:
        """The state at step 0; ``layout`` (:class:`needlesim.loop.compose.Layout`) sizes
        the parts' states and the integrator's (none without: the per-step driver's
        parts keep their own)."""
        from ..kinematics import pose_from_coordinates

        n = self.n
        ne, nc, nx = (layout.est_nx, layout.ctrl_nx, layout.nx) if layout else (0, 0, 0)
        if self.mode == "sampled":
            quat, pos = pose_from_coordinates(self.q0)
        else:  # the continuous mode integrates q; it never reads the pose (NaN shows it)
            quat, pos = np.full((n, 4), np.nan), np.full((n, 3), np.nan)
        return State(
            quat=np.ascontiguousarray(quat),
            pos=np.ascontiguousarray(pos),
            q=self.q0.copy(),
            xe=np.full((n, ne), np.nan),
            th=self.kappa_nominal.copy(),
            xc=np.full((n, nc), np.nan),
            dp_y=np.zeros((n, nx)),
            dp_l=np.zeros(n),
            dp_h=np.zeros(n),
            dp_y0=np.zeros((n, nx)),
            dp_hl=np.zeros(n),
            dp_k=np.zeros((n, 7, nx)),
            dp_n=np.zeros(n),
        )

    def initial_stats(self) -> Stats:
        n = self.n
        return Stats(
            max_abs=np.zeros((n, 3)),
            final=np.full((n, 4), np.nan),
            last_bad_l=np.full(n, -np.inf),
            final_l=np.zeros(n),
            saturated=np.zeros(n),
            sumsq=np.zeros((n, 4)),
        )

    def settle_length(self, stats: Stats) -> np.ndarray:
        """First row length after which the settle test holds to the end; NaN if never.

        The settle point is the row after the last failing one (the grid's own lengths,
        so a shorter final step is handled); "settled" also needs the test to have held
        over at least ``summary.settle_hold`` at the end of the run, so a run that only
        dips inside the tolerance on its last rows does not count.
        """
        lengths, last_bad, final_l = self.lengths, stats.last_bad_l, stats.final_l
        never_bad = np.isinf(last_bad)
        idx = np.searchsorted(lengths, np.where(never_bad, -1.0, last_bad), side="right")
        out = np.where(never_bad, 0.0, lengths[np.minimum(idx, lengths.size - 1)])
        ok = (last_bad < final_l) & (final_l - out >= self.settle_hold - 1e-12)
        return np.where(ok, out, np.nan)
