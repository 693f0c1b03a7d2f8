"""Planar plans executed in the 3D loop: bevel flips, duty cycling, replanning,
needlesim plan / compare and their files."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

import needlesim
from needlesim import cli, kinematics
from needlesim.controllers.plan_following import PlanFollowing
from needlesim.planning import Segment, validate_plan
from needlesim.planning import compare as cmp
from needlesim.planning.plan import Plan

PLANAR = [n for n in needlesim.list_scenarios() if n.startswith("planar/")]


# ------------------------------------------------------------------ bevel flip


def _flip_case(gamma0, direction, observer="high_gain"):
    over = {
        "measurement.mode": "sampled",
        "measurement.noise": 0.0,
        "controller.type": "kallem_cowan",
        "controller.kappa_nominal": 6.0,
        "initial.x": 1e-3,
        "initial.beta": 0.05,
        "initial.gamma": gamma0,
        "controller.direction": direction,
    }
    if observer == "none":
        over.update({"measurement.type": "state", "observer.type": "none"})
    return needlesim.simulate(needlesim.load("paper_baseline", over))


@pytest.mark.parametrize("observer", ["high_gain", "none"])
def test_the_bevel_flip_steers_both_ways(observer):
    # The reduced model is symmetric under gamma -> gamma + pi, kappa -> -kappa: the
    # needle regulated about the flipped bevel (direction +1, gamma about pi) is the
    # mirror image of the one about gamma = 0 (direction -1). x and beta are the same
    # and y is mirrored, to rounding (1e-12 m / rad: a few ulp of O(0.1) values over
    # 3000 steps), and the path bends the other way.
    a = _flip_case(0.3, -1, observer)
    b = _flip_case(math.pi - 0.3, +1, observer)
    np.testing.assert_allclose(a["x"], b["x"], atol=1e-12)
    np.testing.assert_allclose(a["beta"], b["beta"], atol=1e-12)
    np.testing.assert_allclose(a["y"], -b["y"], atol=1e-12)
    assert a["alpha"][-1] > 1.0 and b["alpha"][-1] < -1.0  # opposite turns, ~2 rad each
    assert abs(a["gamma"][-1]) < 0.01 and abs(abs(b["gamma"][-1]) - math.pi) < 0.01
    # Both settle, the flipped one measured about its own bevel (gamma - pi).
    assert a.summary.settled and b.summary.settled
    assert a.summary.settle_length == b.summary.settle_length


def test_the_x_only_observer_needs_the_bevel_sign():
    # The high-gain observer's inverse map cannot tell gamma from pi - gamma: held about
    # the wrong bevel (direction -1 with gamma near pi) its estimate is the mirror image
    # and the run is not the clean flipped one of the test above.
    good = _flip_case(math.pi - 0.3, +1)
    wrong = _flip_case(math.pi - 0.3, -1)
    assert good.summary.max_abs[0] < 3e-3
    assert wrong.summary.max_abs[0] > 3 * good.summary.max_abs[0]


# ------------------------------------------------------------------ duty cycling


class _Holder:
    n = 1


def _duty_path(d: float, mode="spin", kappa=20.0, length=0.05, step=1e-3, cycle=2e-3,
               spin=25133.0):  # fmt: skip
    """The 6-DOF plant driven by the plan-following controller's pieces for one
    segment of duty cycle d, u = 0 while holding (no plane control): the tip's path."""
    cfg = {"planner": "rrt", "replan_interval": 0.0, "max_expansions": 25_000,
           "time_limit": 60.0, "on_no_plan": "stop", "goal_tolerance": 1e-3,
           "cycle_length": cycle, "spin_rate": spin, "duty_cycling": mode}  # fmt: skip
    pf = PlanFollowing(_Holder(), None, cfg, 0)
    seg = Segment(length, -1, d)
    pf.plans = [(0.0, Plan("test", True, None, 0.0, kappa, (seg,)))]
    quat, pos = kinematics.pose_from_coordinates([0, 0, 0, 0, 0, 0])
    pts = [pos[0].copy()]
    flips = 0
    for k in range(round(length / step)):
        for h, u, _, flip in pf.pieces(k * step, step, np.zeros(1)):
            u = np.zeros(1) if u is None else u  # no plane control here
            quat, pos = kinematics.step(quat, pos, kappa, u, h)
            flips += flip
        pts.append(pos[0].copy())
    return np.array(pts), flips


