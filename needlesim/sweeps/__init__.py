"""Monte Carlo sweeps: many closed-loop runs with sampled scenario fields.

A sweep is a base scenario, the fields it varies (each with a distribution: an object,
:class:`Uniform`, :class:`Normal`, :class:`Grid`, :class:`Choice`, or its text, the
``--vary KEY=DIST`` language) and a run count N; :func:`needlesim.sweep` runs one and
returns a :class:`SweepResult`. It returns data and writes files; printing is the
CLI's job. Its parts: :mod:`.distributions` (the objects and the language),
:mod:`.spec` (what determines the numbers), :mod:`.sampling`, :mod:`.chunks` (one
chunk's runs and rows), :mod:`.pool` (local workers), :mod:`.dask_backend`,
:mod:`.runner` (a sweep into a folder, resumable), :mod:`.table` (runs.csv and its
statistics) and :mod:`.figures`.

Distributions (DIST)
--------------------
uniform(a, b)      a < b, each run draws independently
normal(m, s)       s > 0
grid(a, b, n)      n >= 1 evenly spaced values a .. b (numpy.linspace, exact end
                   points). Several grid keys form their cartesian product (first
                   key slowest); run i takes combination i mod (product size), so
                   ``--runs`` a multiple of the product size covers it evenly.
choice(v1, v2, ...)  each run picks one value uniformly; values may be numbers,
                   strings (bare or quoted) or lists (for list fields)

KEY is any scenario field (``needle.kappa``, ``controller.kappa_nominal``,
``initial.beta``, ``measurement.noise``, ``observer.eps``, ...). For list fields
(``controller.poles``, ``controller.lambda_poles``, ``controller.q``, ``observer.a``)
a number is broadcast to every entry (``controller.poles=uniform(-30,-20)`` puts one
sampled value in all three poles) and ``controller.poles[0]=...`` varies one entry
(the others keep the scenario's values). Fields that set a batch's structure
(controller/observer/measurement type, mode, insertion length) may be varied too:
each chunk groups its runs by structure into separate batches.

Every sampled scenario goes through the scenario validation; an invalid sample is a
one-line :class:`~needlesim.errors.ScenarioError` naming the key and the run.

Seeds and reproducibility
-------------------------
With S the base scenario's seed: sampled values of the j-th ``--vary`` come from
``default_rng(SeedSequence(S, spawn_key=(0, j)))`` (all N values drawn at once, in the
driver); run i's own seed (its measurement noise) is
``SeedSequence(S, spawn_key=(1, i)).generate_state(1, uint64) >> 1``. So every number
depends on (S, i) only: any chunk size, worker count or scheduler gives the same
table, and run i alone (``needlesim run`` with its sampled values and seed) gives
its row.

Files (in ``out``)
------------------
sweep.json       the arguments; a rerun with the same ones resumes, other ones are
                 refused
chunks/chunk_NNNNNN.csv   one per finished chunk, written atomically (tmp + rename)
trajectories/run_NNNNNN.csv   full trajectories of the runs asked for (``--record``;
                 same columns as ``needlesim run``'s trajectory.csv)
runs.csv         the per-run table (sampled values and summary), when all chunks are done
aggregates.json, aggregates.md   statistics (see :func:`aggregate`)
plots/*.png      histograms and settle length against each varied key

Success of a run: it completed the insertion (no stop), its state stayed finite
(``nan_free``) and it settled (``settle_length`` defined, see
:class:`needlesim.Summary`); in a scene, reaching the target (``target_reached``)
counts as completing it; a planar run succeeds when it reaches the target.
"""

from __future__ import annotations

from .chunks import (
    PLANAR_COLUMNS,
    SUCCESS_RULE,
    SUMMARY_COLUMNS,
    WALL_CLOCK_COLUMNS,
    format_cell,
    is_success,
    run_chunk,
    summary_columns,
    summary_row,
)
from .dask_backend import _connect
from .distributions import (
    DISTS,
    Choice,
    Distribution,
    Grid,
    Normal,
    Uniform,
    Vary,
    parse_vary,
    vary,
)
from .figures import plot, plot_somewhere
from .pool import _kill_pool, _start_pool, check_workers, max_workers
from .runner import SweepResult, finish, prepare_out, run_sweep
from .sampling import build_scenarios, run_changes, run_seeds, sample
from .spec import MAX_RUNS, SweepSpec
from .table import Table, aggregate, read_table

__all__ = [
    "DISTS", "MAX_RUNS", "PLANAR_COLUMNS", "SUCCESS_RULE", "SUMMARY_COLUMNS",
    "WALL_CLOCK_COLUMNS", "Choice", "Distribution", "Grid", "Normal", "SweepResult",
    "SweepSpec", "Table", "Uniform", "Vary", "_connect", "_kill_pool", "_start_pool",
    "aggregate", "build_scenarios", "check_workers", "finish", "format_cell", "is_success",
    "max_workers", "parse_vary", "plot", "plot_somewhere", "prepare_out", "read_table",
    "run_changes", "run_chunk", "run_seeds", "run_sweep", "sample", "summary_columns",
    "summary_row", "vary",
]  # fmt: skip
