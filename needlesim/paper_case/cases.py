"""The paper's two cases: the bundled scenarios of its baseline and adaptive runs."""

from __future__ import annotations

from ..scenario import load_named as load

CASES = {"baseline": "paper_baseline", "adaptive": "paper_adaptive"}


def load_case(name: str, overrides: dict | None = None):
    """A paper case with Python-value overrides ({"observer.eps": 0.002, ...})."""
    return load(name, overrides or {})
