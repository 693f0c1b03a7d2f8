"""Where the bundled scenarios and models are: package data, or the source checkout."""

from __future__ import annotations

from pathlib import Path

_HERE = Path(__file__).resolve().parent


def data_dir(name: str) -> Path:
    """``needlesim/<name>`` in an installed wheel (pyproject maps ``scenarios/`` and
    ``models/`` into the package), else ``<checkout>/<name>`` (editable install)."""
    for cand in (_HERE / name, _HERE.parent / name):
        if cand.is_dir():
            return cand
    return _HERE / name
