"""``needlesim planar-random``: random planar scenarios, as TOML files."""

from __future__ import annotations

from pathlib import Path

from .._io import make_folder
from ..errors import NeedlesimError
from .common import load_scenario


def add_parser(sub) -> None:

    r = sub.add_parser("planar-random", help="random planar scenarios (TOML files)")
    r.add_argument("--seed", type=int, default=0, help="first seed")
    r.add_argument("--count", type=int, default=1, help="how many scenes")
    r.add_argument("--obstacles", type=int, default=6, help="obstacles per scene")
    r.add_argument("--out", default="out/planar_random", help="folder for the TOML files")
    r.set_defaults(func=command)


def command(args) -> int:
    from ..planning.defaults import EXECUTION_TOML
    from ..planning.random_scene import random_problem, to_toml

    out = make_folder(Path(args.out))
    for j in range(args.count):
        seed = args.seed + j
        name = f"random_{seed:04d}"
        try:
            problem = random_problem(seed, n_obstacles=args.obstacles)
        except ValueError as exc:  # no feasible scene with these settings
            raise NeedlesimError(f"{exc}; allowed: fewer obstacles or another seed",
                                 field="--obstacles") from None  # fmt: skip
        text = to_toml(problem, name, seed=seed)
        path = out / f"{name}.toml"
        path.write_text(text.rstrip() + "\n\n" + EXECUTION_TOML)
        scenario_check = load_scenario(str(path), None)  # it loads (one-line error otherwise)
        print(f"{path}: {len(scenario_check['planar']['obstacles'])} obstacles")
    return 0
