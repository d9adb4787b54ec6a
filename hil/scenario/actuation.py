"""The actuator side of a scenario: the driver's and the emulated devices' configurations
and the protocol profile, built from ``[rig.driver]``, ``[rig.jitter]``, ``[rig.devices]``."""

from __future__ import annotations

from typing import Any

from drivers.devices import DeviceConfig
from drivers.driver import DriverConfig
from drivers.jitter import JitterConfig
from drivers.protocol import Profile, make_profile


def driver_config(scn: Any) -> tuple[DriverConfig, JitterConfig | None]:
    cp = scn.controller
    table = {k: v for k, v in scn.rig.driver.items() if k != "protocol"}
    protocol_profile(scn)  # a bad protocol table is an error here, before any node starts
    cfg = DriverConfig.from_dict({"thruster": cp.thruster, "fins": cp.fins, **table})
    jit = JitterConfig(**scn.rig.jitter) if scn.rig.jitter else None
    return cfg, jit


def protocol_profile(scn: Any) -> Profile:
    """What each device speaks: ``rig.driver.protocol`` (absent = the rig's DBC)."""
    return make_profile(scn.rig.driver.get("protocol"))


def device_config(scn: Any) -> DeviceConfig:
    return DeviceConfig.from_dict({"actuators": scn.actuators, **scn.rig.devices})
