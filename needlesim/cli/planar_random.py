"""``needlesim planar-random``: random planar scenarios, as TOML files."""

from __future__ import annotations

from .. import api


def add_parser(sub) -> None:
    r = sub.add_parser("planar-random", help="random planar scenarios (TOML files)")
    r.add_argument("--seed", type=int, default=0, help="first seed")
    r.add_argument("--count", type=int, default=1, help="how many scenes")
    r.add_argument("--obstacles", type=int, default=6, help="obstacles per scene")
    r.add_argument("--out", default="out/planar_random", help="folder for the TOML files")
    r.set_defaults(func=command)


def command(args) -> int:
    for path in api.planar_random(args.out, args.seed, args.count, args.obstacles):
        print(f"{path}: {args.obstacles} obstacles")  # (each scene has exactly that many)
    return 0
