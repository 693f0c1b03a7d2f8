"""Planar planners: plan validity on the bundled scenes, determinism, the [planar] table,
exact arcs, MuJoCo plane sections and the MJCF round trip."""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from pathlib import Path

import mujoco
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from needlesim.errors import NeedlesimError, ScenarioError
from needlesim.planning import (
    PLANNERS,
    Circle,
    Plan,
    PlanarProblem,
    Rect,
    Segment,
    plan,
    validate_plan,
)
from needlesim.planning import geometry as geo
from needlesim.planning.plan import make_plan
from needlesim.planning.random_scene import random_problem, to_toml
from needlesim.planning.rrt import connect_arc
from needlesim.planning.scene_builder import mjcf_from_problem, problem_from_scene, section_geom
from needlesim.scene import Scene

PLANAR_DIR = Path(__file__).resolve().parent.parent / "scenarios" / "planar"
SCENES = sorted(PLANAR_DIR.glob("*.toml"))
HAVE_OMPL = __import__("importlib").util.find_spec("ompl") is not None
ALL_PLANNERS = [
    "rrt",
    "smr",
    pytest.param(
        "ompl",
        marks=pytest.mark.skipif(not HAVE_OMPL, reason="ompl not installed (pip install ompl)"),
    ),
]


def budget(planner: str) -> dict:
    """The default budget (counted in expansions, so a result never depends on the
    machine's load); the tests check plans, not speed."""
    return {}


def load(path: Path) -> PlanarProblem:
    raw = tomllib.loads(path.read_text())
    return PlanarProblem.from_table(raw["planar"], raw["needle"]["kappa"], str(path))


@pytest.fixture(scope="module")
def problems():
    return {p.stem: load(p) for p in SCENES}


def test_bundled_planar_scenes_found():
    # Guards the parametrisations below against silently testing nothing.
    assert {p.stem for p in SCENES} == {"open_central", "narrow_gap", "target_behind", "cluttered"}
    assert len(load(PLANAR_DIR / "cluttered.toml").obstacles) >= 6


def test_bundled_files_agree_with_their_planar_table():
    for path in SCENES:
        raw = tomllib.loads(path.read_text())
        assert {"name", "description", "needle", "insertion", "initial", "planar"} <= set(raw)
        assert raw["needle"]["kappa"] == 20.0
        # [initial] is the planar start: in the plane, alpha = -heading.
        st = raw["planar"]["start"]
        assert (raw["initial"]["x"], raw["initial"]["y"], raw["initial"]["z"]) == (
            0.0,
            st["y"],
            st["z"],
        )
        assert raw["initial"].get("alpha", 0.0) == -st.get("heading", 0.0)


# ---------------------------------------------------------------- every plan is valid
@pytest.mark.parametrize("planner", ALL_PLANNERS)
@pytest.mark.parametrize("scene", [p.stem for p in SCENES])
def test_plans_are_valid_and_reach_the_target(problems, scene, planner):
    p = problems[scene]
    for seed in (0, 1, 2):
        r = plan(p, planner, seed, **budget(planner))
        assert r.found, (seed, r.reason, r.message)
        # validate_plan: clearance >= margin on the path re-sampled every 0.1 mm (whose
        # samples are within 0.05 mm of any path point: the planners' guard of h/2 >= that
        # keeps the continuous path clear), |k| <= kappa, continuous heading, inside the
        # workspace, ending within the tolerance.
        assert validate_plan(p, r) == [], (seed, validate_plan(p, r))
        # The predicted path ends in the target region: tolerance is the task's own bound.
        assert r.predicted_target_error <= p.tolerance
        assert r.min_clearance >= p.margin
        assert np.allclose(r.path[0], p.start, atol=0, rtol=0)
        assert r.planner == planner and r.reason is None
        assert (r.success_probability is not None) == (planner == "smr")


@pytest.mark.slow
@pytest.mark.parametrize("planner", ALL_PLANNERS)
def test_same_seed_same_plan(problems, planner):
    p = problems["cluttered"]
    a, b = plan(p, planner, 5, **budget(planner)), plan(p, planner, 5, **budget(planner))
    assert a.found and b.found
    assert a.segments == b.segments
    np.testing.assert_array_equal(a.path, b.path)
    # And another seed explores differently (else "deterministic" would be vacuous).
    others = [plan(p, planner, s, **budget(planner)).segments for s in (6, 7)]
    assert any(o != a.segments for o in others)


