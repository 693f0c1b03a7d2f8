"""Parts: every registered estimator and controller satisfies its Protocol, and a part
defined only here (one class each, registered at run time) runs in the loop without
editing a needlesim module."""

from __future__ import annotations

import os

import numba
import numpy as np
import pytest

import needlesim
from needlesim import controllers, core, estimators, sensors
from needlesim.control import law, regulation_frame, trig
from needlesim.controllers.base import Controller, ControllerBase, ControllerKernel
from needlesim.estimators.base import Estimator, EstimatorBase, EstimatorKernel
from needlesim.loop.batch import Batch
from needlesim.sensors.base import DelayedTip, Sensor
from needlesim.simulation import engines_for

#: A scenario that each registered part can run in (its requirements met).
SETTING = {
    "none": {"measurement.type": "state", "observer.type": "none"},
    "high_gain": {"measurement.type": "x", "observer.type": "high_gain"},
    "ekf": {
        "measurement.type": "position",
        "measurement.mode": "sampled",
        "observer.type": "ekf",
        "controller.type": "kallem_cowan",
    },  # fmt: skip
}


def _scenario(**over):
    return needlesim.load("paper_adaptive", {"insertion.length": 0.05, **over})


@pytest.mark.parametrize("name", sorted(estimators.REGISTRY))
def test_every_registered_estimator_satisfies_the_protocol(name):
    cls = estimators.REGISTRY[name]
    b = Batch.from_scenarios([_scenario(**SETTING[name])])
    est = cls.from_batch(b)
    assert isinstance(est, Estimator), name
    assert cls.kernel is None or isinstance(cls.kernel, EstimatorKernel)


@pytest.mark.parametrize("name", sorted(controllers.REGISTRY))
def test_every_registered_controller_satisfies_the_protocol(name):
    over = {"controller.type": name}
    b = Batch.from_scenarios([_scenario(**over)])
    ctrl = controllers.REGISTRY[name].from_batch(b)
    assert isinstance(ctrl, Controller), name
    assert ctrl.bevel_sign().shape == (1,) and ctrl.events() == []


def test_the_plan_follower_satisfies_the_controller_protocol():
    b = Batch.from_scenarios([needlesim.load("planar/open_central")])
    assert isinstance(controllers.build(b), Controller)


class _StateCopy(EstimatorBase):
    """The full-state 'estimator', written here: the measured x and the true angles."""

    measurements = ("state",)
    needs = "the whole state"

    def __init__(self, n):
        self.n = n
        self._t = np.full((n, 5), np.nan)

    @classmethod
    def from_batch(cls, batch):
        return cls(batch.n)

    def initial(self, m):
        self.update(m, np.ones(self.n, bool))

    def update(self, m, active):
        self._t = trig(np.column_stack([m.position[:, 0], m.angles[:, 1:]]))

    def estimate(self, th_s):
        return self._t

    def predict(self, u, h, active, spin=False):
        pass


class _LawCopy(ControllerBase):
    """The Kallem-Cowan law at the nominal curvature, written here."""

    def __init__(self, batch):
        super().__init__(batch.n, batch.col("controller.direction"))
        self.p, self.kn = batch.params, batch.kappa_nominal.copy()

    @classmethod
    def from_batch(cls, batch):
        return cls(batch)

    def kappa_value(self, kappa_hat):
        return self.kn if kappa_hat is None else kappa_hat

    def command(self, t, th_s):
        p = self.p
        return law(regulation_frame(t, th_s), th_s, p.gains, p.c_min, p.u_max)


@pytest.fixture
def registered():
    estimators.register("test_state_copy", _StateCopy)
    controllers.register("test_law_copy", _LawCopy)
    try:
        yield
    finally:
        del estimators.REGISTRY["test_state_copy"], controllers.REGISTRY["test_law_copy"]


