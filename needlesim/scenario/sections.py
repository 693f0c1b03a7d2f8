"""The schema's sections of the needle and its loop: the top level, needle, insertion,
initial, controller, observer and measurement (each part adds its own options to its
section when it is registered: :func:`needlesim.scenario.schema.add_part_options`)."""

from __future__ import annotations

import math

from ..fields import Field, _c, _f, _l3, _registered
from .bounds import _WHY_KAPPA, _WHY_LENGTH, _WHY_SPIN, _WHY_TISSUE, MAX_STEPS, PI_2  # noqa: F401

CORE: dict[str, dict[str, Field]] = {
    "": {
        "name": Field(
            "str",
            "unnamed",
            "Short name of the scenario (a folder's name in compare's results).",
            pattern=(
                r"[A-Za-z0-9][A-Za-z0-9 _.+-]{0,79}",
                "1-80 letters, digits, spaces and _ . + -, the first a letter "
                "or digit (it names folders: no / or ..)",
            ),
        ),  # fmt: skip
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
}
