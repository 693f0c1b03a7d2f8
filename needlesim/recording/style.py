"""What a recording looks like: the columns it needs, its series, colors and beads."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from needlesim.loop.columns import COLUMNS, SCENE_COLUMNS

#: The trajectory columns a recording needs (the core ones up to the estimates).
REQUIRED_COLUMNS = COLUMNS[: COLUMNS.index("gamma_hat") + 1]
OPTIONAL_COLUMNS = SCENE_COLUMNS

# (true column, estimate column or None, entity below plots/, plotted unit per SI unit)
_STATE_SERIES = (
    ("x", "x_hat", "states/x", 1e3),  # mm, as in the figures
    ("beta", "beta_hat", "states/beta", 1.0),
    ("gamma", "gamma_hat", "states/gamma", 1.0),
    ("kappa", "kappa_hat", "curvature", 1.0),
)  # the legend names are the column names
#: The clearance plot's unit per m (mm).
CLEARANCE_SCALE = 1e3

_TRUE_COLOR = (31, 119, 180)
_ESTIMATE_COLOR = (255, 127, 14)
_CONTROL_COLOR = (44, 160, 44)
_CLEARANCE_COLOR = (214, 39, 40)
_PATH_COLOR = (230, 230, 230)
#: Insertion length between the beads that draw the estimated path, m.
BEAD_SPACING = 0.002
_PATH_ESTIMATE_COLOR = (255, 160, 40)
_PLANNED_COLOR = (80, 200, 255)


def _lighter(rgb: tuple[int, int, int], amount: float = 0.5) -> tuple[int, int, int]:
    return tuple(int(round(c + (255 - c) * amount)) for c in rgb)


def _as_columns(columns: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    missing = [k for k in REQUIRED_COLUMNS if k not in columns]
    if missing:
        raise ValueError(f"columns: missing {missing}; required: {list(REQUIRED_COLUMNS)}")
    out = {k: np.asarray(v).reshape(-1) for k, v in columns.items()}
    n = out["step"].shape[0]
    bad = [k for k, v in out.items() if v.shape[0] != n]
    if bad:
        raise ValueError(f"columns: {bad} do not have the length of 'step' ({n})")
    return out
