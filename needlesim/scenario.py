"""Scenario files: one TOML file, validated on load against a declared schema.

Every field, its type, default, unit and allowed range is declared once in
``SCHEMA``; unknown keys are rejected. Errors are one line naming the file, the
dotted field and what is allowed (:class:`needlesim.errors.ScenarioError`).
``--set section.key=value`` overrides go through the same validation.
"""

from __future__ import annotations

import copy
import json
import math
import numbers
import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ScenarioError
from .fields import _UNIT_RE, Field, _c, _f, _l3, _Registered, _registered  # noqa: F401

PI_2 = math.pi / 2
# Control steps per run at most: 5e6 rows of ~20 float columns are ~0.8 GB.
MAX_STEPS = 5_000_000

# Reasons shared by several bounds.
_WHY_KAPPA = "100 1/m (a 1 cm radius): beyond what needles achieve in tissue (about 0.5-50 1/m)"
_WHY_LENGTH = "10 m: the largest insertion.length"
_WHY_TISSUE = "10 cm: beyond any tissue volume's size"
_WHY_SPIN = "1e6 rad/m: 160 turns per mm"

SCHEMA: dict[str, dict[str, Field]] = {
    "": {
        "name": Field("str", "unnamed", "Short name of the scenario."),
        "description": Field("str", "", "One or two sentences on what the scenario shows."),
        "seed": Field(
            "int",
            0,
            "Seed of the random generator (measurement noise).",
            lo=0,
            hi=2**63 - 1,
            why="a 64-bit signed seed",
        ),
    },
    "needle": {
        "kappa": _f(
            6.0,
            "True curvature of the needle in tissue, 1/m (radius 1/kappa). "
            "A scene's tissue layers override it.",
            lo=0.0,
            lo_open=True,
            hi=100.0,
            why=_WHY_KAPPA,
        ),
    },
    "insertion": {
        "length": _f(
            0.3,
            "Insertion length, m.",
            lo=0.0,
            lo_open=True,
            hi=10.0,
            why="10 m: the paper's case is 4 m read in centimetres; a real needle is under 0.3 m",
        ),
        "speed": _f(
            1e-3,
            "Insertion speed u1, m/s.",
            lo=0.0,
            lo_open=True,
            hi=1.0,
            why="1 m/s: insertion speeds are 0.1-10 mm/s",
        ),
    },
    "initial": {
        "x": _f(
            0.0,
            "Initial tip x (distance to the plane x = 0), m.",
            lo=-10.0,
            hi=10.0,
            why=_WHY_LENGTH,
        ),
        "y": _f(0.0, "Initial tip y, m.", lo=-10.0, hi=10.0, why=_WHY_LENGTH),
        "z": _f(
            0.0,
            "Initial tip z (depth), m.",
            lo=-10.0,
            hi=10.0,
            why=_WHY_LENGTH,
        ),
        "alpha": _f(
            0.0,
            "Initial alpha (yaw in the plane), rad.",
            lo=-math.pi,
            hi=math.pi,
            why="an angle, one turn",
        ),
        "beta": _f(
            0.0,
            "Initial beta (pitch out of the plane), rad.",
            lo=-PI_2,
            hi=PI_2,
            lo_open=True,
            hi_open=True,
            why="the Euler angles are singular at +-pi/2",
        ),
        "gamma": _f(
            0.0, "Initial gamma (roll), rad.", lo=-math.pi, hi=math.pi, why="an angle, one turn"
        ),
    },
    "controller": {
        "type": Field(
            "str",
            "adaptive",
            "Plane-stabilising controller: a name in needlesim.controllers.REGISTRY "
            "('kallem_cowan', 'adaptive', 'none', and any registered since).",
            choices=_registered("controllers"),
        ),
        "direction": Field(
            "int",
            -1,
            "In-plane bending direction the controller holds: -1 (bevel gamma about 0, "
            "the paper's) or +1 (bevel flipped, gamma about pi), as a plan's segment "
            "direction (+1 turns the heading from +z toward +y). The law runs on the "
            "signed curvature -direction * kappa_hat (the reduced model's symmetry).",
            lo=-1,
            hi=1,
            why="a sign",
        ),
        "poles": _l3(
            [-25.0, -25.0, -25.0],
            "Closed-loop poles of w''' = v, 1/m (all real parts < 0).",
            hi=0.0,
            hi_open=True,
            lo=-1e5,
            why="1e5 1/m: a time constant of 10 um of insertion, far below any imaging resolution",
        ),
        "kappa_nominal": _f(
            6.0,
            "Nominal curvature of the baseline, and the initial "
            "estimate kappa_hat(0) of the adaptive controller, 1/m.",
            lo=0.0,
            lo_open=True,
            hi=100.0,
            why=_WHY_KAPPA,
        ),
        "adaptation_gain": _f(
            100.0,
            "Adaptation gain Gamma > 0.",
            lo=0.0,
            lo_open=True,
            hi=1e9,
            why="1e9: far beyond the stable range of the adaptation (the paper uses 1-100)",
        ),
        "lambda_poles": _l3(
            [-50.0, -50.0, -50.0],
            "Diagonal of the Hurwitz matrix Lambda of the auxiliary system, 1/m.",
            hi=0.0,
            hi_open=True,
            lo=-1e5,
            why="1e5 1/m, as the poles",
        ),
        "q": _l3(
            [1.0, 1.0, 1.0],
            "Diagonal of Q > 0 in Lambda'P + P Lambda = -Q.",
            lo=0.0,
            lo_open=True,
            hi=1e6,
            why="1e6: Q's scale only weighs the adaptation; beyond it P is ill-conditioned",
        ),
        "kappa_min": _f(
            1.0,
            "Lower projection bound on kappa_hat, 1/m.",
            lo=0.0,
            lo_open=True,
            hi=100.0,
            why=_WHY_KAPPA,
        ),
        "kappa_max": _f(
            30.0,
            "Upper projection bound on kappa_hat, 1/m.",
            lo=0.0,
            lo_open=True,
            hi=100.0,
            why=_WHY_KAPPA,
        ),
        "u_max": _f(
            3000.0,
            "Bound on |u| = |spin rate / insertion speed|, rad/m "
            "(e.g. pi rad/s at 1 mm/s is 3142 rad/m).",
            lo=0.0,
            lo_open=True,
            hi=1e6,
            why=_WHY_SPIN,
        ),
        "beta_max": _f(
            1.2,
            "Saturation of the estimated |beta|, rad (peaking guard).",
            lo=0.0,
            hi=PI_2,
            lo_open=True,
            hi_open=True,
            why="the law is singular at pi/2",
        ),
        "gamma_max": _f(
            1.3,
            "Saturation of the estimated |gamma|, rad (peaking guard).",
            lo=0.0,
            hi=PI_2,
            lo_open=True,
            hi_open=True,
            why="the law is singular at pi/2",
        ),
    },
    "observer": {
        "type": Field(
            "str",
            "high_gain",
            "State observer, a name in needlesim.estimators.REGISTRY; 'none' needs "
            "measurement.type = 'state'; 'ekf' (extended Kalman filter on the 6-DOF model "
            "with kappa as a state, needlesim/estimators/ekf.py) needs measurement.type = "
            "'position' and the sampled mode, and then gives the controller its kappa "
            "estimate (kappa_nominal is the filter's initial kappa).",
            choices=_registered("estimators"),
        ),
        # the observers' own options: each estimator's OPTIONS (assembled below)
    },
    "measurement": {
        "type": _c(
            "x",
            "What the controller measures: 'x' (the paper), 'state' (the true "
            "p, for validation) or 'position' (tip x, y, z, as stereo imaging gives).",
            "x",
            "state",
            "position",
        ),
        "mode": _c(
            "sampled",
            "'sampled': observer and controller run at the measurement "
            "rate, the plant steps exactly in between. 'continuous': the whole "
            "closed loop integrated by fixed-step RK4 (replicates the paper).",
            "sampled",
            "continuous",
        ),
        "rate": _f(
            7.5,
            "Measurement (image) rate, Hz; the control step is speed / rate.",
            lo=0.0,
            lo_open=True,
            hi=1e6,
            why="1 MHz: beyond any imaging",
        ),
        "integrator": _c(
            "dopri5",
            "Integrator of the continuous mode: 'dopri5' (Dormand-Prince 5(4) with step-size "
            "control to rtol / atol and dense output onto the rows), 'rodas4' (Hairer and "
            "Wanner's L-stable Rosenbrock method of order 4, error-controlled the same way: "
            "for a stiff loop, e.g. a high-gain observer with a small eps, where dopri5 "
            "warns) or 'rk4' (classical RK4 at the fixed step measurement.step, as the "
            "paper's figures; warns where the step is too coarse for the loop's fastest "
            "pole).",
            "dopri5",
            "rodas4",
            "rk4",
        ),
        "rtol": _f(
            1e-8,
            "dopri5 and rodas4: relative tolerance of each step's local error.",
            lo=1e-13,
            hi=1e-2,
            why="1e-13: rounding; 1e-2: a looser integration is not worth its rows",
        ),
        "atol": _f(
            1e-10,
            "dopri5 and rodas4: absolute tolerance of each step's local error, in each state "
            "component's unit (m, rad, 1/m, ...).",
            lo=1e-16,
            hi=1e-3,
            why="1e-16: rounding of unit-size values; 1e-3: a millimetre",
        ),
        "step": _f(
            1e-4,
            "Continuous mode: spacing of the output rows, m (rk4: also its fixed step).",
            lo=1e-8,
            lo_open=False,
            hi=0.1,
            why="10 nm to 10 cm: below 10 nm a 1 m insertion is 1e8 steps",
        ),
        "noise": _f(
            0.0,
            "Standard deviation of the position noise on each measured "
            "coordinate, m (about 4e-4 for ultrasound).",
            lo=0.0,
            hi=0.1,
            why=_WHY_TISSUE,
        ),
    },
    "scene": {
        "model": Field(
            "str",
            "",
            "MJCF scene (relative to the scenario file or models/); "
            "empty: homogeneous tissue of needle.kappa, no obstacles.",
        ),
    },
    "imaging": {
        "mode": Field(
            "str",
            "none",
            "The sensor, a name in needlesim.sensors.REGISTRY: 'none' (true position plus "
            "measurement.noise), 'analytic' (projected into both imaging cameras of a "
            "scene, pixel noise, triangulated) or 'render' (rendered, segmented, "
            "triangulated).",
            choices=_registered("sensors"),
        ),
        "pixel_noise": _f(
            0.0,
            "Standard deviation of the pixel noise on u and v, px.",
            lo=0.0,
            hi=100.0,
            why="100 px: beyond it the tip is not found in the image",
        ),
        "latency": _f(
            0.0,
            "Image latency, s: the controller sees the tip as it was "
            "latency * speed of insertion earlier.",
            lo=0.0,
            hi=60.0,
            why="60 s: a minute between image and control",
        ),
        "width": Field(
            "int",
            640,
            "Imaging camera width, px.",
            lo=16,
            hi=1920,
            why="16 px to full HD: MuJoCo's offscreen buffer",
        ),
        "height": Field(
            "int",
            480,
            "Imaging camera height, px.",
            lo=16,
            hi=1440,
            why="16 px to full HD: MuJoCo's offscreen buffer",
        ),
        "save_frames": Field(
            "int",
            0,
            "Imaging frames to save as PNG (evenly spread over the run) to OUT/frames/.",
            lo=0,
            hi=100,
            why="100 PNGs: enough to page through, bounded in disk",
        ),
    },
    "planning": {
        "planner": _c(
            "rrt",
            "Planner of a planar scenario (one with a [planar] table): 'rrt' (kinodynamic "
            "RRT over exact arcs), 'smr' (Stochastic Motion Roadmap), 'ompl' (OMPL, optional).",
            "rrt",
            "smr",
            "ompl",
        ),
        "replan_interval": _f(
            0.01,
            "Insertion length between replans from the current estimate, m (0: never).",
            lo=0.0,
            hi=10.0,
            why=_WHY_LENGTH,
        ),
        "max_expansions": Field(
            "int",
            25_000,
            "Planning budget of each planner call, in expansions (arcs tried from a tree "
            "node: an RRT iteration or an SMR exploration step tries one per control, 5 by "
            "default; an OMPL iteration one), so the same seed gives the same plan on any "
            "machine and under any load.",
            lo=1,
            hi=10_000_000,
            why="1e7 expansions: hours of planning per plan",
        ),
        "time_limit": _f(
            60.0,
            "Wall-clock guard of each planner call, s: a search it ends says so (reason "
            "'time_limit'), and only then does the plan depend on the machine.",
            lo=0.0,
            lo_open=True,
            hi=3600.0,
            why="an hour per plan",
        ),
        "on_no_plan": _c(
            "stop",
            "What a run does when its first plan is not found: 'stop' (stopped_reason "
            "'no_plan', nothing inserted) or 'straight' (insert straight ahead, replanning "
            "every replan_interval).",
            "stop",
            "straight",
        ),
        "goal_tolerance": _f(
            0.001,
            "A plan aims within this of the target, m (the target's own tolerance if no "
            "plan reaches that): room for the execution's errors.",
            lo=0.0,
            lo_open=True,
            hi=0.1,
            why="10 cm: beyond any target",
        ),
        "cycle_length": _f(
            0.002,
            "Duty-cycled insertion: length of one cycle, m (Minhas et al. 2007).",
            lo=0.0,
            lo_open=True,
            hi=0.1,
            why="10 cm: a duty cycle is a few mm",
        ),
        "duty_cycling": _c(
            "spin",
            "How a duty cycle d is made: 'spin' (Minhas et al. 2007: each cycle spins whole "
            "turns for a fraction d of it and holds the bevel for the rest) or 'flip' (each "
            "cycle holds the plan's bevel for a fraction 1 - d/2 and the other bevel for d/2, "
            "with a bevel flip between: the plane controller acts throughout). Either gives "
            "an effective curvature of about kappa (1 - d).",
            "spin",
            "flip",
        ),
        "spin_rate": _f(
            25133.0,
            "Duty-cycled insertion and bevel flips: spin rate while spinning, rad/m (4 turns "
            "per mm; each cycle spins whole turns, at a rate within a factor 2 of this).",
            lo=0.0,
            lo_open=True,
            hi=1e6,
            why=_WHY_SPIN,
        ),
    },
    "uncertainty": {
        "kappa_error": _f(
            0.0,
            "needlesim compare: relative error of the curvature the planner and the "
            "controller assume (controller.kappa_nominal = needle.kappa (1 +/- e)).",
            lo=0.0,
            hi=0.9,
            why="0.9: a curvature off by more than 90 % leaves nothing to plan with",
        ),
        "x0": _f(
            0.0,
            "needlesim compare: out-of-plane start offset |x(0)|, m.",
            lo=0.0,
            hi=0.1,
            why=_WHY_TISSUE,
        ),
        "beta0": _f(
            0.0,
            "needlesim compare: out-of-plane start angle |beta(0)|, rad.",
            lo=0.0,
            hi=1.0,
            why="1 rad: near the Euler singularity at pi/2",
        ),
        "gamma0": _f(
            0.0,
            "needlesim compare: bevel roll error |gamma(0)|, rad.",
            lo=0.0,
            hi=1.0,
            why="1 rad: near the law's singularity at pi/2",
        ),
    },
    "summary": {
        "settle_x_tol": _f(
            5e-4,
            "Settled when |x| stays below this, m ...",
            lo=0.0,
            lo_open=True,
            hi=1.0,
            why="1 m: beyond any tissue volume's size",
        ),
        "settle_angle_tol": _f(
            0.05,
            "... and |beta|, |gamma| stay below this, rad.",
            lo=0.0,
            lo_open=True,
            hi=3.2,
            why="pi: every angle is within it",
        ),
        "settle_hold": _f(
            0.01,
            "... and the test held over at least this length at the end of the run, m "
            "(a run that only dips inside the tolerance on its last rows is not settled).",
            lo=0.0,
            hi=10.0,
            why=_WHY_LENGTH,
        ),
    },
}


