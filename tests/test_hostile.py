"""Hostile input and faults on the API, plan, compare, planar tables and planar-random:
each is one line naming the argument or the file and field, or a correct result; none
hangs, none writes outside its folder or through a planted symlink."""

from __future__ import annotations

import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest

import needlesim
from needlesim import NeedlesimError, ScenarioError
from needlesim.cli import main

BIG = 10**400  # an integer literal no float holds: float(BIG) raises OverflowError


def _one_line(exc) -> str:
    msg = str(exc.value)
    assert "\n" not in msg, msg
    return msg


@pytest.mark.parametrize(
    ("call", "expected"),
    [
        (lambda: needlesim.load("paper_adaptive", {"needle.kappa": BIG}), "needle.kappa: got 1000"),
        (
            lambda: needlesim.load("paper_adaptive", {"controller.poles": [BIG, -1, -1]}),
            "controller.poles: got [1000",
        ),
        (
            lambda: needlesim.load("paper_adaptive", {"needle.kappa": 10**5000}),
            "an integer of about 5000 digits",
        ),
        (lambda: needlesim.load("paper_adaptive", planar=0), "planar: got 0; allowed: a [planar]"),
        (lambda: needlesim.load("paper_adaptive", planar=[]), "planar: got []"),
        (lambda: needlesim.load("paper_adaptive", planar=False), "planar: got False"),
        (lambda: needlesim.load("paper_adaptive", name="../../x"), "name: got '../../x'"),
        (lambda: needlesim.load("paper_adaptive", name="/abs/path"), "name: got '/abs/path'"),
        (lambda: needlesim.load("paper_adaptive", name="a\0b"), "name: got 'a\\x00b'"),
        (lambda: needlesim.load("planar/../../../../etc/passwd"), "no such scenario file"),
        (
            lambda: needlesim.sweep(
                "paper_adaptive", {"needle.kappa": "uniform(-1e308, 1e308)"}, runs=2
            ),
            "b - a below",
        ),
        (
            lambda: needlesim.sweep("paper_adaptive", {"needle.kappa": "grid(-1e308, 1e308, 3)"}),
            "b - a below",
        ),
        (
            lambda: needlesim.sweep("paper_adaptive", [f"needle.kappa=choice({BIG}, 2)"], runs=2),
            "needle.kappa: got 1000",
        ),
        (
            lambda: needlesim.sweep("paper_adaptive", {"needle.kappa": "uniform(4, 8)"}),
            "runs: not given",
        ),
        (
            lambda: needlesim.sweep(
                "paper_adaptive", {"needle.kappa": "uniform(4, 8)"}, runs=2, out=5
            ),
            "out: got 5",
        ),
        (lambda: needlesim.simulate("paper_adaptive").save(None), "out_dir: got None"),
        (lambda: needlesim.compare([], ["rrt"], 2, "unused"), "scenarios: got none"),
        (lambda: needlesim.plan("planar/target_behind", "ompl", seed=2**64), "seed: got 1844"),
        (lambda: needlesim.planar_random("unused", obstacles=10**6), "obstacles: got 1000000"),
        (lambda: needlesim.planar_random("unused", seed=-1), "seed: got -1"),
        (lambda: needlesim.planar_random("unused", count=0), "count: got 0"),
    ],
)
def test_hostile_arguments_are_one_line_errors_naming_the_field(call, expected, tmp_path,
                                                                 monkeypatch):  # fmt: skip
    monkeypatch.chdir(tmp_path)  # ("unused" folders would land here; none is made)
    with pytest.raises(NeedlesimError) as exc:
        call()
    assert expected in _one_line(exc)
    assert list(tmp_path.iterdir()) == []  # refused before anything is written


def _planar(**changes) -> dict:
    t = needlesim.load("planar/target_behind").to_dict()["planar"]
    t.update(changes)
    return t


@pytest.mark.parametrize(
    ("obstacles", "expected"),
    [
        ([{"shape": "circle", "center": [0.05, 0.05], "radius": 0.001}] * 501, "at most 500"),
        (
            [{"shape": "rect", "min": [0.04, 0.05], "max": [0.04, 0.06]}],  # zero width
            "obstacles[0].max: got [0.04, 0.06]; allowed: max y > min y",
        ),
        (
            [
                {"shape": "circle", "center": [0.02, 0.05], "radius": 0.001, "name": "a"},
                {"shape": "circle", "center": [0.03, 0.05], "radius": 0.001, "name": "a_2"},
                {"shape": "circle", "center": [0.04, 0.05], "radius": 0.001, "name": "a"},
            ],
            "obstacles[2].name: got 'a'; allowed: a name of its own (obstacles[0] has it)",
        ),
        ([{"shape": "circle", "center": [0.02, BIG], "radius": 0.001}], "obstacles[0].center"),
        ([{"shape": "circle", "center": [0.02, 0.05], "radius": BIG}], "obstacles[0].radius"),
    ],
)
def test_planar_tables_that_mujoco_or_the_planner_would_choke_on_are_refused(obstacles,
                                                                            expected):  # fmt: skip
    with pytest.raises(ScenarioError) as exc:
        needlesim.load("planar/target_behind", planar=_planar(obstacles=obstacles))
    assert expected in _one_line(exc)


