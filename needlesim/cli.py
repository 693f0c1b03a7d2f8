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

from . import __version__, api, runner  # noqa: E402
from .errors import NeedlesimError  # noqa: E402


def _warn(message: str) -> None:
    print(f"needlesim: warning: {message}", file=sys.stderr)


def _default_out(path: str) -> Path:
    return Path("out") / Path(path).stem


def _fmt(value, unit: str = "", none: str = "n/a") -> str:
    """A summary number for people: 4 significant digits, ``none`` for null (NaN)."""
    return none if value is None else f"{value:.4g}{unit}"


def cmd_run(args) -> int:
    out = Path(args.out) if args.out else _default_out(args.scenario)
    sinks = None if args.no_recording else args
    scen = _load(args.scenario, args.set)
    summary = runner.run(scen, out, sinks=sinks, warn=_warn).summary.to_dict()
    print(
        f"{out}: {summary['stopped_reason']} at l = {_fmt(summary['final_l'], ' m')}, "
        f"settled {_fmt(summary['settle_length'], ' m', 'never')}, "
        f"final kappa_hat {_fmt(summary['final_kappa_hat'], ' 1/m')}"
    )
    if summary["stopped_reason"] == "interrupted":
        print(f"needlesim: interrupted; the rows computed so far are in {out}", file=sys.stderr)
        return 130
    return 0


def _load(name: str, sets: list[str] | None):
    """A scenario from the command line: --set values are read as TOML."""
    from . import scenario

    path = scenario.resolve(name)
    if not path.exists():
        api.load(name)  # the one-line error that names the bundled scenarios
    return scenario.load(path, sets or [])


def cmd_list(args) -> int:
    for name, description in api.list_scenarios().items():
        print(f"{name:28s} {description}")
    return 0


# ---- paper (needlesim.paper) ------------------------------------------------
def cmd_paper(args) -> int:
    from . import paper

    out = runner.prepare_out(Path(args.out))
    runs, summaries = {}, {}
    for key, name in paper.CASES.items():
        result = runner.run(api.load(name), out / key, sinks=args, warn=_warn)
        runs[key], summaries[key] = result, result.summary.to_dict()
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

    from . import montecarlo as sweep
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
    parser.add_argument("--version", action="version", version=f"needlesim {__version__}")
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
