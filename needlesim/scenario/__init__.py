"""Scenarios: one TOML file, validated on load against a declared schema.

Every field, its type, default, unit and allowed range is declared once in
``SCHEMA``; unknown keys are rejected. Errors are one line naming the file, the
dotted field and what is allowed (:class:`needlesim.errors.ScenarioError`).
``--set section.key=value`` overrides go through the same validation.

Its modules: :mod:`.schema` (:mod:`.sections`, :mod:`.world`, :mod:`.bounds`),
:mod:`.document` (the frozen Scenario), :mod:`.overrides`, :mod:`.validation`,
:mod:`.files`.
"""

from __future__ import annotations

from ..errors import ScenarioError
from ..fields import Field
from .bounds import MAX_STEPS, PI_2
from .document import Scenario, Section, _rebuild
from .files import bundled, bundled_dir, bundled_name, load, load_named, read_toml, resolve
from .overrides import apply_overrides, parse_override
from .schema import (
    PART_SECTIONS,
    SCHEMA,
    TABLES,
    _check_value,
    add_part_options,
    field_spec,
    flatten_overrides,
    split_field,
)
from .validation import _cross_checks, part_classes, validate, validate_changes

__all__ = [
    "MAX_STEPS", "PART_SECTIONS", "PI_2", "SCHEMA", "TABLES", "Field", "Scenario",
    "ScenarioError", "Section",
    "_check_value", "_cross_checks", "_rebuild", "add_part_options", "apply_overrides",
    "bundled", "bundled_dir", "bundled_name", "field_spec", "flatten_overrides", "load",
    "load_named", "parse_override", "part_classes", "read_toml", "resolve", "split_field",
    "validate", "validate_changes",
]  # fmt: skip
