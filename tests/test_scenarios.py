"""Every bundled scenario, dm_control style: it loads, runs a short insertion on each
engine that can run it, reruns bit-identically, keeps its columns finite, reports the
same summary fields, and its sweep row equals its single run."""

from __future__ import annotations

import math

import numpy as np
import pytest

import needlesim
from needlesim import scenario as scn
from needlesim import sweeps as sw
from needlesim.loop.columns import COLUMNS, SCENE_COLUMNS
from needlesim.simulation import engines_for

NAMES = list(needlesim.list_scenarios())
SHORT = 0.03  # m of insertion: a few hundred control steps, seconds for the whole file
SUMMARY_KEYS = {
    "settle_length", "settle_rule", "max_abs", "final_abs", "rms", "final_kappa_hat",
    "final_kappa_hat_std", "saturated_length", "nan_free", "stopped_reason", "final_l",
    "target_error", "min_clearance", "events",
}  # fmt: skip


def _short(name):
    s = needlesim.load(name)
    s = s.replace(insertion={"length": min(SHORT, s.insertion.length)})
    return s


def test_every_bundled_scenario_is_listed_and_valid():
    paths = scn.bundled()
    assert len(NAMES) == len(paths) >= 13
    for name, description in needlesim.list_scenarios().items():
        assert not description.startswith("INVALID"), (name, description)
        assert needlesim.load(name).name  # every scenario is named


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_short_run_on_each_engine_is_finite_and_reruns_bitwise(name):
    s = _short(name)
    engines = engines_for(s)
    assert engines, name
    results = {}
    for engine in engines:
        r = needlesim.simulate(s, engine=engine)
        again = needlesim.simulate(s, engine=engine)
        for k in r.columns:
            np.testing.assert_array_equal(r[k], again[k], err_msg=f"{engine}: {k}")
        assert r.summary.to_dict() == again.summary.to_dict()
        # Finite columns: the core ones always; the observer's and the adaptive
        # controller's internal states exactly where that part exists (NaN elsewhere).
        core = COLUMNS[: COLUMNS.index("gamma_hat") + 1]
        for k in core:
            assert np.isfinite(r[k]).all(), (engine, k)
        has_w = s.observer.type == "high_gain"
        has_zeta = s.controller.type == "adaptive"
        for k in ("w_hat_1", "w_hat_2", "w_hat_3"):
            assert np.isfinite(r[k]).all() if has_w else np.isnan(r[k]).all(), (engine, k)
        for k in ("zeta_1", "zeta_2", "zeta_3"):
            assert np.isfinite(r[k]).all() if has_zeta else np.isnan(r[k]).all(), (engine, k)
        if s.scene.model:
            assert set(SCENE_COLUMNS) <= set(r.columns)
            assert (r["layer"] >= 0).all()
            assert not np.isnan(r["min_clearance"]).any()
        assert set(r.summary.to_dict()) == SUMMARY_KEYS
        assert r.summary.nan_free and r.summary.final_l > 0
        results[engine] = r
    if len(results) == 2:  # both drivers: the same bits (same compiled equations)
        a, b = results.values()
        for k in a.columns:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        assert a.summary.to_dict() == b.summary.to_dict()  # events, reasons, scene fields
        assert len(a.frames) == len(b.frames)
        for fa, fb in zip(a.frames, b.frames, strict=True):  # (step, camera, image, tip)
            assert fa[:2] == fb[:2] and np.array_equal(fa[2], fb[2])
            np.testing.assert_array_equal(fa[3], fb[3])


def _row_of_single_run(spec, values, i):
    (s,), _ = sw.build_scenarios(spec, [i], {k: [v[i]] for k, v in values.items()})
    return sw.summary_row(needlesim.simulate(s))