def test_a_part_defined_in_a_test_runs_and_equals_the_built_in_one(registered):
    # The copies compute what 'none' and 'kallem_cowan' compute: the per-step driver
    # gives the built-ins' bits (an independent definition, the same numbers).
    base = {"measurement.type": "state", "measurement.mode": "sampled",
            "measurement.noise": 1e-4, "initial.x": 0.003,
            "initial.gamma": 0.4}  # fmt: skip
    mine = _scenario(**base, **{"observer.type": "test_state_copy",
                                "controller.type": "test_law_copy"})  # fmt: skip
    ref = _scenario(**base, **{"observer.type": "none", "controller.type": "kallem_cowan"})
    assert engines_for(mine) == ["steps"]  # no compiled form
    a = needlesim.simulate(mine)
    b = needlesim.simulate(ref, engine="steps")
    for k in b.columns:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert a.summary.nan_free and a.summary.to_dict() == b.summary.to_dict()
    # its requirement is checked as the built-ins' are: one line naming the field
    with pytest.raises(needlesim.ScenarioError,
                       match="observer.type: measurement.type 'state' measures the whole "
                       "state; allowed: observer.type = 'none', 'test_state_copy'"):  # fmt: skip
        _scenario(**{"observer.type": "high_gain", "measurement.type": "state"})
    with pytest.raises(needlesim.ScenarioError, match="observer 'test_state_copy' needs the "
                       "whole state, got measurement.type 'x'"):  # fmt: skip
        _scenario(**{"observer.type": "test_state_copy"})


def test_unregistered_names_and_bad_classes_are_one_line_errors(registered):
    with pytest.raises(needlesim.ScenarioError, match=r"controller.type: got 'pid'; "
                       r"allowed: one of .*'test_law_copy'"):  # fmt: skip
        _scenario(**{"controller.type": "pid"})

    class Half:
        kernel = None

        def command(self, t, th_s):
            return 0.0

    with pytest.raises(needlesim.NeedlesimError, match=r"Half lacks advance, begin, "):
        controllers.register("half", Half)
    with pytest.raises(needlesim.NeedlesimError, match=r"name: got 'Bad Name'"):
        estimators.register("Bad Name", _StateCopy)
    with pytest.raises(needlesim.NeedlesimError, match=r"'ekf' is taken by EKFEstimator"):
        estimators.register("ekf", _StateCopy)
    assert "half" not in controllers.REGISTRY


@pytest.mark.parametrize("name", sorted(sensors.REGISTRY))
def test_every_registered_sensor_satisfies_the_protocol(name):
    from needlesim.scene_loop import environment_for

    s = needlesim.load("obstacles_ekf", {"imaging.mode": name, "measurement.noise": 0.0})
    b = Batch.from_scenarios([s])
    env = environment_for(s, b.steps)
    try:
        sensor = sensors.REGISTRY[name].from_batch(b, env)
        assert isinstance(sensor, Sensor), name
        m = sensor.measure(0, b.q0[:, :3].copy(), b.q0[:, 3:].copy(), np.ones(1, bool))
        assert m.position.shape == (1, 3) and np.isfinite(m.position).all()
    finally:
        env.close()


class _Exact(DelayedTip):
    """A sensor defined here: the true (delayed) tip, no noise."""

    @classmethod
    def from_batch(cls, batch, env=None):
        return cls(batch)

    def observe(self, k, seen, active):
        return seen.copy()


def test_a_sensor_defined_in_a_test_runs_and_equals_the_noise_free_tip():
    sensors.register("test_exact", _Exact)
    try:
        over = {"measurement.noise": 0.0, "insertion.length": 0.03}
        mine = needlesim.simulate(
            needlesim.load("obstacles_ekf", {**over, "imaging.mode": "test_exact"})
        )
        ref = needlesim.simulate(needlesim.load("obstacles_ekf", {**over, "imaging.mode": "none"}))
    finally:
        del sensors.REGISTRY["test_exact"]
    for k in ref.columns:
        np.testing.assert_array_equal(mine[k], ref[k], err_msg=k)
    with pytest.raises(needlesim.ScenarioError, match=r"imaging.mode: got 'test_exact'"):
        needlesim.load("obstacles_ekf", {"imaging.mode": "test_exact"})


