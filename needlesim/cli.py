"""The ``needlesim`` command line. The only module that prints or exits."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

# Offscreen rendering on the CPU (Mesa EGL) unless the user chose another backend;
# this must happen before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from . import imaging, results, scenario, scene_loop, sim  # noqa: E402
from .errors import NeedlesimError


def run_scenario(path: str, overrides: list[str], out: Path, sinks=None, warn=None):
    """Load, run and write one scenario. Returns (scenario, result, summary).

    ``sinks``: parsed Rerun flags (see :func:`recording.add_sink_args`) to record the run
    (``OUT/run.rrd`` by default) and stream it live; None records nothing. ``warn`` is
    called with each viewer warning (a viewer that cannot be reached never stops a run).
    """
    warn = warn or (lambda _message: None)
    scen = scenario.load(scenario.resolve(path), overrides)
    prepare_out(Path(out))  # after the scenario is known good, before any work
    batch = sim.Batch.from_scenarios([scen])
    env = scene_loop.environment_for(scen, batch.n, batch.steps)
    rec = on_rows = None
    if sinks is not None:
        from . import recording

        imager = env.imager if env is not None else None
        cams = [c.name for c in imager.cameras] if imager is not None else []
        rec = recording.Recorder.from_args(
            sinks, out, camera_names=cams, recording_name=scen["name"]
        )
        for w in rec.warnings:
            warn(w)
        if env is not None:
            rec.log_scene(env.scene.model, env.scene.data)

        on_rows = _Throttled(rec.log_chunk)

    try:
        result = sim.simulate(batch, env, on_rows=on_rows, interrupt="stop")
        if on_rows is not None:
            on_rows.flush()  # every row before the frames and events that refer to them
        summary = results.write_run(out, result, scen)
        frames = env.frames if env is not None else []
        for step, name, img, uv in frames:
            imaging.write_frames(Path(out) / "frames", [(name, img, uv)], step)
        if rec is not None:
            rec.log_events(result.events[0])
            if frames:
                rec.log_frames(frames)
    finally:  # what was computed stays in the file, whatever stopped the run
        if rec is not None:
            try:
                on_rows.flush()
            finally:
                for w in rec.close():
                    warn(w)
    return scen, result, summary


class _Throttled:
    """Forward rows to the recorder at most every ``period`` s of wall time.

    A live viewer needs a few updates a second, not one per chunk of rows; every
    send costs a fixed few ms, which would dominate a run of a few ms (the kernel).
    """

    def __init__(self, log_chunk, period: float = 0.25):
        self.log_chunk, self.period = log_chunk, period
        self.pending: list[dict] = []
        self.last = time.monotonic()

    def __call__(self, start, stop, cols) -> None:
        self.pending.append({k: np.array(v) for k, v in cols.items()})
        if time.monotonic() - self.last >= self.period:
            self.flush()

    def flush(self) -> None:
        if self.pending:
            rows = {k: np.concatenate([p[k] for p in self.pending]) for k in self.pending[0]}
            self.log_chunk(rows)
            self.pending = []  # only once sent: a failed send can be flushed again
        self.last = time.monotonic()


def _warn(message: str) -> None:
    print(f"needlesim: warning: {message}", file=sys.stderr)


def _default_out(path: str) -> Path:
    return Path("out") / Path(path).stem


def _fmt(value, unit: str = "", none: str = "n/a") -> str:
    """A summary number for people: 4 significant digits, ``none`` for null (NaN)."""
    return none if value is None else f"{value:.4g}{unit}"


def prepare_out(out: Path) -> Path:
    """Create the results folder before any work, so a bad --out fails at once."""
    if out.exists() and not out.is_dir():
        raise NeedlesimError(
            "exists and is not a folder; allowed: a folder path", file=str(out), field="--out"
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise NeedlesimError(
            f"cannot be created ({exc.strerror}); allowed: a writable folder path",
            file=str(out),
            field="--out",
        ) from None
    return out


def cmd_run(args) -> int:
    out = Path(args.out) if args.out else _default_out(args.scenario)
    sinks = None if args.no_recording else args
    _, _, summary = run_scenario(args.scenario, args.set or [], out, sinks, _warn)
    print(
        f"{out}: {summary['stopped_reason']} at l = {_fmt(summary['final_l'], ' m')}, "
        f"settled {_fmt(summary['settle_length'], ' m', 'never')}, "
        f"final kappa_hat {_fmt(summary['final_kappa_hat'], ' 1/m')}"
    )
    if summary["stopped_reason"] == "interrupted":
        print(f"needlesim: interrupted; the rows computed so far are in {out}", file=sys.stderr)
        return 130
    return 0


def cmd_list(args) -> int:
    for path in sorted(scenario.bundled_dir().glob("*.toml")):
        try:
            s = scenario.load(path)
            print(f"{path.stem:28s} {s['description']}")
        except NeedlesimError as exc:
            print(f"{path.stem:28s} INVALID: {exc}")
    return 0


# ---- paper (needlesim.paper) ------------------------------------------------
def cmd_paper(args) -> int:
    from . import paper

    out = prepare_out(Path(args.out))
    runs, summaries = {}, {}
    for key, name in paper.CASES.items():
        scen, result, summary = run_scenario(name, [], out / key, args, _warn)
        runs[key], summaries[key] = (scen, result), summary
    paths = paper.write_outputs(out, runs, summaries, do_sweep=args.sweep)
    for key, s in summaries.items():
        x_mm = None if s["final_abs"]["x"] is None else s["final_abs"]["x"] * 1e3
        print(
            f"{out / key}: settled {_fmt(s['settle_length'], ' m', 'never')}, "
            f"final |x| {_fmt(x_mm, ' mm')}"
        )
    for p in paths.values():
        print(p)
    return 0


# ---- end paper --------------------------------------------------------------


def recording_args(parser: argparse.ArgumentParser) -> None:
    """Rerun's own script flags (--headless, --connect, --serve, --url, --save)."""
    from .recording import add_sink_args

    add_sink_args(parser)