@pytest.mark.parametrize("planner", ["rrt", "smr"])
def test_target_behind_needs_a_bevel_flip(problems, planner):
    p = problems["target_behind"]
    # No single arc from the start reaches the target without a collision: the target is
    # straight ahead (a straight arc) and the straight line runs through the disc.
    arc = connect_arc(p.start, p.target, p.kappa)
    assert arc is not None and abs(arc[0]) < 1e-12
    line = geo.sample_path(p.start, [Segment(arc[1], 1, 1.0)], p.kappa, 1e-4)
    assert p.clearance(line).min() < 0
    r = plan(p, planner, 0)
    assert r.found and validate_plan(p, r) == []
    turning = {s.direction for s in r.segments if s.duty_cycle < 1}
    assert turning == {1, -1}, r.segments


def test_smr_reports_a_probability(problems):
    r = plan(problems["open_central"], "smr", 0)
    assert 0.0 < r.success_probability <= 1.0


# ---------------------------------------------------------------- validate_plan can fail
def test_validate_plan_catches_each_violation(problems):
    p = problems["target_behind"]
    k = p.kappa

    def planned(segments):
        return make_plan(p, "test", segments, 0.0)

    # Straight through the disc: collision.
    assert any("collision" in v for v in validate_plan(p, planned([Segment(0.125, 1, 1.0)])))
    # Off the side of the workspace (full turn to +y for 0.1 m from y = 75 mm).
    assert any("leaves workspace" in v for v in validate_plan(p, planned([Segment(0.14, 1, 0.0)])))
    # Curvature above kappa: a negative duty cycle.
    assert any("curvature" in v for v in validate_plan(p, planned([Segment(0.01, 1, -0.5)])))
    bad_kappa = Plan("test", True, None, 0.0, 2 * k)
    assert any("curvature" in v for v in validate_plan(p, bad_kappa))
    # A path whose heading jumps.
    good = plan(p, "rrt", 0)
    path = good.path.copy()
    path[len(path) // 2 :, 2] += 0.3
    jumped = Plan("test", True, None, 0.0, k, good.segments, path, 0.0, 1.0)
    assert any("discontinuous heading" in v for v in validate_plan(p, jumped))
    # Ends away from the target.
    assert any("misses the target" in v for v in validate_plan(p, planned([Segment(0.02, 1, 1.0)])))


# ---------------------------------------------------------------- problems without a plan
@pytest.mark.parametrize(
    "change, reason",
    [
        ({"target": (0.075, 0.065)}, "target_in_obstacle"),
        ({"target": (0.075, 0.2)}, "target_outside_workspace"),
        ({"start": (0.075, 0.05, 0.0)}, "start_in_obstacle"),
        ({"start": (-0.01, 0.005, 0.0)}, "start_outside_workspace"),
    ],
)
def test_impossible_problems_give_the_reason(problems, change, reason):
    p = dataclasses.replace(problems["target_behind"], **change)
    for planner in ("rrt", "smr"):
        r = plan(p, planner, 0)
        assert not r.found and r.reason == reason and r.segments == ()


def test_unknown_planner_or_option_is_a_one_line_error(problems):
    with pytest.raises(NeedlesimError, match=r"planner: got 'astar'; allowed: rrt, smr, ompl"):
        plan(problems["open_central"], "astar")
    with pytest.raises(NeedlesimError, match=r"rrt option: got 'time_budgte'; allowed: .*"):
        plan(problems["open_central"], "rrt", time_budgte=1.0)
    assert set(PLANNERS) == {"rrt", "smr", "ompl"}


@pytest.mark.parametrize("planner", ALL_PLANNERS)
def test_budget_and_time_limit_failures_say_which(problems, planner):
    # The counted budget ends the search: reason "budget", on any machine.
    r = plan(problems["cluttered"], planner, 0, max_expansions=1)
    assert not r.found and r.reason == "budget", r.message
    assert "1 " in r.message  # the budget is named
    d = r.to_dict()
    json.dumps(d)
    assert d["segments"] == [] and d["found"] is False
    # The wall-clock guard ends it: reason "time_limit" (a plan that depends on the machine)
    r = plan(problems["cluttered"], planner, 0, time_limit=1e-9)
    assert not r.found and r.reason == "time_limit", r.message
    assert "wall-clock guard" in r.message


def test_a_boxed_in_start_is_no_path_not_a_budget(problems):
    # The start's every expansion collides (a wall of discs just ahead): the tree cannot
    # grow, which is "no_path", said after a few iterations, not "the budget ran out".
    from dataclasses import replace

    from needlesim.planning import Circle

    p = problems["open_central"]
    y, z, _ = p.start
    wall = tuple(Circle((y + dy, z + 0.0065), 0.002) for dy in np.linspace(-0.02, 0.02, 21))
    r = plan(replace(p, obstacles=p.obstacles + wall), "rrt", 0)
    assert not r.found and r.reason == "no_path", r.message
    assert "cannot grow" in r.message


def test_to_dict_keys(problems):
    r = plan(problems["open_central"], "rrt", 0)
    d = json.loads(json.dumps(r.to_dict()))
    assert {
        "planner",
        "found",
        "reason",
        "planning_time_s",
        "kappa",
        "segments",
        "predicted_target_error",
        "min_clearance",
        "success_probability",
    } <= set(d)
    assert d["segments"][0].keys() == {"length", "direction", "duty_cycle"}
    assert math.isclose(sum(s["length"] for s in d["segments"]), r.length)


# ---------------------------------------------------------------- the [planar] table
TABLE = {
    "obstacles": [
        {"shape": "circle", "center": [0.075, 0.075], "radius": 0.02},
        {"shape": "rect", "min": [0.0, 0.072], "max": [0.067, 0.078]},
        {"shape": "circle", "center": [0.12, 0.04], "radius": 0.01},
    ],
    "workspace": {"min": [0.0, 0.0], "max": [0.15, 0.15]},
    "start": {"y": 0.03, "z": 0.02, "heading": 0.0},
    "target": {"y": 0.03, "z": 0.13, "tolerance": 0.003},
    "margin": 0.002,
}


def edited(path: str, value):
    t = json.loads(json.dumps(TABLE))
    *keys, last = path
    node = t
    for k in keys:
        node = node[k]
    node[last] = value
    return t


def test_table_parses():
    p = PlanarProblem.from_table(TABLE, 20.0, "s.toml")
    assert p.obstacles == (
        Circle((0.075, 0.075), 0.02),
        Rect((0.0, 0.072), (0.067, 0.078)),
        Circle((0.12, 0.04), 0.01),
    )
    assert p.start == (0.03, 0.02, 0.0) and p.target == (0.03, 0.13) and p.kappa == 20.0


@pytest.mark.parametrize(
    "path, value, pattern",
    [
        (
            ("target",),
            {"y": 0.075, "z": 0.075, "tolerance": 0.003},
            r"^s\.toml: planar\.target: "
            r"got \[0\.075, 0\.075\]; allowed: at least the margin 0\.002 m from every obstacle "
            r"\(inside obstacle planar\.obstacles\[0\]\)$",
        ),
        (
            ("target",),
            {"y": 0.075, "z": 0.096, "tolerance": 0.003},
            r"^s\.toml: planar\.target: "
            r"got .*; allowed: at least the margin .*"
            r"\(0\.001 m from obstacle planar\.obstacles\[0\]\)",
        ),
        (
            ("start", "y"),
            -0.01,
            r"^s\.toml: planar\.start: got \[-0\.01, 0\.02\]; allowed: "
            r"inside the workspace",
        ),
        (("target", "z"), 0.2, r"^s\.toml: planar\.target: got .*; allowed: inside the workspace"),
        (
            ("obstacles", 2, "radius"),
            -0.01,
            r"^s\.toml: planar\.obstacles\[2\]\.radius: got "
            r"-0\.01; allowed: > 0",
        ),
        (("obstacles", 2, "radius"), 0, r"planar\.obstacles\[2\]\.radius: got 0; allowed: > 0"),
        (
            ("obstacles", 1, "max"),
            [0.067, 0.07],
            r"^s\.toml: planar\.obstacles\[1\]\.max: got "
            r"\[0\.067, 0\.07\]; allowed: max z > min z = 0\.072",
        ),
        (
            ("obstacles", 1, "min"),
            [0.07, 0.072],
            r"planar\.obstacles\[1\]\.max: got .*; allowed: "
            r"max y > min y = 0\.07",
        ),
        (
            ("obstacles", 0, "colour"),
            "red",
            r"planar\.obstacles\[0\]\.colour: got 'colour'; "
            r"allowed: keys center, name, radius, shape",
        ),
        (("obstacles", 0, "shape"), "star", r"planar\.obstacles\[0\]\.shape: got 'star'; allowed"),
        (("obstacles", 0, "radius"), "big", r"planar\.obstacles\[0\]\.radius: got 'big'; allowed"),
        (
            ("obstacles", 0, "center"),
            [0.1],
            r"planar\.obstacles\[0\]\.center: got \[0\.1\]; "
            r"allowed: \[y, z\]",
        ),
        (("target", "tolerance"), 0.0, r"planar\.target\.tolerance: got 0\.0; allowed: > 0"),
        (("margin",), -0.001, r"planar\.margin: got -0\.001; allowed: >= 0"),
        (("speed",), 1.0, r"^s\.toml: planar\.speed: got 'speed'; allowed: keys"),
        (("start", "heading"), True, r"planar\.start\.heading: got True; allowed"),
        (
            ("start",),
            {"y": 0.03, "z": 0.071},
            r"planar\.start: got \[0\.03, 0\.071\]; allowed: at "
            r"least the margin .*\(0\.001 m from obstacle planar\.obstacles\[1\]\)",
        ),
    ],
)
def test_bad_table_is_a_one_line_error(path, value, pattern):
    with pytest.raises(ScenarioError, match=pattern) as info:
        PlanarProblem.from_table(edited(path, value), 20.0, "s.toml")
    assert "\n" not in str(info.value)


def test_start_inside_an_obstacle_is_rejected():
    t = edited(("start",), {"y": 0.075, "z": 0.075})
    pattern = r"planar\.start: .*\(inside obstacle planar\.obstacles\[0\]\)"
    with pytest.raises(ScenarioError, match=pattern):
        PlanarProblem.from_table(t, 20.0, "s.toml")


# ---------------------------------------------------------------- exact arcs
@pytest.mark.parametrize("k", [0.0, 1e-9, 5.0, -20.0, 20.0])
def test_arc_end_matches_the_planar_ode(k):
    start = np.array([0.03, 0.01, 0.4])
    s = 0.4  # up to 8 rad of turning at |k| = 20: well past a full circle

    def rhs(_, x):
        return [math.sin(x[2]), math.cos(x[2]), k]

    sol = solve_ivp(rhs, (0, s), start, method="DOP853", rtol=1e-13, atol=1e-15, dense_output=True)
    for si in (0.0, 0.01, 0.13, s):
        # 1e-9 m / rad: far above DOP853's error at these tolerances (~1e-13), far below
        # any planning scale (the collision spacing is 5e-4 m).
        np.testing.assert_allclose(geo.arc_end(start, k, si), sol.sol(si), rtol=0, atol=1e-9)


def test_sample_path_rows_and_ends():
    segs = [Segment(0.02, 1, 0.0), Segment(0.013, -1, 0.5), Segment(0.007, 1, 1.0)]
    path = geo.sample_path((0.0, 0.0, 0.0), segs, 20.0, 1e-3)
    np.testing.assert_allclose(path[-1], geo.path_end((0.0, 0.0, 0.0), segs, 20.0), atol=1e-15)
    # 20 + 13 + 7 pieces of <= 1 mm, the start row once.
    assert path.shape == (41, 3)
    step = np.hypot(*np.diff(path[:, :2], axis=0).T)
    assert step.max() <= 1e-3 + 1e-15


def test_signed_distances():
    pts = np.array([[0.0, 0.0], [0.3, 0.0], [1.0, 1.0], [0.05, 0.1]])
    np.testing.assert_allclose(
        geo.circle_distance(pts, [[0.0, 0.0]], [0.1])[:, 0],
        [-0.1, 0.2, math.sqrt(2) - 0.1, math.hypot(0.05, 0.1) - 0.1],
    )
    d = geo.rect_distance(pts, [[-0.1, -0.2]], [[0.1, 0.2]])[:, 0]
    np.testing.assert_allclose(d, [-0.1, 0.2, math.hypot(0.9, 0.8), -0.05])


# ---------------------------------------------------------------- MuJoCo round trip
def test_mjcf_round_trip_through_mujoco(problems):
    p = problems["cluttered"]
    xml = mjcf_from_problem(p)
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    scene = Scene(model, data)
    assert scene.layer_kappa.tolist() == [p.kappa]
    assert scene.obstacle_names == [o.name for o in p.obstacles]
    np.testing.assert_allclose(scene.target_pos, [0.0, *p.target], atol=1e-12)
    assert scene.target_tolerance == p.tolerance
    # Both imaging cameras, as the bundled models have them.
    assert {"imaging_yz", "imaging_xz"} <= set(scene.camera_names)
    # Obstacles recovered from MuJoCo's own geometry (1e-9 m: far below any planning scale).
    q = problem_from_scene(model, data, p.start, margin=p.margin)
    assert len(q.obstacles) == len(p.obstacles)
    for a, b in zip(p.obstacles, q.obstacles, strict=True):
        assert type(a) is type(b) and a.name == b.name
        va = np.r_[a.center, a.radius] if isinstance(a, Circle) else np.r_[a.min, a.max]
        vb = np.r_[b.center, b.radius] if isinstance(b, Circle) else np.r_[b.min, b.max]
        np.testing.assert_allclose(va, vb, rtol=0, atol=1e-9)
    np.testing.assert_allclose(
        [*q.workspace_min, *q.workspace_max], [*p.workspace_min, *p.workspace_max], atol=1e-9
    )
    assert q.kappa == p.kappa and q.tolerance == p.tolerance
    np.testing.assert_allclose(q.target, p.target, atol=1e-12)
    # The scene's own clearance query agrees with the planar distance at a few points.
    for y, z in [(0.07, 0.06), (0.03, 0.1), (0.1, 0.12)]:
        scene_c = scene.clearances([0.0, y, z]).min()
        assert abs(scene_c - float(p.clearance(np.array([y, z])))) < 1e-6


def test_from_scene_on_the_bundled_obstacle_scene():
    from needlesim.scene import MODELS_DIR

    scene = Scene.from_file(MODELS_DIR / "scene_obstacles.xml")
    q = problem_from_scene(scene.model, scene.data, (0.0, 0.005, 0.0))
    # Every obstacle there is at least 2 cm off the plane: no cross-section at all.
    assert q.obstacles == ()
    assert q.kappa == 4.0 and q.tolerance == 0.003
    np.testing.assert_allclose(q.target, [-0.149, 0.246])
    np.testing.assert_allclose([*q.workspace_min, *q.workspace_max], [-0.3, 0.0, 0.3, 0.35])


def _rot(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, q)
    return m.reshape(3, 3)


@pytest.mark.parametrize("gtype", ["box", "ellipsoid", "capsule", "cylinder"])
def test_tilted_sections_contain_the_true_section(gtype):
    # Points of the plane x = 0 inside the tilted geom (tested in its own frame) must lie
    # inside the returned shape (conservative), and the shape must not be much larger
    # than their bounding box: 1 mm (twice the grid's 0.5 mm spacing) for the exact
    # bounding boxes, plus the radius for a cylinder (bounded by its capsule).
    rng = np.random.default_rng(1)
    g = getattr(mujoco.mjtGeom, f"mjGEOM_{gtype.upper()}")
    ys, zs = np.meshgrid(np.arange(-0.05, 0.05, 5e-4), np.arange(-0.05, 0.05, 5e-4))
    plane = np.column_stack([np.zeros(ys.size), ys.ravel(), zs.ravel()])
    for _ in range(5):
        R = _rot(rng)
        c = np.array([rng.uniform(-0.005, 0.005), 0.001, -0.002])
        size = np.array([0.012, 0.02, 0.008])
        local = (plane - c) @ R  # rows: R^T (p - c)
        if gtype == "box":
            inside = np.all(np.abs(local) <= size, axis=1)
        elif gtype == "ellipsoid":
            inside = np.sum((local / size) ** 2, axis=1) <= 1
        else:
            r, h = size[0], size[1]
            radial = np.hypot(local[:, 0], local[:, 1])
            if gtype == "cylinder":
                inside = (radial <= r) & (np.abs(local[:, 2]) <= h)
            else:
                dz = np.maximum(np.abs(local[:, 2]) - h, 0)
                inside = np.hypot(radial, dz) <= r
        shape = section_geom(g, c, R.ravel(), size)
        pts = plane[inside][:, 1:]
        assert pts.size, "the test geometry crosses the plane"
        assert np.all(shape.distance(pts) <= 1e-12)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        slack = 1e-3 + (size[0] if gtype == "cylinder" else 0.0)
        if isinstance(shape, Rect):
            assert np.all(np.array(shape.min) >= lo - slack), (shape, lo)
            assert np.all(np.array(shape.max) <= hi + slack), (shape, hi)
        else:
            assert np.all(np.abs(np.array(shape.center) - 0.5 * (lo + hi)) <= slack)


def test_exact_sections():
    eye = np.eye(3).ravel()
    s = section_geom(mujoco.mjtGeom.mjGEOM_SPHERE, [0.006, 0.1, 0.2], eye, [0.01, 0, 0])
    assert isinstance(s, Circle) and s.center == (0.1, 0.2) and math.isclose(s.radius, 0.008)
    assert section_geom(mujoco.mjtGeom.mjGEOM_SPHERE, [0.02, 0, 0], eye, [0.01, 0, 0]) is None
    # A capsule along x cut through its cap: the cap's smaller circle.
    along_x = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float).ravel()  # local z -> world x
    s = section_geom(mujoco.mjtGeom.mjGEOM_CAPSULE, [0.026, 0.1, 0.2], along_x, [0.01, 0.02, 0])
    assert isinstance(s, Circle) and math.isclose(s.radius, 0.008)
    # A box rotated by 90 degrees about x is still axis aligned: half sizes swap.
    rx90 = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float).ravel()
    s = section_geom(mujoco.mjtGeom.mjGEOM_BOX, [0, 0.1, 0.2], rx90, [0.01, 0.02, 0.03])
    np.testing.assert_allclose([*s.min, *s.max], [0.07, 0.18, 0.13, 0.22])


