"""The public Python API: load, Scenario.replace, simulate, Result, sweep, plan."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import needlesim
from needlesim.loop.columns import COLUMNS, UNITS


def test_load_takes_python_values_and_the_scenario_is_frozen():
    s = needlesim.load("paper_adaptive", {"observer.eps": 0.003}, seed=4,
                       controller={"poles": [-10, -20, -30], "adaptation_gain": 7.0})  # fmt: skip
    assert s.observer.eps == 0.003 and s["seed"] == 4
    assert s.controller.poles == (-10.0, -20.0, -30.0)  # lists become tuples
    assert s.get_field("controller.adaptation_gain") == 7.0
    with pytest.raises(AttributeError, match="frozen"):
        s.seed = 5
    with pytest.raises(TypeError):
        s["controller"]["poles"] = (1, 2, 3)  # a Section has no item assignment
    t = s.replace(seed=5)
    assert t.seed == 5 and s.seed == 4 and t.observer.eps == 0.003
    assert t != s and s.replace(seed=4) == s and hash(s.replace(seed=4)) == hash(s)
    # replace validates like a file: one line naming the file, the field, what is allowed
    with pytest.raises(needlesim.ScenarioError) as exc:
        s.replace(controller={"u_max": -1.0})
    msg = str(exc.value)
    assert "\n" not in msg and "paper_adaptive.toml: controller.u_max: got -1.0" in msg
    assert "allowed: a finite number in (0, 1e+06] (bound: 1e6 rad/m" in msg
    with pytest.raises(needlesim.ScenarioError, match="controller.gian: unknown key"):
        needlesim.load("paper_adaptive", controller={"gian": 1.0})
    with pytest.raises(needlesim.ScenarioError, match="no_such: no such scenario"):
        needlesim.load("no_such")


def test_simulate_returns_results_with_units_and_one_summary_schema(tmp_path):
    scens = [needlesim.load("paper_adaptive", {"insertion.length": 0.02}),
             needlesim.load("obstacles_offplane", {"insertion.length": 0.02})]  # fmt: skip
    a, b = needlesim.simulate(scens)
    assert isinstance(a, needlesim.Result) and a.scenario == scens[0]
    assert a.units["x"] == "m" and a.units["u"] == "rad/m" and a.units["kappa"] == "1/m"
    assert list(a.columns) == list(COLUMNS)
    assert set(b.columns) == set(COLUMNS) | {"layer", "min_clearance"}
    assert all(UNITS[k] == b.units[k] for k in b.columns)
    # the same Summary fields for the kernel run and the scene run
    da, db = a.summary.to_dict(), b.summary.to_dict()
    assert da.keys() == db.keys()
    assert da["target_error"] is None and db["target_error"] > 0  # no target vs the scene's
    assert a.summary.final_l == pytest.approx(0.02) and a["l"][-1] == a.summary.final_l
    # save writes what `needlesim run` writes
    data = a.save(tmp_path / "a")
    assert json.loads((tmp_path / "a" / "summary.json").read_text()) == json.loads(json.dumps(data))
    header = (tmp_path / "a" / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert header == list(COLUMNS)
    # the standard figure
    fig = a.plot(tmp_path / "a.png")
    assert len(fig.axes) == 5 and (tmp_path / "a.png").read_bytes()[:4] == b"\x89PNG"


def test_to_pandas_keeps_the_columns_and_their_units():
    pd = pytest.importorskip("pandas")
    r = needlesim.simulate(needlesim.load("paper_adaptive", {"insertion.length": 0.01}))
    df = r.to_pandas()
    assert isinstance(df, pd.DataFrame) and list(df.columns) == list(r.columns)
    np.testing.assert_array_equal(df["x"].to_numpy(), r["x"])
    assert df.attrs["units"]["x"] == "m"


def test_a_summary_only_run_has_no_columns():
    (r,) = needlesim.simulate([needlesim.load("paper_adaptive")], record=False)
    assert r.columns is None and math.isfinite(r.summary.final_kappa_hat)
    with pytest.raises(KeyError, match="record=False"):
        r["x"]


def test_sweep_returns_the_table_and_row_i_is_run_i(tmp_path):
    s = needlesim.load("paper_adaptive", {"insertion.length": 0.02})
    table = needlesim.sweep(s, {"needle.kappa": "uniform(4, 8)"}, runs=3)
    assert table["run"].tolist() == [0, 1, 2] and np.all(
        (table["kappa"] >= 4) & (table["kappa"] <= 8)
    )
    for i in range(3):
        one = needlesim.simulate(s.replace({"needle.kappa": float(table["kappa"][i]),
                                            "seed": int(table["seed"][i])}))  # fmt: skip
        assert one.summary.final_kappa_hat == table["final_kappa_hat"][i]


def test_sweep_takes_distribution_objects_and_returns_a_sweep_result(tmp_path):
    from needlesim.sweeps import Choice, Grid, Normal, SweepResult, Uniform

    s = needlesim.load("paper_adaptive", {"insertion.length": 0.02})
    varies = {"needle.kappa": Uniform(4, 8), "initial.gamma": Normal(0.5, 0.1),
              "controller.poles[0]": Grid(-25.0, -15.0, 2),
              "measurement.integrator": Choice("rk4", "dopri5")}  # fmt: skip
    res = needlesim.sweep(s, varies, runs=4)
    # the objects are the language: the same sweep written as text, the same table
    texts = needlesim.sweep(s, {k: str(v) for k, v in varies.items()}, runs=4)
    assert isinstance(res, SweepResult) and res.complete and res.out is None
    for k in texts.table:
        if res[k].dtype == object:
            assert list(res[k]) == list(texts[k]), k
        else:
            assert np.array_equal(res[k], texts[k], equal_nan=True), k
    assert res.table["controller.poles[0]"].tolist() == [-25.0, -15.0, -25.0, -15.0]
    assert set(res.table["measurement.integrator"]) <= {"rk4", "dopri5"}
    assert res.aggregates["runs"] == 4
    assert res.aggregates["varied"][0] == "needle.kappa=uniform(4, 8)"
    df = res.table.to_pandas()
    assert list(df["run"]) == [0, 1, 2, 3] and df.shape[0] == 4
    # a bad object is a one-line error naming the field, as its text would be
    cases = [
        (Uniform(8, 4), r"needle.kappa: uniform\(8, 4\); allowed: uniform\(a, b\) with numbers"),
        (Normal(0, 0), r"allowed: normal\(m, s\)"),
        (Grid(1, 2, 0), r"allowed: grid\(a, b, n\)"),
        (Choice(), r"choice\(\) is empty"),
        (3.0, r"got float; allowed: Uniform, Normal, Grid, Choice"),
    ]
    for bad, msg in cases:
        with pytest.raises(needlesim.ScenarioError, match=msg):
            needlesim.sweep(s, {"needle.kappa": bad}, runs=2)
    with pytest.raises(needlesim.NeedlesimError, match=r"vary: got int; allowed: a mapping"):
        needlesim.sweep(s, 5, runs=2)


def test_plan_of_a_planar_scenario_and_the_error_for_another():
    s = needlesim.load("planar/target_behind")
    p = needlesim.plan(s, "rrt", seed=1)
    assert p.found and p.planner == "rrt" and p.kappa == s.controller.kappa_nominal
    # planning.goal_tolerance: the plan aims within 1 mm of the target
    assert p.predicted_target_error <= s.planning.goal_tolerance
    with pytest.raises(needlesim.ScenarioError, match=r"planar: has no \[planar\] table"):
        needlesim.plan("paper_adaptive")
    with pytest.raises(needlesim.ScenarioError, match=r"needlesim.plan\(\): planner: got 'astar'"):
        needlesim.plan(s, "astar")
    for bad in (-1, "3", 1.5, 2**64, True):  # the seed is checked as the scenario's seed
        with pytest.raises(needlesim.ScenarioError, match=r"needlesim.plan\(\): seed: got "):
            needlesim.plan(s, "rrt", seed=bad)


def test_simulate_takes_names_and_refuses_what_is_not_a_scenario():
    # A bundled name is loaded as needlesim.load loads it: the same bits.
    s = needlesim.load("paper_adaptive", insertion={"length": 0.1})
    by_name = needlesim.simulate("paper_baseline")
    ref = needlesim.simulate(needlesim.load("paper_baseline"))
    np.testing.assert_array_equal(by_name["x"], ref["x"])
    two = needlesim.simulate(("paper_baseline", s))
    assert isinstance(two, list) and len(two) == 2
    np.testing.assert_array_equal(two[0]["x"], ref["x"])
    # what is not a scenario: one line naming the argument and what is allowed
    cases = [
        ({}, r"scenarios: got \{\}; allowed: a Scenario"),
        ([], r"scenarios: got \[\]; allowed: at least one scenario"),
        ([s, None], r"scenarios\[1\]: got None; allowed: a Scenario"),
        (np.array([s]), r"scenarios: got array"),
        (s.to_dict(), r"scenarios: got \{'name'"),
    ]
    for bad, msg in cases:
        with pytest.raises(needlesim.NeedlesimError, match="needlesim.simulate\\(\\): " + msg):
            needlesim.simulate(bad)
    kwargs = [
        ({"environment": 5}, r"environment: got 5; allowed: None or an environment"),
        (
            {"record": [99]},
            r"record: got \[99\]; allowed: True, False or a list of run "
            r"indices in \[0, 0\]",
        ),
        ({"record": [-1]}, r"record: got \[-1\]"),
        ({"record": [0.5]}, r"record: got \[0.5\]"),
        ({"record": 3}, r"record: got 3"),
        ({"threads": 0}, r"threads: got 0; allowed: 1 to 1024"),
        ({"threads": 10**6}, r"threads: got 1000000"),
        ({"threads": True}, r"threads: got True"),
        ({"engine": "fast"}, r"engine: got 'fast'; allowed: one of 'auto', 'kernel', 'steps'"),
        ({"interrupt": None}, r"interrupt: got None"),
    ]
    for kw, msg in kwargs:
        with pytest.raises(needlesim.NeedlesimError, match="needlesim.simulate\\(\\): " + msg):
            needlesim.simulate(s, **kw)


def test_load_refuses_what_cannot_name_a_scenario():
    for bad in (None, 123, 1.5):
        with pytest.raises(needlesim.ScenarioError,
                           match=r"needlesim.load\(\): name_or_path: got "):  # fmt: skip
            needlesim.load(bad)
    for bad in ("a" * 5000, "bad\x00name"):
        with pytest.raises(needlesim.ScenarioError, match=r"cannot be a file"):
            needlesim.load(bad)


def test_run_writes_what_the_command_writes(tmp_path):
    # needlesim.run is what `needlesim run` calls: the same files, the same bytes.
    from needlesim import cli

    r = needlesim.run("paper_baseline", tmp_path / "api")
    assert cli.main(["run", "paper_baseline", "--headless", "--out", str(tmp_path / "cli")]) == 0
    for f in ("trajectory.csv", "summary.json"):
        assert (tmp_path / "api" / f).read_bytes() == (tmp_path / "cli" / f).read_bytes(), f
    assert (tmp_path / "api" / "run.rrd").stat().st_size > 10_000
    written = json.loads((tmp_path / "api" / "summary.json").read_text())
    assert written["scenario"] == r.scenario.to_dict()
    assert {k: v for k, v in written.items() if k != "scenario"} == r.summary.to_dict()
    needlesim.run("paper_baseline", tmp_path / "plain", recording=False)
    assert not (tmp_path / "plain" / "run.rrd").exists()


def test_path_like_names_and_the_commands_arguments(tmp_path):
    import pathlib

    p = pathlib.PurePath(needlesim.load("paper_baseline").path)
    assert needlesim.load(p).name == needlesim.load("paper_baseline").name
    for call, msg in [
        (lambda: needlesim.run("paper_baseline", None), r"needlesim.run\(\): out: got None"),
        (lambda: needlesim.run("paper_baseline", tmp_path / "x", engine="gpu"),
         r"needlesim.run\(\): engine: got 'gpu'"),
        (lambda: needlesim.paper(None), r"needlesim.paper\(\): out: got None"),
        (lambda: needlesim.compare(5), r"needlesim.compare\(\): scenarios: got 5"),
        (lambda: needlesim.compare(["planar/open_central"], planners=5),
         r"needlesim.compare\(\): planners: got 5"),
        (lambda: needlesim.compare(["planar/open_central"], runs=0),
         r"needlesim.compare\(\): runs: got 0"),
        (lambda: needlesim.simulate("paper_baseline", on_rows=5), r"on_rows: got 5"),
        (lambda: needlesim.simulate("paper_baseline", environment=type("E", (), {
            "query": 1, "stopped": 1, "summary": 1, "close": 1})()),
         r"environment: got .*allowed: None or an environment with compiled"),
    ]:  # fmt: skip
        with pytest.raises(needlesim.NeedlesimError, match=msg):
            call()
    assert not (tmp_path / "x").exists()  # a bad engine is refused before the folder is made
    from needlesim.planning import plan, problem_for

    prob = problem_for(needlesim.load("planar/open_central"))
    for kw, msg in (({"max_expansions": 2.5}, "max_expansions: got 2.5"),
                    ({"time_limit": "x"}, "time_limit: got 'x'")):  # fmt: skip
        with pytest.raises(needlesim.NeedlesimError, match=msg):
            plan(prob, "rrt", 0, **kw)


def test_summaries_and_plans_carry_their_names():
    # Summary.max_abs was an unnamed tuple in Python and a dict in summary.json;
    # Result.plans raw (l, Plan) tuples: both are named tuples now, unpacking as before
    r = needlesim.simulate("paper_adaptive")
    s = r.summary
    assert s.max_abs._fields == ("x", "beta", "gamma") and s.max_abs.x == s.max_abs[0]
    assert s.to_dict()["max_abs"] == dict(s.max_abs._asdict())
    p = needlesim.simulate("planar/target_behind")
    l, plan = p.plans[0]
    assert (l, plan) == (p.plans[0].l, p.plans[0].plan) and plan.found


def test_the_planning_package_exports_what_it_declares():
    # (it exported annotations, inspect and time)
    import needlesim.planning as planning

    public = {n for n in dir(planning) if not n.startswith("_")}
    assert not {"annotations", "inspect", "time", "NeedlesimError"} & public
    assert set(planning.__all__) <= public


def test_variants_of_one_file_tell_themselves_apart():
    # repr(Scenario) was the same after replace, and so was Result.plot's title
    s = needlesim.load("paper_adaptive")
    t = s.replace(seed=9)
    assert repr(s) != repr(t) and s.digest != t.digest
    assert s.replace(seed=s.seed).digest == s.digest  # (a digest of the fields alone)
    title = needlesim.simulate(t).plot().axes[0].get_title()
    assert t.digest in title and "seed 9" in title


def test_a_planar_runs_figure_shows_its_plane_with_the_plans(tmp_path):
    # (r.plot() of a planar run omitted the plan)
    r = needlesim.simulate("planar/target_behind")
    fig = r.plot(tmp_path / "p.png")
    assert len(fig.axes) == 6  # the five panels against l, and the insertion plane
    plane = fig.axes[-1]
    labels = [ln.get_label() for ln in plane.get_lines()]
    assert {"plan", "executed", "target", "start"} <= set(labels)
    n_obstacles = len(r.scenario["planar"]["obstacles"])
    assert len(plane.patches) >= 2 * n_obstacles + 2  # each with its margin; workspace, target
    assert len(needlesim.simulate("paper_adaptive").plot().axes) == 5


def test_counting_columns_are_integers():
    # (the step column was float64: the driver's row buffer's type)
    r = needlesim.simulate("paper_adaptive")
    assert r["step"].dtype == np.int64
    assert (r["step"] == np.arange(len(r["l"]))).all()