def test_register_refuses_what_the_loop_would_run_wrongly():
    # A subclass of a built-in inherits its compiled functions: the kernel would run
    # the parent's law, not the override. Refused, with what to do.
    class Zero(controllers.KallemCowan):
        def command(self, t, th_s):
            return 0.0 * th_s

    with pytest.raises(needlesim.NeedlesimError, match=r"Zero inherits its kernel from "
                       r"KallemCowan.*allowed: kernel = None"):  # fmt: skip
        controllers.register("zero", Zero)

    class ZeroSteps(Zero):
        kernel = None  # the per-step driver runs its command

    controllers.register("zero_steps", ZeroSteps)
    try:
        r = needlesim.simulate(_scenario(**{"controller.type": "zero_steps",
                                            "measurement.mode": "sampled"}))  # fmt: skip
        assert np.all(r["u"] == 0.0)  # its own law ran
    finally:
        del controllers.REGISTRY["zero_steps"]

    class Odd(_LawCopy):
        kernel = 99

    with pytest.raises(needlesim.NeedlesimError, match=r"Odd.kernel is int; allowed: None "
                       r".*ControllerKernel"):  # fmt: skip
        controllers.register("odd", Odd)

    class Wide(_LawCopy):
        kernel = ControllerKernel(nx=2, columns=("zeta_1", "x"), pack=lambda b: None)

    with pytest.raises(needlesim.NeedlesimError, match=r"Wide.kernel: columns \('zeta_1', "
                       r"'x'\); allowed: \(\) or 2 of the trajectory's"):  # fmt: skip
        controllers.register("wide", Wide)

    class Bare:  # the Protocol's methods, but not its attributes (measurements, ...)
        kernel = None
        for _m in ("from_batch", "check", "initial", "update", "estimate", "kappa_hat",
                   "predict", "pose", "record", "kappa_std"):  # fmt: skip
            locals()[_m] = classmethod(lambda cls, *a: None)

    with pytest.raises(needlesim.NeedlesimError, match=r"Bare lacks estimates_kappa, "
                       r"latency_ok, measurements"):  # fmt: skip
        estimators.register("bare", Bare)
    for bad, msg in (("a\n", r"name: got 'a\\n'"), ("ok", r"replace: got 'no'")):
        with pytest.raises(needlesim.NeedlesimError, match=msg):
            estimators.register(bad, _StateCopy, replace="no")


def test_a_part_known_only_to_another_process_is_a_one_line_error(registered):
    # A sweep worker validates each run's changes against a base that names a part
    # registered in the parent only: one line, saying why, not a KeyError.
    from needlesim import scenario as scn

    base = _scenario(**{"measurement.type": "state", "observer.type": "test_state_copy"})
    del estimators.REGISTRY["test_state_copy"]
    try:
        with pytest.raises(needlesim.ScenarioError, match=r"observer.type: 'test_state_copy' "
                           r"is not registered in this process"):  # fmt: skip
            scn.validate_changes(base, [("seed", 3)])
    finally:
        estimators.register("test_state_copy", _StateCopy)


def test_a_registered_sensor_without_cameras_needs_no_scene():
    sensors.register("test_exact", _Exact)
    try:
        s = needlesim.load("paper_adaptive", {"imaging.mode": "test_exact",
                                              "measurement.mode": "sampled",
                                              "insertion.length": 0.05})  # fmt: skip
        ref = needlesim.load("paper_adaptive", {"measurement.mode": "sampled",
                                                "insertion.length": 0.05})  # fmt: skip
        a, b = needlesim.simulate(s, engine="steps"), needlesim.simulate(ref, engine="steps")
    finally:
        del sensors.REGISTRY["test_exact"]
    np.testing.assert_array_equal(a["x"], b["x"])  # no noise in either: the same tip


