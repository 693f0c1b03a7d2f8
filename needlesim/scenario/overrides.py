"""Overrides: ``--set section.key=value`` texts and dotted changes applied to a raw
scenario (validated after, as a file is)."""

from __future__ import annotations

import copy
import tomllib
from typing import Any

from ..errors import ScenarioError
from .schema import SCHEMA, TABLES, split_field


def parse_override(text: str, file: str = "--set") -> tuple[str, Any]:
    """Parse ``section.key=value``; the value is read as TOML (numbers, lists, strings)."""
    if "=" not in text:
        raise ScenarioError(f"{text!r} is not KEY=VALUE; allowed: section.key=value", file=file)
    if "\n" in text or "\r" in text:
        raise ScenarioError(
            f"{text!r} spans lines; allowed: one section.key=value per {file}", file=file
        )
    key, value = text.split("=", 1)
    key = key.strip()
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()  # bare strings need no quotes: --set controller.type=adaptive
    except RecursionError:
        raise ScenarioError(
            f"{key}: nested too deeply; allowed: a number, a string or a list", file=file
        ) from None
    return key, parsed


def apply_overrides(raw: dict, overrides: list[tuple[str, Any]], file: str) -> dict:
    """Return a copy of ``raw`` with dotted overrides applied (validated later)."""
    raw = copy.deepcopy(raw)
    for dotted, value in overrides:
        section, key = split_field(dotted)
        if section == "" and key in TABLES:
            raw[key] = copy.deepcopy(value)
            continue
        if section not in SCHEMA or (section == "" and key in SCHEMA):
            allowed = ", ".join(sorted(k for k in SCHEMA if k))
            raise ScenarioError(f"unknown section; allowed: {allowed}", file=file, field=dotted)
        if key not in SCHEMA[section]:
            raise ScenarioError(
                f"unknown key; allowed: {', '.join(SCHEMA[section])}", file=file, field=dotted
            )
        if section == "":
            raw[key] = value
        else:
            raw.setdefault(section, {})[key] = value
    return raw