#: The section each kind of part declares its options in.
PART_SECTIONS = {"estimators": "observer", "controllers": "controller", "sensors": "imaging"}


def add_part_options(kind: str, cls) -> None:
    """Add a part's ``OPTIONS`` (name -> :class:`Field`) to its kind's section of the
    schema; a name that another part declares differently is refused."""
    from .errors import NeedlesimError

    section = SCHEMA[PART_SECTIONS[kind]]
    for key, field in getattr(cls, "OPTIONS", {}).items():
        if not isinstance(field, Field):
            raise NeedlesimError(f"{cls.__name__}.OPTIONS[{key!r}] is {field!r}; allowed: a "
                                 "needlesim.fields.Field", file=f"needlesim.{kind}.register()",
                                 field="cls")  # fmt: skip
        if key in section and section[key] is not field:
            raise NeedlesimError(
                f"{cls.__name__}.OPTIONS[{key!r}]: {PART_SECTIONS[kind]}.{key} is declared "
                "already; allowed: a field name of its own (e.g. prefixed by the part's)",
                file=f"needlesim.{kind}.register()",
                field="cls",
            )
        section[key] = field


def _assemble() -> None:
    """The parts' own options, in registry order (the observer's: none, the high-gain
    observer's a and eps, the EKF's ekf_*), after each section's common fields."""
    from . import registry

    for kind in PART_SECTIONS:
        reg = getattr(registry, kind.upper())
        for name in reg:
            add_part_options(kind, reg[name])


