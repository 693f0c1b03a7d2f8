"""needlesim sweep: distribution parsing, sampling, end to end, resume, Dask."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import needlesim
from needlesim import cli
from needlesim import sweeps as sweep
from needlesim.errors import NeedlesimError, ScenarioError
from needlesim.loop.result import read_trajectory

# Short sampled runs: 0.01 m at 7.5 Hz and 1 mm/s is 75 control steps.
BASE_SET = ["measurement.mode=sampled", "insertion.length=0.01", "measurement.noise=1e-7"]
VARY = [
    "needle.kappa=uniform(4, 8)",
    "controller.poles[0]=grid(-30, -20, 3)",
    "initial.beta=normal(0.1, 0.05)",
    "observer.eps=choice(0.004, 0.006)",
]


def _spec(runs=40, chunk=10, vary=VARY, sets=BASE_SET, record=()):
    return sweep.SweepSpec.build("paper_adaptive", sets, vary, runs, chunk, record)


# ----------------------------------------------------------------- parsing


def test_each_distribution_parses():
    v = sweep.parse_vary("needle.kappa=uniform(4, 8)")
    assert (v.field, v.index, v.dist, v.args) == ("needle.kappa", None, "uniform", (4, 8))
    v = sweep.parse_vary("initial.x = normal(0, 1e-3)")
    assert (v.dist, v.args) == ("normal", (0, 1e-3))
    v = sweep.parse_vary("controller.poles[2]=grid(-30,-20,6)")
    assert (v.field, v.index, v.dist, v.args) == ("controller.poles", 2, "grid", (-30, -20, 6))
    v = sweep.parse_vary("controller.type=choice(kallem_cowan, 'adaptive')")
    assert v.args == ("kallem_cowan", "adaptive")
    v = sweep.parse_vary("controller.q=choice([1, 1, 1], [2, 2, 2])")
    assert v.args == ([1, 1, 1], [2, 2, 2])


@pytest.mark.parametrize(
    ("text", "names"),
    [
        ("needle.kappa", "KEY=DIST"),
        ("needle.kapa=uniform(1,2)", "needle.kapa"),
        ("nosuch.kappa=uniform(1,2)", "nosuch.kappa"),
        ("needle.kappa=gauss(1,2)", "uniform(a,b)"),
        ("needle.kappa=uniform(2,1)", "a < b"),
        ("needle.kappa=uniform(1)", "uniform(a, b)"),
        ("needle.kappa=normal(1,-2)", "s > 0"),
        ("needle.kappa=grid(1,2,-3)", "n >= 1"),
        ("needle.kappa=grid(1,2,2.5)", "n >= 1"),
        ("needle.kappa=choice()", "empty"),
        ("needle.kappa[0]=uniform(1,2)", "list field"),
        ("controller.poles[3]=uniform(-2,-1)", "0, 1, 2"),
        ("controller.type=uniform(1,2)", "numeric"),
        ("seed=choice(1, 2)", "derived"),
    ],
)
def test_bad_specs_are_one_line_errors(text, names):
    with pytest.raises(ScenarioError) as exc:
        sweep.parse_vary(text)
    msg = str(exc.value)
    # a library error names the API's argument (the command line maps it to --vary)
    assert "\n" not in msg and names in msg and msg.startswith("needlesim.sweep(): vary: ")
    assert exc.value.named({"vary": "--vary"}).startswith("--vary: ")


def test_bad_counts_and_duplicates():
    for runs in (0, -3):
        with pytest.raises(ScenarioError, match=r"^needlesim.sweep\(\): runs: got"):
            _spec(runs=runs)
    with pytest.raises(ScenarioError, match=r"sweep\(\): chunk_size: got 0"):
        _spec(chunk=0)
    with pytest.raises(ScenarioError, match=r"sweep\(\): record: got run 40"):
        _spec(record=(40,))
    with pytest.raises(ScenarioError, match="varied twice"):
        _spec(vary=["needle.kappa=uniform(4,8)", "needle.kappa=normal(6,1)"])
    with pytest.raises(ScenarioError, match="varied twice"):
        _spec(vary=["controller.poles=uniform(-30,-20)", "controller.poles[1]=normal(-25,1)"])


def test_out_of_range_sample_names_the_key(tmp_path):
    spec = _spec(runs=50, vary=["needle.kappa=normal(0.5, 1)"])
    with pytest.raises(ScenarioError) as exc:
        sweep.run_sweep(spec, tmp_path / "s")
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("needlesim.sweep(): vary: needle.kappa: run ")
    assert not (tmp_path / "s" / "sweep.json").exists()  # nothing written on a bad sample
    # the same through the CLI: one line on stderr, exit 2
    rc = cli.main(["sweep", "paper_adaptive", "--vary", "needle.kappa=normal(0.5, 1)",
                   "--runs", "50", "--out", str(tmp_path / "c")])  # fmt: skip
    assert rc == 2


def test_cli_bad_spec_exits_2(capsys, tmp_path):
    rc = cli.main(["sweep", "paper_adaptive", "--vary", "needle.kappa=gauss(1,2)",
                   "--out", str(tmp_path / "x")])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "needle.kappa" in err[0]


# ----------------------------------------------------------------- sampling


def test_grid_exact_values_and_product():
    vs = [sweep.parse_vary("needle.kappa=grid(4, 8, 5)"), sweep.parse_vary("initial.x=grid(0,1,2)")]
    s = sweep.sample(vs, 25, seed=0)
    # first key slowest; run i takes combination i mod 10
    assert s["needle.kappa"][:10] == [4.0, 4.0, 5.0, 5.0, 6.0, 6.0, 7.0, 7.0, 8.0, 8.0]
    assert s["initial.x"][:4] == [0.0, 1.0, 0.0, 1.0]
    assert s["needle.kappa"][10:20] == s["needle.kappa"][:10]
    spec = sweep.SweepSpec.build("paper_adaptive", [], ["needle.kappa=grid(4, 8, 5)"])
    assert spec.runs == 5  # --runs defaults to the grid size


def test_sampling_reproducible_and_seeded():
    vs = [sweep.parse_vary(t) for t in VARY]
    a, b = sweep.sample(vs, 100, seed=3), sweep.sample(vs, 100, seed=3)
    assert a == b
    c = sweep.sample(vs, 100, seed=4)
    assert a["needle.kappa"] != c["needle.kappa"]
    # prefix property: the first 40 of 100 runs are the 40 runs of a 40-run sweep
    d = sweep.sample(vs, 40, seed=3)
    assert all(d[k] == a[k][:40] for k in d)
    k = np.array(a["needle.kappa"])
    assert k.min() >= 4 and k.max() < 8
    assert set(a["observer.eps"]) == {0.004, 0.006}
    np.testing.assert_array_equal(sweep.run_seeds(3, [5, 0]), sweep.run_seeds(3, range(6))[[5, 0]])


def test_list_field_broadcast_and_index():
    spec = _spec(runs=3, vary=["controller.poles=uniform(-30,-20)", "observer.a[2]=choice(0.5)"])
    scens, _ = sweep.build_scenarios(spec, range(3))
    for s in scens:
        p = s["controller"]["poles"]
        assert p[0] == p[1] == p[2] and -30 <= p[0] < -20
        assert s["observer"]["a"] == (3.0, 3.0, 0.5)


# ----------------------------------------------------------------- end to end


def _table_text(out: Path) -> str:
    return (out / "runs.csv").read_text()


def test_end_to_end_files_and_run_alone(tmp_path):
    spec = _spec()
    res = sweep.run_sweep(spec, tmp_path / "s")
    out = tmp_path / "s"
    assert res.complete and res.chunks_done == 4
    t = sweep.read_table(out / "runs.csv")
    assert t["run"].tolist() == list(range(40))
    assert set(VARY[0].split("=")[:1]) <= set(t)
    agg = json.loads((out / "aggregates.json").read_text())
    assert agg["runs"] == 40
    assert agg["counts"]["success"] == int(t["success"].sum())
    assert agg["success_rate"] == pytest.approx(t["success"].mean(), abs=1e-12)
    assert "success rate" in (out / "aggregates.md").read_text()
    pngs = sorted(p.name for p in (out / "plots").glob("*.png"))
    assert len(pngs) == 3 + 1 + len(VARY)  # 3 histograms, kappa_hat vs kappa, one per key
    assert all((out / "plots" / p).read_bytes()[:4] == b"\x89PNG" for p in pngs)
    # plots=False: the same tables, no plots/
    bare = sweep.run_sweep(spec, tmp_path / "bare", plots=False)
    assert bare.complete and not (tmp_path / "bare" / "plots").exists()
    assert _table_text(tmp_path / "bare") == _table_text(out)
    # row i equals run i simulated alone
    scens, seeds = sweep.build_scenarios(spec, [0, 17, 39])
    for s, i in zip(scens, (0, 17, 39), strict=True):
        r = needlesim.simulate(s)
        assert t["seed"][i] == s["seed"]
        np.testing.assert_array_equal(t["final_kappa_hat"][i], r.summary.final_kappa_hat)
        np.testing.assert_array_equal(t["max_abs_x"][i], r.summary.max_abs[0])
        np.testing.assert_array_equal(t["settle_length"][i], r.summary.settle_length)


def test_recorded_runs_write_their_trajectories(tmp_path):
    sweep.run_sweep(_spec(record=(3, 25)), tmp_path / "s")
    files = sorted(p.name for p in (tmp_path / "s" / "trajectories").iterdir())
    assert files == ["run_000003.csv", "run_000025.csv"]
    (s,), _ = sweep.build_scenarios(_spec(), [25])
    alone = needlesim.simulate(s).columns
    got = read_trajectory(tmp_path / "s" / "trajectories" / "run_000025.csv")
    for k, v in alone.items():  # written with %.17g: exact round trip
        np.testing.assert_array_equal(got[k], v, err_msg=k)
    # the table does not depend on which runs are recorded
    sweep.run_sweep(_spec(), tmp_path / "plain")
    assert _table_text(tmp_path / "s") == _table_text(tmp_path / "plain")


def test_chunking_and_workers_do_not_change_results(tmp_path):
    sweep.run_sweep(_spec(chunk=40), tmp_path / "one")
    sweep.run_sweep(_spec(chunk=7), tmp_path / "seven", workers=2)
    assert _table_text(tmp_path / "one") == _table_text(tmp_path / "seven")


@pytest.mark.slow
@pytest.mark.parametrize("start_method, drawn_here", [("fork", False), ("spawn", True)])
def test_forked_workers_draw_the_plots_and_they_equal_those_drawn_here(
    tmp_path, start_method, drawn_here
):
    """With forked workers one of them (matplotlib imported in its warm-up) draws the
    plots, so the sweep's own process never imports matplotlib; spawned ones leave them
    to it. The files are the same bytes as one process's (Agg is deterministic; no time
    stamp)."""
    spec_args = ("paper_adaptive", BASE_SET, VARY, 40, 10)
    code = (
        "import sys\n"
        "from needlesim import sweeps as sweep\n"
        f"spec = sweep.SweepSpec.build(*{spec_args!r})\n"
        f"res = sweep.run_sweep(spec, {str(tmp_path / 'two')!r}, workers=2,"
        f" start_method={start_method!r})\n"
        "print(res.complete, 'matplotlib' in sys.modules)\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["True", str(drawn_here)]
    sweep.run_sweep(sweep.SweepSpec.build(*spec_args), tmp_path / "one")
    names = sorted(f.name for f in (tmp_path / "one/plots").iterdir())
    assert len(names) == 4 + len(VARY) and names == sorted(
        f.name for f in (tmp_path / "two/plots").iterdir()
    )
    for name in names:
        assert (tmp_path / "one/plots" / name).read_bytes() == (
            tmp_path / "two/plots" / name
        ).read_bytes(), name
    assert _table_text(tmp_path / "one") == _table_text(tmp_path / "two")


@pytest.mark.slow
@pytest.mark.parametrize("start_method", ["fork", "spawn"])
def test_a_callers_matplotlib_style_is_kept_with_workers(tmp_path, start_method):
    """A caller's matplotlib style (a changed rcParams) is in the plots whatever the
    workers: a spawned worker would draw with the default style, so spawned workers
    never draw them; a forked one is a copy of the caller, style included."""
    spec_args = ("paper_adaptive", BASE_SET, VARY[:1], 20, 10)
    code = (
        "import matplotlib\n"
        "matplotlib.use('Agg')\n"
        "import matplotlib.pyplot as plt\n"
        "plt.rcParams['axes.facecolor'] = '#ffe0e0'\n"
        "from needlesim import sweeps as sweep\n"
        f"spec = sweep.SweepSpec.build(*{spec_args!r})\n"
        f"sweep.run_sweep(spec, {str(tmp_path / 'one')!r})\n"
        f"sweep.run_sweep(spec, {str(tmp_path / 'two')!r}, workers=2,"
        f" start_method={start_method!r})\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    sweep.run_sweep(sweep.SweepSpec.build(*spec_args), tmp_path / "default")
    for f in sorted((tmp_path / "one/plots").iterdir()):
        assert f.read_bytes() == (tmp_path / "two/plots" / f.name).read_bytes(), f.name
        assert f.read_bytes() != (tmp_path / "default/plots" / f.name).read_bytes(), f.name


@pytest.mark.slow
def test_plots_fall_back_to_this_process_when_the_pool_broke(tmp_path):
    """The worker that was to draw the plots is gone (SIGKILL): they are drawn here, the
    same bytes as without a pool."""
    spec = _spec(runs=20)
    res = sweep.run_sweep(spec, tmp_path / "s", plots=False)
    pool = sweep._start_pool(spec, 1, "spawn", True)
    try:
        for f in pool.warm_ups:
            f.result(timeout=120)
        (pid,) = list(pool._processes)
        os.kill(pid, signal.SIGKILL)
        sweep.plot_somewhere(res.table, spec, tmp_path / "fallback", pool)
    finally:
        sweep._kill_pool(pool)
    sweep.plot(res.table, spec, tmp_path / "direct")
    names = sorted(f.name for f in (tmp_path / "direct").iterdir())
    assert names and names == sorted(f.name for f in (tmp_path / "fallback").iterdir())
    for name in names:
        assert (tmp_path / "direct" / name).read_bytes() == (
            tmp_path / "fallback" / name
        ).read_bytes(), name


def test_a_script_without_the_main_guard_is_told_about_it(tmp_path):
    """A spawned worker imports the main script; without ``if __name__ == "__main__":``
    it would start a sweep of its own, which multiprocessing refuses, so every worker
    dies while starting. The error says so, instead of only "a worker failed"."""
    script = tmp_path / "my_sweep.py"
    script.write_text(
        "import needlesim\n"
        "needlesim.sweep('paper_adaptive', {'needle.kappa': 'uniform(4, 8)'}, runs=2000,\n"
        f"                workers=2, out={str(tmp_path / 's')!r})\n"
    )
    p = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                       timeout=180, cwd=tmp_path)  # fmt: skip
    assert p.returncode == 1
    last = p.stderr.strip().splitlines()[-1]
    assert "a worker failed" in last and "no worker finished starting" in last, last
    assert "if __name__ == '__main__':" in last, last


def test_an_unknown_start_method_is_one_line(tmp_path):
    with pytest.raises(NeedlesimError, match=r"start_method: got 'thread'; allowed: .*spawn"):
        sweep.run_sweep(_spec(), tmp_path / "s", workers=2, start_method="thread")
    assert not (tmp_path / "s").exists()


def test_interrupt_and_resume(tmp_path):
    ref = tmp_path / "ref"
    sweep.run_sweep(_spec(), ref)
    out = tmp_path / "cut"
    part = sweep.run_sweep(_spec(), out, max_chunks=2)
    assert not part.complete and not (out / "runs.csv").exists()
    assert len(list((out / "chunks").glob("chunk_*.csv"))) == 2
    rest = sweep.run_sweep(_spec(), out)
    assert rest.complete and rest.chunks_skipped == 2 and rest.chunks_done == 2
    assert _table_text(out) == _table_text(ref)
    with pytest.raises(NeedlesimError, match="other arguments.*runs"):
        sweep.run_sweep(_spec(runs=41), out)


@pytest.mark.slow
def test_ctrl_c_keeps_finished_chunks_and_resumes(tmp_path):
    # A real SIGINT to a CLI process that is mid-sweep: 200 chunks of 5 continuous runs
    # of 0.4 m (~20 ms of kernel time each, seconds in all), so that it is still
    # computing chunks, not plotting, when the signal lands.
    args = ["sweep", "paper_adaptive", "--set", "measurement.mode=continuous",
            "--set", "insertion.length=0.4", "--vary", "needle.kappa=uniform(4,8)",
            "--runs", "1000", "--chunk-size", "5", "--out", str(tmp_path / "s")]  # fmt: skip
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "needlesim.cli", *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    chunks = tmp_path / "s" / "chunks"
    t0 = time.time()
    while time.time() - t0 < 60 and len(list(chunks.glob("chunk_*.csv"))) < 2:
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    kept = sorted(chunks.glob("chunk_*.csv"))
    # (198 chunks of ~0.1 s each were still to come when the signal was sent 20 ms after
    # the second landed: a sweep that ends first is a failure, not a skip)
    assert proc.returncode == 130 and "resume" in err, (proc.returncode, err)
    assert 2 <= len(kept) < 200 and not list(chunks.glob("*.tmp*"))
    assert cli.main(args) == 0
    ref = tmp_path / "ref"
    assert cli.main([*args[:-1], str(ref)]) == 0
    assert _table_text(tmp_path / "s") == _table_text(ref)


def test_dask_local_cluster_equals_local(tmp_path):
    distributed = pytest.importorskip("distributed")
    local = tmp_path / "local"
    sweep.run_sweep(_spec(), local)
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=False, protocol="tcp", host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:  # fmt: skip
        res = sweep.run_sweep(_spec(), tmp_path / "dask", scheduler=cluster.scheduler_address)
    assert res.complete
    assert _table_text(tmp_path / "dask") == _table_text(local)


def _children(pid: int) -> list[int]:
    """The sweep's workers (forked by the command line, spawned by a library call), not
    the resource tracker that spawned workers come with."""
    import psutil

    out = []
    for c in psutil.Process(pid).children():
        try:
            if "resource_tracker" not in " ".join(c.cmdline()):
                out.append(c.pid)
        except psutil.Error:  # gone meanwhile
            continue
    return out


@pytest.mark.slow
def test_killed_worker_keeps_finished_chunks_and_resumes(tmp_path):
    # SIGKILL one worker process of `--workers 2` after some chunks landed.
    args = ["sweep", "paper_adaptive", "--set", "measurement.mode=sampled",
            "--set", "insertion.length=0.3", "--vary", "needle.kappa=uniform(4,8)",
            "--runs", "400", "--chunk-size", "5", "--workers", "2",
            "--out", str(tmp_path / "s")]  # fmt: skip
    proc = subprocess.Popen([sys.executable, "-m", "needlesim.cli", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    chunks = tmp_path / "s" / "chunks"
    t0 = time.time()
    while time.time() - t0 < 90 and len(list(chunks.glob("chunk_*.csv"))) < 2:
        time.sleep(0.02)
    workers = _children(proc.pid)
    assert workers, "no worker process found"
    os.kill(workers[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=90)
    # (78 chunks were still to come: a sweep that ends first is a failure, not a skip)
    assert proc.returncode == 2 and "worker failed" in err and "resume" in err, err
    # The CLI ends with one line that names the error (no traceback), and no chunk
    # was left half-written.
    last = err.strip().splitlines()[-1]
    assert last.startswith("needlesim: error:") and "Traceback" not in err
    assert not list(chunks.glob("*.tmp*"))
    kept = len(list(chunks.glob("chunk_*.csv")))
    assert 2 <= kept < 80
    assert cli.main(args) == 0  # resume
    ref = tmp_path / "ref"
    assert cli.main([*args[:-1], str(ref)]) == 0
    assert _table_text(tmp_path / "s") == _table_text(ref)