def _fitted_curvature(p: np.ndarray) -> float:
    """Least-squares circle through the (y, z) points (Kasa fit): 1 / radius."""
    y, z = p[:, 1], p[:, 2]
    A = np.column_stack([y, z, np.ones_like(y)])
    c = np.linalg.lstsq(A, y**2 + z**2, rcond=None)[0]
    r = math.sqrt(c[2] + (c[0] / 2) ** 2 + (c[1] / 2) ** 2)
    return 1.0 / r


@pytest.mark.parametrize("mode", ["spin", "flip"])
@pytest.mark.parametrize("d", [0.0, 0.25, 0.5, 0.75])
def test_duty_cycle_gives_the_effective_curvature_over_50_mm(d, mode):
    # The spin itself is simulated (a real helix each cycle, or the bevel flips'
    # half turns); over 50 mm the path's curvature is within 5 % of kappa (1 - d), the
    # issue's bound (the discrete spins make it an average, not an identity).
    p, flips = _duty_path(d, mode)
    want = 20.0 * (1 - d)
    assert _fitted_curvature(p) == pytest.approx(want, rel=0.05)
    # It stays near the plane: the spin's wiggle out of it is small (< 0.2 mm).
    assert np.abs(p[:, 0]).max() < 2e-4
    if d > 0:  # and the wiggle is there: the spin is simulated, not averaged away
        assert np.abs(p[:, 0]).max() > 1e-7
    # 'flip' flips twice a cycle (2 mm, longer for small d: 25 cycles at most); 'spin'
    # never flips
    assert (flips > 0 and flips % 2 == 0 and flips <= 50) if mode == "flip" and d else not flips


@pytest.mark.parametrize("g0", [0.3, -0.2, 0.0])
def test_a_bevel_flip_mirrors_the_roll_and_keeps_the_out_of_plane_bending(g0):
    # A flip from roll g (about gamma = 0) ends at pi - g, turning by pi - 2|g| through
    # +-pi/2 on g's side: the in-plane bending (kappa cos g) reverses and the
    # out-of-plane bending (kappa sin g, the plane controller's w3) is the same before
    # and after (a turn by exactly pi would reverse both). The plan turns at once, so
    # the flip starts at l = 0 from roll g; to 1e-5 rad: the roll also drifts by
    # -kappa cos g tan b while the flip bends the needle out of the plane (b up to
    # kappa 0.125 mm = 2.5e-3 rad over 0.125 mm: < 1e-5 rad).
    cfg = {"planner": "rrt", "replan_interval": 0.0, "max_expansions": 25_000,
           "time_limit": 60.0, "on_no_plan": "stop", "goal_tolerance": 1e-3,
           "cycle_length": 2e-3, "spin_rate": 25133.0, "duty_cycling": "spin"}  # fmt: skip
    pf = PlanFollowing(_Holder(), None, cfg, 0)
    segs = (Segment(5e-3, 1, 0.0),)
    pf.plans = [(0.0, Plan("test", True, None, 0.0, 20.0, segs))]
    pf._g = g0  # the estimated roll begin() takes from the estimator (exact here)
    quat, pos = kinematics.pose_from_coordinates([0, 0, 0, 0, 0, g0])
    spun = []
    for k in range(3):
        for h, u, spin, flip in pf.pieces(k * 1e-3, 1e-3, np.zeros(1)):
            u = np.zeros(1) if u is None else u
            quat, pos = kinematics.step(quat, pos, 20.0, u, h)
            if spin:
                spun.append(float(u[0]) * h)
            if flip:
                gamma = kinematics.euler_from_quat(quat)[2][0]
    assert len(spun) == 1 and spun[0] == pytest.approx(math.copysign(math.pi - 2 * abs(g0),
                                                                    g0 or 1.0))  # fmt: skip
    assert math.sin(gamma) == pytest.approx(math.sin(g0), abs=1e-5)
    assert math.cos(gamma) == pytest.approx(-math.cos(g0), abs=1e-5)
    assert pf.bevel_sign()[0] == 1.0  # the loop calls flip(); pieces() only announce it


