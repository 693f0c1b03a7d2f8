"""The scenario schema: every field's type, default, unit and allowed range, declared
once (:mod:`.sections`, :mod:`.world`, and the registered parts' ``OPTIONS``), and the
check of one value against its field."""

from __future__ import annotations

import copy
import math
import numbers
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..errors import ScenarioError
from ..fields import Field
from ..fields import real_number as _real
from ..fields import shown as _shown
from .sections import CORE
from .world import WORLD

SCHEMA: dict[str, dict[str, Field]] = {**CORE, **WORLD}


#: The section each kind of part declares its options in.
PART_SECTIONS = {"estimators": "observer", "controllers": "controller", "sensors": "imaging"}


def add_part_options(kind: str, cls) -> None:
    """Add a part's ``OPTIONS`` (name -> :class:`Field`) to its kind's section of the
    schema; a name that another part declares differently is refused."""
    from ..errors import NeedlesimError

    section = SCHEMA[PART_SECTIONS[kind]]
    for key, field in getattr(cls, "OPTIONS", {}).items():
        if not isinstance(field, Field):
            raise NeedlesimError(f"{cls.__name__}.OPTIONS[{key!r}] is {field!r}; allowed: a "
                                 "needlesim.fields.Field", file=f"needlesim.{kind}.register()",
                                 field="cls")  # fmt: skip
        if key in section and section[key] is not field:
            raise NeedlesimError(
                f"{cls.__name__}.OPTIONS[{key!r}]: {PART_SECTIONS[kind]}.{key} is declared "
                "already; allowed: a field name of its own (e.g. prefixed by the part's)",
                file=f"needlesim.{kind}.register()",
                field="cls",
            )
        section[key] = field


def _assemble() -> None:
    """The parts' own options, in registry order (the observer's: none, the high-gain
    observer's a and eps, the EKF's ekf_*), after each section's common fields."""
    from .. import registry

    for kind in PART_SECTIONS:
        reg = getattr(registry, kind.upper())
        for name in reg:
            add_part_options(kind, reg[name])


_assemble()


def _planar_table(table, scenario: dict, file: str) -> dict:
    """The ``[planar]`` table: validated by the planar problem it describes."""
    from ..planning.problem import PlanarProblem

    PlanarProblem.from_table(table, scenario["needle"]["kappa"], file)
    return copy.deepcopy(table)


#: Free-form tables validated as a whole (not field by field): name -> check(table,
#: the validated scenario so far, file) -> the table to keep. Absent: {}.
TABLES = {"planar": _planar_table}


def split_field(dotted: str) -> tuple[str, str]:
    """'section.key' -> ('section', 'key'); a top-level field -> ('', key)."""
    if "." in dotted:
        section, key = dotted.split(".", 1)
        return section, key
    return "", dotted


def field_spec(dotted: str) -> Field:
    """The declared :class:`Field` of a dotted name (KeyError if there is none)."""
    section, key = split_field(dotted)
    return SCHEMA[section][key]


def flatten_overrides(overrides: Mapping[str, Any]) -> list[tuple[str, Any]]:
    """{"controller": {"poles": v}, "seed": 3, "observer.eps": e} -> dotted pairs."""
    pairs = []
    for key, value in overrides.items():
        if isinstance(value, Mapping) and key in SCHEMA and key != "":
            pairs.extend((f"{key}.{k}", v) for k, v in value.items())
        else:
            pairs.append((key, value))
    return pairs


def _check_value(file: str, dotted: str, field: Field, value):
    def bad(extra=""):
        shown = _shown(value)
        raise ScenarioError(
            f"got {shown}{extra}; allowed: {field.allowed()}", file=file, field=dotted
        )

    if value is None and field.allow_none:
        return None
    if field.kind == "float":
        f = _real(value)
        if f is None or not math.isfinite(f):
            bad()
        _check_range(f, field, bad)
        return f
    if field.kind == "int":
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            bad()
        value = int(value)
        _check_range(value, field, bad)
        return value
    if field.kind == "bool":
        if not isinstance(value, bool):
            bad()
        return value
    if field.kind == "str":
        if not isinstance(value, str):
            bad()
        if field.choices and value not in field.choices:
            bad()
        if field.pattern and not re.fullmatch(field.pattern[0], value):
            bad()
        return value
    if field.kind in ("list3", "list"):
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if not isinstance(value, list | tuple) or (field.kind == "list3" and len(value) != 3):
            bad()
        out = []
        for v in value:
            f = _real(v)
            if f is None or not math.isfinite(f):
                bad()
            _check_range(f, field, bad)
            out.append(f)
        return out
    raise AssertionError(field.kind)


def _check_range(v, field: Field, bad):
    if field.lo is not None and (v < field.lo or (field.lo_open and v == field.lo)):
        bad()
    if field.hi is not None and (v > field.hi or (field.hi_open and v == field.hi)):
        bad()