# ---------------------------------------------------------------- sweep (batch)


def cmd_sweep(args) -> int:
    from tqdm import tqdm

    from . import sweep
    from .errors import ScenarioError

    record = []
    for part in (args.record or "").split(","):
        if part.strip():
            try:
                record.append(int(part))
            except ValueError:
                raise ScenarioError(
                    f"got {part.strip()!r}; allowed: comma-separated run indices", file="--record"
                ) from None
    spec = sweep.SweepSpec.build(
        args.scenario, args.set or [], args.vary or [], args.runs, args.chunk_size, record
    )
    out = Path(args.out) if args.out else Path("out") / f"{Path(args.scenario).stem}_sweep"
    bars = []

    def start(total, done):
        bars.append(tqdm(total=total, initial=done, unit="run", file=sys.stderr))

    def close():
        for b in bars:
            b.close()

    try:
        res = sweep.run_sweep(
            spec, out, args.workers, args.scheduler, progress=lambda k: bars[0].update(k),
            max_chunks=args.max_chunks, on_start=start,
        )  # fmt: skip
    except KeyboardInterrupt:
        close()
        print(
            f"needlesim: interrupted; finished chunks are kept in {out}; "
            "rerun the same command to resume",
            file=sys.stderr,
        )
        return 130
    finally:
        close()
    if not res.complete:
        print(
            f"{out}: {res.chunks_skipped + res.chunks_done} of {res.chunks_total} chunks done "
            "(chunk limit); rerun without --max-chunks to finish"
        )
        return 0
    agg = res.aggregates
    print(
        f"{out}: {agg['runs']} runs, success rate {agg['success_rate']:.3f}, "
        f"settled {agg['counts']['settled']}, not NaN-free {agg['counts']['not_nan_free']}, "
        f"stopped {agg['counts']['stopped']} ({res.chunks_skipped} chunks resumed)"
    )
    return 0


def _add_sweep_parser(sub) -> None:
    p = sub.add_parser("sweep", help="Monte Carlo sweep: many runs with sampled fields")
    p.add_argument("scenario", help="a scenario file, or the name of a bundled one")
    p.add_argument(
        "--vary",
        action="append",
        metavar="KEY=DIST",
        help="uniform(a,b), normal(m,s), grid(a,b,n) or choice(v,...) over a field, e.g. "
        "needle.kappa=uniform(4,8), controller.poles[0]=grid(-30,-20,5)",
    )
    p.add_argument("--runs", type=int, help="number of runs (default: the grid's size)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a field")
    p.add_argument("--workers", type=int, default=1, help="local processes (default 1)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler, tcp://HOST:PORT")
    p.add_argument("--out", help="results folder (default: out/<scenario>_sweep)")
    p.add_argument("--chunk-size", type=int, default=200, help="runs per chunk file")
    p.add_argument("--max-chunks", type=int, help="stop after this many new chunks (resume later)")
    p.add_argument(
        "--record", metavar="RUNS", help="write the full trajectories of these runs, e.g. 0,17"
    )
    p.set_defaults(func=cmd_sweep)


# ---------------------------------------------------------------- end sweep


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="needlesim", description="Image-guided bevel-tip needle steering in 3D."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p_run = sub.add_parser("run", help="run one scenario headless")
    p_run.add_argument("scenario", help="a scenario file, or the name of a bundled one")
    p_run.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a field, e.g. --set controller.adaptation_gain=0.1",
    )
    p_run.add_argument("--out", help="results folder (default: out/<scenario>)")
    p_run.add_argument(
        "--no-recording",
        action="store_true",
        help="write no Rerun recording (the CSV and JSON are the same)",
    )
    recording_args(p_run)
    p_run.set_defaults(func=cmd_run)

    p_list = sub.add_parser("list", help="list the bundled scenarios")
    p_list.set_defaults(func=cmd_list)

    # ---- paper (needlesim.paper) --------------------------------------------
    p_paper = sub.add_parser("paper", help="the paper's case: figures, table, analysis")
    p_paper.add_argument("--out", default="out/paper", help="results folder")
    p_paper.add_argument("--sweep", action="store_true", help="also write sweep.md (~1 min)")
    recording_args(p_paper)
    p_paper.set_defaults(func=cmd_paper)
    # ---- end paper ----------------------------------------------------------

    _add_sweep_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except NeedlesimError as exc:
        print(f"needlesim: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("needlesim: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
