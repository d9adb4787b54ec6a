"""The actuator side of a scenario: the driver's and the emulated devices' configurations
and the protocol profile, built from ``[rig.driver]``, ``[rig.jitter]``, ``[rig.devices]``."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

from drivers.devices import DeviceConfig
from drivers.driver import DriverConfig
from drivers.jitter import JitterConfig
from drivers.protocol import Profile, make_profile

# the ESC's own ramp, as configured for the vehicle: headroom over the driver's rate limit, so
# that it never shapes a command the driver sent (a 10 Hz staircase of setpoints at the limit
# asks a 0.3 s lag for about 1.3x the limit just after each step), yet bounds what a foreign
# command can do to the propeller
ESC_RAMP_HEADROOM = 2.0


def driver_config(scn: Any) -> tuple[DriverConfig, JitterConfig | None]:
    cp = scn.controller
    table = {k: v for k, v in scn.rig.driver.items() if k != "protocol"}
    protocol_profile(scn)  # a bad protocol table is an error here, before any node starts
    # what the devices can physically do bounds what their statuses may say (one source:
    # the devices' own configuration)
    dev = device_config(scn)
    act = dev.actuators
    physics = {"status_n_max": dev.esc_n_max, "status_ndot_max": act.thruster_rate,
               "status_fin_max": act.fin_max, "status_fin_rate": act.fin_rate}
    cfg = DriverConfig.from_dict({"thruster": cp.thruster, "fins": cp.fins, **physics,
                                  **table})
    jit = JitterConfig(**scn.rig.jitter) if scn.rig.jitter else None
    return cfg, jit


def protocol_profile(scn: Any) -> Profile:
    """What each device speaks: ``rig.driver.protocol`` (absent = the rig's DBC)."""
    return make_profile(scn.rig.driver.get("protocol"))


def device_config(scn: Any) -> DeviceConfig:
    """The emulated devices as configured for the vehicle: the ESC's speed ceiling, its
    direction (forward only when the scenario's ``limits.sign`` is ``forbid``) and its ramp
    (``ESC_RAMP_HEADROOM`` x ``limits.ndot_max``) from the scenario's thruster limits, unless
    ``[rig.devices]`` sets them."""
    thr = scn.controller.thruster
    act = scn.actuators
    over = dict(scn.rig.devices)
    table = over.pop("actuators", None)
    if isinstance(table, dict):
        act = replace(act, **table) if table else act
    elif table is not None:
        over["actuators"] = table  # not a table: DeviceConfig says why
    if math.isinf(act.thruster_rate) and not (isinstance(table, dict)
                                              and "thruster_rate" in table):
        act = replace(act, thruster_rate=ESC_RAMP_HEADROOM * thr.ndot_max)
    base = {"actuators": act, "esc_n_max": thr.n_max, "esc_reverse": thr.sign != "forbid"}
    return DeviceConfig.from_dict({**base, **over})