def test_obstacle_names_that_collide_after_renaming_still_build_a_scene():
    # unnamed obstacles get circle_<i>; a user's "circle_1" beside them must not collide
    from needlesim.planning.problem import Circle
    from needlesim.planning.scene_builder import mjcf_from_problem

    p = needlesim.api.planar_problem(needlesim.load("planar/target_behind"))
    obs = (
        Circle((0.02, 0.05), 0.001, ""),
        Circle((0.03, 0.05), 0.001, "circle_0"),
        Circle((0.04, 0.05), 0.001, "circle_0_1"),
        Circle((0.05, 0.05), 0.001, ""),
    )
    import dataclasses

    import mujoco

    xml = mjcf_from_problem(dataclasses.replace(p, obstacles=obs))
    m = mujoco.MjModel.from_xml_string(xml)  # compiles: every geom name is its own
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(m.ngeom)]
    obstacle_names = [n for n in names if n and n.startswith("obstacle_")]
    assert len(obstacle_names) == 4 == len(set(obstacle_names))


def test_planar_random_writes_only_scenarios_that_load_and_is_deterministic(tmp_path):
    a = needlesim.planar_random(tmp_path / "a", seed=3, count=2, obstacles=4)
    b = needlesim.planar_random(tmp_path / "b", seed=3, count=2, obstacles=4)
    assert [p.name for p in a] == ["random_0003.toml", "random_0004.toml"]
    assert [p.read_bytes() for p in a] == [p.read_bytes() for p in b]
    for p in a:
        s = needlesim.load(p)
        assert len(s["planar"]["obstacles"]) == 4
    assert sorted(os.listdir(tmp_path / "a")) == ["random_0003.toml", "random_0004.toml"]


def _cli(args, cwd, limit_bytes=None, timeout=120):
    """The command line in a process of its own, optionally under ``ulimit -f``."""

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    env = {**os.environ, "MUJOCO_GL": "egl"}
    return subprocess.run([sys.executable, "-m", "needlesim", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout,
                          preexec_fn=limit if limit_bytes else None)  # fmt: skip


def test_a_recording_that_cannot_be_written_does_not_hang_the_run(tmp_path):
    # ulimit -f 20 (20 KB): Rerun's file writer failed at once and set_sinks waited for
    # it forever (4 of 6 tries hung). Now the file is not started without room: the run
    # says so, and its own files fail with one line naming the file. (timeout 120 s:
    # a hang fails the test instead of the suite)
    for i in range(3):  # the hang was intermittent
        r = _cli(["run", "paper_adaptive", "--headless", "--out", f"o{i}"], tmp_path,
                 limit_bytes=20 * 1024)  # fmt: skip
        err = [ln for ln in r.stderr.splitlines() if ln.startswith("needlesim:")]
        assert r.returncode == 2, r.stderr[-2000:]
        assert any("no recording written" in ln for ln in err), err
        assert err[-1].startswith("needlesim: error: ") and "trajectory.csv" in err[-1], err
        assert not (tmp_path / f"o{i}" / ".needlesim.lock").exists()


def test_a_model_that_includes_a_fifo_is_refused_at_once(tmp_path):
    # MuJoCo opening a FIFO blocks forever, in silence (it ran past 120 s)
    models = Path(needlesim.__file__).resolve().parent.parent / "models"
    scene = tmp_path / "scene.xml"
    os.mkfifo(tmp_path / "fifo.xml")
    text = (models / "scene_homogeneous.xml").read_text()
    text = text.replace('file="needle.xml"', f'file="{models / "needle.xml"}"')
    text = text.replace('file="common/scene_defaults.xml"', 'file="fifo.xml"')
    scene.write_text(text)
    toml = tmp_path / "s.toml"
    src = needlesim.load("scene_paper_homogeneous").path
    toml.write_text(Path(src).read_text().replace('model = "scene_homogeneous.xml"',
                                                  f'model = "{scene}"'))  # fmt: skip
    r = _cli(["run", str(toml), "--no-recording", "--out", "o"], tmp_path, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().endswith("<include file='fifo.xml'> is not a regular file (a "
                                     "FIFO, a device or a folder, which MuJoCo would block on "
                                     "or misread); allowed: a regular file"), r.stderr  # fmt: skip


def test_symlinks_planted_in_out_are_replaced_not_written_through(tmp_path):
    precious = tmp_path / "precious"
    precious.write_text("keep")
    out = tmp_path / "o"
    out.mkdir()
    for name in ("plan.png", "run.rrd", "plan.json", "path.csv"):
        (out / name).symlink_to(precious)
    assert main(["plan", "planar/target_behind", "--headless", "--out", str(out)]) == 0
    assert precious.read_text() == "keep"
    for name in ("plan.png", "run.rrd", "plan.json", "path.csv"):
        assert not (out / name).is_symlink() and (out / name).stat().st_size > 0, name


def test_a_figure_is_written_whole_or_not_at_all(tmp_path):
    from needlesim.plots import figures, save

    fig, ax = figures().subplots()
    ax.plot([0, 1], [0, 1])
    save(fig, tmp_path / "a.png")
    assert (tmp_path / "a.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(OSError) as exc:  # a folder that is gone: the target is named
        save(fig, tmp_path / "gone" / "b.png")
    assert exc.value.filename == str(tmp_path / "gone" / "b.png")
    assert sorted(os.listdir(tmp_path)) == ["a.png"]  # no temporary file left


def test_plotting_leaves_pyplot_and_the_backend_alone(tmp_path):
    # Result.plot called matplotlib.use("Agg"), switching a notebook user's backend
    # (matplotlib.get_backend() itself imports pyplot to resolve "auto": not called)
    code = ("import sys, matplotlib; rc = matplotlib.rcParams; "
            "before = rc._get_backend_or_none(); import needlesim; "
            "r = needlesim.simulate('paper_adaptive'); f = r.plot(sys.argv[1]); "
            "assert 'matplotlib.pyplot' not in sys.modules, 'pyplot'; "
            "assert rc._get_backend_or_none() == before, 'backend'; "
            "print(type(f).__name__)")  # fmt: skip
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "p.png")], text=True,
                       capture_output=True, timeout=300)  # fmt: skip
    assert r.returncode == 0 and r.stdout.strip() == "Figure", r.stderr[-2000:]
    assert (tmp_path / "p.png").stat().st_size > 10_000


