"""A scenario field's declaration: type, default, unit, range and the reason for it.

At the bottom of the import graph, so that a part's module can declare its own
options (``OPTIONS``: the fields of its section it reads) beside its code, and the
scenario schema (:mod:`needlesim.scenario`) is assembled from them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

#: A unit as the field descriptions give it: after a comma, before a stop, a colon or a
#: parenthesis ("Insertion length, m.", "curvature ..., 1/m (radius ...", "latency, s:").
_UNIT_RE = re.compile(r",\s*((?:1/m|rad/m|m/s|rad|Hz|px|m|s)(?: per sqrt\(m\))?)(?=[\s.:;(]|$)")


def real_number(value) -> float | None:
    """A real number as a float; None where it is not one (a bool, a string), or is too
    large for a float (an integer literal of 10**400: float() would raise OverflowError)."""
    import numbers

    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return None
    try:
        return float(value)
    except OverflowError:
        return None


def shown(value, width: int = 80) -> str:
    """A value as an error shows it: its repr, cut to ``width`` characters (an integer
    of 10**5000 has no repr under Python's digit limit: its size instead)."""
    try:
        text = repr(value)
    except ValueError:
        return f"an integer of about {value.bit_length() * 0.30103:.0f} digits"
    return text if len(text) <= width else text[: width - 3] + "..."


@dataclass(frozen=True)
class Field:
    """One scenario field. ``kind`` is float, int, str, bool, or 'list3' / 'list' of floats."""

    kind: str
    default: Any
    doc: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[str, ...] | _Registered | None = None
    allow_none: bool = False
    why: str = ""  # the reason for the range, shown with it
    #: a str field's values: a regular expression each must match whole, and its words
    pattern: tuple[str, str] | None = None

    @property
    def unit(self) -> str:
        """The SI unit the description gives after a comma (", m.", ", 1/m (...", ", s:"),
        or "" (a dimensionless or non-numeric field)."""
        m = _UNIT_RE.search(self.doc)
        return m.group(1) if m else ""

    def allowed(self) -> str:
        if self.pattern:
            return self.pattern[1]
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        rng = ""
        if self.lo is not None or self.hi is not None:

            def num(v):
                return str(v) if isinstance(v, int) else f"{v:g}"

            left = "(-inf" if self.lo is None else ("(" if self.lo_open else "[") + num(self.lo)
            right = "inf)" if self.hi is None else num(self.hi) + (")" if self.hi_open else "]")
            rng = f" in {left}, {right}"
        what = {
            "float": "a finite number",
            "int": "an integer",
            "str": "a string",
            "bool": "true or false",
            "list3": "a list of 3 numbers",
            "list": "a list of numbers",
        }[self.kind]
        why = f" (bound: {self.why})" if self.why else ""
        return what + (" (each)" if self.kind.startswith("list") and rng else "") + rng + why


class _Registered:
    """A field's choices read from a part registry when asked (a part registered at run
    time is a valid choice from then on): the names of ``needlesim.<package>.REGISTRY``."""

    def __init__(self, package: str):
        self.package = package

    def _names(self) -> tuple[str, ...]:
        from . import registry

        return tuple(getattr(registry, self.package.upper()))

    def __iter__(self):
        return iter(self._names())

    def __contains__(self, name) -> bool:
        from . import registry

        return name in getattr(registry, self.package.upper())

    def __bool__(self) -> bool:
        return True

    def __repr__(self) -> str:
        return f"needlesim.{self.package}.REGISTRY {self._names()}"


def _registered(package: str) -> _Registered:
    return _Registered(package)


def _f(default, doc, lo=None, hi=None, lo_open=False, hi_open=False, allow_none=False, why=""):
    return Field("float", default, doc, lo, hi, lo_open, hi_open, allow_none=allow_none, why=why)


def _c(default, doc, *choices):
    return Field("str", default, doc, choices=choices)


def _l3(default, doc, lo=None, hi=None, lo_open=False, hi_open=False, why=""):
    return Field("list3", default, doc, lo, hi, lo_open, hi_open, why=why)


# Public names for a part's module (its OPTIONS).
float_field, choice_field, list3_field = _f, _c, _l3