def test_a_part_declares_its_own_options_and_the_schema_is_assembled_from_them():
    from needlesim import scenario as scn
    from needlesim.estimators.ekf import EKFEstimator
    from needlesim.estimators.high_gain import HighGainEstimator
    from needlesim.fields import float_field

    # the observer section: its common field, then each registered estimator's options
    assert list(scn.SCHEMA["observer"])[:3] == ["type", "a", "eps"]
    assert scn.SCHEMA["observer"]["eps"] is HighGainEstimator.OPTIONS["eps"]
    assert scn.SCHEMA["observer"]["ekf_kappa_walk"] is EKFEstimator.OPTIONS["ekf_kappa_walk"]

    class Tuned(_StateCopy):
        OPTIONS = {"test_gain": float_field(2.0, "A test part's gain, 1/m.", lo=0.0, hi=10.0,
                                            why="a test's range")}  # fmt: skip

        def __init__(self, n, gain):
            super().__init__(n)
            self.gain = gain

        @classmethod
        def from_batch(cls, batch):
            return cls(batch.n, batch.col("observer.test_gain"))

    estimators.register("test_tuned", Tuned)
    try:
        s = _scenario(**{"measurement.type": "state", "observer.type": "test_tuned",
                         "observer.test_gain": 3.5})  # fmt: skip
        assert s.observer.test_gain == 3.5
        assert Tuned.from_batch(Batch.from_scenarios([s])).gain.tolist() == [3.5]
        with pytest.raises(needlesim.ScenarioError, match=r"observer.test_gain: got 11"):
            s.replace(observer={"test_gain": 11.0})

        class Clash(_StateCopy):
            OPTIONS = {"eps": float_field(1.0, "Another eps, m.")}

        with pytest.raises(needlesim.NeedlesimError, match=r"observer.eps is declared already"):
            estimators.register("test_clash", Clash)
    finally:
        del estimators.REGISTRY["test_tuned"]
        del scn.SCHEMA["observer"]["test_gain"]


# ---- parts with compiled functions, defined only here: the kernel runs them ---------
# An estimator that measures the whole state (the defaults' estimate: the measured x,
# the true angles) and keeps one state, the integral of the measured x; a controller
# with the Kallem-Cowan law (its own compiled copy) and one state, the integral of u.
# Their trajectories must equal the built-in none + kallem_cowan bit for bit, and their
# states the integrals of the x and u columns: an independent computation.

_hook = numba.njit(inline="always")


@_hook
def _int_start(x, y, c):
    x[0] = 0.0


@_hook
def _int_rates(s, o, y, sb, cb, cg, th, u, c, outs, r):
    outs[r, o] = y


@_hook
def _int_sampled(x, y, sb, cb, cg, th, u, c, p, h, last):
    x[0] = x[0] + h * y


@_hook
def _law_consts(p):
    return (p[0], p[1], p[2], p[3], p[4])


@_hook
def _law(x, sb, cb, sg, cg, th, c):
    return core.law(x, sb, cb, sg, cg, th, c[0], c[1], c[2], c[3], c[4])


@_hook
def _u_start(z, x, sb, cb, sg, th, c):
    z[0] = 0.0


@_hook
def _u_rates(s, o, x, sb, cb, sg, cg, th, u, c, outs, r):
    outs[r, o] = u


@_hook
def _u_sampled(x, sb, cb, sg, cg, th, z, u, c, h):
    z[0] = z[0] + h * u
    return th


class _IntegratingCopy(_StateCopy):
    """_StateCopy that also integrates the measured x (its w_hat_1 column)."""

    # its "curvature std" is |w_hat_1| at the end (any function of the final states)
    kernel = EstimatorKernel(nx=1, columns=("w_hat_1",), pack=lambda b: np.zeros((b.n, 0)),
                             start=_int_start, rates=_int_rates, sampled=_int_sampled,
                             kappa_std=lambda xe, rows: np.abs(xe[:, 0]))  # fmt: skip

    def initial(self, m):
        super().initial(m)
        self.i = np.zeros(self.n)

    def update(self, m, active):
        super().update(m, active)

    def predict(self, u, h, active, spin=False):
        self.i = np.where(active, self.i + h * self._t[:, 0], self.i)

    def record(self):
        return np.column_stack([self.i, np.full((self.n, 2), np.nan)])

    def kappa_std(self):
        return np.abs(self.i)


class _IntegratingLaw(_LawCopy):
    """_LawCopy that also integrates u (its zeta_1 column)."""

    kernel = ControllerKernel(
        nx=1, columns=("zeta_1",),
        pack=lambda b: np.column_stack([b.params.gains, b.params.c_min, b.params.u_max]),
        consts=_law_consts, law=_law, start=_u_start, rates=_u_rates, sampled=_u_sampled,
    )  # fmt: skip

    def initial(self, t, th_s):
        self.z = np.zeros(self.n)

    def advance(self, t, th_s, u, h, active, spin=False):
        self.z = np.where(active, self.z + h * u, self.z)

    def record(self):
        return np.column_stack([self.z, np.full((self.n, 2), np.nan)])


