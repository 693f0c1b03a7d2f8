import os
import signal
import time
import uuid

import psutil  # a dependency of dask, which needlesim's sweep uses
import pytest

# Offscreen rendering without a display; must be set before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")

# No test opens a window on the developer's display: without a display, a run that is
# not --headless warns instead of spawning a Rerun viewer that would outlive the test
# (the screenshot test brings its own X server through xvfb-run).
for _var in ("DISPLAY", "WAYLAND_DISPLAY"):
    os.environ.pop(_var, None)

# A test run started in the background of a non-interactive shell (`pytest &`) has
# SIGINT ignored, and every process it starts inherits that: the Ctrl-C tests' children
# would then run through their SIGINT. The tests are about needlesim's handling, so
# this process takes Python's default handler back (its children then start with it).
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

# Every process a test starts inherits this variable, so the check at the end of the
# session finds it even after it was orphaned: an orphan's parent becomes init, and a
# walk over this process's children alone would miss exactly the leak it looks for.
_SESSION_VAR = "NEEDLESIM_TEST_SESSION"
_SESSION = f"{os.getpid()}-{uuid.uuid4().hex}"
os.environ[_SESSION_VAR] = _SESSION

# Helpers that multiprocessing starts for this interpreter and that end with it.
_INTERPRETER_HELPERS = ("multiprocessing.resource_tracker", "multiprocessing.forkserver")


def _processes_left() -> list[psutil.Process]:
    """Live processes started by this test run: descendants, or carrying its mark."""
    me = psutil.Process()
    found = {p.pid: p for p in me.children(recursive=True)}
    for p in psutil.process_iter():
        if p.pid == me.pid or p.pid in found:
            continue
        try:
            if p.environ().get(_SESSION_VAR) == _SESSION:
                found[p.pid] = p
        except (psutil.Error, OSError):  # another user's process, or gone meanwhile
            continue
    left = []
    for p in found.values():
        try:
            if p.status() == psutil.STATUS_ZOMBIE:
                continue
            if any(h in " ".join(p.cmdline()) for h in _INTERPRETER_HELPERS):
                continue
            left.append(p)
        except psutil.NoSuchProcess:
            continue
    return left


@pytest.fixture(scope="session", autouse=True)
def no_process_left_behind():
    """Fail the session if a test left a process running; kill what is left."""
    yield
    deadline = time.monotonic() + 5.0  # a process stopped by the last test may be exiting
    left = _processes_left()
    while left and time.monotonic() < deadline:
        time.sleep(0.1)
        left = _processes_left()
    if not left:
        return
    names = []
    for p in left:
        try:
            names.append(f"{p.pid}: {' '.join(p.cmdline())}")
            p.kill()
        except psutil.Error:
            continue
    psutil.wait_procs(left, timeout=5.0)
    pytest.fail("the tests left processes running (now killed): " + "; ".join(names), pytrace=False)


@pytest.fixture(autouse=True)
def sigint_handler_restored():
    """A test must leave the SIGINT handler as it found it: a test that left SIGINT
    ignored made every later child process ignore a Ctrl-C too (they inherit SIG_IGN),
    and a later Ctrl-C test then saw its sweep run to the end."""
    before = signal.getsignal(signal.SIGINT)
    yield
    after = signal.getsignal(signal.SIGINT)
    if after is not before:
        signal.signal(signal.SIGINT, before)
        pytest.fail(f"the test changed the SIGINT handler ({before!r} -> {after!r})",
                    pytrace=False)  # fmt: skip
