"""What the commands share: warnings and numbers for people, scenarios from flags, progress."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .. import api


def warn(message: str) -> None:
    print(f"needlesim: warning: {message}", file=sys.stderr)


def default_out(path: str) -> Path:
    return Path("out") / Path(path).stem


def fmt(value, unit: str = "", none: str = "n/a") -> str:
    """A summary number for people: 4 significant digits at a resolution of 1e-6 of its
    unit (a target error of 3.1e-14 mm, rounding, reads 0 mm); ``none`` for null (NaN)."""
    return none if value is None else f"{round(value, 6) + 0.0:.4g}{unit}"


def load_scenario(name: str, sets: list[str] | None):
    """A scenario from the command line: --set values are read as TOML."""
    from .. import scenario

    path = scenario.resolve(name)
    if not path.exists():
        api.load(name)  # the one-line error that names the bundled scenarios
    return scenario.load(path, sets or [])


def set_arg(parser: argparse.ArgumentParser, example: str = "") -> None:
    """--set KEY=VALUE, repeatable: a scenario field overridden (its value read as TOML)."""
    parser.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a field" + (f", e.g. --set {example}" if example else ""),
    )


def pool_args(parser: argparse.ArgumentParser) -> None:
    """--workers and --scheduler: where a sweep's chunks run."""
    parser.add_argument(
        "--workers", type=int, default=1, help="local processes, this one included (default 1)"
    )
    parser.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler, tcp://HOST:PORT")


def recording_args(parser: argparse.ArgumentParser) -> None:
    """Rerun's own script flags (--headless, --connect, --serve, --url, --save)."""
    from ..sink_args import add_sink_args

    add_sink_args(parser)


class Progress:
    """Items done out of a total, on stderr: a tqdm bar on a terminal, closed as the last
    item lands (a sweep's tables and plots come after); in a log (stderr not a terminal)
    a plain line every LOG_EVERY_S seconds and one at the end, instead of a bar whose
    carriage returns a log keeps (its final line twice).

    ``quiet_s``: for a run's steps: nothing shows (bar or line) until this many seconds
    have passed, and a log's lines come every LOG_EVERY_S after that, so a run of a few
    ms says nothing and a long one tells early that it is under way.
    """

    LOG_EVERY_S = 30.0

    def __init__(self, total: int, done: int = 0, unit: str = "run", quiet_s: float = 0.0):
        import time

        self.total, self.n, self.unit, self._clock = total, done, unit, time.monotonic
        self._quiet_until = self._clock() + quiet_s
        self._last = self._clock() + (quiet_s - self.LOG_EVERY_S if quiet_s else 0.0)
        self._bar = None
        if sys.stderr.isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=done, unit=unit, file=sys.stderr,
                             delay=quiet_s)  # fmt: skip

    def update(self, k: int) -> None:
        self.n += k
        if self._bar is not None:
            self._bar.update(k)
            if self.n >= self.total:
                self.close()
            return
        now = self._clock()
        due = self.n >= self.total or now - self._last >= self.LOG_EVERY_S
        if due and now >= self._quiet_until:
            self._last = now
            print(f"needlesim: {self.n} of {self.total} {self.unit}s done", file=sys.stderr)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
