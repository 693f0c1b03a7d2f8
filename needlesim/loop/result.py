"""What a run returns: named columns with units, one Summary, events and frames."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from .._io import atomic_open, check_folder_arg, write_atomic
from ..errors import NeedlesimError
from .columns import DOCS, INTEGER_COLUMNS, UNITS

if TYPE_CHECKING:
    from ..scenario import Scenario

STATE_KEYS = ("x", "beta", "gamma")
SETTLE_RULE = (
    "first l (m) after which |x| <= summary.settle_x_tol and |beta|, |gamma| <= "
    "summary.settle_angle_tol hold to the end of the run, over at least "
    "summary.settle_hold; null if never"
)


def _num(v) -> float | None:
    """JSON-safe float: NaN and inf become None (they mean 'never' / 'not defined')."""
    v = float(v)
    return v if math.isfinite(v) else None


@dataclass(frozen=True)
class Event:
    """Something that happened at a control step (it stops the run)."""

    step: int
    l: float  # m
    event: str  # "left_tissue", "hit_obstacle:<name>", "target_reached", ...


class States(NamedTuple):
    """|x| (m), |beta| (rad), |gamma| (rad) of a summary: a tuple with names, as
    summary.json's dicts have them."""

    x: float
    beta: float
    gamma: float


@dataclass(frozen=True)
class Summary:
    """One run's summary. The same fields whatever the driver; NaN where undefined.

    settle_length : m, first l after which the settle test holds to the end (NaN: never).
    max_abs, final_abs, rms : (|x| m, |beta| rad, |gamma| rad), maximum, at the last
        row, and root mean square over the rows; gamma is measured from the bevel the
        controller holds (gamma - pi when flipped).
    final_kappa_hat : 1/m, the curvature the controller used on the last row.
    final_kappa_hat_std : 1/m, the estimator's own standard deviation of it (the EKF's; NaN
        for an estimator with none).
    saturated_length : m run with |u| = u_max.
    nan_free : the state stayed finite.
    stopped_reason : "completed", an event, "non_finite" or "interrupted".
    final_l : m, insertion length of the last row.
    target_error : m, the tip's closest approach to the scene's target (NaN without
        a target).
    min_clearance : m, smallest tip-to-obstacle distance over the run (inf without
        obstacles, NaN without a scene).
    """

    settle_length: float
    max_abs: States
    final_abs: States
    rms: States
    final_kappa_hat: float
    final_kappa_hat_std: float
    saturated_length: float
    nan_free: bool
    stopped_reason: str
    final_l: float
    target_error: float
    min_clearance: float
    events: tuple[Event, ...] = ()

    @property
    def settled(self) -> bool:
        return not math.isnan(self.settle_length)

    def to_dict(self) -> dict:
        """summary.json's fields (None for NaN or inf)."""
        return {
            "settle_length": _num(self.settle_length),
            "settle_rule": SETTLE_RULE,
            "max_abs": dict(zip(STATE_KEYS, map(_num, self.max_abs), strict=True)),
            "final_abs": dict(zip(STATE_KEYS, map(_num, self.final_abs), strict=True)),
            "rms": dict(zip(STATE_KEYS, map(_num, self.rms), strict=True)),
            "final_kappa_hat": _num(self.final_kappa_hat),
            "final_kappa_hat_std": _num(self.final_kappa_hat_std),
            "saturated_length": _num(self.saturated_length),
            "nan_free": bool(self.nan_free),
            "stopped_reason": self.stopped_reason,
            "final_l": _num(self.final_l),
            "target_error": _num(self.target_error),
            "min_clearance": _num(self.min_clearance),
            "events": [asdict(e) for e in self.events],
        }


@dataclass
class Result:
    """One run: its scenario, trajectory columns (SI units, see :attr:`units`) and summary.

    ``columns`` is None when the run was simulated without keeping its trajectory
    (a large sweep keeps only summaries); otherwise its arrays are views of the rows
    the driver filled for the whole batch (no copy: each run has its own rows, but
    keeping one Result keeps the batch's recorded rows in memory; copy a column to
    keep it alone). ``frames`` holds the imaging frames kept (step, camera, image,
    detected pixel).
    """

    scenario: Scenario
    summary: Summary
    columns: dict[str, np.ndarray] | None = None
    frames: list = field(default_factory=list)
    path: np.ndarray | None = None  # (M, 3) inserted tip path of a scene run, m
    #: planar runs: each plan followed (:class:`needlesim.planning.plan.PlanAt`: l, plan)
    plans: list = field(default_factory=list)
    #: planar runs: every planning attempt (:class:`needlesim.planning.plan.PlanAttempt`:
    #: l, found, reason, planning_time_s)
    plan_attempts: list = field(default_factory=list)
    #: planar runs: the problem planned in (:class:`needlesim.planning.PlanarProblem`)
    planar_problem: object | None = None

    @property
    def units(self) -> dict[str, str]:
        """Unit of each column ('' for dimensionless or an index)."""
        return {k: UNITS.get(k, "") for k in (self.columns or {})}

    @property
    def docs(self) -> dict[str, str]:
        return {k: DOCS.get(k, "") for k in (self.columns or {})}

    def __getitem__(self, name: str) -> np.ndarray:
        if self.columns is None:
            raise KeyError(f"{name}: this run kept no trajectory (record=False)")
        return self.columns[name]

    def to_pandas(self):
        """The trajectory as a pandas DataFrame (pandas is optional: pip install pandas)."""
        try:
            import pandas as pd
        except ImportError:  # pragma: no cover - depends on the environment
            raise ImportError("Result.to_pandas needs pandas: pip install pandas") from None
        self["l"]  # a run without a trajectory raises here
        df = pd.DataFrame({k: np.asarray(v) for k, v in self.columns.items()})
        df.attrs["units"] = self.units
        return df

    def plot(self, path: str | Path | None = None):
        """The standard figure: x, beta, gamma (estimates dashed), u, and kappa with
        kappa_hat against l. Returns the matplotlib Figure; saved to ``path`` if given."""
        from ..plots import run_figure

        return run_figure(self, path)

    def save(self, out_dir: str | Path, trajectory_format: str = "csv") -> dict:
        """Write what ``needlesim run`` writes: the trajectory (``trajectory.csv``, or
        with ``trajectory_format="npz"`` ``trajectory.npz``: the same columns as numpy
        arrays, ~20x faster to write), summary.json and the kept imaging frames
        (frames/*.png). Returns summary.json's content."""
        check_folder_arg("Result.save()", out_dir, "out_dir")
        path = trajectory_path(out_dir, trajectory_format)
        out = path.parent
        out.mkdir(parents=True, exist_ok=True)
        # summary.json last: an earlier run's goes first, so a folder without one is a
        # run that did not finish writing (every file appears whole or not at all); an
        # earlier run's trajectory in the other format must not stand beside this one
        (out / "summary.json").unlink(missing_ok=True)
        for other in TRAJECTORY_FORMATS:
            if other != trajectory_format:
                trajectory_path(out, other).unlink(missing_ok=True)
        if self.columns is not None:
            write_trajectory(path, self.columns)
        data = self.summary.to_dict()
        data["scenario"] = self.scenario.to_dict()
        write_atomic(out / "summary.json", json.dumps(data, indent=2) + "\n")
        for step, name, img, uv in self.frames:
            from ..imaging import write_frames  # (MuJoCo comes with it: frames only)

            write_frames(out / "frames", [(name, img, uv)], step)
        return data


