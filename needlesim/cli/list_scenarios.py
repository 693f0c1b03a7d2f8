"""``needlesim list``: the bundled scenarios."""

from __future__ import annotations

from .. import api


def add_parser(sub) -> None:
    p = sub.add_parser("list", help="list the bundled scenarios")
    p.set_defaults(func=command)


def command(args) -> int:
    for name, description in api.list_scenarios().items():
        print(f"{name:28s} {description}")
    return 0
