"""Monte Carlo sweeps: many closed-loop runs with sampled scenario fields.

A sweep is a base scenario, a list of ``--vary KEY=DIST`` specifications and a run
count N. It returns data and writes files; printing is the CLI's job.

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

import csv
import hashlib
import io
import json
import math
import os
import re
import sys
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import scenario as scn
from ._io import folder_lock, make_folder, write_atomic
from .errors import NeedlesimError, ScenarioError
from .loop.result import write_trajectory
from .simulation import simulate

DISTS = ("uniform", "normal", "grid", "choice")
#: Runs per sweep at most: its sampled values and its result rows (about 0.4 kB a run)
#: are held in memory, 4 GB at this bound.
MAX_RUNS = 10_000_000
_DIST_RE = re.compile(r"^\s*([A-Za-z_]+)\s*\((.*)\)\s*$", re.S)
_KEY_RE = re.compile(r"^([A-Za-z_]+(?:\.[A-Za-z_]+)?)(?:\[(-?\d+)\])?$")

SUMMARY_COLUMNS = (
    "settle_length",
    "settled",
    "max_abs_x",
    "max_abs_beta",
    "max_abs_gamma",
    "final_abs_x",
    "final_abs_beta",
    "final_abs_gamma",
    "kappa",
    "final_kappa_hat",
    "kappa_hat_error",
    "final_kappa_hat_std",
    "saturated_length",
    "nan_free",
    "stopped_reason",
    "final_l",
    "target_error",
    "min_clearance",
    "success",
)
#: Extra columns of a planar scenario's runs (a plan executed in 3D with replanning).
PLANAR_COLUMNS = (
    "plan_found",
    "plan_success_probability",
    "predicted_target_error",
    "planning_time_ms",  # median over every planning attempt of the run
    "replans",
    "failed_plans",
    "time_limited_plans",  # attempts the wall-clock guard ended (0 unless the machine stalls)
    "rms_x",
    "path_length",
)
#: Columns that measure wall time: the only ones a rerun of the same run may change.
WALL_CLOCK_COLUMNS = ("planning_time_ms",)
SUCCESS_RULE = (
    "completed the insertion or reached the scene's target (stopped_reason = completed "
    "or target_reached), nan_free, and settled "
    "(settle_length defined: |x| <= summary.settle_x_tol and |beta|, |gamma| <= "
    "summary.settle_angle_tol from then to the end); a planar scenario's run "
    "(a plan executed with replanning) succeeds when it reaches the target "
    "(stopped_reason = target_reached) and stays nan_free"
)


# ----------------------------------------------------------------- specifications


@dataclass(frozen=True)
class Vary:
    """One ``--vary KEY=DIST``: ``field`` the dotted scenario field, ``index`` a list entry."""

    text: str
    key: str
    field: str
    index: int | None
    dist: str
    args: tuple

    @property
    def is_list_field(self) -> bool:
        return _field(self.field).kind.startswith("list")


def _field(dotted: str) -> scn.Field:
    section, key = scn.split_field(dotted)
    return scn.SCHEMA[section][key]


def _err(text: str, message: str) -> ScenarioError:
    return ScenarioError(message, file="--vary", field=text)


def _parse_args(body: str) -> list:
    """Arguments of a distribution: TOML values, falling back to bare strings."""
    body = body.strip()
    if not body:
        return []
    try:
        return list(tomllib.loads(f"v = [{body}]")["v"])
    except tomllib.TOMLDecodeError:
        pass
    except RecursionError:
        return [body]  # nested too deeply: reported as a bad argument
    out = []
    for part in body.split(","):
        part = part.strip()
        try:
            out.append(tomllib.loads(f"v = {part}")["v"])
        except tomllib.TOMLDecodeError:
            try:
                out.append(float(part))
            except ValueError:
                out.append(part)
    return out


def _is_num(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def parse_vary(text: str) -> Vary:
    """Parse ``KEY=DIST``; raise a one-line ScenarioError for anything malformed."""
    if "=" not in text:
        raise _err(text, "not KEY=DIST; allowed: e.g. needle.kappa=uniform(4, 8)")
    key, dist_text = (s.strip() for s in text.split("=", 1))
    m = _KEY_RE.match(key)
    if not m:
        raise _err(key, "not a field name; allowed: section.key or section.key[i]")
    dotted, index = m.group(1), m.group(2)
    section, name = scn.split_field(dotted)
    if section not in scn.SCHEMA or (section == "" and name in scn.SCHEMA):
        allowed = ", ".join(sorted(k for k in scn.SCHEMA if k))
        raise _err(key, f"unknown section; allowed: {allowed}")
    if name not in scn.SCHEMA[section]:
        raise _err(key, f"unknown key; allowed: {', '.join(scn.SCHEMA[section])}")
    if dotted == "seed":
        raise _err(
            key, "each run's seed is derived from the scenario seed; allowed: any other field"
        )
    f = scn.SCHEMA[section][name]
    is_list = f.kind.startswith("list")
    if index is not None:
        if not is_list:
            raise _err(key, "an index needs a list field; allowed: no [i] here")
        index = int(index)
        if not 0 <= index < 3:
            raise _err(key, f"index {index} out of range; allowed: 0, 1, 2")
    dm = _DIST_RE.match(dist_text)
    if not dm or dm.group(1) not in DISTS:
        raise _err(
            key,
            f"bad distribution {dist_text!r}; allowed: uniform(a,b), normal(m,s), "
            "grid(a,b,n), choice(v1,v2,...)",
        )
    dist, args = dm.group(1), _parse_args(dm.group(2))
    written = f"{dist}({dm.group(2).strip()})"  # errors quote the distribution as written
    numeric = f.kind in ("float", "int") or is_list
    if dist in ("uniform", "normal", "grid") and not numeric:
        raise _err(key, f"{dist} needs a numeric field; allowed: choice(...) for {f.kind}")
    if dist == "uniform":
        if len(args) != 2 or not all(map(_is_num, args)) or not args[0] < args[1]:
            raise _err(key, f"{written}; allowed: uniform(a, b) with numbers a < b")
    elif dist == "normal":
        if len(args) != 2 or not all(map(_is_num, args)) or not args[1] > 0:
            raise _err(key, f"{written}; allowed: normal(m, s) with numbers, s > 0")
    elif dist == "grid":
        ok = len(args) == 3 and _is_num(args[0]) and _is_num(args[1])
        ok = ok and isinstance(args[2], int) and not isinstance(args[2], bool) and args[2] >= 1
        if not ok:
            raise _err(key, f"{written}; allowed: grid(a, b, n) with numbers a, b, n >= 1")
    elif dist == "choice" and not args:
        raise _err(key, "choice() is empty; allowed: choice(v1, v2, ...)")
    return Vary(text, key, dotted, index, dist, tuple(args))


@dataclass
class SweepSpec:
    """Everything that determines a sweep's numbers (and so its resume identity)."""

    scenario_path: str
    overrides: list[str]
    varies: list[Vary]
    runs: int
    chunk_size: int = 200
    record: tuple[int, ...] = ()
    base: scn.Scenario | None = field(default=None, repr=False)

    source_sha256: str = ""

    @classmethod
    def build(cls, scenario_path, overrides, vary_texts, runs=None, chunk_size=200, record=()):
        """``scenario_path``: a file, a bundled name or a :class:`Scenario`."""
        if isinstance(scenario_path, scn.Scenario):
            path, raw0 = scenario_path.path, scenario_path.to_dict()
            sha = hashlib.sha256(json.dumps(raw0, sort_keys=True).encode()).hexdigest()
        else:
            path = scn.resolve(str(scenario_path))
            raw0 = scn.read_toml(path)
            sha = hashlib.sha256(Path(path).read_bytes()).hexdigest()
        raw = scn.apply_overrides(raw0, [scn.parse_override(o) for o in overrides], str(path))
        base = scn.validate(raw, str(path))
        varies = [parse_vary(t) for t in vary_texts]
        seen = set()
        for v in varies:
            ident = (v.field, v.index)
            clash = (v.field, None) in seen or (v.index is None and any(
                f == v.field for f, _ in seen
            ))  # fmt: skip
            if ident in seen or clash:
                raise _err(v.key, "varied twice; allowed: each field once")
            seen.add(ident)
        grid_size = math.prod(v.args[2] for v in varies if v.dist == "grid")
        if grid_size > MAX_RUNS:
            raise ScenarioError(
                f"the grids give {grid_size:,} runs; allowed: at most {MAX_RUNS:,} per sweep "
                "(its values and rows are held in memory)",
                file="--vary",
            )
        if runs is None:
            runs = grid_size if any(v.dist == "grid" for v in varies) else 1
        if isinstance(runs, bool) or not isinstance(runs, int) or not 1 <= runs <= MAX_RUNS:
            raise ScenarioError(
                f"got {runs!r}; allowed: an integer in [1, {MAX_RUNS:,}] (a sweep's values "
                "and rows are held in memory)",
                file="--runs",
            )
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
            raise ScenarioError(
                f"got {chunk_size!r}; allowed: an integer >= 1", file="--chunk-size"
            )
        record = tuple(sorted(set(record)))
        bad = [
            r for r in record if isinstance(r, bool) or not isinstance(r, int) or not 0 <= r < runs
        ]
        if bad:
            raise ScenarioError(
                f"got run {bad[0]!r}; allowed: run indices 0 .. {runs - 1}", file="--record"
            )
        return cls(str(path), list(overrides), varies, runs, chunk_size, record, base, sha)

    @property
    def seed(self) -> int:
        return int(self.base["seed"])

    def identity(self) -> dict:
        """What a resume must match: arguments and the scenario file's content."""
        return {
            "format": 2,
            "scenario": self.scenario_path,
            "scenario_sha256": self.source_sha256,
            "set": self.overrides,
            "vary": [v.text for v in self.varies],
            "runs": self.runs,
            "chunk_size": self.chunk_size,
            "record": list(self.record),
        }

    @property
    def n_chunks(self) -> int:
        return -(-self.runs // self.chunk_size)

    def chunk_runs(self, c: int) -> range:
        return range(c * self.chunk_size, min(self.runs, (c + 1) * self.chunk_size))


# ----------------------------------------------------------------- sampling


def run_seeds(seed: int, runs) -> np.ndarray:
    """Run i's seed: SeedSequence(seed, spawn_key=(1, i)), 63 bits (int64 >= 0)."""
    out = np.empty(len(runs), dtype=np.int64)
    for j, i in enumerate(runs):
        s = np.random.SeedSequence(seed, spawn_key=(1, int(i))).generate_state(1, np.uint64)[0]
        out[j] = int(s >> np.uint64(1))
    return out


def sample(varies: list[Vary], runs: int, seed: int) -> dict[str, list]:
    """The sampled value of every varied key for runs 0 .. runs-1 (see module doc)."""
    out: dict[str, list] = {}
    grids = [v for v in varies if v.dist == "grid"]
    if grids:
        shape = tuple(v.args[2] for v in grids)
        combo = np.unravel_index(np.arange(runs) % math.prod(shape), shape)
        for v, idx in zip(grids, combo, strict=True):
            values = np.linspace(float(v.args[0]), float(v.args[1]), v.args[2])
            out[v.key] = [float(x) for x in values[idx]]
    for j, v in enumerate(varies):
        if v.dist == "grid":
            continue
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0, j)))
        if v.dist == "uniform":
            out[v.key] = [float(x) for x in rng.uniform(v.args[0], v.args[1], runs)]
        elif v.dist == "normal":
            out[v.key] = [float(x) for x in rng.normal(v.args[0], v.args[1], runs)]
        else:
            idx = rng.integers(0, len(v.args), runs)
            out[v.key] = [v.args[int(k)] for k in idx]
    return {v.key: out[v.key] for v in varies}