@pytest.fixture
def compiled_parts(tmp_path, monkeypatch):
    from needlesim.loop import compose

    monkeypatch.setattr(compose, "directory", lambda: tmp_path)  # its kernel's copy
    estimators.register("test_integrating", _IntegratingCopy)
    controllers.register("test_integrating_law", _IntegratingLaw)
    try:
        yield compose
    finally:
        del estimators.REGISTRY["test_integrating"], controllers.REGISTRY["test_integrating_law"]


@pytest.mark.parametrize("mode", ["sampled", "rk4"])
def test_parts_with_compiled_functions_defined_in_a_test_run_on_the_kernel(compiled_parts, mode,
                                                                          monkeypatch):  # fmt: skip
    compose = compiled_parts
    m = ({"measurement.mode": "sampled", "measurement.noise": 1e-4} if mode == "sampled"
         else {"measurement.mode": "continuous", "measurement.integrator": "rk4"})  # fmt: skip
    base = {"measurement.type": "state", "initial.x": 0.003, "initial.gamma": 0.4, **m}
    mine = _scenario(**base, **{"observer.type": "test_integrating",
                                "controller.type": "test_integrating_law"})  # fmt: skip
    ref = _scenario(**base, **{"observer.type": "none", "controller.type": "kallem_cowan"})
    used = []
    pick = compose.serial_segment

    def spy(est, ctrl, args):
        used.append((est, ctrl))
        return pick(est, ctrl, args)

    monkeypatch.setattr(compose, "serial_segment", spy)
    a = needlesim.simulate(mine)  # engine "auto": the kernel, composed of the test's parts
    assert used == [(_IntegratingCopy.kernel, _IntegratingLaw.kernel)]
    b = needlesim.simulate(ref)
    own = ("w_hat_1", "zeta_1")
    for k in b.columns:
        if k not in own:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    sa, sb = a.summary.to_dict(), b.summary.to_dict()
    # the kernel asks the part for its std (hook kappa_std) of its final state
    assert sa.pop("final_kappa_hat_std") == abs(float(a["w_hat_1"][-1])) > 0
    assert sb.pop("final_kappa_hat_std") is None  # (the observer "none" has none: NaN)
    assert sa == sb
    dl = float(a["l"][1] - a["l"][0])
    if mode == "sampled":
        # x_{k+1} = x_k + h_k y_k: the running sum of the measured x (x_hat, the estimate
        # is the measurement) and of u, in the same order of additions: the same bits
        h = np.diff(a["l"])  # (the step's own h: l_k+1 - l_k, not dl itself)
        np.testing.assert_array_equal(a["w_hat_1"][1:], np.cumsum(h * a["x_hat"][:-1]))
        np.testing.assert_array_equal(a["zeta_1"][1:], np.cumsum(h * a["u"][:-1]))
        # and the per-step driver runs the classes' Python methods to the same numbers
        steps = needlesim.simulate(mine, engine="steps")
        for k in a.columns:
            np.testing.assert_array_equal(steps[k], a[k], err_msg=k)
        assert steps.summary.to_dict() == a.summary.to_dict()
    else:
        # RK4 integrates x and u with the loop: against the trapezoid rule on the rows,
        # whose error is dl^2 / 12 |x''| L ~ 1e-9 m here (x'' < 1 1/m over 0.05 m,
        # dl 1e-3 m); a wrong state (u for x, a missing h) is off by > 1e-6
        trap = np.concatenate([[0.0], np.cumsum(dl * (a["x"][1:] + a["x"][:-1]) / 2)])
        np.testing.assert_allclose(a["w_hat_1"], trap, rtol=0, atol=1e-8)
        trap = np.concatenate([[0.0], np.cumsum(dl * (a["u"][1:] + a["u"][:-1]) / 2)])
        np.testing.assert_allclose(a["zeta_1"], trap, rtol=1e-3, atol=1e-6)
    # its kernel is the composed copy of the kernel's text, named by the parts' digest
    assert os.path.basename(compose.module(*used[0]).__file__) == compose.name(*used[0]) + ".py"