# ---------------------------------------------------------------- random scenes
def test_random_problem_is_feasible_deterministic_and_round_trips():
    p = random_problem(3)
    assert p == random_problem(3) and p != random_problem(4)
    assert len(p.obstacles) == 6 and p.infeasibility() is None
    raw = tomllib.loads(to_toml(p, "random_3"))
    assert set(raw) == {"name", "description", "seed", "needle", "insertion", "initial", "planar"}
    assert PlanarProblem.from_table(raw["planar"], raw["needle"]["kappa"], "r.toml") == p
    r = plan(p, "rrt", 1)
    assert r.found and validate_plan(p, r) == []


# ---------------------------------------------------------------- OMPL specifics
@pytest.mark.skipif(not HAVE_OMPL, reason="ompl not installed (pip install ompl)")
def test_dubins_conversion_matches_ompl_lengths_and_sign():
    from ompl import base as ob

    from needlesim.planning.ompl_planner import dubins_segments

    kappa = 20.0
    space = ob.DubinsStateSpace(1 / kappa, False)
    rng = np.random.default_rng(0)
    for _ in range(200):
        q0 = (*rng.uniform(0, 0.15, 2), rng.uniform(-math.pi, math.pi))
        q1 = (*rng.uniform(0, 0.15, 2), rng.uniform(-math.pi, math.pi))
        a, b = space.allocState(), space.allocState()
        for st, q in ((a, q0), (b, q1)):  # OMPL (X, Y, yaw) = our (z, y, heading)
            st.setX(q[1])
            st.setY(q[0])
            st.setYaw(q[2])
        segs = dubins_segments(q0, q1, kappa)
        assert math.isclose(sum(s.length for s in segs), space.distance(a, b), rel_tol=1e-9)
        np.testing.assert_allclose(geo.path_end(q0, segs, kappa)[:2], q1[:2], atol=1e-9)
    # A goal ahead and to +y is reached by turning toward +y first: direction +1.
    segs = dubins_segments((0.0, 0.0, 0.0), (0.02, 0.05, 0.0), kappa)
    assert segs[0].direction == 1 and segs[0].duty_cycle == 0.0


def test_ompl_missing_is_a_one_line_error(monkeypatch, problems):
    import sys

    from needlesim.planning import ompl_planner

    monkeypatch.setitem(sys.modules, "ompl", None)  # makes "import ompl" fail
    with pytest.raises(NeedlesimError, match=r"pip install needlesim\[planning\]") as info:
        ompl_planner.plan_ompl(problems["open_central"])
    assert "\n" not in str(info.value)
