"""Bounds shared by several of the schema's fields, and why."""

from __future__ import annotations

import math

PI_2 = math.pi / 2
# Control steps per run at most: 5e6 rows of ~20 float columns are ~0.8 GB.
MAX_STEPS = 5_000_000

# Reasons shared by several bounds.
_WHY_KAPPA = "100 1/m (a 1 cm radius): beyond what needles achieve in tissue (about 0.5-50 1/m)"
_WHY_LENGTH = "10 m: the largest insertion.length"
_WHY_TISSUE = "10 cm: beyond any tissue volume's size"
_WHY_SPIN = "1e6 rad/m: 160 turns per mm"
