"""``needlesim sweep``: a Monte Carlo sweep, many runs with sampled fields."""

from __future__ import annotations

import sys
from pathlib import Path

from .. import api
from .common import Progress, pool_args, set_arg

#: How `needlesim sweep --workers N` starts its workers when the command line is the
#: whole process. It has no thread but OpenBLAS's when they start (OpenBLAS stops its
#: threads around a fork; the progress bar comes later), so on Linux they are forked:
#: ready at once, where a spawned worker spends ~0.3 s importing. An in-process
#: ``main([...])`` and a library call spawn (run_sweep's default): their process may
#: have threads that a fork would copy in a bad state.
SWEEP_START_METHOD = "fork" if sys.platform == "linux" else "spawn"


def add_parser(sub) -> None:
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
    set_arg(p)
    pool_args(p)
    p.add_argument("--out", help="results folder (default: out/<scenario>_sweep)")
    p.add_argument("--chunk-size", type=int, default=200, help="runs per chunk file")
    p.add_argument("--max-chunks", type=int, help="stop after this many new chunks (resume later)")
    p.add_argument(
        "--record", metavar="RUNS", help="write the full trajectories of these runs, e.g. 0,17"
    )
    p.add_argument(
        "--no-plots", action="store_true", help="write the tables only, no plots/ (~1 s less)"
    )
    p.set_defaults(func=command)


def command(args) -> int:
    from ..errors import ScenarioError

    record = []
    for part in (args.record or "").split(","):
        if part.strip():
            try:
                record.append(int(part))
            except ValueError:
                raise ScenarioError(
                    f"got {part.strip()!r}; allowed: comma-separated run indices", file="--record"
                ) from None
    out = Path(args.out) if args.out else Path("out") / f"{Path(args.scenario).stem}_sweep"
    bars: list[Progress] = []

    def start(total, done):
        bars.append(Progress(total, done))

    def close():
        for b in bars:
            b.close()

    try:
        res = api.sweep(
            args.scenario, args.vary or [], args.runs, workers=args.workers, out=out,
            chunk_size=args.chunk_size, scheduler=args.scheduler, plots=not args.no_plots,
            start_method=SWEEP_START_METHOD if getattr(args, "whole_process", False) else "spawn",
            sets=args.set or [], record=record, max_chunks=args.max_chunks,
            progress=lambda k: bars[0].update(k), on_start=start,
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
