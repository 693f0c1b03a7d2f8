"""``needlesim paper``: the paper's case, its figures, table and analysis."""

from __future__ import annotations

from pathlib import Path

from .. import api
from .common import fmt, recording_args, warn


def add_parser(sub) -> None:
    p = sub.add_parser("paper", help="the paper's case: figures, table, analysis")
    p.add_argument("--out", default="out/paper", help="results folder")
    p.add_argument("--sweep", action="store_true", help="also write sweep.md (~1 min)")
    recording_args(p)
    p.set_defaults(func=command)


def command(args) -> int:
    out = Path(args.out)
    res = api.paper(out, sweep=args.sweep, sinks=args, warn=warn)
    summaries, paths = res["summaries"], res["paths"]
    for key, s in summaries.items():
        x_mm = None if s["final_abs"]["x"] is None else s["final_abs"]["x"] * 1e3
        print(
            f"{out / key}: settled {fmt(s['settle_length'], ' m', 'never')}, "
            f"final |x| {fmt(x_mm, ' mm')}"
        )
    for p in paths.values():
        print(p)
    return 0