def run_changes(spec: SweepSpec, values: dict[str, list], pos: int, seed: int) -> dict:
    """One run's fields that differ from the base: {dotted field: value} of its sampled
    values and its seed (list fields whole: an indexed vary sets one element)."""
    changes: dict = {"seed": int(seed)}
    for v in spec.varies:
        val = values[v.key][pos]
        if v.is_list_field:
            if v.index is not None:
                cur = list(changes.get(v.field, spec.base.get_field(v.field)))
                cur[v.index] = val
                val = cur
            elif not isinstance(val, list):
                val = [val] * 3
        changes[v.field] = val
    return changes


def build_scenarios(spec: SweepSpec, runs, values: dict[str, list] | None = None, keep=True):
    """Validated scenarios of the given run indices (values sampled if not given).

    keep=False only validates (returns an empty list): the driver's fail-fast check.
    """
    runs = list(runs)
    if values is None:
        values = {
            k: [vs[i] for i in runs] for k, vs in sample(spec.varies, spec.runs, spec.seed).items()
        }
    seeds = run_seeds(spec.seed, runs)
    out = []
    for pos, i in enumerate(runs):
        changes = run_changes(spec, values, pos, seeds[pos])
        try:  # the base is valid: only what the run changes is checked again
            s = scn.validate_changes(spec.base, list(changes.items()), spec.scenario_path)
            if keep:
                out.append(s)
        except ScenarioError as exc:
            inner = str(exc)
            if exc.file and inner.startswith(exc.file + ": "):
                inner = inner[len(exc.file) + 2 :]
            culprit = next((v.key for v in spec.varies if exc.field == v.field), None)
            shown = {v.key: values[v.key][pos] for v in spec.varies}
            raise ScenarioError(
                f"run {i} with {shown}: {inner}", file="--vary", field=culprit
            ) from None
    return out, seeds


