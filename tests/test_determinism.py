"""Planning is deterministic: budgets are counted, so a run's plans and trajectory
never depend on the machine's speed or load; and a run without a first plan stops."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

import needlesim
from needlesim import cli

#: A busy loop per core: with both cores taken, a planner that watched the wall clock
#: (the old 0.5 s budget) lost half its iterations and found other plans, or none.
BUSY = "import time\nt = time.monotonic()\nwhile time.monotonic() - t < 600: pass\n"


def _run(name, out, *sets) -> None:
    args = ["run", name, "--out", str(out), "--no-recording"]
    for s in sets:
        args += ["--set", s]
    assert cli.main(args) == 0


@pytest.mark.slow
def test_a_planar_run_is_the_same_idle_and_with_both_cores_busy(tmp_path):
    # planar/cluttered on its default seed: the scene whose tight first tries needed
    # ~300-1000 RRT iterations (once cut at 0.25 s), and whose run found no plan on a
    # loaded machine before the budgets were counted.
    _run("planar/cluttered", tmp_path / "idle")
    busy = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(2)]
    try:
        time.sleep(0.2)  # both loops running
        _run("planar/cluttered", tmp_path / "busy")
    finally:
        for p in busy:
            p.kill()
            p.wait()
    for f in ("plans.json", "trajectory.csv", "summary.json"):
        a, b = (tmp_path / d / f for d in ("idle", "busy"))
        assert a.read_bytes() == b.read_bytes(), f
    summary = json.loads((tmp_path / "idle" / "summary.json").read_text())
    assert summary["stopped_reason"] == "target_reached"
    # the timings differ (that is what timings.json is for) and say which attempts ran
    t = json.loads((tmp_path / "busy" / "timings.json").read_text())["plan_attempts"]
    assert t and all(a["reason"] != "time_limit" for a in t)


def test_no_first_plan_stops_the_run_and_says_so(tmp_path, capsys):
    # A budget of 5 expansions (one RRT iteration) cannot reach the target: the run
    # stops at l = 0 with no_plan, the summary line says why, and the exit status is 1.
    out = tmp_path / "r"
    rc = cli.main(["run", "planar/target_behind", "--out", str(out), "--no-recording",
                   "--set", "planning.max_expansions=5"])  # fmt: skip
    assert rc == 1
    captured = capsys.readouterr()
    assert "no_plan at l = 0 m" in captured.out and "no first plan (budget:" in captured.out
    assert "no first plan was found, so nothing was inserted" in captured.err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stopped_reason"] == "no_plan" and summary["final_l"] == 0.0
    assert summary["events"] == [{"step": 0, "l": 0.0, "event": "no_plan"}]
    plans = json.loads((out / "plans.json").read_text())
    assert len(plans) == 1 and plans[0]["found"] is False and plans[0]["reason"] == "budget"
    # the API: the same stop, one row
    s = needlesim.load("planar/target_behind", planning={"max_expansions": 5})
    r = needlesim.simulate(s)
    assert r.summary.stopped_reason == "no_plan" and len(r["l"]) == 1
    assert [a.reason for a in r.plan_attempts] == ["budget"] * 4  # four seeds, then stop


def test_inserting_straight_without_a_plan_is_an_explicit_choice():
    s = needlesim.load("planar/target_behind", planning={"max_expansions": 5,
                                                         "on_no_plan": "straight"})  # fmt: skip
    r = needlesim.simulate(s.replace(insertion={"length": 0.02}))
    assert r.summary.stopped_reason != "no_plan"
    assert r.summary.final_l > 0.019  # it went in, straight ahead, replanning as it went
    assert np.all(np.diff(r["z"]) > 0)


def test_needlesim_plan_exits_1_without_a_plan(tmp_path, capsys):
    rc = cli.main(["plan", "planar/target_behind", "--out", str(tmp_path / "p"),
                   "--no-recording", "--set", "planning.max_expansions=5"])  # fmt: skip
    assert rc == 1
    assert "not found (budget:" in capsys.readouterr().out
    assert json.loads((tmp_path / "p" / "plan.json").read_text())["found"] is False
