"""``needlesim compare``: planners executed in 3D under the scenarios' uncertainty."""

from __future__ import annotations

from pathlib import Path

from .. import api
from .common import Progress, load_scenario, pool_args, set_arg


def add_parser(sub) -> None:
    c = sub.add_parser("compare", help="planners executed in 3D under the scenarios' uncertainty")
    c.add_argument("scenarios", nargs="+", help="planar scenarios")
    c.add_argument("--planners", default="rrt,smr", help="comma-separated: rrt, smr, ompl")
    c.add_argument("--runs", type=int, default=20, help="runs per scenario and planner")
    set_arg(c)
    pool_args(c)
    c.add_argument("--out", help="results folder (default: out/compare)")
    c.set_defaults(func=command)


def command(args) -> int:
    from ..planning import compare

    planners = [p.strip() for p in args.planners.split(",") if p.strip()]
    out = Path(args.out) if args.out else Path("out") / "compare"  # made once all is valid
    scens = [load_scenario(name, args.set) for name in args.scenarios]
    total = args.runs * len(planners) * len(scens)
    bar = Progress(total)
    try:
        res = api.compare(scens, planners, args.runs, out, workers=args.workers,
                          scheduler=args.scheduler, progress=bar.update)  # fmt: skip
    finally:
        bar.close()
    print(compare.markdown(res["table"]))
    print(f"{out}: runs.csv, table.md, table.csv, plots/, recordings/")
    return 0
