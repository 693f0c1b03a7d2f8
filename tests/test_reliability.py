"""Bad input and faults: one-line errors (exit 2, naming the field), whole files on
disk after a kill at any moment, one writer per results folder."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import needlesim
from needlesim import scenario
from needlesim._io import LOCK_NAME, folder_lock
from needlesim.loop.result import read_trajectory

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "needlesim", *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=timeout)  # fmt: skip


def _one_line_error(r, *needles):
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


# Each of these was a traceback, an overflow or a silent acceptance (issue 11).
@pytest.mark.parametrize(
    "sets, field, shown",
    [
        (["seed=9223372036854775808"], "seed", "[0, 9223372036854775807]"),
        (["seed=18446744073709551616"], "seed", "[0, 9223372036854775807]"),
        (["observer.ekf_position_std=1e-300"], "observer.ekf_position_std", "[1e-07, 0.1]"),
        (["imaging.latency=1e308"], "imaging.latency", "[0, 60]"),
        (["initial.x=1e308"], "initial.x", "[-10, 10]"),
        (["needle.kappa=1e308"], "needle.kappa", "(0, 100]"),
        (["insertion.speed=1e308"], "insertion.speed", "(0, 1]"),
        (["needle.kappa=inf"], "needle.kappa", "a finite number in (0, 100]"),
    ],
)
def test_values_no_user_means_are_refused_with_the_range_and_its_reason(sets, field, shown):
    with pytest.raises(needlesim.ScenarioError) as exc:
        scenario.load(ROOT / "scenarios/paper_adaptive.toml", sets)
    msg = str(exc.value)
    assert "\n" not in msg and f"{field}: got" in msg and shown in msg and "(bound: " in msg


def test_every_numeric_field_has_a_finite_range_with_a_reason():
    # "Give every field a physical range": none is open-ended, and each says why.
    for section, fields in scenario.SCHEMA.items():
        for key, f in fields.items():
            if f.kind in ("float", "int", "list3", "list"):
                assert f.lo is not None and f.hi is not None and f.why, f"{section}.{key}"


#: Numeric fields that are dimensionless (counts, ratios, gains, polynomial
#: coefficients, tolerances relative to each state's own unit).
_DIMENSIONLESS = {
    ".seed", "controller.direction", "controller.adaptation_gain", "controller.q",
    "observer.a", "observer.ekf_kappa_rel_std", "measurement.rtol", "measurement.atol",
    "imaging.save_frames", "uncertainty.kappa_error", "planning.max_expansions",
}  # fmt: skip


def test_every_numeric_field_states_its_unit():
    # The unit comes from the description (", m.", ", 1/m (...") and labels sweep plots.
    from needlesim.scenario import field_spec
    from needlesim.sweeps import parse_vary

    def _unit_of(dotted):
        return field_spec(dotted).unit

    for section, fields in scenario.SCHEMA.items():
        for key, f in fields.items():
            if f.kind in ("float", "int", "list3", "list"):
                name = f"{section}.{key}"
                assert bool(f.unit) != (name in _DIMENSIONLESS), (name, f.unit, f.doc)
    assert _unit_of("needle.kappa") == "1/m" and _unit_of("observer.eps") == "m"
    assert _unit_of("observer.ekf_angle_walk") == "rad per sqrt(m)"
    assert _unit_of("imaging.latency") == "s" and _unit_of("seed") == ""
    # an indexed vary labels its plot with the list field's unit
    assert _unit_of(parse_vary("controller.poles[1]=uniform(-30, -10)").field) == "1/m"


def test_a_deeply_nested_toml_and_a_multiline_set_are_one_line_errors(tmp_path):
    deep = tmp_path / "deep.toml"
    deep.write_text("[a]\nb = " + "[" * 20000 + "]" * 20000 + "\n")
    _one_line_error(_cli("run", str(deep), "--no-recording", "--out", str(tmp_path / "o")),
                    "deep.toml", "nested too deeply")  # fmt: skip
    r = _cli("run", "paper_adaptive", "--no-recording", "--out", str(tmp_path / "o"), "--set",
             "needle.kappa=6\n[foo]\nbar=1")  # fmt: skip
    _one_line_error(r, "--set", "spans lines")


def test_a_typo_in_a_scenario_name_suggests_the_nearest(tmp_path):
    line = _one_line_error(_cli("run", "paper_adaptve", "--out", str(tmp_path)))
    assert "did you mean paper_adaptive" in line and "needlesim list" in line


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--vary", "needle.kappa=grid(1,2,100000000)"], "at most 10,000,000"),
        (["--runs", "3", "--max-chunks", "-1"], "--max-chunks: got -1"),
        (["--vary", "needle.kappa=uniform(4)"], "uniform(4);"),
        (["--runs", "3", "--scheduler", "banana"], "--scheduler: got 'banana'"),
        (["--runs", "3", "--scheduler", "tcp://127.0.0.1:99999"], "--scheduler"),
    ],
)
def test_bad_sweep_arguments_are_one_line_errors_before_any_file(tmp_path, args, needle):
    out = tmp_path / "sw"
    _one_line_error(_cli("sweep", "paper_adaptive", *args, "--out", str(out)), needle)
    assert not (out / "chunks").exists()  # refused before any work


@pytest.mark.parametrize("command", ["run", "sweep"])
def test_an_out_that_is_a_file_or_under_one_is_a_one_line_error(tmp_path, command):
    f = tmp_path / "afile"
    f.write_text("x")
    extra = ["--no-recording"] if command == "run" else ["--runs", "2"]
    _one_line_error(_cli(command, "paper_adaptive", *extra, "--out", str(f)), "not a folder")
    _one_line_error(_cli(command, "paper_adaptive", *extra, "--out", str(f / "sub")),
                    "cannot be created")  # fmt: skip


def test_a_second_writer_is_refused_and_a_stale_lock_taken_over(tmp_path):
    with folder_lock(tmp_path):
        with folder_lock(tmp_path):  # re-entrant in one process
            assert (tmp_path / LOCK_NAME).read_text() == str(os.getpid())
        # another process writing there is refused, naming this one
        r = _cli("run", "paper_adaptive", "--no-recording", "--out", str(tmp_path))
        _one_line_error(r, f"pid {os.getpid()}", "another needlesim process")
    assert not (tmp_path / LOCK_NAME).exists()
    # a lock left by a process that is gone (a pid no process has) is taken over
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()  # fmt: skip
    (tmp_path / LOCK_NAME).write_text(dead)
    with folder_lock(tmp_path):
        assert (tmp_path / LOCK_NAME).read_text() == str(os.getpid())


@pytest.mark.slow
def test_a_run_killed_at_random_moments_leaves_whole_files_or_none(tmp_path):
    # SIGKILL at random moments of a run whose writing takes a while (100,000 rows):
    # whatever is on disk is a valid file of whole rows, and summary.json, written
    # last, exists only beside the trajectory of its own run (its final row). Into a
    # folder holding an earlier run: that run's summary never stays beside a new file.
    rng = random.Random(11)
    sets = ["--set", "insertion.length=1.0", "--set", "measurement.mode=continuous",
            "--set", "measurement.step=1e-5"]  # fmt: skip
    out = tmp_path / "run"
    ok = _cli("run", "paper_adaptive", "--no-recording", "--out", str(out), *sets)
    assert ok.returncode == 0, ok.stderr
    full = read_trajectory(out / "trajectory.csv")
    outcomes = set()
    # Four kills at random moments, and two at the worst one: while the trajectory's
    # temporary file is being written (polled every 2 ms; the 100,000-row CSV takes
    # ~1 s to write here).
    for trial in range(6):
        p = subprocess.Popen([sys.executable, "-m", "needlesim", "run", "paper_adaptive",
                              "--no-recording", "--out", str(out), *sets], cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        if trial < 4:
            time.sleep(rng.uniform(0.5, 5.0))
        else:
            tmp = out / f".trajectory.csv.tmp{p.pid}"  # this process's (_io.atomic_open)
            deadline = time.monotonic() + 60
            while not tmp.exists() and time.monotonic() < deadline:
                time.sleep(0.002)
            assert tmp.exists(), "never saw the trajectory being written"
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=60)
        summary = out / "summary.json"
        if summary.exists():  # the run finished writing: both files are its own
            data = json.loads(summary.read_text())
            cols = read_trajectory(out / "trajectory.csv")
            assert data["final_l"] == cols["l"][-1] == full["l"][-1]
            outcomes.add("complete")
        else:  # killed before the end: the trajectory is a whole file (old or new) or none
            if (out / "trajectory.csv").exists():
                cols = read_trajectory(out / "trajectory.csv")
                assert len(cols["l"]) == len(full["l"])
            outcomes.add("incomplete")
        if trial >= 4:  # the kill landed mid-write, and what it left passed the checks
            outcomes.add("killed while writing")
    assert "killed while writing" in outcomes and "incomplete" in outcomes, outcomes
    # A killed writer's temporary file (hidden, never read) is removed by the next one.
    ok = _cli("run", "paper_adaptive", "--no-recording", "--out", str(out))
    assert ok.returncode == 0 and not list(out.glob(".*.tmp*")) and not (out / LOCK_NAME).exists()


@pytest.mark.slow
def test_a_ctrl_c_around_the_end_of_a_run_never_kills_it_silently(tmp_path):
    # SIGINT at moments around summary.json's appearance (with the recording on, whose
    # closing comes after): the process either finishes (0, its result line) or says it
    # was interrupted (130, one line); never death by the signal, never a silent exit.
    for j, delay in enumerate((0.0, 0.005, 0.02, 0.05, 0.1, 0.2, 0.4)):
        out = tmp_path / f"run{j}"  # a new folder: no summary.json before this run's
        p = subprocess.Popen([sys.executable, "-m", "needlesim", "run", "paper_adaptive",
                              "--headless", "--out", str(out)], cwd=ROOT, text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
        deadline = time.monotonic() + 120
        while not (out / "summary.json").exists() and p.poll() is None:
            assert time.monotonic() < deadline
            time.sleep(0.002)
        time.sleep(delay)
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
        stdout, stderr = p.communicate(timeout=120)
        assert p.returncode in (0, 130), (delay, p.returncode, stderr)
        if p.returncode == 0:
            assert "completed at l = 0.4 m" in stdout and stderr == "", (delay, stderr)
        else:
            assert len(stderr.strip().splitlines()) == 1 and "interrupted" in stderr, stderr
        if (out / "summary.json").exists():  # a whole run beside it
            data = json.loads((out / "summary.json").read_text())
            assert data["final_l"] == read_trajectory(out / "trajectory.csv")["l"][-1]


def test_an_interrupt_before_the_results_never_reports_an_older_run(tmp_path, monkeypatch,
                                                                    capsys):  # fmt: skip
    # A Ctrl-C while the simulation runs, into a folder holding an earlier run: the old
    # summary.json is gone from the start, and the CLI does not call the run complete.
    from needlesim import cli, runner

    out = tmp_path / "run"
    assert cli.main(["run", "paper_adaptive", "--no-recording", "--out", str(out)]) == 0
    assert (out / "summary.json").exists()

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "simulate", interrupted)
    capsys.readouterr()
    assert cli.main(["run", "paper_adaptive", "--no-recording", "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert "interrupted" in err and "complete" not in err, err
    assert not (out / "summary.json").exists()


def test_sweep_workers_die_with_their_parent(tmp_path):
    # SIGKILL of `sweep --workers 3` (this process and two forked ones): the workers
    # (and, for spawned workers, the resource tracker, whose pipe they hold) must not
    # live on holding the caller's stdout/stderr.
    import psutil

    args = ["sweep", "paper_adaptive", "--runs", "20000", "--workers", "3", "--chunk-size",
            "50", "--vary", "needle.kappa=uniform(4, 8)", "--out", str(tmp_path)]  # fmt: skip
    p = subprocess.Popen([sys.executable, "-m", "needlesim", *args], cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    parent = psutil.Process(p.pid)
    deadline = time.monotonic() + 120
    workers = []
    while time.monotonic() < deadline and len(workers) < 2:
        workers = [c for c in parent.children(recursive=True)
                   if "resource_tracker" not in " ".join(c.cmdline())]  # fmt: skip
        time.sleep(0.2)
    assert len(workers) >= 2, "the workers never started"
    everyone = parent.children(recursive=True)
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)
    gone, alive = psutil.wait_procs(everyone, timeout=20)
    for proc in alive:  # leave nothing behind even when the test fails
        proc.kill()
    assert not alive, [proc.cmdline() for proc in alive]


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.slow
@pytest.mark.parametrize("plots", [True, False])
def test_ctrl_c_of_a_sweep_with_workers_is_one_line_and_leaves_no_worker(tmp_path, plots):
    """A terminal's Ctrl-C reaches the whole process group: the sweep's own process
    ends with its one line (rc 130) and ends the pool; the (forked) workers ignore
    SIGINT, so none prints a KeyboardInterrupt traceback, and none is left."""
    import psutil

    out = tmp_path / "s"
    # 100,000 runs (~30 s of work here): the signal lands long before the sweep ends,
    # on any machine (20,000 runs once finished first, and the test saw rc 0).
    args = ["sweep", "paper_adaptive", "--runs", "100000", "--workers", "2",
            "--vary", "needle.kappa=uniform(4, 8)", "--out", str(out),
            *([] if plots else ["--no-plots"])]  # fmt: skip
    # (SIGINT at its default in the child, whatever this process has: an ignored SIGINT
    # is inherited, and Python then installs no KeyboardInterrupt handler)
    p = subprocess.Popen([sys.executable, "-m", "needlesim", *args], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True, preexec_fn=_default_sigint)  # fmt: skip
    parent = psutil.Process(p.pid)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(list(out.glob("chunks/chunk_*.csv"))) < 3:
            time.sleep(0.05)  # a few chunks landed: both processes are at work
        everyone = parent.children(recursive=True)
        assert everyone, "no worker process found"
        os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    gone, alive = psutil.wait_procs(everyone, timeout=20)
    for proc in alive:
        proc.kill()
    assert not alive, [proc.cmdline() for proc in alive]
    assert p.returncode == 130, err
    lines = [ln for ln in err.strip().splitlines() if not ln.endswith(" runs done")]
    assert lines == [  # (a progress line, every 30 s, may come first on a slow machine)
        f"needlesim: interrupted; finished chunks are kept in {out}; "
        "rerun the same command to resume"
    ], err


def test_a_full_disk_with_the_recording_on_ends_with_one_line(tmp_path):
    # A 1 MiB tmpfs: the recording fills it, then the trajectory cannot be written. The
    # run must end (it used to hang in Rerun's disconnect), exit 2 with the file named,
    # and leave no summary.json. Needs root for the mount; skipped where it is refused.
    full = tmp_path / "full"
    full.mkdir()
    m = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(full)],
                       capture_output=True, text=True)  # fmt: skip
    if m.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({m.stderr.strip()})")
    try:
        r = _cli("run", "paper_adaptive", "--headless", "--out", str(full / "run"), timeout=180)
        assert r.returncode == 2, r.stderr
        errors = [ln for ln in r.stderr.splitlines() if ln.startswith("needlesim: error:")]
        assert len(errors) == 1 and "No space left on device" in errors[0], r.stderr
        assert "Traceback" not in r.stderr
        assert not (full / "run" / "summary.json").exists()
    finally:
        subprocess.run(["umount", "-l", str(full)], capture_output=True)


class _NotDask:
    """A TCP service on a free loopback port that is not a Dask scheduler: it accepts
    connections and either never answers (as an HTTP server waiting for its request
    line) or answers junk."""

    def __init__(self, answer: bytes | None):
        import socket
        import threading

        self.sock = socket.create_server(("127.0.0.1", 0))
        self.address = f"tcp://127.0.0.1:{self.sock.getsockname()[1]}"
        self.answer, self.conns = answer, []
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        while True:
            try:
                c, _ = self.sock.accept()
            except OSError:  # closed
                return
            self.conns.append(c)
            if self.answer is not None:
                c.sendall(self.answer)

    def close(self):
        for c in [*self.conns, self.sock]:
            c.close()


def test_a_service_that_is_not_dask_is_a_one_line_error_not_a_hang(tmp_path):
    junk = _NotDask(bytes(range(256)) * 16)
    try:
        r = _cli("sweep", "paper_adaptive", "--runs", "3", "--scheduler", junk.address,
                 "--out", str(tmp_path / "sw"), timeout=120)  # fmt: skip
    finally:
        junk.close()
    _one_line_error(r, "--scheduler", "is not a Dask scheduler")
    # Silent (an HTTP server): Dask's connect timeout does not cover the handshake, so
    # needlesim's own deadline ends the wait (2 s here; CONNECT_TIMEOUT_S on the CLI).
    from needlesim.errors import NeedlesimError
    from needlesim.sweeps import _connect

    silent = _NotDask(None)
    try:
        t0 = time.monotonic()
        with pytest.raises(NeedlesimError, match="no Dask scheduler answered .* within 2 s"):
            _connect(silent.address, timeout_s=2.0)
        assert time.monotonic() - t0 < 60  # a hang would be stopped by nothing else
    finally:
        silent.close()


def test_a_sweep_log_holds_plain_progress_lines_not_a_bar(tmp_path):
    # stderr is a pipe here, as in CI logs: no carriage returns, the final count once.
    r = _cli("sweep", "paper_adaptive", "--runs", "6", "--chunk-size", "2",
             "--out", str(tmp_path / "sw"))  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "\r" not in r.stderr
    assert r.stderr.splitlines().count("needlesim: 6 of 6 runs done") == 1, r.stderr
