"""The frozen scenario: a validated mapping, section -> key -> value, read-only."""

from __future__ import annotations

import copy
import json
from collections.abc import Mapping

from .schema import flatten_overrides, split_field

#: How a changed scenario is validated again: (raw, file) -> Scenario, set by
#: :mod:`needlesim.scenario.validation` (which builds scenarios: the document does not
#: import its validation).
_revalidate = None
#: And how dotted changes are applied to its data: (raw, pairs, file) -> raw.
_apply = None


class _Frozen(Mapping):
    """A read-only mapping whose keys also read as attributes."""

    __slots__ = ()

    def __getattr__(self, key):
        if key.startswith("_"):
            raise AttributeError(key)
        try:
            return self[key]
        except KeyError:
            raise AttributeError(key) from None

    def __setattr__(self, key, value):
        raise AttributeError("a scenario is frozen; use Scenario.replace(...)")


class Section(_Frozen):
    """One read-only table of a scenario: ``s.controller.poles`` or ``s["controller"]["poles"]``."""

    __slots__ = ("_d",)

    def __init__(self, d: dict):
        object.__setattr__(self, "_d", d)

    def __getitem__(self, key):
        return self._d[key]

    def __reduce__(self):
        return (Section, (self._d,))

    def __iter__(self):
        return iter(self._d)

    def __len__(self):
        return len(self._d)

    def __repr__(self):
        return f"Section({self._d!r})"


def _freeze(v):
    if isinstance(v, list):
        return tuple(_freeze(x) for x in v)
    if isinstance(v, dict):
        return Section({k: _freeze(x) for k, x in v.items()})
    return v


def _thaw(v):
    if isinstance(v, tuple):
        return [_thaw(x) for x in v]
    if isinstance(v, Section):
        return {k: _thaw(x) for k, x in v.items()}
    return copy.deepcopy(v)


class Scenario(_Frozen):
    """A validated, frozen scenario: section -> key -> value, plus the file it came from.

    Read it as ``s.controller.poles``, ``s["controller"]["poles"]`` or
    ``s.get_field("controller.poles")``; list fields are tuples. Change it with
    :meth:`replace`, which validates again. Build one with :func:`needlesim.load`.
    """

    __slots__ = ("_data", "_sections", "path")

    def __init__(self, data: dict, path: str = "<scenario>"):
        frozen = {
            k: ({kk: _freeze(vv) for kk, vv in v.items()} if isinstance(v, dict) else v)
            for k, v in data.items()
        }
        self._hold(frozen, path)

    def _hold(self, frozen: dict, path: str) -> None:
        object.__setattr__(self, "_data", frozen)
        object.__setattr__(
            self, "_sections", {k: Section(v) for k, v in frozen.items() if isinstance(v, dict)}
        )
        object.__setattr__(self, "path", str(path))

    @classmethod
    def _from_frozen(cls, frozen: dict, path: str) -> Scenario:
        """From data already frozen (section dicts of frozen values), as validate_changes
        builds it."""
        self = object.__new__(cls)
        self._hold(frozen, path)
        return self

    def __getitem__(self, key):
        if key in self._sections:
            return self._sections[key]
        return self._data[key]

    def __reduce__(self):
        return (_rebuild, (self.to_dict(), self.path))

    def __iter__(self):
        return iter(self._data)

    def __len__(self):
        return len(self._data)

    def __eq__(self, other):
        return isinstance(other, Scenario) and self.to_dict() == other.to_dict()

    def __hash__(self):
        return hash(json.dumps(self.to_dict(), sort_keys=True))

    def __repr__(self):
        return (f"Scenario({self._data.get('name')!r}, path={self.path!r}, "
                f"digest={self.digest!r})")  # fmt: skip

    @property
    def digest(self) -> str:
        """8 hex digits of sha256 over every field: two variants of one file (a replace,
        an override) differ here, in ``repr`` and in a run's figure title."""
        import hashlib

        text = json.dumps(self.to_dict(), sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:8]

    def get_field(self, dotted: str):
        section, key = split_field(dotted)
        return self[key] if section == "" else self[section][key]

    def to_dict(self) -> dict:
        """Plain nested dict (lists, not tuples): what summary.json records."""
        return {
            k: ({kk: _thaw(vv) for kk, vv in v.items()} if isinstance(v, dict) else _thaw(v))
            for k, v in self._data.items()
        }

    def replace(self, overrides: dict | None = None, **sections) -> Scenario:
        """A new scenario with fields changed, validated like a file.

        ``s.replace(seed=3, controller={"poles": [-20, -20, -20]})`` or
        ``s.replace({"controller.poles": [-20, -20, -20]})``: Python values, no strings
        to parse. Errors are one-line :class:`ScenarioError`s naming the field.
        """
        pairs = flatten_overrides({**(overrides or {}), **sections})
        raw = _apply(self.to_dict(), pairs, self.path)
        return _revalidate(raw, self.path)


def _rebuild(data: dict, path: str) -> Scenario:
    return Scenario(data, path)
