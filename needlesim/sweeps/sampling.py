"""Sampling a sweep: each run's values and seed, and its validated scenario.

Every number depends on (the base's seed, the run's index) only (see
:mod:`needlesim.sweeps`), so any chunk size, worker count or scheduler gives the same
table.
"""

from __future__ import annotations

import math

import numpy as np

from .. import scenario as scn
from ..errors import ScenarioError
from ..fields import shown as _shown
from .distributions import SWEEP, Vary
from .spec import SweepSpec


def run_seeds(seed: int, runs) -> np.ndarray:
    """Run i's seed: SeedSequence(seed, spawn_key=(1, i)), 63 bits (int64 >= 0)."""
    out = np.empty(len(runs), dtype=np.int64)
    for j, i in enumerate(runs):
        s = np.random.SeedSequence(seed, spawn_key=(1, int(i))).generate_state(1, np.uint64)[0]
        out[j] = int(s >> np.uint64(1))
    return out


def sample(varies: list[Vary], runs: int, seed: int) -> dict[str, list]:
    """The sampled value of every varied key for runs 0 .. runs-1 (see module doc)."""
    out: dict[str, list] = {}
    grids = [v for v in varies if v.dist == "grid"]
    if grids:
        shape = tuple(v.args[2] for v in grids)
        combo = np.unravel_index(np.arange(runs) % math.prod(shape), shape)
        for v, idx in zip(grids, combo, strict=True):
            values = np.linspace(float(v.args[0]), float(v.args[1]), v.args[2])
            out[v.key] = [float(x) for x in values[idx]]
    for j, v in enumerate(varies):
        if v.dist == "grid":
            continue
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0, j)))
        if v.dist == "uniform":
            out[v.key] = [float(x) for x in rng.uniform(v.args[0], v.args[1], runs)]
        elif v.dist == "normal":
            out[v.key] = [float(x) for x in rng.normal(v.args[0], v.args[1], runs)]
        else:
            idx = rng.integers(0, len(v.args), runs)
            out[v.key] = [v.args[int(k)] for k in idx]
    return {v.key: out[v.key] for v in varies}


def run_changes(spec: SweepSpec, values: dict[str, list], pos: int, seed: int) -> dict:
    """One run's fields that differ from the base: {dotted field: value} of its sampled
    values and its seed (list fields whole: an indexed vary sets one element)."""
    changes: dict = {"seed": int(seed)}
    for v in spec.varies:
        val = values[v.key][pos]
        if v.is_list_field:
            if v.index is not None:
                cur = list(changes.get(v.field, spec.base.get_field(v.field)))
                cur[v.index] = val
                val = cur
            elif not isinstance(val, list):
                val = [val] * 3
        changes[v.field] = val
    return changes


def build_scenarios(spec: SweepSpec, runs, values: dict[str, list] | None = None, keep=True):
    """Validated scenarios of the given run indices (values sampled if not given).

    keep=False only validates (returns an empty list): the driver's fail-fast check.
    """
    runs = list(runs)
    if values is None:
        values = {
            k: [vs[i] for i in runs] for k, vs in sample(spec.varies, spec.runs, spec.seed).items()
        }
    seeds = run_seeds(spec.seed, runs)
    out = []
    for pos, i in enumerate(runs):
        changes = run_changes(spec, values, pos, seeds[pos])
        try:  # the base is valid: only what the run changes is checked again
            s = scn.validate_changes(spec.base, list(changes.items()), spec.scenario_path)
            if keep:
                out.append(s)
        except ScenarioError as exc:
            inner = str(exc)
            if exc.file and inner.startswith(exc.file + ": "):
                inner = inner[len(exc.file) + 2 :]
            culprit = next((v.key for v in spec.varies if exc.field == v.field), None)
            shown = "{" + ", ".join(f"{v.key!r}: {_shown(values[v.key][pos])}"
                                    for v in spec.varies) + "}"  # fmt: skip
            raise ScenarioError(
                f"{culprit + ': ' if culprit else ''}run {i} with {shown}: {inner}",
                file=SWEEP,
                field="vary",
            ) from None
    return out, seeds
