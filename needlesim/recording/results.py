"""Read a results folder (``trajectory.csv`` or ``.npz``, + ``summary.json``) back.

Used by the viewer scripts to replay and overlay runs. The CSV has one header line with
the column names of :data:`needlesim.recording.REQUIRED_COLUMNS` (and optionally
``layer``, ``min_clearance``) and one row per control step.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from needlesim.errors import NeedlesimError
from needlesim.loop.result import read_trajectory, trajectory_path

from .style import REQUIRED_COLUMNS

SUMMARY = "summary.json"


def read_trajectory_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of a trajectory.csv or .npz (``step`` and ``layer`` as int64), validated."""
    cols = read_trajectory(path, required=tuple(REQUIRED_COLUMNS))
    for k in ("step", "layer"):
        if k in cols:
            cols[k] = cols[k].astype(np.int64)
    return cols


def read_results_dir(folder: str | Path) -> tuple[dict[str, np.ndarray], dict, list]:
    """(columns, summary dict (empty if no summary.json), events [(step, text)]); the
    trajectory from trajectory.csv, or trajectory.npz where there is no CSV."""
    folder = Path(folder)
    path = trajectory_path(folder, "csv")
    if not path.is_file() and trajectory_path(folder, "npz").is_file():
        path = trajectory_path(folder, "npz")
    cols = read_trajectory_csv(path)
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
