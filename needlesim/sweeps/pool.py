"""Local worker processes of a sweep: started warm, fed chunks, killed at the end."""

from __future__ import annotations

import os
from pathlib import Path

from .. import scenario as scn
from ..errors import NeedlesimError, ScenarioError
from ..simulation import simulate
from .chunks import _chunk_path, _chunk_task, run_chunk
from .spec import SweepSpec


def max_workers() -> int:
    """The most local worker processes a sweep starts: 4 per core (at least 8); more only
    contend for the cores (a cluster is --scheduler's, not --workers')."""
    return max(8, 4 * (os.cpu_count() or 1))


def check_workers(workers, where: str = "needlesim.sweep()") -> None:
    """A one-line error for a worker count that is not an integer in [1, max_workers()]
    (compare --workers 1000000 started processes without bound)."""
    hi = max_workers()
    if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= hi:
        raise ScenarioError(
            f"got {workers!r}; allowed: an integer in [1, {hi}] (4 per core: more only "
            "contend for the cores; a Dask cluster is the scheduler's)",
            file=where,
            field="workers",
        )


def _init_worker(parent: int) -> None:
    """Worker initialiser: ignore SIGINT (a terminal's Ctrl-C reaches the whole process
    group; the sweep's own process then ends the pool, and a worker's KeyboardInterrupt
    would only print its traceback); and on Linux, have the kernel kill this worker when
    its parent dies (even by SIGKILL), so no worker outlives a killed sweep or holds its
    caller's pipes open (elsewhere, or if prctl is missing, that part is a no-op)."""
    import ctypes
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)


def _kill_pool(pool) -> None:
    """End a pool now: a sweep that finished, failed or was interrupted must not wait for
    the chunks its workers are computing or have queued (nobody would write them), nor
    for their warm-up. ``shutdown`` alone cannot cancel a task a worker has taken."""
    for p in list(getattr(pool, "_processes", {}).values()):  # the executor's own record
        p.terminate()
    pool.shutdown(wait=True, cancel_futures=True)


def _start_pool(spec: SweepSpec, workers: int, start_method: str, plots: bool):
    """A pool of ``workers`` processes, each warming up (:func:`_warm_up`) at once, with
    matplotlib if they are to draw the plots (``plots``); the pool keeps its size, start
    method, warm-up futures and that choice (``n_workers``, ``start_method``,
    ``warm_ups``, ``plots``)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context(start_method),
                               initializer=_init_worker, initargs=(os.getpid(),))  # fmt: skip
    # one task each: the pool starts a process per waiting task
    pool.warm_ups = [pool.submit(_warm_up, spec.base, plots) for _ in range(workers)]
    pool.n_workers, pool.start_method, pool.plots = workers, start_method, plots
    return pool


#: Insertion length of a worker's warm-up run, m: a few dozen control steps.
WARM_UP_LENGTH = 0.005


def _warm_up(base: scn.Scenario, plots: bool = False) -> None:
    """Import the simulation and load its compiled kernel (the ahead-of-time build, or
    numba's cache) with one short run of the sweep's base, so a worker's first chunk
    pays none of it; with ``plots``, import matplotlib too, so that the worker that
    draws the plots at the end (:func:`finish`) does not import it then. Best effort: a
    base that cannot be shortened only imports; a scene or planar base (the per-step
    driver, no kernel to load; a render or a plan would only delay the chunks) imports
    the scene modules."""
    if plots:
        from ..plots import figures

        figures()
    if base["planar"] or base["scene"]["model"]:
        from .. import scene_loop  # noqa: F401 - MuJoCo and the imaging

        return
    try:
        short = base.replace(insertion={"length": WARM_UP_LENGTH})
        simulate(short)
    except Exception:  # noqa: BLE001 - the chunks report any real problem
        pass


#: Chunks kept queued per pool worker: one running and one waiting, so a worker
#: never idles while this process is busy with a chunk of its own.
IN_FLIGHT_PER_WORKER = 2


def _run_local(spec, pending, values_of, land, pool, out) -> int:
    """Run the pending chunks in this process and, given a pool, in its workers too:
    one code path for one worker and for several. This process keeps each pool worker
    IN_FLIGHT_PER_WORKER chunks ahead, lands what they finished, and otherwise runs the
    next chunk itself. Which process runs a chunk changes no number in it."""
    from concurrent.futures import FIRST_COMPLETED, wait
    from concurrent.futures.process import BrokenProcessPool

    queue = list(pending)
    inflight: set = set()
    done = 0
    room = IN_FLIGHT_PER_WORKER * pool.n_workers if pool is not None else 0
    try:
        while queue or inflight:
            for f in [f for f in inflight if f.done()]:
                inflight.discard(f)
                land(*f.result())
                done += 1
            while len(queue) > 1 and len(inflight) < room:  # one is always left for here
                c = queue.pop(0)
                inflight.add(pool.submit(_chunk_task, spec, c, values_of(c)))
            if queue:
                c = queue.pop(0)
                land(c, *run_chunk(spec, c, values_of(c)))
                done += 1
            elif inflight:
                wait(inflight, return_when=FIRST_COMPLETED)
    except BrokenProcessPool as exc:
        raise _lost(out, spec, exc, pool) from None
    return done


def _lost(out: Path, spec: SweepSpec, exc: BaseException, pool=None) -> NeedlesimError:
    have = sum(_chunk_path(out, c).exists() for c in range(spec.n_chunks))
    why = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    started = pool is None or any(
        f.done() and not f.cancelled() and f.exception() is None for f in pool.warm_ups
    )
    if not started and pool.start_method != "fork":  # most often a script without the guard
        why += (
            f"; no worker finished starting. With start_method {pool.start_method!r} each "
            "worker imports the main script: a script must start the sweep under "
            "`if __name__ == '__main__':`"
        )
    return NeedlesimError(
        f"a worker failed ({why}); {have} of {spec.n_chunks} chunks are on disk; "
        "rerun the same command to resume",
        file=str(out),
    )
