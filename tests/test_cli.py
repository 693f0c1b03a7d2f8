"""Scenario validation, `needlesim run` / `list`, determinism and the scene loop end to end."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import needlesim
from needlesim import cli, scenario
from needlesim.errors import ScenarioError
from needlesim.loop.result import read_trajectory

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = sorted((ROOT / "scenarios").glob("*.toml"))
REQUIRED = [
    "l",
    "x",
    "y",
    "z",
    "alpha",
    "beta",
    "gamma",
    "u",
    "kappa",
    "kappa_hat",
    "x_hat",
    "beta_hat",
    "gamma_hat",
]


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_every_bundled_scenario_validates(path):
    s = scenario.load(path)
    assert s["name"] == path.stem


def test_unknown_keys_and_bad_values_name_file_field_and_allowed(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[controller]\ntyp = 'adaptive'\n")
    with pytest.raises(ScenarioError, match=r"bad.toml: controller.typ: unknown key; allowed"):
        scenario.load(f)
    f.write_text("[insertion]\nlength = -1.0\n")
    with pytest.raises(ScenarioError, match=r"insertion.length: got -1.0; allowed: a finite"):
        scenario.load(f)
    f.write_text("[measurement]\ntype = 'ultrasound'\n")
    with pytest.raises(ScenarioError, match=r"measurement.type: .*allowed: one of 'x', 'state'"):
        scenario.load(f)
    f.write_text("[bogus]\n")
    with pytest.raises(ScenarioError, match=r"bogus: unknown key"):
        scenario.load(f)
    f.write_text("not = [toml")
    with pytest.raises(ScenarioError, match=r"bad.toml: not valid TOML"):
        scenario.load(f)
    with pytest.raises(ScenarioError, match=r"observer.a: .* is not Hurwitz"):
        scenario.load(ROOT / "scenarios/paper_adaptive.toml", ["observer.a=[1, 1, 5]"])


def test_overrides_set_any_field_and_are_validated():
    s = scenario.load(
        ROOT / "scenarios/paper_adaptive.toml",
        [
            "controller.adaptation_gain=0.1",
            "controller.type=kallem_cowan",
            "controller.poles=[-10, -20, -30]",
            "seed=3",
        ],
    )
    assert s["controller"]["adaptation_gain"] == 0.1
    assert s["controller"]["type"] == "kallem_cowan"
    assert s["controller"]["poles"] == (-10.0, -20.0, -30.0)
    assert s["seed"] == 3
    with pytest.raises(ScenarioError, match=r"controller.adaptation_gain: got 'fast'"):
        scenario.load(ROOT / "scenarios/paper_adaptive.toml", ["controller.adaptation_gain=fast"])


def _run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "needlesim.cli", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )


def test_bad_override_exits_nonzero_with_one_line_and_no_traceback(tmp_path):
    r = _run_cli("run", "paper_adaptive", "--set", "controller.u_max=-1", "--out", str(tmp_path))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "controller.u_max" in lines[0] and "allowed" in lines[0]
    assert "Traceback" not in r.stderr
    r = _run_cli("run", str(tmp_path / "missing.toml"))
    assert r.returncode == 2 and "missing.toml" in r.stderr and len(r.stderr.splitlines()) == 1


def test_run_writes_trajectory_and_summary_and_is_bit_identical(tmp_path):
    over = ["measurement.mode=sampled", "measurement.noise=4e-4", "insertion.length=0.05"]
    for out in ("a", "b"):
        args = ["run", "paper_adaptive", "--no-recording", "--out", str(tmp_path / out)]
        for o in over:
            args += ["--set", o]
        assert cli.main(args) == 0
    a = (tmp_path / "a/trajectory.csv").read_bytes()
    b = (tmp_path / "b/trajectory.csv").read_bytes()
    assert a == b  # same scenario, same seed: same bytes (the README's claim)
    assert (tmp_path / "a/summary.json").read_bytes() == (tmp_path / "b/summary.json").read_bytes()
    cols = read_trajectory(tmp_path / "a/trajectory.csv")
    assert set(REQUIRED) <= set(cols)
    assert np.isfinite(np.column_stack([cols[k] for k in REQUIRED])).all()
    summary = json.loads((tmp_path / "a/summary.json").read_text())
    for key in (
        "settle_length",
        "max_abs",
        "final_abs",
        "final_kappa_hat",
        "saturated_length",
        "nan_free",
        "stopped_reason",
        "scenario",
    ):
        assert key in summary
    assert summary["final_kappa_hat"] == cols["kappa_hat"][-1]
    assert summary["max_abs"]["x"] == pytest.approx(np.abs(cols["x"]).max(), rel=0, abs=0)
    assert summary["scenario"]["measurement"]["noise"] == 4e-4
    # A different seed gives different noise, hence a different run.
    cli.main(
        [
            "run",
            "paper_adaptive",
            "--no-recording",
            "--out",
            str(tmp_path / "c"),
            "--set",
            "seed=1",
            *sum((["--set", o] for o in over), []),
        ]
    )
    assert (tmp_path / "c/trajectory.csv").read_bytes() != a


def test_the_npz_trajectory_holds_the_csvs_values_bit_for_bit(tmp_path):
    """--trajectory-format npz: the same columns, names, order and float64 values as the
    CSV (whose 17 significant digits round-trip exactly), step and layer as int64; the
    same summary.json; and a rerun in the other format leaves no stale trajectory."""
    from needlesim.recording.results import read_results_dir

    base = ["run", "obstacles_offplane", "--set", "insertion.length=0.03", "--no-recording"]
    assert cli.main([*base, "--out", str(tmp_path / "c")]) == 0
    assert cli.main([*base, "--out", str(tmp_path / "n"), "--trajectory-format", "npz"]) == 0
    assert not (tmp_path / "n/trajectory.csv").exists()
    csv_cols, csv_summary, _ = read_results_dir(tmp_path / "c")
    npz_cols, npz_summary, _ = read_results_dir(tmp_path / "n")
    assert list(npz_cols) == list(csv_cols) and "layer" in npz_cols
    for k, v in csv_cols.items():
        assert npz_cols[k].dtype == v.dtype and np.array_equal(npz_cols[k], v, equal_nan=True), k
    assert (tmp_path / "c/summary.json").read_bytes() == (tmp_path / "n/summary.json").read_bytes()
    with np.load(tmp_path / "n/trajectory.npz") as z:  # what a user's numpy.load sees
        assert z["step"].dtype == np.int64 and z["x"].dtype == np.float64
        assert z["step"].tolist() == list(range(len(csv_cols["l"])))
    assert cli.main([*base, "--out", str(tmp_path / "n")]) == 0  # now CSV, same folder
    assert sorted(p.name for p in (tmp_path / "n").glob("trajectory.*")) == ["trajectory.csv"]


def test_a_broken_npz_trajectory_and_an_unknown_format_are_one_line(tmp_path):
    from needlesim import runner
    from needlesim.errors import NeedlesimError

    bad = tmp_path / "trajectory.npz"
    bad.write_bytes(b"not a zip archive")
    with pytest.raises(NeedlesimError, match=r"trajectory\.npz: not a numpy archive"):
        read_trajectory(bad)
    np.savez(bad, l=np.zeros((3, 2)))
    with pytest.raises(NeedlesimError, match="other shapes or types"):
        read_trajectory(bad)
    np.savez(bad, l=np.zeros(3))
    with pytest.raises(NeedlesimError, match=r"missing columns \['x'\]"):
        read_trajectory(bad, required=("l", "x"))
    with pytest.raises(NeedlesimError, match="trajectory_format: got 'parquet'; allowed: csv, npz"):
        runner.run(needlesim.load("paper_adaptive"), tmp_path / "out", trajectory_format="parquet")
    assert not (tmp_path / "out").exists()  # refused before the folder or the run


def test_list_shows_every_bundled_scenario(capsys):
    assert cli.main(["list"]) == 0
    out = capsys.readouterr().out.splitlines()
    names = [scenario.bundled_name(p) for p in scenario.bundled()]
    assert [line.split()[0] for line in out] == names
    assert {p.stem for p in SCENARIOS} < set(names)  # the top-level ones and planar/*
    assert all("INVALID" not in line for line in out)


def test_version_and_an_unknown_scenario_name(capsys):
    import needlesim

    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"needlesim {needlesim.__version__}"
    assert cli.main(["run", "no_such_scenario", "--no-recording"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no_such_scenario" in err[0] and "paper_adaptive" in err[0], err


def test_scene_run_adds_layer_and_clearance_and_stops_on_event_with_partial_results(tmp_path):
    # Drive the baseline with a wrong sign of kappa_nominal... simpler: head straight at the
    # vessel with no control; the run must stop on the event and keep what it computed.
    args = [
        "run",
        "obstacles_offplane",
        "--no-recording",
        "--out",
        str(tmp_path),
        "--set",
        "controller.type=none",
        "--set",
        "initial.beta=0.3",
        "--set",
        "initial.gamma=1.5707963",
        "--set",
        "imaging.save_frames=2",
    ]
    assert cli.main(args) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    cols = read_trajectory(tmp_path / "trajectory.csv")
    assert summary["stopped_reason"] in ("hit_obstacle:vessel", "left_tissue")
    assert summary["stopped_reason"] != "completed"
    assert summary["events"][0]["event"] == summary["stopped_reason"]
    assert len(cols["l"]) == summary["events"][0]["step"] + 1  # rows up to the stop, kept
    assert {"layer", "min_clearance"} <= set(cols)
    assert summary["min_clearance"] == pytest.approx(np.nanmin(cols["min_clearance"]))
    assert "target_error" in summary
    # Frames at step 0 and at the stop (not only at the planned end, never reached), one
    # per imaging camera: the last frame shows where the run ended.
    stop = summary["events"][0]["step"]
    steps = sorted({int(p.stem.rsplit("_", 1)[1]) for p in (tmp_path / "frames").glob("*.png")})
    assert steps[0] == 0 and steps[-1] == stop, steps


def test_layered_scene_switches_curvature_at_the_boundary(tmp_path):
    assert (
        cli.main(
            [
                "run",
                "layered_kallem_cowan",
                "--no-recording",
                "--out",
                str(tmp_path),
                "--set",
                "insertion.length=0.2",
            ]
        )
        == 0
    )
    cols = read_trajectory(tmp_path / "trajectory.csv")
    # Layers from models/scene_layered.xml: fat (6 1/m) until z = 0.12 m, muscle (10 1/m).
    deep = cols["z"] > 0.12 + 1e-3
    shallow = (cols["z"] < 0.12 - 1e-3) & (cols["z"] > 0.004)
    assert deep.any() and shallow.any()
    assert np.all(cols["kappa"][deep] == 10.0) and np.all(cols["kappa"][shallow] == 6.0)


def test_a_scenario_naming_a_broken_or_missing_model_gives_one_line(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><geom type='box'/></worldbody></mujoco>")
    for model in (str(bad), "no_such_model.xml"):
        r = _run_cli(
            "run",
            "obstacles_offplane",
            "--headless",
            "--out",
            str(tmp_path / "o"),
            "--set",
            f"scene.model={model}",
        )
        assert r.returncode == 2
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1, r.stderr
        assert "obstacles_offplane.toml: scene.model:" in lines[0] and Path(model).name in lines[0]
        assert "Traceback" not in r.stderr


@pytest.mark.slow
def test_ctrl_c_keeps_the_rows_computed_so_far(tmp_path):
    import os
    import re
    import selectors
    import signal
    import time

    out = tmp_path / "run"
    # 400,000 control steps in a scene (the numpy engine): a minute or more, so it is
    # surely still running when the signal comes. Its progress line on stderr (a log:
    # stderr is a pipe) says how many rows were computed; the signal comes after it, so
    # at least those rows must be kept. (Waiting on the recording's size instead was a
    # race: it can grow before the first row is finished.)
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "needlesim.cli",
            "run",
            "scene_paper_homogeneous",
            "--headless",
            "--set",
            "measurement.rate=1000",
            "--out",
            str(out),
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline, seen, done = time.monotonic() + 120, b"", None
        with selectors.DefaultSelector() as sel:  # the pipe's bytes as they come (no buffer)
            sel.register(p.stderr, selectors.EVENT_READ)
            while done is None and time.monotonic() < deadline and p.poll() is None:
                if sel.select(timeout=0.5):
                    seen += os.read(p.stderr.fileno(), 1 << 16)
                    m = re.search(rb"^needlesim: (\d+) of (\d+) steps done$", seen, re.M)
                    done, total = (int(m.group(1)), int(m.group(2))) if m else (None, None)
        assert done is not None, ("no progress line within 120 s", seen)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=120)
    finally:
        p.kill()
        p.wait()
    assert p.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err
    summary = json.loads((out / "summary.json").read_text())
    cols = read_trajectory(out / "trajectory.csv")
    assert summary["stopped_reason"] == "interrupted"
    assert 1 < done <= len(cols["l"]) < total
    assert np.array_equal(cols["step"], np.arange(len(cols["l"])))  # no row lost or torn
    assert summary["final_l"] == cols["l"][-1]
    assert summary["final_kappa_hat"] == cols["kappa_hat"][-1]  # the summary is of the last row
    assert summary["max_abs"]["x"] == np.abs(cols["x"]).max()
    assert np.isfinite(cols["x"]).all()


@pytest.mark.parametrize(
    "args, expected",
    [
        (
            ["--set", "measurement.mode=continuous", "--set", "measurement.step=1e-8"],
            "measurement.step: 4e+07 control steps",
        ),
        (
            ["--set", "measurement.mode=sampled", "--set", "measurement.rate=1e-9"],
            "measurement.rate: the control step",
        ),
        (
            [
                "--set",
                "measurement.type=state",
                "--set",
                "observer.type=none",
                "--set",
                "measurement.mode=sampled",
                "--set",
                "imaging.latency=0.1",
            ],
            "imaging.latency",
        ),
        (["--set", "insertion.length=0"], "insertion.length: got 0"),
    ],
)
def test_out_of_range_runs_are_refused_with_one_line(tmp_path, capsys, args, expected):
    assert cli.main(["run", "paper_adaptive", "--no-recording", "--out", str(tmp_path), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0] and "allowed" in err[0], err


def test_unreadable_scenarios_and_a_bad_out_folder_are_one_line_errors(tmp_path, capsys):
    empty, binary, afile = tmp_path / "empty.toml", tmp_path / "bin.toml", tmp_path / "afile"
    empty.write_text("")
    binary.write_bytes(b"\xff\xfe\x00")
    afile.write_text("x")
    cases = [
        ([str(empty)], "is empty"),
        ([str(binary)], "not UTF-8"),
        ([str(tmp_path)], "is a folder"),
        (["paper_adaptive", "--out", str(afile)], f"--out: {afile}: exists and is not a folder"),
    ]
    for argv, expected in cases:
        assert cli.main(["run", *argv, "--no-recording"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and expected in err[0], (argv, err)


def test_render_mode_says_how_long_it_will_take(capsys):
    # Two camera images per control step: a full insertion at the largest image size is
    # minutes; the command line says so before it starts (one line on stderr).
    from needlesim.cli import run as c

    s = needlesim.load("obstacles_ekf", {"imaging.mode": "render", "imaging.width": 1920,
                                         "imaging.height": 1440})  # fmt: skip
    c.render_note(s)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "render mode" in err[0] and "1920 x 1440" in err[0]
    c.render_note(needlesim.load("obstacles_ekf"))  # analytic imaging: nothing to say
    assert capsys.readouterr().err == ""


def test_a_stalled_integration_exits_1_with_its_rows_and_what_to_change(tmp_path, capsys):
    # eps 1e-6 m: the observer's w_hat_3 is known only to ~7e-8 (double precision), so
    # the default atol 1e-10 cannot be met and rodas4 stalls (at ~0.13 m, after its
    # DP_MAX_STEPS steps, ~2 s); the command keeps the rows, says so and how to change
    # the run, and exits 1.
    out = tmp_path / "stall"
    sets = ["observer.eps=1e-6", "measurement.integrator=rodas4", "insertion.length=0.3",
            "measurement.step=1e-3"]  # fmt: skip
    args = ["run", "paper_adaptive", "--no-recording", "--out", str(out)]
    code = cli.main(args + [a for s in sets for a in ("--set", s)])
    err = capsys.readouterr().err
    assert code == 1
    assert "integrator stalled" in err and "measurement.atol" in err and str(out) in err
    assert len(err.strip().splitlines()) == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stopped_reason"] == "integration_stalled"
    rows = (out / "trajectory.csv").read_text().splitlines()
    assert 10 < len(rows) - 1 < 301  # some rows, not the whole 0.3 m


def test_compare_and_sweep_refuse_bad_planner_lists_and_worker_counts(tmp_path, capsys):
    # --planners '' gave an IndexError, rrt,rrt counted each run twice, and --workers
    # 1000000 started processes without bound: each is one line and exit 2, no run made.
    from needlesim.sweeps import max_workers

    cases = [
        (["compare", "planar/open_central", "--planners", ""], "--planners: got none"),
        (["compare", "planar/open_central", "--planners", ","], "--planners: got none"),
        (["compare", "planar/open_central", "--planners", "rrt,rrt"],
         "--planners: got rrt, rrt; allowed: each planner once"),
        (["compare", "planar/open_central", "planar/open_central", "--planners", "rrt"],
         "scenario name 'planar_open_central' given twice"),
        (["compare", "planar/open_central", "--workers", "1000000"],
         f"--workers: got 1000000; allowed: an integer in [1, {max_workers()}]"),
        (["sweep", "paper_adaptive", "--runs", "2", "--workers", "1000000",
          "--vary", "needle.kappa=uniform(4, 8)"], "--workers: got 1000000"),
    ]  # fmt: skip
    for j, (args, msg) in enumerate(cases):
        assert cli.main([*args, "--runs", "1", "--out", str(tmp_path / f"o{j}")]) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], (args, err)
        assert not list((tmp_path / f"o{j}").glob("**/runs.csv"))


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["sweep", "paper_adaptive", "--runs", "0"], "--runs: got 0"),
        (["sweep", "paper_adaptive", "--vary", "needle.kappa=uniform(1)"], "--vary: needle.kappa"),
        (["sweep", "paper_adaptive", "--workers", "0"], "--workers: got 0"),
        (["sweep", "paper_adaptive", "--chunk-size", "0"], "--chunk-size: got 0"),
        (["sweep", "paper_adaptive", "--scheduler", "nowhere"], "--scheduler: got 'nowhere'"),
        (["compare", "planar/target_behind", "--planners", "foo"], "--planners: got 'foo'"),
        (["compare", "planar/target_behind", "--planners", ","], "--planners: got none"),
        (["compare", "planar/target_behind", "--workers", "1000000"], "--workers: got 1000000"),
        (["plan", "planar/target_behind", "--seed", "-1"], "--seed: got -1"),
    ],
)
def test_the_librarys_argument_errors_name_the_commands_flags(argv, flag, tmp_path, capsys):
    # The library names its API arguments (needlesim.sweep(): runs: ...); the command
    # line alone maps them to the flags its user typed, one line, exit 2, before any run.
    assert cli.main([*argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"needlesim: error: {flag}"), err
    assert "needlesim.sweep()" not in err[0] and "needlesim.compare()" not in err[0]
