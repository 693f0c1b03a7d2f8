"""Scenario files: reading TOML, the bundled scenarios by name, and loading."""

from __future__ import annotations

import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..errors import ScenarioError
from .document import Scenario
from .overrides import apply_overrides, parse_override
from .schema import flatten_overrides
from .validation import validate


def read_toml(path: str | Path) -> dict:
    path = Path(path)
    if path.is_dir():
        raise ScenarioError("is a folder; allowed: a scenario .toml file", file=str(path))
    if not path.is_file():
        raise ScenarioError("no such scenario file", file=str(path))
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"not valid TOML ({exc})", file=str(path)) from None
    except RecursionError:
        raise ScenarioError(
            "nested too deeply to read; allowed: a scenario TOML file", file=str(path)
        ) from None
    except UnicodeDecodeError:
        raise ScenarioError("not UTF-8 text; allowed: a TOML file", file=str(path)) from None
    except OSError as exc:
        raise ScenarioError(f"cannot be read ({exc.strerror})", file=str(path)) from None
    if not raw:
        raise ScenarioError(
            "is empty; allowed: a scenario TOML with at least one field (no field is "
            'required: every one has a default, e.g. name = "x" runs them all)',
            file=str(path),
        )
    return raw


def load(path: str | Path, overrides: list[str] | dict[str, Any] | None = None) -> Scenario:
    """Load, override and validate a scenario file.

    ``overrides``: ``{"controller.poles": [-20, -20, -20]}`` (Python values) or, from
    the command line, ``["controller.poles=[-20,-20,-20]"]`` (values read as TOML).
    """
    raw = read_toml(path)
    if isinstance(overrides, Mapping):
        parsed = flatten_overrides(overrides)
    else:
        parsed = [parse_override(o) for o in overrides or []]
    try:
        return validate(apply_overrides(raw, parsed, file=str(path)), file=str(path))
    except ScenarioError as exc:  # a value an override gave is the override's, not the file's
        f = exc.field or ""
        if exc.file == str(path) and any(f == d or f.startswith((f"{d}.", f"{d}["))
                                         for d, _ in parsed):  # fmt: skip
            raise ScenarioError(exc.message, file=f"{path} (as overridden)",
                                field=exc.field) from None  # fmt: skip
        raise


def bundled_dir() -> Path:
    """The bundled scenarios: package data in an installed wheel, ``scenarios/`` in a
    source checkout (an editable install)."""
    from .._data import data_dir

    return data_dir("scenarios")


def bundled() -> list[Path]:
    """Every bundled scenario file, sorted by its name relative to the folder."""
    root = bundled_dir()
    return sorted(root.rglob("*.toml"), key=lambda p: p.relative_to(root).as_posix())


def bundled_name(path: Path) -> str:
    """'paper_adaptive', 'planar/open_central': how a bundled file is named."""
    return path.relative_to(bundled_dir()).with_suffix("").as_posix()


def resolve(name_or_path: str | Path) -> Path:
    """A path, or the name of a bundled scenario (with or without .toml)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    root = bundled_dir().resolve()
    for cand in (bundled_dir() / name_or_path, bundled_dir() / f"{name_or_path}.toml"):
        # a bundled name stays inside the bundle ("planar/../../../etc/passwd" is none)
        if cand.is_file() and cand.resolve().is_relative_to(root):
            return cand
    return p


def load_named(name_or_path: str | os.PathLike, overrides: Mapping[str, Any] | None = None
               ) -> Scenario:  # fmt: skip
    """:func:`load` of a bundled name or a path (a near miss gets a "did you mean")."""
    if isinstance(name_or_path, os.PathLike) and not isinstance(name_or_path, Path):
        name_or_path = os.fspath(name_or_path)  # (a PurePath, py.path, ...: its text)
    if not isinstance(name_or_path, str | Path):
        raise ScenarioError(
            f"got {name_or_path!r}; allowed: a bundled name (needlesim list) or a .toml path",
            file="needlesim.load()",
            field="name_or_path",
        )
    try:
        if "\x00" in str(name_or_path):
            raise ValueError("embedded null byte")
        path = resolve(name_or_path)
        found = path.is_file() or path.is_dir()
    except (OSError, ValueError) as exc:  # a name too long, a NUL byte
        shown = str(name_or_path)
        shown = shown if len(shown) <= 60 else shown[:57] + "..."
        raise ScenarioError(
            f"cannot be a file ({type(exc).__name__}: {getattr(exc, 'strerror', None) or exc});"
            " allowed: a bundled name (needlesim list) or a .toml path",
            file=repr(shown),
        ) from None
    if not found:
        import difflib

        names = [bundled_name(p) for p in bundled()]
        near = difflib.get_close_matches(str(name_or_path), names, n=3, cutoff=0.6)
        hint = f"did you mean {' or '.join(near)}? " if near else ""
        raise ScenarioError(
            f"no such scenario file or bundled name; {hint}allowed: a .toml path or a "
            f"bundled name (needlesim list): {', '.join(names)}",
            file=str(name_or_path),
        )
    return load(path, dict(overrides or {}))