@pytest.mark.parametrize("mode", ["spin", "flip"])
def test_a_full_duty_cycle_goes_straight(mode):
    p, _ = _duty_path(1.0, mode)
    heading = math.atan2(p[-1, 1] - p[0, 1], p[-1, 2] - p[0, 2])
    assert abs(heading) < 0.01 and abs(p[-1, 2] - 0.05) < 1e-4


# ------------------------------------------------------------------ execution


# The planners' budgets are counted (planning.max_expansions), so the defaults give the
# same plans on a loaded machine as on an idle one.
BUDGET: dict = {}


def _ideal(name, planner):
    """The planar scenario with the true kappa, no noise, no replanning."""
    s = needlesim.load(name, BUDGET)
    return s.replace({"planning.planner": planner, "planning.replan_interval": 0.0,
                      "measurement.noise": 0.0,
                      "controller.kappa_nominal": s.needle.kappa})  # fmt: skip


@pytest.mark.parametrize("planner", ["rrt", "smr"])
@pytest.mark.parametrize("name", PLANAR)
def test_a_plan_executed_without_replanning_reaches_the_target(name, planner):
    # True kappa, no noise, the needle started on the plan: executing the plan alone
    # (bevel flips and duty cycles spun in the 6-DOF plant) reaches the target within
    # its tolerance, and the plan itself is valid.
    s = _ideal(name, planner)
    r = needlesim.simulate(s)
    ((l0, plan),) = r.plans
    assert l0 == 0.0 and plan.found and validate_plan(needlesim.planning.problem_for(s), plan) == []
    assert r.summary.stopped_reason == "target_reached", r.summary
    assert r.summary.target_error <= s.planar.target.tolerance
    assert r.summary.min_clearance > 0