_assemble()


def _planar_table(table, scenario: dict, file: str) -> dict:
    """The ``[planar]`` table: validated by the planar problem it describes."""
    from .planning.problem import PlanarProblem

    PlanarProblem.from_table(table, scenario["needle"]["kappa"], file)
    return copy.deepcopy(table)


#: Free-form tables validated as a whole (not field by field): name -> check(table,
#: the validated scenario so far, file) -> the table to keep. Absent: {}.
TABLES = {"planar": _planar_table}


class _Frozen(Mapping):
    """A read-only mapping whose keys also read as attributes."""

    __slots__ = ()

    def __getattr__(self, key):
        if key.startswith("_"):
            raise AttributeError(key)
        try:
            return self[key]
        except KeyError:
            raise AttributeError(key) from None

    def __setattr__(self, key, value):
        raise AttributeError("a scenario is frozen; use Scenario.replace(...)")


class Section(_Frozen):
    """One read-only table of a scenario: ``s.controller.poles`` or ``s["controller"]["poles"]``."""

    __slots__ = ("_d",)

    def __init__(self, d: dict):
        object.__setattr__(self, "_d", d)

    def __getitem__(self, key):
        return self._d[key]

    def __reduce__(self):
        return (Section, (self._d,))

    def __iter__(self):
        return iter(self._d)

    def __len__(self):
        return len(self._d)

    def __repr__(self):
        return f"Section({self._d!r})"


