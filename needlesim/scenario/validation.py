"""Validation: a raw scenario against the schema and its parts' requirements, into a
frozen :class:`~needlesim.scenario.document.Scenario`; and a valid one with fields
changed (a sweep's runs), checking only what changed."""

from __future__ import annotations

import copy
from typing import Any

from ..errors import ScenarioError
from ..fields import shown
from . import document
from .bounds import MAX_STEPS
from .document import Scenario, _freeze
from .overrides import apply_overrides
from .schema import SCHEMA, TABLES, _check_value, split_field


def part_classes(s, file: str = "<scenario>"):
    """The registered (estimator, controller, sensor) classes a scenario names; a name
    registered in another process only (a spawned sweep worker imports needlesim afresh)
    is a one-line error that says so."""
    from ..registry import CONTROLLERS, ESTIMATORS, SENSORS

    out = []
    for reg, field in ((ESTIMATORS, "observer.type"), (CONTROLLERS, "controller.type"),
                       (SENSORS, "imaging.mode")):  # fmt: skip
        section, key = split_field(field)
        name = s[section][key]
        if name not in reg:
            raise ScenarioError(
                f"{name!r} is not registered in this process; allowed: "
                f"{', '.join(repr(n) for n in reg)} (a part registered at run time is known "
                "to the process that registered it: a spawned sweep worker imports "
                "needlesim afresh, so register it in a module the worker imports too, or "
                "run the sweep with workers=1)",
                file=file,
                field=field,
            )
        out.append(reg[name])
    return tuple(out)


def _cross_checks(s: Scenario, file: str):
    c, m = s["controller"], s["measurement"]
    if c["direction"] == 0:
        raise ScenarioError("got 0; allowed: -1 or +1", file=file, field="controller.direction")
    if c["kappa_min"] >= c["kappa_max"]:
        raise ScenarioError(
            f"kappa_min {c['kappa_min']:g} must be below kappa_max {c['kappa_max']:g}",
            file=file,
            field="controller.kappa_min",
        )
    # What each part requires of the others lives with the part (its class's check).
    est, ctrl, sensor = part_classes(s, file)
    ctrl.check(s, file)
    est.check(s, file)
    if m["mode"] == "continuous" and m["noise"] > 0.0:
        raise ScenarioError(
            "noise needs the sampled mode; allowed: 0 in 'continuous' mode",
            file=file,
            field="measurement.noise",
        )
    im = s["imaging"]
    if s["planar"]:  # the plant starts where the planner plans from (x, beta, gamma free)
        st, ini = s["planar"]["start"], s["initial"]
        want = {"y": st["y"], "z": st["z"], "alpha": -st.get("heading", 0.0)}
        for key, v in want.items():
            if abs(ini[key] - v) > 1e-9:
                raise ScenarioError(
                    f"got {ini[key]!r}; allowed: {v!r}, the [planar] start (alpha = -heading; "
                    "an out-of-plane start is initial.x, beta, gamma)",
                    file=file,
                    field=f"initial.{key}",
                )
    scene = s["scene"]["model"] or s["planar"]  # a planar scenario builds its scene
    cameras = sensor.cameras  # the sensor measures through the scene's imaging cameras
    if (cameras or im["save_frames"] > 0) and not scene:
        raise ScenarioError(
            "imaging needs cameras; allowed: set scene.model or a [planar] table, or "
            "an imaging.mode without cameras ('none') and imaging.save_frames = 0",
            file=file,
            field="imaging.mode",
        )
    sensor.check(s, file)
    if (cameras or im["latency"] > 0) and m["mode"] != "sampled":
        raise ScenarioError(
            "imaging and latency need the sampled mode; allowed: 'sampled'",
            file=file,
            field="measurement.mode",
        )
    length = s["insertion"]["length"]
    if m["mode"] == "continuous":
        dl, where = m["step"], "measurement.step"
    else:
        dl, where = s["insertion"]["speed"] / m["rate"], "measurement.rate"
    if dl > length:
        raise ScenarioError(
            f"the control step {dl:.3g} m exceeds the insertion length {length:g} m; "
            "allowed: a step no longer than the insertion",
            file=file,
            field=where,
        )
    if length / dl > MAX_STEPS:
        raise ScenarioError(
            f"{length / dl:.3g} control steps (length / step); allowed: at most {MAX_STEPS:.0e}",
            file=file,
            field=where,
        )
    if scene and m["mode"] != "sampled":
        raise ScenarioError(
            "a scene is queried at every control step; allowed: measurement.mode 'sampled' "
            "(the continuous mode replicates the paper in homogeneous tissue)",
            file=file,
            field="measurement.mode",
        )
    if im["latency"] > 0 and not est.latency_ok:
        raise ScenarioError(
            "latency delays a position measurement; allowed: 0 with measurement.type "
            "'state' or observer.type 'ekf' (the EKF fuses each frame as current)",
            file=file,
            field="imaging.latency",
        )


