"""Turning a run into files: trajectory.csv and summary.json (SI units)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .errors import NeedlesimError
from .scenario import Scenario
from .sim import RunResult

STATE_KEYS = ("x", "beta", "gamma")


def _num(v):
    """JSON-safe float: NaN and inf become null (they mean 'never' / 'not defined')."""
    v = float(v)
    return v if math.isfinite(v) else None


def summary_dict(result: RunResult, i: int, scenario: Scenario) -> dict:
    """The summary of run ``i`` as plain JSON-able data."""
    s = result.summary
    out = {
        "settle_length": _num(s["settle_length"][i]),
        "settle_rule": (
            "first l (m) after which |x| <= summary.settle_x_tol and |beta|, |gamma| <= "
            "summary.settle_angle_tol hold to the end of the run, over at least "
            "summary.settle_hold; null if never"
        ),
        "max_abs": dict(zip(STATE_KEYS, map(_num, s["max_abs"][i]), strict=True)),
        "final_abs": dict(zip(STATE_KEYS, map(_num, s["final_abs"][i]), strict=True)),
        "final_kappa_hat": _num(s["final_kappa_hat"][i]),
        "saturated_length": _num(s["saturated_length"][i]),
        "nan_free": bool(s["nan_free"][i]),
        "stopped_reason": result.stopped_reason[i],
        "final_l": _num(s["final_l"][i]),
        "events": [{"step": k, "l": l, "event": t} for k, l, t in result.events[i]]
        if result.events
        else [],
    }
    for key in ("target_error", "min_clearance", "final_kappa_hat_std"):
        if key in s:
            out[key] = _num(s[key][i])
    out["scenario"] = scenario.to_dict()
    return out


def write_trajectory(path: Path, columns: dict[str, np.ndarray]) -> None:
    """CSV with a header line and one row per control step; full float precision."""
    names = list(columns)
    data = np.column_stack([np.asarray(columns[n], float) for n in names])
    fmt = ["%d" if n in ("step", "layer") else "%.17g" for n in names]
    with open(path, "w") as fh:
        fh.write(",".join(names) + "\n")
        if len(data):
            np.savetxt(fh, data, delimiter=",", fmt=fmt)


def read_trajectory(path, required: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Read a trajectory.csv back into {column: float array}.

    ``required``: columns that must be in the header. A missing file, a missing column
    or a cell that is not a number is a one-line :class:`NeedlesimError`.
    """
    path = Path(path)
    if not path.is_file():
        raise NeedlesimError(
            "no such file; allowed: a results folder's trajectory.csv", file=str(path)
        )
    with open(path) as fh:
        names = [h.strip() for h in fh.readline().strip().split(",")]
    missing = [k for k in required if k not in names]
    if missing:
        raise NeedlesimError(
            f"missing columns {missing}; allowed: a header with {', '.join(required)}",
            file=str(path),
            field="header",
        )
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as exc:
        raise NeedlesimError(
            f"not a table of numbers ({exc}); allowed: one number per column",
            file=str(path),
            field="rows",
        ) from None
    if data.size == 0:
        data = np.zeros((0, len(names)))
    return {n: data[:, j] for j, n in enumerate(names)}


def write_run(out_dir: Path, result: RunResult, scenario: Scenario, i: int = 0) -> dict:
    """Write trajectory.csv and summary.json of run ``i``; returns the summary."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_trajectory(out_dir / "trajectory.csv", result.run_columns(i))
    summary = summary_dict(result, i, scenario)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