def _freeze(v):
    if isinstance(v, list):
        return tuple(_freeze(x) for x in v)
    if isinstance(v, dict):
        return Section({k: _freeze(x) for k, x in v.items()})
    return v


def _thaw(v):
    if isinstance(v, tuple):
        return [_thaw(x) for x in v]
    if isinstance(v, Section):
        return {k: _thaw(x) for k, x in v.items()}
    return copy.deepcopy(v)


class Scenario(_Frozen):
    """A validated, frozen scenario: section -> key -> value, plus the file it came from.

    Read it as ``s.controller.poles``, ``s["controller"]["poles"]`` or
    ``s.get_field("controller.poles")``; list fields are tuples. Change it with
    :meth:`replace`, which validates again. Build one with :func:`needlesim.load`.
    """

    __slots__ = ("_data", "_sections", "path")

    def __init__(self, data: dict, path: str = "<scenario>"):
        frozen = {
            k: ({kk: _freeze(vv) for kk, vv in v.items()} if isinstance(v, dict) else v)
            for k, v in data.items()
        }
        self._hold(frozen, path)

    def _hold(self, frozen: dict, path: str) -> None:
        object.__setattr__(self, "_data", frozen)
        object.__setattr__(
            self, "_sections", {k: Section(v) for k, v in frozen.items() if isinstance(v, dict)}
        )
        object.__setattr__(self, "path", str(path))

    @classmethod
    def _from_frozen(cls, frozen: dict, path: str) -> Scenario:
        """From data already frozen (section dicts of frozen values), as validate_changes
        builds it."""
        self = object.__new__(cls)
        self._hold(frozen, path)
        return self

    def __getitem__(self, key):
        if key in self._sections:
            return self._sections[key]
        return self._data[key]

    def __reduce__(self):
        return (_rebuild, (self.to_dict(), self.path))

    def __iter__(self):
        return iter(self._data)

    def __len__(self):
        return len(self._data)

    def __eq__(self, other):
        return isinstance(other, Scenario) and self.to_dict() == other.to_dict()

    def __hash__(self):
        return hash(json.dumps(self.to_dict(), sort_keys=True))

    def __repr__(self):
        return f"Scenario({self._data.get('name')!r}, path={self.path!r})"

    def get_field(self, dotted: str):
        section, key = split_field(dotted)
        return self[key] if section == "" else self[section][key]

    def to_dict(self) -> dict:
        """Plain nested dict (lists, not tuples): what summary.json records."""
        return {
            k: ({kk: _thaw(vv) for kk, vv in v.items()} if isinstance(v, dict) else _thaw(v))
            for k, v in self._data.items()
        }

    def replace(self, overrides: dict | None = None, **sections) -> Scenario:
        """A new scenario with fields changed, validated like a file.

        ``s.replace(seed=3, controller={"poles": [-20, -20, -20]})`` or
        ``s.replace({"controller.poles": [-20, -20, -20]})``: Python values, no strings
        to parse. Errors are one-line :class:`ScenarioError`s naming the field.
        """
        pairs = flatten_overrides({**(overrides or {}), **sections})
        raw = apply_overrides(self.to_dict(), pairs, file=self.path)
        return validate(raw, file=self.path)


