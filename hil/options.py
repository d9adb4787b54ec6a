"""The one KEY=VALUE syntax of every option that takes one (``--set``, ``--zenoh``, ``--bus``,
``hil param set``): the value is a TOML value — ``0.3``, ``true``, ``"text"``, ``[1, 2]``,
``{ a = 1 }`` — and a bare word that is not TOML is the string itself (``attitude=paper``,
``channel=vcan0``, ``bitrate=500k``)."""

from __future__ import annotations

import tomllib
from typing import Any, Iterable

__all__ = ["OptionError", "parse_value", "parse_assignments"]


class OptionError(ValueError):
    """A KEY=VALUE option that cannot be read (the message names the option)."""


def parse_value(text: str) -> Any:
    """A TOML value, or the text itself when it is not one."""
    text = text.strip()
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_assignments(items: Iterable[str], option: str) -> list[tuple[str, Any]]:
    """``["a.b=1", "c=x"]`` -> ``[("a.b", 1), ("c", "x")]``, in order (later ones win)."""
    out = []
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise OptionError(f"{option} takes KEY=VALUE, got {item!r}")
        out.append((key.strip(), parse_value(value)))
    return out
