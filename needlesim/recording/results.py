"""Read a results folder (``trajectory.csv`` + ``summary.json``) back into columns.

Used by the viewer scripts to replay and overlay runs. The CSV has one header line with
the column names of :data:`needlesim.recording.REQUIRED_COLUMNS` (and optionally
``layer``, ``min_clearance``) and one row per control step.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from needlesim.errors import NeedlesimError

from .recorder import REQUIRED_COLUMNS

TRAJECTORY = "trajectory.csv"
SUMMARY = "summary.json"


def read_trajectory_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of a trajectory.csv as float arrays (``step`` and ``layer`` as int64)."""
    path = Path(path)
    if not path.is_file():
        raise NeedlesimError(
            "no such file; allowed: a results folder's trajectory.csv", file=str(path)
        )
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        header = [h.strip() for h in next(reader, [])]
        rows = [r for r in reader if r]
    missing = [k for k in REQUIRED_COLUMNS if k not in header]
    if missing:
        raise NeedlesimError(
            f"missing columns {missing}; allowed: a header with {', '.join(REQUIRED_COLUMNS)}",
            file=str(path),
            field="header",
        )
    try:
        data = np.array(rows, dtype=float).reshape(len(rows), len(header))
    except ValueError as exc:
        raise NeedlesimError(
            f"not a table of numbers ({exc}); allowed: one number per column",
            file=str(path),
            field="rows",
        ) from exc
    cols = {name: data[:, i] for i, name in enumerate(header)}
    for k in ("step", "layer"):
        if k in cols:
            cols[k] = cols[k].astype(np.int64)
    return cols


def read_results_dir(folder: str | Path) -> tuple[dict[str, np.ndarray], dict, list]:
    """(columns, summary dict (empty if no summary.json), events [(step, text)])."""
    folder = Path(folder)
    cols = read_trajectory_csv(folder / TRAJECTORY)
    summary: dict = {}
    spath = folder / SUMMARY
    if spath.is_file():
        try:
            summary = json.loads(spath.read_text())
        except json.JSONDecodeError as exc:
            raise NeedlesimError(
                f"not JSON ({exc.msg}); allowed: a JSON object", file=str(spath)
            ) from exc
    events = []
    for ev in summary.get("events", []) if isinstance(summary, dict) else []:
        if isinstance(ev, dict):
            # The core writes {"step", "l", "event"}; "text" is accepted too.
            events.append((int(ev["step"]), str(ev.get("event", ev.get("text", "")))))
        else:
            events.append((int(ev[0]), str(ev[-1])))  # (step, text) or (step, l, text)
    return cols, summary, events