def flatten_overrides(overrides: Mapping[str, Any]) -> list[tuple[str, Any]]:
    """{"controller": {"poles": v}, "seed": 3, "observer.eps": e} -> dotted pairs."""
    pairs = []
    for key, value in overrides.items():
        if isinstance(value, Mapping) and key in SCHEMA and key != "":
            pairs.extend((f"{key}.{k}", v) for k, v in value.items())
        else:
            pairs.append((key, value))
    return pairs


def _rebuild(data: dict, path: str) -> Scenario:
    return Scenario(data, path)


def split_field(dotted: str) -> tuple[str, str]:
    """'section.key' -> ('section', 'key'); a top-level field -> ('', key)."""
    if "." in dotted:
        section, key = dotted.split(".", 1)
        return section, key
    return "", dotted


def field_spec(dotted: str) -> Field:
    """The declared :class:`Field` of a dotted name (KeyError if there is none)."""
    section, key = split_field(dotted)
    return SCHEMA[section][key]


def _check_value(file: str, dotted: str, field: Field, value):
    def bad(extra=""):
        shown = repr(value)
        raise ScenarioError(
            f"got {shown}{extra}; allowed: {field.allowed()}", file=file, field=dotted
        )

    if value is None and field.allow_none:
        return None
    if field.kind == "float":
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            bad()
        value = float(value)
        if not math.isfinite(value):
            bad()
        _check_range(value, field, bad)
        return value
    if field.kind == "int":
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            bad()
        value = int(value)
        _check_range(value, field, bad)
        return value
    if field.kind == "bool":
        if not isinstance(value, bool):
            bad()
        return value
    if field.kind == "str":
        if not isinstance(value, str):
            bad()
        if field.choices and value not in field.choices:
            bad()
        return value
    if field.kind in ("list3", "list"):
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if not isinstance(value, list | tuple) or (field.kind == "list3" and len(value) != 3):
            bad()
        out = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
                bad()
            _check_range(float(v), field, bad)
            out.append(float(v))
        return out
    raise AssertionError(field.kind)