# ----------------------------------------------------------------- one chunk


def run_chunk(spec: SweepSpec, c: int, values: dict[str, list]) -> tuple[str, dict]:
    """Simulate chunk c; return its rows as CSV text (header included) and the
    trajectories {run: columns} of the runs of ``spec.record`` in this chunk.

    The chunk's scenarios go through :func:`needlesim.simulate` as one list (it groups
    them by structure), so run i here is exactly ``needlesim run`` of run i, a scene
    scenario included."""
    runs = list(spec.chunk_runs(c))
    scenarios, seeds = build_scenarios(spec, runs, values)
    keep = [pos for pos, i in enumerate(runs) if i in spec.record]
    results = simulate(scenarios, record=keep)
    trajectories = {runs[pos]: results[pos].columns for pos in keep}
    columns = summary_columns(spec)
    header = ["run", "seed", *[v.key for v in spec.varies], *columns]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for pos, i in enumerate(runs):
        r = summary_row(results[pos])
        w.writerow(
            [i, int(seeds[pos])]
            + [_cell(values[v.key][pos]) for v in spec.varies]
            + [_fmt(r[k]) for k in columns]
        )
    return buf.getvalue(), trajectories


def summary_columns(spec) -> tuple[str, ...]:
    """runs.csv's summary columns: :data:`SUMMARY_COLUMNS`, and for a planar scenario
    :data:`PLANAR_COLUMNS` too."""
    return SUMMARY_COLUMNS + (PLANAR_COLUMNS if spec.base["planar"] else ())


