"""Sensors: what is measured, and when. ``imaging.mode`` names the sensor of a scenario
(:data:`REGISTRY`): "none", the true tip plus noise (:mod:`.tip`); "analytic" and
"render", stereo imaging (:mod:`.stereo`). The interface is
:class:`needlesim.sensors.base.Sensor`; a new sensor (an ultrasound plane) is one module
with a class like these and one line in :data:`needlesim.registry.SENSORS`, or
:func:`register` at run time."""

from __future__ import annotations

from ..registry import SENSORS
from .base import DelayedTip, Measurement, Sensor

#: imaging.mode -> sensor class; each has ``from_batch(batch, env)``.
REGISTRY = SENSORS


def register(name: str, cls: type, *, replace: bool = False) -> None:
    """Make ``cls`` (a :class:`~needlesim.sensors.base.Sensor`) the sensor of
    ``imaging.mode = name``; one-line errors for a bad name or class."""
    from .._parts import register as _register

    _register(REGISTRY, "sensors", Sensor, name, cls, replace)


def build(batch, env):
    """The sensor a batch's scenarios name (imaging.mode), in its environment."""
    return REGISTRY[batch.scenarios[0]["imaging"]["mode"]].from_batch(batch, env)


__all__ = ["REGISTRY", "build", "register", "DelayedTip", "Measurement", "Sensor"]