def _check_range(v, field: Field, bad):
    if field.lo is not None and (v < field.lo or (field.lo_open and v == field.lo)):
        bad()
    if field.hi is not None and (v > field.hi or (field.hi_open and v == field.hi)):
        bad()


def part_classes(s, file: str = "<scenario>"):
    """The registered (estimator, controller, sensor) classes a scenario names; a name
    registered in another process only (a spawned sweep worker imports needlesim afresh)
    is a one-line error that says so."""
    from .registry import CONTROLLERS, ESTIMATORS, SENSORS

    out = []
    for reg, field in ((ESTIMATORS, "observer.type"), (CONTROLLERS, "controller.type"),
                       (SENSORS, "imaging.mode")):  # fmt: skip
        section, key = split_field(field)
        name = s[section][key]
        if name not in reg:
            raise ScenarioError(
                f"{name!r} is not registered in this process; allowed: "
                f"{', '.join(repr(n) for n in reg)} (a part registered at run time is known "
                "to the process that registered it: a spawned sweep worker imports "
                "needlesim afresh, so register it in a module the worker imports too, or "
                "run the sweep with workers=1)",
                file=file,
                field=field,
            )
        out.append(reg[name])
    return tuple(out)


def _cross_checks(s: Scenario, file: str):
    c, m = s["controller"], s["measurement"]
    if c["direction"] == 0:
        raise ScenarioError("got 0; allowed: -1 or +1", file=file, field="controller.direction")
    if c["kappa_min"] >= c["kappa_max"]:
        raise ScenarioError(
            f"kappa_min {c['kappa_min']:g} must be below kappa_max {c['kappa_max']:g}",
            file=file,
            field="controller.kappa_min",
        )
    # What each part requires of the others lives with the part (its class's check).
    est, ctrl, sensor = part_classes(s, file)
    ctrl.check(s, file)
    est.check(s, file)
    if m["mode"] == "continuous" and m["noise"] > 0.0:
        raise ScenarioError(
            "noise needs the sampled mode; allowed: 0 in 'continuous' mode",
            file=file,
            field="measurement.noise",
        )
    im = s["imaging"]
    if s["planar"]:  # the plant starts where the planner plans from (x, beta, gamma free)
        st, ini = s["planar"]["start"], s["initial"]
        want = {"y": st["y"], "z": st["z"], "alpha": -st.get("heading", 0.0)}
        for key, v in want.items():
            if abs(ini[key] - v) > 1e-9:
                raise ScenarioError(
                    f"got {ini[key]!r}; allowed: {v!r}, the [planar] start (alpha = -heading; "
                    "an out-of-plane start is initial.x, beta, gamma)",
                    file=file,
                    field=f"initial.{key}",
                )
    scene = s["scene"]["model"] or s["planar"]  # a planar scenario builds its scene
    cameras = sensor.cameras  # the sensor measures through the scene's imaging cameras
    if (cameras or im["save_frames"] > 0) and not scene:
        raise ScenarioError(
            "imaging needs cameras; allowed: set scene.model or a [planar] table, or "
            "an imaging.mode without cameras ('none') and imaging.save_frames = 0",
            file=file,
            field="imaging.mode",
        )
    sensor.check(s, file)
    if (cameras or im["latency"] > 0) and m["mode"] != "sampled":
        raise ScenarioError(
            "imaging and latency need the sampled mode; allowed: 'sampled'",
            file=file,
            field="measurement.mode",
        )
    length = s["insertion"]["length"]
    if m["mode"] == "continuous":
        dl, where = m["step"], "measurement.step"
    else:
        dl, where = s["insertion"]["speed"] / m["rate"], "measurement.rate"
    if dl > length:
        raise ScenarioError(
            f"the control step {dl:.3g} m exceeds the insertion length {length:g} m; "
            "allowed: a step no longer than the insertion",
            file=file,
            field=where,
        )
    if length / dl > MAX_STEPS:
        raise ScenarioError(
            f"{length / dl:.3g} control steps (length / step); allowed: at most {MAX_STEPS:.0e}",
            file=file,
            field=where,
        )
    if scene and m["mode"] != "sampled":
        raise ScenarioError(
            "a scene is queried at every control step; allowed: measurement.mode 'sampled' "
            "(the continuous mode replicates the paper in homogeneous tissue)",
            file=file,
            field="measurement.mode",
        )
    if im["latency"] > 0 and not est.latency_ok:
        raise ScenarioError(
            "latency delays a position measurement; allowed: 0 with measurement.type "
            "'state' or observer.type 'ekf' (the EKF fuses each frame as current)",
            file=file,
            field="imaging.latency",
        )


