"""The columns of a run's trajectory: names, units and meaning, declared once.

Every driver writes its rows in this order, trajectory.csv has this header, the
recording reads these names and the tests refer to them by name.
"""

from __future__ import annotations

# (name, unit, meaning)
CORE = (
    ("step", "", "control step index k"),
    ("l", "m", "insertion length at the row"),
    ("x", "m", "tip x: distance to the plane x = 0"),
    ("y", "m", "tip y"),
    ("z", "m", "tip z (depth)"),
    ("alpha", "rad", "Euler alpha of R = Rx(alpha) Ry(beta) Rz(gamma)"),
    ("beta", "rad", "Euler beta (pitch out of the plane)"),
    ("gamma", "rad", "Euler gamma (bevel roll)"),
    ("u", "rad/m", "spin input: spin rate over insertion speed"),
    ("kappa", "1/m", "true curvature at the tip"),
    ("kappa_hat", "1/m", "curvature the controller uses (its nominal value for the baseline)"),
    ("x_hat", "m", "estimated x"),
    ("beta_hat", "rad", "estimated beta"),
    ("gamma_hat", "rad", "estimated gamma"),
    ("w_hat_1", "m", "high-gain observer state w1 (NaN without it)"),
    ("w_hat_2", "", "high-gain observer state w2"),
    ("w_hat_3", "1/m", "high-gain observer state w3"),
    ("zeta_1", "m", "adaptive controller's auxiliary state (NaN for other controllers)"),
    ("zeta_2", "", "auxiliary state zeta_2"),
    ("zeta_3", "1/m", "auxiliary state zeta_3"),
)
#: Columns an environment with a scene adds.
SCENE = (
    ("layer", "", "index of the tissue layer holding the tip, -1 outside tissue"),
    ("min_clearance", "m", "distance from the tip to the nearest obstacle surface"),
)

COLUMNS: tuple[str, ...] = tuple(c[0] for c in CORE)
SCENE_COLUMNS: tuple[str, ...] = tuple(c[0] for c in SCENE)
UNITS: dict[str, str] = {c[0]: c[1] for c in CORE + SCENE}
DOCS: dict[str, str] = {c[0]: c[2] for c in CORE + SCENE}
#: Columns written as integers in trajectory.csv.
INTEGER_COLUMNS = ("step", "layer")

INDEX = {name: j for j, name in enumerate(COLUMNS)}
#: The columns of the parts' own states (an estimator's or a controller's, recorded by
#: the part that has them, NaN otherwise).
PART_STATE: tuple[str, ...] = COLUMNS[COLUMNS.index("w_hat_1") :]
