"""The part registries: observer.type and controller.type name a class here.

At the bottom of the import graph: a registry holds each built-in part as the text
"module:Class" and imports its module only when the class is first looked up, so the
scenario schema (which takes its choices from here), the parts' requirement checks
(which look up other parts) and the packages' ``register`` share one table without
importing each other. ``needlesim.estimators.REGISTRY`` and
``needlesim.controllers.REGISTRY`` are these objects.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator, MutableMapping
from typing import Any


class Registry(MutableMapping[str, Any]):
    """name -> part class; a built-in entry is resolved from "module:Class" on first use.
    (Its values are typed Any: each registry's classes satisfy its kind's Protocol,
    which the ``register`` functions check.)"""

    def __init__(self, kind: str, builtins: dict[str, str]):
        self.kind = kind
        self._entries: dict[str, object] = dict(builtins)

    def __getitem__(self, name: str) -> Any:
        v = self._entries[name]
        if isinstance(v, str):
            module, attr = v.split(":")
            v = self._entries[name] = getattr(importlib.import_module(module), attr)
        return v

    def __setitem__(self, name: str, cls: Any) -> None:
        self._entries[name] = cls

    def __delitem__(self, name: str) -> None:
        del self._entries[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {list(self._entries)})"


ESTIMATORS = Registry("estimators", {
    "none": "needlesim.estimators.none:FullStateEstimator",
    "high_gain": "needlesim.estimators.high_gain:HighGainEstimator",
    "ekf": "needlesim.estimators.ekf:EKFEstimator",
})  # fmt: skip
#: imaging.mode -> the sensor that measures the tip.
SENSORS = Registry("sensors", {
    "none": "needlesim.sensors.tip:NoisyTip",
    "analytic": "needlesim.sensors.stereo:StereoImaging",
    "render": "needlesim.sensors.stereo:StereoImaging",
})  # fmt: skip
CONTROLLERS = Registry("controllers", {
    "none": "needlesim.controllers.kallem_cowan:NoControl",
    "kallem_cowan": "needlesim.controllers.kallem_cowan:KallemCowan",
    "adaptive": "needlesim.controllers.adaptive:AdaptiveController",
})  # fmt: skip
