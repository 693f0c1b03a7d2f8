"""What determines a sweep's numbers: its base, its varied fields, its run count."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from .. import scenario as scn
from ..errors import ScenarioError
from .distributions import SWEEP, Vary, _err, parse_vary, vary

#: Runs per sweep at most: its sampled values and its result rows (about 0.4 kB a run)
#: are held in memory, 4 GB at this bound.
MAX_RUNS = 10_000_000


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
        varies = [_as_vary(t) for t in vary_texts]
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
                file=SWEEP,
                field="vary",
            )
        if runs is None and any(v.dist == "grid" for v in varies):
            runs = grid_size
        elif runs is None and varies:  # one sample of a distribution is no Monte Carlo
            raise ScenarioError(
                "not given; allowed: the number of runs, an integer >= 1 (only grids give "
                "their own count: their product's size)",
                file=SWEEP,
                field="runs",
            )
        elif runs is None:
            runs = 1  # nothing varied: the base scenario once
        if isinstance(runs, bool) or not isinstance(runs, int) or not 1 <= runs <= MAX_RUNS:
            raise ScenarioError(
                f"got {runs!r}; allowed: an integer in [1, {MAX_RUNS:,}] (a sweep's values "
                "and rows are held in memory)",
                file=SWEEP,
                field="runs",
            )
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
            raise ScenarioError(
                f"got {chunk_size!r}; allowed: an integer >= 1", file=SWEEP, field="chunk_size"
            )
        record = tuple(sorted(set(record)))
        bad = [
            r for r in record if isinstance(r, bool) or not isinstance(r, int) or not 0 <= r < runs
        ]
        if bad:
            raise ScenarioError(
                f"got run {bad[0]!r}; allowed: run indices 0 .. {runs - 1}",
                file=SWEEP,
                field="record",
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


def _as_vary(v) -> Vary:
    """A ``KEY=DIST`` text, a (key, distribution) pair or a :class:`Vary`."""
    if isinstance(v, Vary):
        return v
    if isinstance(v, tuple) and len(v) == 2:
        return vary(*v)
    if not isinstance(v, str):
        raise _err(repr(v), f"got {type(v).__name__}; allowed: 'KEY=DIST' or (key, distribution)")
    return parse_vary(v)
