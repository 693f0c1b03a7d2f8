"""The distributions a sweep samples a field from, and the ``KEY=DIST`` language.

A distribution is an object (:class:`Uniform`, :class:`Normal`, :class:`Grid`,
:class:`Choice`), or its text (``uniform(4, 8)``), which :func:`parse_vary` turns into
one; :func:`vary` checks an object against the field it varies, as the text is checked.
Their sampling is :mod:`needlesim.sweeps.sampling`.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass

from .. import scenario as scn
from ..errors import ScenarioError
from ..fields import real_number

#: What an argument's error names as its file: the API call (the command line maps its
#: fields, "vary", "runs", ..., to its flags).
SWEEP = "needlesim.sweep()"

DISTS = ("uniform", "normal", "grid", "choice")
_DIST_RE = re.compile(r"^\s*([A-Za-z_]+)\s*\((.*)\)\s*$", re.S)
_KEY_RE = re.compile(r"^([A-Za-z_]+(?:\.[A-Za-z_]+)?)(?:\[(-?\d+)\])?$")


@dataclass(frozen=True)
class Uniform:
    """Each run draws from U(a, b), a < b."""

    a: float
    b: float
    name = "uniform"

    @property
    def args(self) -> tuple:
        return (self.a, self.b)

    def __str__(self) -> str:
        return f"uniform({self.a!r}, {self.b!r})"


@dataclass(frozen=True)
class Normal:
    """Each run draws from N(mean, std^2), std > 0."""

    mean: float
    std: float
    name = "normal"

    @property
    def args(self) -> tuple:
        return (self.mean, self.std)

    def __str__(self) -> str:
        return f"normal({self.mean!r}, {self.std!r})"


@dataclass(frozen=True)
class Grid:
    """n >= 1 evenly spaced values start .. stop (numpy.linspace, exact end points);
    several grids form their cartesian product (the first slowest), run i takes
    combination i mod (its size)."""

    start: float
    stop: float
    n: int
    name = "grid"

    @property
    def args(self) -> tuple:
        return (self.start, self.stop, self.n)

    def __str__(self) -> str:
        return f"grid({self.start!r}, {self.stop!r}, {self.n!r})"


class Choice:
    """Each run picks one of the values uniformly: numbers, strings or lists."""

    name = "choice"

    def __init__(self, *values):
        self.values = tuple(_plain(v) for v in values)

    @property
    def args(self) -> tuple:
        return self.values

    def __eq__(self, other) -> bool:
        return isinstance(other, Choice) and self.values == other.values

    def __hash__(self) -> int:
        return hash(("choice", repr(self.values)))

    def __repr__(self) -> str:
        return f"Choice({', '.join(map(repr, self.values))})"

    def __str__(self) -> str:
        import json

        def text(v):  # the language's spelling: TOML-like numbers, quoted strings, lists
            return repr(v) if isinstance(v, float) else json.dumps(v)

        return f"choice({', '.join(text(v) for v in self.values)})"


Distribution = Uniform | Normal | Grid | Choice


def _plain(v):
    """numpy scalars as Python numbers (their text is the language's)."""
    return v.item() if hasattr(v, "item") and not isinstance(v, list | tuple) else v


for _c in (Uniform, Normal, Grid):

    def _post_init(self):
        for k in self.__dataclass_fields__:
            object.__setattr__(self, k, _plain(getattr(self, k)))

    _c.__post_init__ = _post_init
_CLASSES = {c.name: c for c in (Uniform, Normal, Grid, Choice)}


@dataclass(frozen=True)
class Vary:
    """One ``--vary KEY=DIST``: ``field`` the dotted scenario field, ``index`` a list entry."""

    text: str
    key: str
    field: str
    index: int | None
    dist: str
    args: tuple

    @property
    def is_list_field(self) -> bool:
        return _field(self.field).kind.startswith("list")


def _field(dotted: str) -> scn.Field:
    section, key = scn.split_field(dotted)
    return scn.SCHEMA[section][key]


def _err(text: str, message: str) -> ScenarioError:
    return ScenarioError(f"{text}: {message}", file=SWEEP, field="vary")


def _parse_args(body: str) -> list:
    """Arguments of a distribution: TOML values, falling back to bare strings."""
    body = body.strip()
    if not body:
        return []
    try:
        return list(tomllib.loads(f"v = [{body}]")["v"])
    except tomllib.TOMLDecodeError:
        pass
    except RecursionError:
        return [body]  # nested too deeply: reported as a bad argument
    out = []
    for part in body.split(","):
        part = part.strip()
        try:
            out.append(tomllib.loads(f"v = {part}")["v"])
        except tomllib.TOMLDecodeError:
            try:
                out.append(float(part))
            except ValueError:
                out.append(part)
    return out


def _is_num(v) -> bool:
    """A finite number that a float holds (an integer literal of 10**400 is not one)."""
    f = real_number(v)
    return f is not None and math.isfinite(f)


def _span_ok(a, b) -> bool:
    """b - a is a finite float: numpy draws U(a, b) as a + (b - a) U(0, 1), and a grid's
    spacing is (b - a) / (n - 1); uniform(-1e308, 1e308) overflows both."""
    return math.isfinite(float(b) - float(a))


def parse_vary(text: str) -> Vary:
    """Parse ``KEY=DIST``; raise a one-line ScenarioError for anything malformed."""
    if "=" not in text:
        raise _err(text, "not KEY=DIST; allowed: e.g. needle.kappa=uniform(4, 8)")
    key, dist_text = (s.strip() for s in text.split("=", 1))
    m = _KEY_RE.match(key)
    if not m:
        raise _err(key, "not a field name; allowed: section.key or section.key[i]")
    dotted, index = m.group(1), m.group(2)
    section, name = scn.split_field(dotted)
    if section not in scn.SCHEMA or (section == "" and name in scn.SCHEMA):
        allowed = ", ".join(sorted(k for k in scn.SCHEMA if k))
        raise _err(key, f"unknown section; allowed: {allowed}")
    if name not in scn.SCHEMA[section]:
        raise _err(key, f"unknown key; allowed: {', '.join(scn.SCHEMA[section])}")
    if dotted == "seed":
        raise _err(
            key, "each run's seed is derived from the scenario seed; allowed: any other field"
        )
    f = scn.SCHEMA[section][name]
    is_list = f.kind.startswith("list")
    if index is not None:
        if not is_list:
            raise _err(key, "an index needs a list field; allowed: no [i] here")
        index = int(index)
        if not 0 <= index < 3:
            raise _err(key, f"index {index} out of range; allowed: 0, 1, 2")
    dm = _DIST_RE.match(dist_text)
    if not dm or dm.group(1) not in DISTS:
        raise _err(
            key,
            f"bad distribution {dist_text!r}; allowed: uniform(a,b), normal(m,s), "
            "grid(a,b,n), choice(v1,v2,...)",
        )
    dist, args = dm.group(1), _parse_args(dm.group(2))
    written = f"{dist}({dm.group(2).strip()})"  # errors quote the distribution as written
    _check(key, f, dist, args, written)
    return Vary(text, key, dotted, index, dist, tuple(args))


def vary(key: str, distribution) -> Vary:
    """A field and its distribution, an object (:data:`Distribution`) or its text:
    checked as ``--vary KEY=DIST`` is (its text is ``KEY=str(distribution)``)."""
    if isinstance(distribution, str):
        return parse_vary(f"{key}={distribution}")
    if not isinstance(distribution, Uniform | Normal | Grid | Choice):
        raise _err(str(key), f"got {type(distribution).__name__}; allowed: Uniform, Normal, "
                   "Grid, Choice (needlesim.sweeps) or a distribution's text")  # fmt: skip
    if not isinstance(key, str):
        raise _err(repr(key), "not a field name; allowed: section.key or section.key[i]")
    v = parse_vary(f"{key}=choice(0)")  # the key's checks (the value is checked below)
    f = _field(v.field)
    _check(v.key, f, distribution.name, list(distribution.args), str(distribution))
    return Vary(f"{v.key}={distribution}", v.key, v.field, v.index, distribution.name,
                tuple(distribution.args))  # fmt: skip


def _check(key: str, f, dist: str, args: list, written: str) -> None:
    """A distribution's arguments, for the field f it varies."""
    is_list = f.kind.startswith("list")
    numeric = f.kind in ("float", "int") or is_list
    if dist in ("uniform", "normal", "grid") and not numeric:
        raise _err(key, f"{dist} needs a numeric field; allowed: choice(...) for {f.kind}")
    if dist == "uniform":
        if len(args) != 2 or not all(map(_is_num, args)) or not args[0] < args[1]:
            raise _err(key, f"{written}; allowed: uniform(a, b) with numbers a < b")
        if not _span_ok(*args):
            raise _err(key, f"{written}; allowed: uniform(a, b) with b - a below ~1.8e308")
    elif dist == "normal":
        if len(args) != 2 or not all(map(_is_num, args)) or not args[1] > 0:
            raise _err(key, f"{written}; allowed: normal(m, s) with numbers, s > 0")
    elif dist == "grid":
        ok = len(args) == 3 and _is_num(args[0]) and _is_num(args[1])
        ok = ok and isinstance(args[2], int) and not isinstance(args[2], bool) and args[2] >= 1
        if not ok:
            raise _err(key, f"{written}; allowed: grid(a, b, n) with numbers a, b, n >= 1")
        if not _span_ok(args[0], args[1]):
            raise _err(key, f"{written}; allowed: grid(a, b, n) with b - a below ~1.8e308")
    elif dist == "choice" and not args:
        raise _err(key, "choice() is empty; allowed: choice(v1, v2, ...)")


def distribution(v: Vary):
    """A vary's distribution as an object."""
    return _CLASSES[v.dist](*v.args)