def validate(raw: dict, file: str = "<scenario>") -> Scenario:
    """Validate a raw nested mapping against :data:`SCHEMA`; fill defaults."""
    if not isinstance(raw, dict):
        raise ScenarioError("expected a table", file=file)
    out: dict = {}
    for key in raw:
        if key in TABLES:
            continue
        if key in SCHEMA and key != "":
            if not isinstance(raw[key], dict):
                raise ScenarioError(f"expected a [{key}] table", file=file, field=key)
            continue
        if key not in SCHEMA[""]:
            sections = (
                ", ".join(sorted([*(k for k in SCHEMA if k), *TABLES]))
                + ", "
                + ", ".join(SCHEMA[""])
            )
            raise ScenarioError(f"unknown key; allowed: {sections}", file=file, field=key)
    for section, fields in SCHEMA.items():
        src = raw if section == "" else raw.get(section, {})
        dst = out if section == "" else out.setdefault(section, {})
        for key in src:
            if section != "" and key not in fields:
                raise ScenarioError(
                    f"unknown key; allowed: {', '.join(fields)}",
                    file=file,
                    field=f"{section}.{key}",
                )
        for key, field in fields.items():
            if section == "" and key in SCHEMA:
                continue
            dotted = key if section == "" else f"{section}.{key}"
            value = src[key] if key in src else copy.deepcopy(field.default)
            dst[key] = _check_value(file, dotted, field, value)
    for key, check in TABLES.items():
        out[key] = check(raw[key], out, file) if raw.get(key) else {}
    _cross_checks(out, file)
    return Scenario(out, file)


def validate_changes(base: Scenario, changes: list[tuple[str, Any]], file: str | None = None
                     ) -> Scenario:  # fmt: skip
    """``base`` with dotted fields changed, validated: the same Scenario as
    ``validate(apply_overrides(base.to_dict(), changes, file), file)`` (a test holds
    them equal) at a fraction of its cost, for a sweep's many runs of one base.

    ``base`` is valid already, and a field's own check depends on that field alone, so
    only the changed fields and the cross-field checks are checked again. A base with
    tables ([planar], whose checks read other fields), or a change that names a table
    or no field, goes through the full validation instead (and its usual errors).
    """
    file = base.path if file is None else file

    def plain(dotted: str) -> bool:
        section, key = split_field(dotted)
        return section in SCHEMA and key in SCHEMA[section] and not (section == "" and key
                                                                     in SCHEMA)  # fmt: skip

    if any(base._data.get(t) for t in TABLES) or not all(plain(d) for d, _ in changes):
        return validate(apply_overrides(base.to_dict(), changes, file), file)
    data = dict(base._data)  # frozen values: shared, never changed in place
    wanted = {split_field(d): v for d, v in changes}  # a field set twice: the last wins
    for section, fields in SCHEMA.items():  # in the schema's order, as validate checks
        for key, field in fields.items():
            if (section, key) not in wanted:
                continue
            dotted = key if section == "" else f"{section}.{key}"
            value = copy.deepcopy(wanted[section, key])
            checked = _freeze(_check_value(file, dotted, field, value))
            if section == "":
                data[key] = checked
            else:
                data[section] = {**data[section], key: checked}
    _cross_checks(data, file)
    return Scenario._from_frozen(data, file)


def parse_override(text: str, file: str = "--set") -> tuple[str, Any]:
    """Parse ``section.key=value``; the value is read as TOML (numbers, lists, strings)."""
    if "=" not in text:
        raise ScenarioError(f"{text!r} is not KEY=VALUE; allowed: section.key=value", file=file)
    if "\n" in text or "\r" in text:
        raise ScenarioError(
            f"{text!r} spans lines; allowed: one section.key=value per {file}", file=file
        )
    key, value = text.split("=", 1)
    key = key.strip()
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()  # bare strings need no quotes: --set controller.type=adaptive
    except RecursionError:
        raise ScenarioError(
            f"{key}: nested too deeply; allowed: a number, a string or a list", file=file
        ) from None
    return key, parsed


