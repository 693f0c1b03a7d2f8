"""A sweep's per-run table (runs.csv) and its statistics (aggregates)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from .chunks import SUCCESS_RULE


class Table(dict):
    """runs.csv's columns, {name: array}: numbers as float, flags as bool, the run and
    seed as int; ``to_pandas()`` gives a pandas DataFrame of them."""

    def to_pandas(self):
        try:
            import pandas as pd
        except ImportError:
            from ..errors import NeedlesimError

            raise NeedlesimError(
                "pandas is not installed; allowed: the table's arrays "
                "themselves (a dict of numpy arrays)",
                field="to_pandas",
            ) from None
        return pd.DataFrame(dict(self))

    @property
    def n(self) -> int:
        """Its number of runs."""
        return int(self["run"].size) if "run" in self else 0


def read_table(path: Path) -> Table:
    """Read runs.csv (or a chunk) into columns: numbers as float, flags as bool."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    cols = Table()
    for j, name in enumerate(header):
        vals = [r[j] for r in body]
        if name in ("settled", "nan_free", "success", "plan_found"):
            cols[name] = np.array([v == "True" for v in vals], bool)
        elif name in ("run", "seed"):
            cols[name] = np.array([int(v) for v in vals], np.int64)
        else:
            try:
                cols[name] = np.array([float(v) for v in vals])
            except ValueError:
                cols[name] = np.array(vals, dtype=object)
    return cols


def _quantiles(x: np.ndarray) -> dict:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if not x.size:
        return {"n": 0}
    qs = np.quantile(x, [0.05, 0.25, 0.5, 0.75, 0.95])
    return {
        "n": int(x.size),
        "mean": float(x.mean()),
        "min": float(x.min()),
        **{
            f"q{int(p * 100):02d}": float(v)
            for p, v in zip((0.05, 0.25, 0.5, 0.75, 0.95), qs, strict=True)
        },
        "max": float(x.max()),
    }


def aggregate(table, spec) -> dict:
    """Statistics of a finished sweep's table."""
    n = table["run"].size
    reason = table["stopped_reason"]
    return {
        "runs": int(n),
        "success_rule": SUCCESS_RULE,
        "success_rate": float(table["success"].mean()) if n else None,
        "counts": {
            "success": int(table["success"].sum()),
            "settled": int(table["settled"].sum()),
            "not_nan_free": int((~table["nan_free"]).sum()),
            "stopped": int(sum(r != "completed" for r in reason)),
        },
        "settle_length_m": _quantiles(table["settle_length"][table["settled"]]),
        "kappa_hat_error_per_m": _quantiles(table["kappa_hat_error"]),
        "abs_kappa_hat_error_per_m": _quantiles(np.abs(table["kappa_hat_error"])),
        "final_abs_x_m": _quantiles(table["final_abs_x"]),
        "varied": [v.text for v in spec.varies],
        "scenario": spec.scenario_path,
        "set": spec.overrides,
    }


def _markdown(agg: dict) -> str:
    c = agg["counts"]
    lines = [
        f"# Sweep of {agg['scenario']}",
        "",
        f"Varied: {', '.join(agg['varied']) or 'nothing'}; overrides: "
        f"{', '.join(agg['set']) or 'none'}.",
        "",
        f"- runs: {agg['runs']}",
        f"- success rate: {agg['success_rate']:.4f} ({c['success']} runs); success = "
        f"{agg['success_rule']}",
        f"- settled: {c['settled']}, not NaN-free: {c['not_nan_free']}, stopped: {c['stopped']}",
        "",
        "| quantity | n | mean | q05 | q25 | median | q75 | q95 | max |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for label, key in (
        ("settle length (m), settled runs", "settle_length_m"),
        ("kappa_hat - kappa (1/m)", "kappa_hat_error_per_m"),
        ("abs(kappa_hat - kappa) (1/m)", "abs_kappa_hat_error_per_m"),
        ("final abs(x) (m)", "final_abs_x_m"),
    ):
        q = agg[key]
        if q["n"] == 0:
            lines.append(f"| {label} | 0 | | | | | | | |")
            continue
        vals = [q[k] for k in ("mean", "q05", "q25", "q50", "q75", "q95", "max")]
        lines.append(f"| {label} | {q['n']} | " + " | ".join(f"{v:.4g}" for v in vals) + " |")
    return "\n".join(lines) + "\n"