def test_plan_and_compare_refuse_a_folder_another_process_is_writing(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        for cmd in (
            ["plan", "planar/target_behind", "--no-recording"],
            ["compare", "planar/target_behind", "--runs", "1", "--planners", "rrt"],
        ):
            out = tmp_path / cmd[0]
            out.mkdir()
            (out / ".needlesim.lock").write_text(str(holder.pid))
            assert main([*cmd, "--out", str(out)]) == 2
            assert sorted(os.listdir(out)) == [".needlesim.lock"]  # nothing written
    finally:
        holder.kill()
        holder.wait()


@pytest.mark.parametrize("tolerance", [0.003, 0.14])
def test_a_start_already_within_the_targets_tolerance_is_refused(tolerance):
    # (it was "found: false, reason budget" after 2.8 s at the start, and a run that hit
    # an obstacle after a straight replan at 0.14 m)
    t = _planar()
    st = t["start"]
    target = {"y": st["y"], "z": st["z"] + 0.125, "tolerance": tolerance}
    if tolerance < 0.1:
        target.update(y=st["y"], z=st["z"])  # the target at the start itself
    with pytest.raises(ScenarioError) as exc:
        needlesim.load("planar/target_behind", planar={**t, "target": target})
    assert "planar.target.tolerance" in _one_line(exc) and "nothing to plan" in str(exc.value)


def test_an_overrides_bad_value_is_the_overrides_not_the_files():
    # (the error named the TOML file, which holds another value)
    with pytest.raises(ScenarioError) as exc:
        needlesim.load("paper_adaptive", {"needle.kappa": -1})
    assert "paper_adaptive.toml (as overridden): needle.kappa: got -1" in _one_line(exc)
    with pytest.raises(ScenarioError) as exc:  # a field the override did not touch
        needlesim.load("paper_adaptive", {"needle.kappa": 7, "controller.kappa_min": 50,
                                           "controller.kappa_max": 40})  # fmt: skip
    assert "(as overridden): controller.kappa_min" in _one_line(exc)


def test_an_obstacle_beyond_mujocos_distance_cap_is_not_reported_as_10_m_away():
    # mj_geomDistance stops at DISTMAX (10 m) and returns it: "min clearance 1e+04 mm"
    # was that cap shown as a measurement. Beyond it the clearance is inf (JSON null).
    t = _planar(obstacles=[{"shape": "circle", "center": [50.0, 0.05], "radius": 0.01,
                            "name": "far"}])  # fmt: skip
    r = needlesim.simulate(needlesim.load("planar/target_behind", planar=t))
    assert r.summary.min_clearance == float("inf")
    assert r.summary.to_dict()["min_clearance"] is None