def apply_overrides(raw: dict, overrides: list[tuple[str, Any]], file: str) -> dict:
    """Return a copy of ``raw`` with dotted overrides applied (validated later)."""
    raw = copy.deepcopy(raw)
    for dotted, value in overrides:
        section, key = split_field(dotted)
        if section == "" and key in TABLES:
            raw[key] = copy.deepcopy(value)
            continue
        if section not in SCHEMA or (section == "" and key in SCHEMA):
            allowed = ", ".join(sorted(k for k in SCHEMA if k))
            raise ScenarioError(f"unknown section; allowed: {allowed}", file=file, field=dotted)
        if key not in SCHEMA[section]:
            raise ScenarioError(
                f"unknown key; allowed: {', '.join(SCHEMA[section])}", file=file, field=dotted
            )
        if section == "":
            raw[key] = value
        else:
            raw.setdefault(section, {})[key] = value
    return raw


def read_toml(path: str | Path) -> dict:
    path = Path(path)
    if path.is_dir():
        raise ScenarioError("is a folder; allowed: a scenario .toml file", file=str(path))
    if not path.is_file():
        raise ScenarioError("no such scenario file", file=str(path))
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"not valid TOML ({exc})", file=str(path)) from None
    except RecursionError:
        raise ScenarioError(
            "nested too deeply to read; allowed: a scenario TOML file", file=str(path)
        ) from None
    except UnicodeDecodeError:
        raise ScenarioError("not UTF-8 text; allowed: a TOML file", file=str(path)) from None
    except OSError as exc:
        raise ScenarioError(f"cannot be read ({exc.strerror})", file=str(path)) from None
    if not raw:
        raise ScenarioError(
            "is empty; allowed: a scenario TOML with at least one field (no field is "
            'required: every one has a default, e.g. name = "x" runs them all)',
            file=str(path),
        )
    return raw


def load(path: str | Path, overrides: list[str] | dict[str, Any] | None = None) -> Scenario:
    """Load, override and validate a scenario file.

    ``overrides``: ``{"controller.poles": [-20, -20, -20]}`` (Python values) or, from
    the command line, ``["controller.poles=[-20,-20,-20]"]`` (values read as TOML).
    """
    raw = read_toml(path)
    if isinstance(overrides, Mapping):
        parsed = flatten_overrides(overrides)
    else:
        parsed = [parse_override(o) for o in overrides or []]
    return validate(apply_overrides(raw, parsed, file=str(path)), file=str(path))


def bundled_dir() -> Path:
    """The bundled scenarios: package data in an installed wheel, ``scenarios/`` in a
    source checkout (an editable install)."""
    from ._data import data_dir

    return data_dir("scenarios")


def bundled() -> list[Path]:
    """Every bundled scenario file, sorted by its name relative to the folder."""
    root = bundled_dir()
    return sorted(root.rglob("*.toml"), key=lambda p: p.relative_to(root).as_posix())


def bundled_name(path: Path) -> str:
    """'paper_adaptive', 'planar/open_central': how a bundled file is named."""
    return path.relative_to(bundled_dir()).with_suffix("").as_posix()


def resolve(name_or_path: str | Path) -> Path:
    """A path, or the name of a bundled scenario (with or without .toml)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    for cand in (bundled_dir() / name_or_path, bundled_dir() / f"{name_or_path}.toml"):
        if cand.is_file():
            return cand
    return p


def load_named(name_or_path: str | os.PathLike, overrides: Mapping[str, Any] | None = None
               ) -> Scenario:  # fmt: skip
    """:func:`load` of a bundled name or a path (a near miss gets a "did you mean")."""
    if isinstance(name_or_path, os.PathLike) and not isinstance(name_or_path, Path):
        name_or_path = os.fspath(name_or_path)  # (a PurePath, py.path, ...: its text)
    if not isinstance(name_or_path, str | Path):
        raise ScenarioError(
            f"got {name_or_path!r}; allowed: a bundled name (needlesim list) or a .toml path",
            file="needlesim.load()",
            field="name_or_path",
        )
    try:
        if "\x00" in str(name_or_path):
            raise ValueError("embedded null byte")
        path = resolve(name_or_path)
        found = path.is_file() or path.is_dir()
    except (OSError, ValueError) as exc:  # a name too long, a NUL byte
        shown = str(name_or_path)
        shown = shown if len(shown) <= 60 else shown[:57] + "..."
        raise ScenarioError(
            f"cannot be a file ({type(exc).__name__}: {getattr(exc, 'strerror', None) or exc});"
            " allowed: a bundled name (needlesim list) or a .toml path",
            file=repr(shown),
        ) from None
    if not found:
        import difflib

        names = [bundled_name(p) for p in bundled()]
        near = difflib.get_close_matches(str(name_or_path), names, n=3, cutoff=0.6)
        hint = f"did you mean {' or '.join(near)}? " if near else ""
        raise ScenarioError(
            f"no such scenario file or bundled name; {hint}allowed: a .toml path or a "
            f"bundled name (needlesim list): {', '.join(names)}",
            file=str(name_or_path),
        )
    return load(path, dict(overrides or {}))