def validate(raw: dict, file: str = "<scenario>") -> Scenario:
    """Validate a raw nested mapping against :data:`SCHEMA`; fill defaults."""
    if not isinstance(raw, dict):
        raise ScenarioError("expected a table", file=file)
    out: dict = {}
    for key in raw:
        if key in TABLES:
            if not isinstance(raw[key], dict):  # (planar = 0 is no "no planar table")
                raise ScenarioError(f"got {shown(raw[key])}; allowed: a [{key}] table",
                                    file=file, field=key)  # fmt: skip
            continue
        if key in SCHEMA and key != "":
            if not isinstance(raw[key], dict):
                raise ScenarioError(f"expected a [{key}] table", file=file, field=key)
            continue
        if key not in SCHEMA[""]:
            sections = (
                ", ".join(sorted([*(k for k in SCHEMA if k), *TABLES]))
                + ", "
                + ", ".join(SCHEMA[""])
            )
            raise ScenarioError(f"unknown key; allowed: {sections}", file=file, field=key)
    for section, fields in SCHEMA.items():
        src = raw if section == "" else raw.get(section, {})
        dst = out if section == "" else out.setdefault(section, {})
        for key in src:
            if section != "" and key not in fields:
                raise ScenarioError(
                    f"unknown key; allowed: {', '.join(fields)}",
                    file=file,
                    field=f"{section}.{key}",
                )
        for key, field in fields.items():
            if section == "" and key in SCHEMA:
                continue
            dotted = key if section == "" else f"{section}.{key}"
            value = src[key] if key in src else copy.deepcopy(field.default)
            dst[key] = _check_value(file, dotted, field, value)
    for key, check in TABLES.items():
        out[key] = check(raw[key], out, file) if raw.get(key) else {}
    _cross_checks(out, file)
    return Scenario(out, file)


def validate_changes(base: Scenario, changes: list[tuple[str, Any]], file: str | None = None
                     ) -> Scenario:  # fmt: skip
    """``base`` with dotted fields changed, validated: the same Scenario as
    ``validate(apply_overrides(base.to_dict(), changes, file), file)`` (a test holds
    them equal) at a fraction of its cost, for a sweep's many runs of one base.

    ``base`` is valid already, and a field's own check depends on that field alone, so
    only the changed fields and the cross-field checks are checked again. A base with
    tables ([planar], whose checks read other fields), or a change that names a table
    or no field, goes through the full validation instead (and its usual errors).
    """
    file = base.path if file is None else file

    def plain(dotted: str) -> bool:
        section, key = split_field(dotted)
        return section in SCHEMA and key in SCHEMA[section] and not (section == "" and key
                                                                     in SCHEMA)  # fmt: skip

    if any(base._data.get(t) for t in TABLES) or not all(plain(d) for d, _ in changes):
        return validate(apply_overrides(base.to_dict(), changes, file), file)
    data = dict(base._data)  # frozen values: shared, never changed in place
    wanted = {split_field(d): v for d, v in changes}  # a field set twice: the last wins
    for section, fields in SCHEMA.items():  # in the schema's order, as validate checks
        for key, field in fields.items():
            if (section, key) not in wanted:
                continue
            dotted = key if section == "" else f"{section}.{key}"
            value = copy.deepcopy(wanted[section, key])
            checked = _freeze(_check_value(file, dotted, field, value))
            if section == "":
                data[key] = checked
            else:
                data[section] = {**data[section], key: checked}
    _cross_checks(data, file)
    return Scenario._from_frozen(data, file)


document._revalidate = validate
document._apply = apply_overrides
