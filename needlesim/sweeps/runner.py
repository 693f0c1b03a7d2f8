"""Running (or resuming) a sweep into a folder, and what it returns."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from .._io import folder_lock, make_folder, write_atomic
from ..errors import NeedlesimError, ScenarioError
from ..loop.result import write_trajectory
from .chunks import _chunk_path
from .dask_backend import _connect, _run_dask, _scheduler_address_ok
from .distributions import SWEEP
from .figures import plot_somewhere
from .pool import _kill_pool, _run_local, _start_pool, check_workers
from .sampling import build_scenarios, sample
from .spec import SweepSpec
from .table import Table, _markdown, aggregate, read_table


@dataclass(eq=False)
class SweepResult(Mapping):
    """What a sweep did: ``table`` (:class:`~needlesim.sweeps.table.Table`, runs.csv's
    columns; ``.to_pandas()``) and ``aggregates`` (its statistics) once it is
    ``complete`` (False after a chunk limit: None then), where it wrote (``out``; None
    for a sweep without a folder) and its chunks. Indexing it reads the table:
    ``result["settle_length"]``."""

    out: Path | None
    runs: int
    chunks_total: int
    chunks_done: int
    chunks_skipped: int
    complete: bool
    table: Table | None = None
    aggregates: dict | None = None

    def _t(self) -> Table:
        if self.table is None:
            raise KeyError("the sweep is not complete: it has no table yet")
        return self.table

    def __getitem__(self, key: str):
        return self._t()[key]

    def __iter__(self):
        return iter(self._t())

    def __len__(self) -> int:
        return len(self._t())

    def __repr__(self) -> str:
        state = "complete" if self.complete else f"{self.chunks_done} of {self.chunks_total} chunks"
        return f"SweepResult({self.runs} runs, {state}, out={str(self.out)!r})"


def prepare_out(spec: SweepSpec, out: Path) -> list[int]:
    """Check ``out`` (made by :func:`make_folder`); return the chunks still to run."""
    (out / "chunks").mkdir(exist_ok=True)
    ident = spec.identity()
    manifest = out / "sweep.json"
    if manifest.exists():
        try:
            old = json.loads(manifest.read_text())
        except json.JSONDecodeError:
            old = {}
        if old != ident:
            diff = sorted(k for k in set(old) | set(ident) if old.get(k) != ident.get(k))
            raise NeedlesimError(
                f"holds a sweep with other arguments (differs in: {', '.join(diff)}); "
                "allowed: the same arguments to resume it, or another --out",
                file=str(out),
            )
    else:
        write_atomic(manifest, json.dumps(ident, indent=2) + "\n")
    return [c for c in range(spec.n_chunks) if not _chunk_path(out, c).exists()]


def run_sweep(
    spec: SweepSpec,
    out: str | Path,
    workers: int = 1,
    scheduler: str | None = None,
    progress: Callable[[int], None] | None = None,
    max_chunks: int | None = None,
    on_start: Callable[[int, int], None] | None = None,
    plots: bool = True,
    start_method: str = "spawn",
) -> SweepResult:
    """Run (or resume) a sweep into ``out``.

    workers : local processes, this one included (1: chunks run here only; N: here and
        in N - 1 worker processes). scheduler : address of a Dask distributed
        scheduler ("tcp://host:port"); chunks go there instead.
    start_method : how the worker processes start (:mod:`multiprocessing`): "spawn", a
        fresh interpreter (~0.3 s of imports each, safe in any process); "fork" (Linux:
        a copy of this process, ready at once; only for a process whose other threads
        hold no lock the workers need, as the command line's, which passes it);
        "forkserver".
    progress : called with the number of runs of each chunk as it lands on disk.
    max_chunks : run at most this many new chunks, then return (complete=False).
    on_start : called as on_start(total_runs, runs_already_on_disk) once the
        arguments are validated, before any chunk runs.
    plots : write plots/ (matplotlib: ~0.6 s, its import included) with the tables;
        with forked workers, one of them draws them (it imports matplotlib while the
        sweep starts), unless this process has matplotlib already.
    """
    check_workers(workers)
    import multiprocessing as mp

    if start_method not in mp.get_all_start_methods():
        raise NeedlesimError(
            f"got {start_method!r}; allowed: one of {', '.join(mp.get_all_start_methods())}",
            file=SWEEP,
            field="start_method",
        )
    if scheduler is not None and not _scheduler_address_ok(scheduler):
        raise NeedlesimError(
            f"got {scheduler!r}; allowed: a Dask scheduler address tcp://HOST:PORT",
            file=SWEEP,
            field="scheduler",
        )
    if max_chunks is not None:
        if isinstance(max_chunks, bool) or not isinstance(max_chunks, int) or max_chunks < 1:
            raise ScenarioError(
                f"got {max_chunks!r}; allowed: an integer >= 1", file=SWEEP, field="max_chunks"
            )
    out = Path(out)
    # The workers start now: they import and load the compiled kernel (and matplotlib,
    # for the plots) while this process samples and validates.
    pool = None
    if workers > 1 and scheduler is None:
        # Forked workers (ready at once) import matplotlib while this process samples,
        # and one draws the plots; spawned ones would import it after ~0.3 s of their
        # own start, delaying their chunks, and in a fresh process at every call, with
        # the default style rather than the caller's (which needs matplotlib imported).
        plot_there = plots and start_method == "fork" and "matplotlib" not in sys.modules
        pool = _start_pool(spec, workers - 1, start_method, plot_there)
    client = None
    try:
        all_values = sample(spec.varies, spec.runs, spec.seed)
        # Fail fast on an invalid sample, before any file is written or work sent out.
        build_scenarios(spec, range(spec.runs), all_values, keep=False)
        client = _connect(scheduler) if scheduler is not None else None  # before files
        return _sweep_into(spec, out, all_values, pool, client, progress, max_chunks,
                           on_start, plots)  # fmt: skip
    finally:
        if client is not None:
            client.close()
        if pool is not None:  # done, failed or interrupted: no worker is needed any more
            _kill_pool(pool)


def _sweep_into(spec, out, all_values, pool, client, progress, max_chunks, on_start, plots):
    with folder_lock(make_folder(out)):  # one process writes a sweep folder at a time
        pending = todo = prepare_out(spec, out)
        skipped = spec.n_chunks - len(pending)
        if max_chunks is not None:
            pending = pending[:max_chunks]
        if on_start:
            on_start(spec.runs, spec.runs - sum(len(spec.chunk_runs(c)) for c in todo))

        def values_of(c):
            r = spec.chunk_runs(c)
            return {k: vs[r.start : r.stop] for k, vs in all_values.items()}

        def land(c, text, trajectories):
            # trajectories first: the chunk file is what marks the chunk as done
            for i, cols in trajectories.items():
                folder = out / "trajectories"
                folder.mkdir(exist_ok=True)
                write_trajectory(folder / f"run_{i:06d}.csv", cols)  # atomic
            write_atomic(_chunk_path(out, c), text)
            if progress:
                progress(len(spec.chunk_runs(c)))

        done = 0
        if client is not None:
            done = _run_dask(spec, pending, values_of, land, client, out)
        else:
            done = _run_local(spec, pending, values_of, land, pool, out)
        complete = skipped + done == spec.n_chunks
        res = SweepResult(out, spec.runs, spec.n_chunks, done, skipped, complete)
        if complete:
            res.table, res.aggregates = finish(spec, out, plots, pool)
        return res


def finish(spec: SweepSpec, out: Path, plots: bool = True, pool=None):
    """Concatenate the chunks into runs.csv; write aggregates and (``plots``) plots, in a
    worker of ``pool`` if its workers are to draw them (the same files either way: both
    draw with matplotlib's default style)."""
    parts = []
    for c in range(spec.n_chunks):
        text = _chunk_path(out, c).read_text()
        parts.append(text if c == 0 else text.split("\n", 1)[1])
    write_atomic(out / "runs.csv", "".join(parts))
    table = read_table(out / "runs.csv")
    agg = aggregate(table, spec)
    write_atomic(out / "aggregates.json", json.dumps(agg, indent=2) + "\n")
    write_atomic(out / "aggregates.md", _markdown(agg))
    if plots:
        plot_somewhere(table, spec, out / "plots", pool)
    return table, agg