#: The trajectory's file formats: ``csv`` (a header line, one row per control step,
#: every float to 17 significant digits) and ``npz`` (numpy's uncompressed archive of one
#: array per column, ``step`` and ``layer`` int64, the others float64: the same values,
#: bit for bit, written ~20x faster; ``numpy.load`` reads it).
TRAJECTORY_FORMATS = ("csv", "npz")


def trajectory_path(out_dir: str | Path, trajectory_format: str = "csv") -> Path:
    """``out_dir/trajectory.<format>``; an unknown format is a one-line error."""
    if trajectory_format not in TRAJECTORY_FORMATS:
        raise NeedlesimError(
            f"got {trajectory_format!r}; allowed: {', '.join(TRAJECTORY_FORMATS)}",
            file="trajectory_format",
        )
    return Path(out_dir) / f"trajectory.{trajectory_format}"


def write_trajectory(path: Path, columns: dict[str, np.ndarray]) -> None:
    """The columns to ``path``, atomically: a .npz archive if its name ends so, else CSV
    with a header line and one row per control step; full precision either way."""
    path = Path(path)
    if path.suffix == ".npz":
        arrays = {
            n: np.asarray(v, np.int64 if n in INTEGER_COLUMNS else float)
            for n, v in columns.items()
        }
        with atomic_open(path, "wb") as fh:
            np.savez(fh, **arrays)  # type: ignore[arg-type]  # (numpy's stub: a bool allow_pickle)
        return
    names = list(columns)
    data = np.column_stack([np.asarray(columns[n], float) for n in names])
    fmt = ["%d" if n in INTEGER_COLUMNS else "%.17g" for n in names]
    with atomic_open(path) as fh:
        fh.write(",".join(names) + "\n")
        if len(data):
            np.savetxt(fh, data, delimiter=",", fmt=fmt)


def read_trajectory(path, required: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Read a trajectory.csv (or .npz) back into {column: float array}.

    ``required``: columns that must be in the header. A missing file, a missing column
    or a cell that is not a number is a one-line :class:`NeedlesimError`.
    """
    path = Path(path)
    if not path.is_file():
        raise NeedlesimError(
            "no such file; allowed: a results folder's trajectory.csv or trajectory.npz",
            file=str(path),
        )
    if path.suffix == ".npz":
        return _read_npz(path, required)
    with open(path) as fh:
        names = [h.strip() for h in fh.readline().strip().split(",")]
    _require(names, required, path, "header", "a header with")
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


def _require(names, required: tuple[str, ...], path: Path, field: str, allowed: str) -> None:
    """A one-line error naming the ``required`` columns missing from ``names``."""
    missing = [k for k in required if k not in names]
    if missing:
        raise NeedlesimError(
            f"missing columns {missing}; allowed: {allowed} {', '.join(required)}",
            file=str(path),
            field=field,
        )


def _read_npz(path: Path, required: tuple[str, ...]) -> dict[str, np.ndarray]:
    """A trajectory.npz as {column: float array} (as the CSV reader gives), validated."""
    import zipfile

    allowed = "allowed: a trajectory.npz written by needlesim (one 1-D array per column)"
    try:
        with np.load(path, allow_pickle=False) as z:
            cols = {n: z[n] for n in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise NeedlesimError(f"not a numpy archive ({exc}); {allowed}", file=str(path)) from None
    _require(cols, required, path, "columns", "arrays named")
    shapes = {v.shape for v in cols.values()}
    if any(v.ndim != 1 or v.dtype.kind not in "iuf" for v in cols.values()) or len(shapes) > 1:
        raise NeedlesimError(f"columns of other shapes or types; {allowed}", file=str(path))
    return {n: np.asarray(v, float) for n, v in cols.items()}