def _assert_rows_equal(table, spec, values):
    for i in range(spec.runs):
        want = _row_of_single_run(spec, values, i)
        for k in sw.summary_columns(spec):
            if k in sw.WALL_CLOCK_COLUMNS:  # the planner's wall time, not a result
                continue
            got = table[k][i]
            if isinstance(want[k], float) and math.isnan(want[k]):
                assert math.isnan(got), k
            else:
                assert got == want[k], (i, k, got, want[k])


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_sweep_row_equals_the_single_run(name, tmp_path):
    # Two runs with a varied initial x: each row of runs.csv is exactly needlesim.simulate
    # of that run's scenario, a scene scenario included (the sweep runs in the scene).
    s = _short(name)
    x0 = s.initial.x
    vary = {"initial.x": f"choice({x0}, {x0 + 5e-4})"}
    table = needlesim.sweep(s, vary, runs=2, out=tmp_path / "sw")
    spec = sw.SweepSpec.build(s, [], [f"{k}={v}" for k, v in vary.items()], 2)
    values = sw.sample(spec.varies, spec.runs, spec.seed)
    _assert_rows_equal(table, spec, values)
    if s.scene.model:
        assert np.isfinite(table["min_clearance"]).all() or np.isinf(table["min_clearance"]).all()
        assert not np.isnan(table["min_clearance"]).any()


@pytest.mark.slow
def test_a_latency_varied_sweep_groups_runs_and_each_row_equals_its_run(tmp_path):
    # imaging.latency changes a batch's structure (latency in control steps): the runs
    # are grouped into batches by structure, and each row still equals its single run.
    s = needlesim.load("scene_paper_homogeneous", insertion={"length": 0.03})
    vary = ["imaging.latency=choice(0, 0.4)", "needle.kappa=uniform(5, 7)"]
    table = needlesim.sweep(s, vary, runs=4, out=tmp_path / "lat")
    spec = sw.SweepSpec.build(s, [], vary, 4)
    values = sw.sample(spec.varies, spec.runs, spec.seed)
    assert set(values["imaging.latency"]) == {0, 0.4}
    _assert_rows_equal(table, spec, values)
    # And without a scene: the homogeneous paper case batched by latency.
    h = needlesim.load(
        "paper_adaptive", measurement={"mode": "sampled"}, insertion={"length": 0.03}
    )
    table = needlesim.sweep(h, vary, runs=4, out=tmp_path / "lat2")
    spec = sw.SweepSpec.build(h, [], vary, 4)
    _assert_rows_equal(table, spec, sw.sample(spec.varies, spec.runs, spec.seed))


def _full(base, changes):
    return scn.validate(scn.apply_overrides(base.to_dict(), changes, base.path), base.path)


@pytest.mark.parametrize("name", ["paper_adaptive", "obstacles_ekf", "planar/cluttered"])
def test_validating_only_the_changes_gives_the_full_validation(name):
    # A sweep checks only the fields a run changes (and the cross-field rules) against
    # its valid base: the scenario must be the one a full validation gives, and so must
    # the error, for good values, out-of-range ones and cross-field violations.
    base = needlesim.load(name)
    good = [
        [("seed", 7), ("needle.kappa", 5.5)],
        [("controller.poles", [-15.0, -20.0, -25.0]), ("initial.x", 1e-3)],
        [("measurement.rate", 10), ("controller.kappa_nominal", 4.2)],
    ]
    for changes in good:
        fast = scn.validate_changes(base, changes)
        assert fast == _full(base, changes) and fast.to_dict() == _full(base, changes).to_dict()
    bad = [
        [("needle.kappa", 1e308)],  # a field's own range
        [("controller.kappa_min", 9.0), ("controller.kappa_max", 8.0)],  # a cross-field rule
        [("observer.a", [1.0, 1.0, 5.0])],  # not Hurwitz (checked with the high-gain observer)
        [("imaging.mode", "render"), ("measurement.mode", "continuous")],
        [("nosuch.key", 1)],  # no such field: the full validation's error
        [("observer.eps", -1.0), ("needle.kappa", -1.0)],  # two bad: the schema's first
        [("needle.kappa", -1.0), ("needle.kappa", 5.0)],  # set twice: the last one wins
    ]
    for changes in bad:
        try:
            _full(base, changes)
        except scn.ScenarioError as exc:
            with pytest.raises(scn.ScenarioError) as fast_exc:
                scn.validate_changes(base, changes)
            assert str(fast_exc.value) == str(exc)
        else:
            assert scn.validate_changes(base, changes) == _full(base, changes)