def summary_row(result) -> dict:
    """One run's row of runs.csv (the columns of :func:`summary_columns`)."""
    sm = result.summary
    plans = [p for _, p in result.plans]
    attempts = result.plan_attempts
    kappa = float(result.scenario["needle"]["kappa"])
    row = dict(
        settle_length=sm.settle_length,
        settled=sm.settled,
        kappa=kappa,
        final_kappa_hat=sm.final_kappa_hat,
        kappa_hat_error=sm.final_kappa_hat - kappa,
        final_kappa_hat_std=sm.final_kappa_hat_std,
        saturated_length=sm.saturated_length,
        nan_free=sm.nan_free,
        stopped_reason=sm.stopped_reason,
        final_l=sm.final_l,
        target_error=sm.target_error,
        min_clearance=sm.min_clearance,
        success=is_success(sm, bool(result.scenario["planar"])),
    )
    if plans:
        first = plans[0]
        times = [a.planning_time_s for a in attempts] or [p.planning_time_s for p in plans]
        row.update(
            plan_found=bool(first.found),
            plan_success_probability=(
                math.nan if first.success_probability is None else float(first.success_probability)
            ),  # fmt: skip
            predicted_target_error=float(first.predicted_target_error),
            planning_time_ms=float(np.median(times) * 1e3),
            replans=len(plans) - 1,
            failed_plans=sum(not a.found for a in attempts),
            time_limited_plans=sum(a.reason == "time_limit" for a in attempts),
            rms_x=sm.rms[0],
            path_length=sm.final_l,
        )
    for k, name in enumerate(("x", "beta", "gamma")):
        row[f"max_abs_{name}"] = sm.max_abs[k]
        row[f"final_abs_{name}"] = sm.final_abs[k]
    return row


def is_success(sm, planar: bool = False) -> bool:
    """See :data:`SUCCESS_RULE`; a planar run succeeds when it reaches the target."""
    if planar:
        return sm.stopped_reason == "target_reached" and sm.nan_free
    ok_stop = sm.stopped_reason == "completed" or sm.stopped_reason == "target_reached"
    return ok_stop and sm.nan_free and sm.settled


def _cell(v):
    if isinstance(v, list):
        return json.dumps(v)
    return v