@pytest.mark.slow
def test_replanning_under_the_scenario_uncertainty_reaches_the_target(tmp_path):
    # compare draws the scenario's uncertainty (20 % curvature error, 2 mm / 0.1 rad
    # off-plane start, 0.1 rad roll, 0.4 mm noise): 6 runs, all reach the target (the
    # benchmark measures the rate over many more); the table recomputes from runs.csv.
    cmp.run([needlesim.load("planar/target_behind", BUDGET)], ["rrt"], 6, tmp_path)
    rows = cmp.read_runs(tmp_path / "runs.csv")
    assert len(rows) == 6 and all(r["planner"] == "rrt" for r in rows)
    assert {r["controller.kappa_nominal"] for r in rows} == {16.0, 24.0}
    assert all(r["success"] for r in rows), [r["stopped_reason"] for r in rows]
    assert all(r["replans"] >= 5 for r in rows)
    table = cmp.aggregate(rows)
    with open(tmp_path / "table.csv") as fh:
        head, *lines = [line.strip().split(",") for line in fh]
    assert head == list(cmp.TABLE_COLUMNS) and len(lines) == 1
    for k, v in zip(head, lines[0], strict=True):
        want = table[0][k]
        if isinstance(want, float):
            assert float(v) == pytest.approx(want, rel=1e-12, abs=1e-12), k
        else:
            assert str(want) == v, k
    assert table[0]["execution_success_rate"] == 1.0
    assert (tmp_path / "plots" / "planar_target_behind.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "recordings" / "planar_target_behind.rrd").stat().st_size > 10_000


def test_needlesim_plan_writes_its_files(tmp_path, capsys):
    out = tmp_path / "p"
    budget: list[str] = []
    assert cli.main(["plan", "planar/target_behind", "--planner", "rrt", "--seed", "3",
                     "--out", str(out), "--no-recording", *budget]) == 0  # fmt: skip
    d = json.loads((out / "plan.json").read_text())
    for k in ("planner", "found", "reason", "kappa", "segments",
              "predicted_target_error", "min_clearance"):  # fmt: skip
        assert k in d, k
    assert d["planner"] == "rrt" and d["found"] is True and d["reason"] is None
    assert d["kappa"] == 20.0 and len(d["segments"]) >= 2
    assert {s["direction"] for s in d["segments"]} == {-1, 1}  # round the disc: a flip
    assert sum(s["length"] for s in d["segments"]) > 0.125
    path = np.loadtxt(out / "path.csv", delimiter=",", skiprows=1)
    assert path.shape[1] == 3 and np.hypot(*(path[-1, :2] - [0.075, 0.13])) < 1e-9
    assert (out / "plan.png").read_bytes()[:4] == b"\x89PNG"
    # the same seed, the same plan
    assert cli.main(["plan", "planar/target_behind", "--planner", "rrt", "--seed", "3",
                     "--out", str(tmp_path / "q"), "--no-recording", *budget]) == 0  # fmt: skip
    # bit for bit: the one timing is in timings.json
    assert (tmp_path / "q" / "plan.json").read_bytes() == (out / "plan.json").read_bytes()
    assert "planning_time_s" not in d
    assert json.loads((out / "timings.json").read_text())["planning_time_s"] > 0


@pytest.mark.parametrize(
    "table, field",
    [
        ('{ shape = "circle", center = [0.03, 0.13], radius = 0.01 }', "planar.target"),
        (
            '{ shape = "circle", center = [0.07, 0.07], radius = -0.01 }',
            "planar.obstacles[0].radius",
        ),
        ('{ shape = "rect", min = [0.05, 0.08], max = [0.04, 0.09] }', "planar.obstacles[0].max"),
    ],
)
def test_a_bad_planar_scene_is_a_one_line_error(tmp_path, table, field):
    f = tmp_path / "bad.toml"
    f.write_text(
        "name = 'bad'\n[needle]\nkappa = 20.0\n[planar]\n"
        f"obstacles = [{table}]\n"
        "workspace = { min = [0.0, 0.0], max = [0.15, 0.15] }\n"
        "start = { y = 0.03, z = 0.02 }\ntarget = { y = 0.03, z = 0.13, tolerance = 0.003 }\n"
    )
    r = subprocess.run([sys.executable, "-m", "needlesim.cli", "run", str(f), "--no-recording",
                        "--out", str(tmp_path / "o")], capture_output=True, text=True,
                       timeout=120)  # fmt: skip
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"bad.toml: {field}:" in lines[0] and "allowed" in lines[0]
    # and the start outside the workspace (a scene valid otherwise)
    f.write_text(
        f.read_text().replace(table, "").replace("start = { y = 0.03", "start = { y = 0.3")
    )
    with pytest.raises(needlesim.ScenarioError, match=r"planar.start: .*allowed: inside"):
        needlesim.load(f)


@pytest.mark.parametrize("mode, x_max", [("spin", 1e-4), ("flip", 5e-4)])
@pytest.mark.parametrize("controller", ["kallem_cowan", "adaptive"])
def test_flips_and_duty_cycles_in_the_loop_with_the_x_only_observer(controller, mode, x_max):
    # The paper's observer measures x only; a bevel flip mirrors the roll, so its w3
    # (and the adaptive zeta3) carry on unchanged in the new regulation frame.
    # Noise-free, true kappa: the plan round the disc (flips included) is followed near
    # the plane and the target is reached well inside its 3 mm tolerance. Within 0.1 mm
    # with whole-turn duty cycles; within 0.5 mm with 'flip' duty cycling, whose flip
    # every cycle (2 mm) each disturbs the observer a little (its phi0 is held at its
    # no-spin part while the bevel turns; measured 0.27 mm).
    s = needlesim.load("planar/target_behind", BUDGET, observer={"type": "high_gain",
                       "eps": 0.005}, measurement={"type": "x", "noise": 0.0},
                       controller={"type": controller},
                       planning={"duty_cycling": mode})  # fmt: skip
    r = needlesim.simulate(s)
    directions = {sg.direction for _, p in r.plans for sg in p.segments}
    assert directions == {-1, 1}  # the plans flip the bevel
    assert r.summary.stopped_reason == "target_reached"
    assert r.summary.target_error < 1e-3 and r.summary.max_abs[0] < x_max
