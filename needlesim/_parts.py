"""Registering a part (an estimator, a controller) by name, checked against its Protocol.

Each part package keeps its own ``REGISTRY`` (name -> class); the scenario schema reads
its choices from there when it validates (:mod:`needlesim.scenario`), so a part that is
registered at run time is a valid ``observer.type`` / ``controller.type`` from then on,
in this process (a spawned sweep worker imports the package afresh: register the part
in a module the worker imports too, or run the sweep with ``workers=1``).
"""

from __future__ import annotations

import re
from typing import Generic, Protocol, runtime_checkable

from .errors import NeedlesimError

_NAME = re.compile(r"[a-z][a-z0-9_]{0,63}")


@runtime_checkable
class Part(Protocol):
    """What every part has: what it requires of the scenario."""

    @classmethod
    def check(cls, s, file: str) -> None:
        """Raise a one-line :class:`needlesim.ScenarioError` where the scenario ``s``
        does not give this part what it needs (called by the validation of every
        scenario, file, override and sweep run)."""


def members(protocol) -> list[str]:
    """The public members a Protocol declares (methods, class attributes), its bases'
    included."""
    names: set[str] = set()
    for c in protocol.__mro__:
        if c in (object, Protocol, Generic):
            continue
        names |= set(getattr(c, "__annotations__", {}))
        names |= {n for n in vars(c) if not n.startswith("_")}
    return sorted(names)


def register(registry: dict, kind: str, protocol, name, cls, replace: bool = False,
             kernel_type: type | None = None) -> None:  # fmt: skip
    """Add ``cls`` to ``registry`` under ``name``; one-line errors for a bad name, a class
    that lacks a member of the Protocol, a ``kernel`` that is not a ``kernel_type`` (the
    kind's compiled functions; None: the kernel runs no part of this kind), or a name
    taken (unless ``replace``)."""
    where = f"needlesim.{kind}.register()"
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise NeedlesimError(
            f"got {name!r}; allowed: a lower-case name of letters, digits and _ (at most 64)",
            file=where,
            field="name",
        )
    if not isinstance(cls, type):
        raise NeedlesimError(f"got {cls!r}; allowed: a class", file=where, field="cls")
    missing = [m for m in members(protocol) if not hasattr(cls, m)]
    if missing:
        raise NeedlesimError(
            f"{cls.__name__} lacks {', '.join(missing)}; allowed: a class with every member "
            f"of needlesim.{kind}.base.{protocol.__name__} (subclass the package's base class "
            "for the defaults)",
            file=where,
            field="cls",
        )
    if not isinstance(replace, bool):
        raise NeedlesimError(f"got {replace!r}; allowed: True or False", file=where,
                             field="replace")  # fmt: skip
    spec = getattr(cls, "kernel", None)
    if spec is not None:
        _check_kernel(kind, cls, spec, where, kernel_type)
    if name in registry and registry[name] is not cls and not replace:
        pass  # (refused below, before anything is added)
    elif getattr(cls, "OPTIONS", None):
        from .scenario import add_part_options

        add_part_options(kind, cls)
    if name in registry and registry[name] is not cls and not replace:
        raise NeedlesimError(
            f"{name!r} is taken by {registry[name].__name__}; allowed: another name, or "
            "replace=True",
            file=where,
            field="name",
        )
    registry[name] = cls


def _check_kernel(kind: str, cls, spec, where: str, Spec) -> None:
    """A part's compiled functions: of the kind's spec type, declared in the class itself
    (inherited, the kernel would run the parent's equations, not its methods), its
    recorded columns named and counted."""
    from .loop.columns import PART_STATE as COLUMNS

    if Spec is None:
        raise NeedlesimError(f"{cls.__name__}.kernel is set; allowed: None (the kernel runs no "
                             f"{kind})", file=where, field="cls")  # fmt: skip
    if not isinstance(spec, Spec):
        raise NeedlesimError(
            f"{cls.__name__}.kernel is {type(spec).__name__}; allowed: None (the per-step "
            f"driver runs the class's methods) or a needlesim.{kind}.base.{Spec.__name__}",
            file=where,
            field="cls",
        )
    if "kernel" not in vars(cls):
        owner = next(c for c in cls.__mro__ if "kernel" in vars(c))
        raise NeedlesimError(
            f"{cls.__name__} inherits its kernel from {owner.__name__}, so the compiled "
            f"kernel would run {owner.__name__}'s equations, not its methods; allowed: "
            "kernel = None in the class (the per-step driver runs its methods), or declared "
            "there if its equations are the parent's",
            file=where,
            field="cls",
        )
    bad = [c for c in spec.columns if c not in COLUMNS]
    if isinstance(spec.nx, bool) or not isinstance(spec.nx, int) or not 0 <= spec.nx <= 16:
        why = f"nx is {spec.nx!r}; allowed: an integer 0 .. 16"
    elif len(spec.columns) not in (0, spec.nx) or bad:
        why = (f"columns {spec.columns!r}; allowed: () or {spec.nx} of the trajectory's "
               "columns")  # fmt: skip
    else:
        return
    raise NeedlesimError(f"{cls.__name__}.kernel: {why}", file=where, field="cls")


def pack_nothing(batch):
    """No constants per run: an (N, 0) array (a part's kernel ``pack``)."""
    import numpy as np

    return np.zeros((batch.n, 0))