def _fmt(v):
    if isinstance(v, float):
        return repr(v)  # round-trips exactly; nan stays 'nan'
    return v


def _chunk_task(spec: SweepSpec, c: int, values: dict[str, list]) -> tuple[int, str, dict]:
    return c, *run_chunk(spec, c, values)


# ----------------------------------------------------------------- driver


@dataclass
class SweepResult:
    """What a sweep call left on disk. ``complete`` is False after a chunk limit."""

    out: Path
    runs: int
    chunks_total: int
    chunks_done: int
    chunks_skipped: int
    complete: bool
    table: dict[str, np.ndarray] | None = None
    aggregates: dict | None = None


def _chunk_path(out: Path, c: int) -> Path:
    return out / "chunks" / f"chunk_{c:06d}.csv"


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
            file="start_method",
        )
    if scheduler is not None and not _scheduler_address_ok(scheduler):
        raise NeedlesimError(
            f"got {scheduler!r}; allowed: a Dask scheduler address tcp://HOST:PORT",
            file="--scheduler",
        )
    if max_chunks is not None:
        if isinstance(max_chunks, bool) or not isinstance(max_chunks, int) or max_chunks < 1:
            raise ScenarioError(
                f"got {max_chunks!r}; allowed: an integer >= 1", file="--max-chunks"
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


def max_workers() -> int:
    """The most local worker processes a sweep starts: 4 per core (at least 8); more only
    contend for the cores (a cluster is --scheduler's, not --workers')."""
    return max(8, 4 * (os.cpu_count() or 1))


def check_workers(workers) -> None:
    """A one-line error for a worker count that is not an integer in [1, max_workers()]
    (compare --workers 1000000 started processes without bound)."""
    hi = max_workers()
    if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= hi:
        raise ScenarioError(
            f"got {workers!r}; allowed: an integer in [1, {hi}] (4 per core: more only "
            "contend for the cores; a Dask cluster is the scheduler's)",
            file="--workers",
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
        from .plots import pyplot

        pyplot()
    if base["planar"] or base["scene"]["model"]:
        from . import scene_loop  # noqa: F401 - MuJoCo and the imaging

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


_SCHEDULER_RE = re.compile(r"(tcp|tls)://([^\s/:\[\]]+|\[[0-9a-fA-F:.]+\])(:(\d{1,5}))?")


def _scheduler_address_ok(address: str) -> bool:
    """tcp://HOST[:PORT] or tls://..., HOST a name, an IPv4 or a bracketed IPv6 address."""
    m = _SCHEDULER_RE.fullmatch(address)
    return bool(m) and (m.group(4) is None or 0 < int(m.group(4)) <= 65535)


#: Seconds to wait for a scheduler's handshake. Dask's own connect timeout covers the TCP
#: connection, not the handshake: a service that accepts the connection and never
#: answers (an HTTP server) would hold the sweep forever.
CONNECT_TIMEOUT_S = 20.0


def _connect(address: str, timeout_s: float = CONNECT_TIMEOUT_S):
    """A Dask client of the scheduler at ``address``, or a one-line NeedlesimError."""
    import threading

    from distributed import Client as client_cls

    got: dict = {}
    lock = threading.Lock()

    def connect():
        try:
            client = client_cls(address, timeout=f"{timeout_s / 2:g}s")
        except BaseException as exc:  # noqa: BLE001 - whatever a non-scheduler makes Dask raise
            got["error"] = exc
            return
        with lock:
            if got.get("abandoned"):  # it answered after the deadline: nobody will use it
                client.close()
            else:
                got["client"] = client

    allowed = "allowed: the address of a running Dask scheduler, e.g. tcp://127.0.0.1:8786"
    t = threading.Thread(target=connect, daemon=True, name="dask-connect")
    t.start()
    t.join(timeout_s)
    with lock:
        if "client" in got:
            return got["client"]
        got["abandoned"] = True
    if "error" not in got:  # connected, and no Dask handshake came back
        why = f"no Dask scheduler answered at {address} within {timeout_s:g} s"
    else:
        exc = got["error"]
        if isinstance(exc, OSError):  # refused, unroutable, timed out, name unknown
            why = f"cannot reach the Dask scheduler at {address} ({exc})"
        else:  # it answered, and not in Dask's protocol (the message can be absurd)
            why = f"the service at {address} is not a Dask scheduler ({type(exc).__name__})"
    raise NeedlesimError(f"{why}; {allowed}", file="--scheduler")


def _run_dask(spec, pending, values_of, land, client, out) -> int:
    from distributed import as_completed

    done = 0
    futs = [client.submit(_chunk_task, spec, c, values_of(c), pure=False) for c in pending]
    try:
        for f in as_completed(futs):
            c, text, trajectories = f.result()
            land(c, text, trajectories)
            done += 1
    except (KeyboardInterrupt, NeedlesimError):
        raise
    except Exception as exc:  # KilledWorker, lost connection, ...
        raise _lost(out, spec, exc) from None
    finally:
        client.cancel(futs)
    return done


# ----------------------------------------------------------------- results


def read_table(path: Path) -> dict[str, np.ndarray]:
    """Read runs.csv (or a chunk) into columns: numbers as float, flags as bool."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    cols: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        vals = [r[j] for r in body]
        if name in ("settled", "nan_free", "success", "plan_found"):
            cols[name] = np.array([v == "True" for v in vals], bool)
        elif name in ("run", "seed"):
            cols[name] = np.array([int(v) for v in vals], np.int64)
        else:
            try:
                cols[name] = np.array([float(v) for v in vals])
            except ValueError:
                cols[name] = np.array(vals, dtype=object)
    return cols


def _quantiles(x: np.ndarray) -> dict:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if not x.size:
        return {"n": 0}
    qs = np.quantile(x, [0.05, 0.25, 0.5, 0.75, 0.95])
    return {
        "n": int(x.size),
        "mean": float(x.mean()),
        "min": float(x.min()),
        **{
            f"q{int(p * 100):02d}": float(v)
            for p, v in zip((0.05, 0.25, 0.5, 0.75, 0.95), qs, strict=True)
        },
        "max": float(x.max()),
    }


def aggregate(table: dict[str, np.ndarray], spec: SweepSpec) -> dict:
    """Statistics of a finished sweep's table."""
    n = table["run"].size
    reason = table["stopped_reason"]
    return {
        "runs": int(n),
        "success_rule": SUCCESS_RULE,
        "success_rate": float(table["success"].mean()) if n else None,
        "counts": {
            "success": int(table["success"].sum()),
            "settled": int(table["settled"].sum()),
            "not_nan_free": int((~table["nan_free"]).sum()),
            "stopped": int(sum(r != "completed" for r in reason)),
        },
        "settle_length_m": _quantiles(table["settle_length"][table["settled"]]),
        "kappa_hat_error_per_m": _quantiles(table["kappa_hat_error"]),
        "abs_kappa_hat_error_per_m": _quantiles(np.abs(table["kappa_hat_error"])),
        "final_abs_x_m": _quantiles(table["final_abs_x"]),
        "varied": [v.text for v in spec.varies],
        "scenario": spec.scenario_path,
        "set": spec.overrides,
    }


def _markdown(agg: dict) -> str:
    c = agg["counts"]
    lines = [
        f"# Sweep of {agg['scenario']}",
        "",
        f"Varied: {', '.join(agg['varied']) or 'nothing'}; overrides: "
        f"{', '.join(agg['set']) or 'none'}.",
        "",
        f"- runs: {agg['runs']}",
        f"- success rate: {agg['success_rate']:.4f} ({c['success']} runs); success = "
        f"{agg['success_rule']}",
        f"- settled: {c['settled']}, not NaN-free: {c['not_nan_free']}, stopped: {c['stopped']}",
        "",
        "| quantity | n | mean | q05 | q25 | median | q75 | q95 | max |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for label, key in (
        ("settle length (m), settled runs", "settle_length_m"),
        ("kappa_hat - kappa (1/m)", "kappa_hat_error_per_m"),
        ("abs(kappa_hat - kappa) (1/m)", "abs_kappa_hat_error_per_m"),
        ("final abs(x) (m)", "final_abs_x_m"),
    ):
        q = agg[key]
        if q["n"] == 0:
            lines.append(f"| {label} | 0 | | | | | | | |")
            continue
        vals = [q[k] for k in ("mean", "q05", "q25", "q50", "q75", "q95", "max")]
        lines.append(f"| {label} | {q['n']} | " + " | ".join(f"{v:.4g}" for v in vals) + " |")
    return "\n".join(lines) + "\n"


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def _save(plt, fig, path: Path, bottom: float = 0.17) -> Path:
    """A sweep plot to ``path`` (90 dpi), then closed. Fixed margins that fit the labels
    of these small figures: ``tight_layout`` drew each figure once more to measure them
    (~40 % of the plotting time)."""
    fig.subplots_adjust(left=0.15, right=0.96, bottom=bottom, top=0.9)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot(table: dict[str, np.ndarray], spec: SweepSpec, folder: Path) -> list[Path]:
    """Histograms of settle length, kappa_hat error, final |x|; settle length vs each key."""
    from .plots import pyplot

    plt = pyplot()

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for key, label in (
        ("settle_length", "settle length (m)"),
        ("kappa_hat_error", "final kappa_hat - kappa (1/m)"),
        ("final_abs_x", "final |x| (m)"),
    ):
        x = np.asarray(table[key], float)
        x = x[np.isfinite(x)]
        fig, ax = plt.subplots(figsize=(5, 3.5))
        nb = min(50, max(5, int(np.sqrt(x.size))))
        pos = x[x > 0]
        if key == "final_abs_x" and pos.size and pos.max() > 100 * pos.min():
            # log bins: with outliers a linear histogram is one bar
            ax.hist(pos, bins=np.geomspace(pos.min(), pos.max(), nb + 1))
            ax.set_xscale("log")
        elif x.size:
            ax.hist(x, bins=nb)
        ax.set_xlabel(label)
        ax.set_ylabel("runs")
        ax.set_title(f"{key}: {x.size} of {table['run'].size} runs finite")
        paths.append(_save(plt, fig, folder / f"hist_{key}.png"))
    if "kappa" in table and "final_kappa_hat" in table:  # the estimate against the truth
        k, kh = np.asarray(table["kappa"], float), np.asarray(table["final_kappa_hat"], float)
        fig, ax = plt.subplots(figsize=(5, 3.8))
        ax.plot(k, kh, ".", ms=3, label="runs")
        lim = [np.nanmin([k.min(), np.nanmin(kh)]), np.nanmax([k.max(), np.nanmax(kh)])]
        ax.plot(lim, lim, "k--", lw=0.8, label=r"$\hat\kappa = \kappa$")
        ax.set_xlabel(r"true $\kappa$ (1/m)")
        ax.set_ylabel(r"final $\hat\kappa$ (1/m)")
        ax.legend(fontsize=7)
        paths.append(_save(plt, fig, folder / "kappa_hat_vs_kappa.png"))
    settle = np.asarray(table["settle_length"], float)
    for v in spec.varies:
        col = table[v.key]
        if col.dtype == object:  # strings or lists: one position per distinct value
            labels = sorted(set(col.tolist()))
            xs = np.array([labels.index(c) for c in col], float)
        else:
            labels, xs = None, np.asarray(col, float)
        fig, ax = plt.subplots(figsize=(5, 3.5))
        ok = np.isfinite(settle)
        ax.plot(xs[ok], settle[ok], ".", ms=3, label="settled")
        if (~ok).any():
            top = np.nanmax(settle) if ok.any() else 1.0
            ax.plot(xs[~ok], np.full((~ok).sum(), top * 1.05), "x", ms=3, color="C3",
                    label="never settled")  # fmt: skip
            ax.legend(fontsize=7)
        if labels is not None:
            ax.set_xticks(range(len(labels)), labels, fontsize=7, rotation=20)
        unit = scn.field_spec(v.field).unit  # (v.key may carry an index: poles[1])
        ax.set_xlabel(f"{v.key} ({unit})" if unit else v.key)
        ax.set_ylabel("settle length (m)")
        paths.append(
            _save(
                plt,
                fig,
                folder / f"settle_vs_{_safe(v.key)}.png",
                bottom=0.17 if labels is None else 0.3,
            )
        )  # (rotated labels)
    return paths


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
        _plot_somewhere(table, spec, out / "plots", pool)
    return table, agg


def _plot_somewhere(table, spec: SweepSpec, folder: Path, pool) -> None:
    """:func:`plot` in a pool worker whose warm-up imported matplotlib (a forked one:
    see :func:`run_sweep`), while every chunk is done and the workers are idle: this
    process is spared matplotlib's import, ~0.35 s of a sweep's serial end. Here
    otherwise, or if the pool broke."""
    from concurrent.futures.process import BrokenProcessPool

    if pool is not None and pool.plots:
        try:
            pool.submit(plot, table, spec, folder.absolute()).result()
            return
        except BrokenProcessPool:
            pass
    plot(table, spec, folder)
