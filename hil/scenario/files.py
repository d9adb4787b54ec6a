"""Scenario files without building a scenario: the built-in ones, TOML reading, ``--set``
overrides and the ``[rig]`` section alone (what ``hil scenarios``, ``hil param`` and
``hil status`` need: none of them loads the controller, the plant or the drivers)."""

from __future__ import annotations

import copy
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from hil.options import OptionError, parse_assignments
from hil.scenario.rig import RigConfig, RigConfigError

__all__ = ["ScenarioError", "builtin_scenarios", "resolve_path", "read_toml", "read_scenario",
           "parse_overrides", "merge_overrides", "load_rig"]


class ScenarioError(ValueError):
    """A scenario that cannot be run; the message names the key."""


def builtin_scenarios() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("hil").joinpath("scenarios").iterdir()
                  if p.name.endswith(".toml"))


def resolve_path(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.is_file():
        return p
    res = resources.files("hil").joinpath("scenarios", f"{name_or_path}.toml")
    if res.is_file():
        return Path(str(res))
    raise ScenarioError(
        f"scenario not found: {name_or_path!r} (a TOML file, or one of: "
        f"{', '.join(builtin_scenarios())})")


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["controller.K_y=0.3", "run.seed=2"]`` -> nested dict (values: hil.options)."""
    out: dict[str, Any] = {}
    try:
        pairs = parse_assignments(items, "--set")
    except OptionError as e:
        raise ScenarioError(str(e)) from None
    for key, value in pairs:
        parts = key.split(".")
        if len(parts) < 2 or not all(parts):
            raise ScenarioError(f"--set key must be section.key, got {key!r}")
        d = out
        for p in parts[:-1]:
            d = d.setdefault(p, {})
            if not isinstance(d, dict):
                raise ScenarioError(f"--set {key}: {p} is not a section")
        d[parts[-1]] = value
    return out


def read_toml(path: str | Path, what: str = "") -> dict[str, Any]:
    """A TOML file as a dict; a missing or malformed file is a ScenarioError naming it."""
    p = Path(path)
    if not p.is_file():
        raise ScenarioError(f"{what + ': ' if what else ''}no such file: {p}")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{what + ' ' if what else ''}{p}: {e}") from None


def merge_overrides(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Deep merge of two override trees (no key checks: load_scenario checks the result)."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge_overrides(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def read_scenario(name_or_path: str | Path) -> tuple[dict[str, Any], str]:
    """A scenario file (a path or a built-in name) as data, and where it came from."""
    p = resolve_path(name_or_path)
    try:
        return tomllib.loads(p.read_text()), str(p)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{p}: {e}") from None


def load_rig(name_or_path: str | Path | dict[str, Any],
             overrides: dict[str, Any] | None = None) -> RigConfig:
    """Only the ``[rig]`` section of a scenario, with the overrides' ``rig`` over it, checked
    (a client of a running rig needs nothing else of the scenario)."""
    data = name_or_path if isinstance(name_or_path, dict) else read_scenario(name_or_path)[0]
    rig = merge_overrides(data.get("rig", {}), (overrides or {}).get("rig", {}))
    try:
        return RigConfig.from_dict(rig)
    except (RigConfigError, TypeError) as e:
        raise ScenarioError(f"rig: {e}") from None
