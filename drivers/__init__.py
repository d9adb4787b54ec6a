"""CAN actuator driver of the HIL rig.

Pure core (no I/O, no clock): :mod:`drivers.limits` (actuator limits), :mod:`drivers.codec`
(frames of ``auv.dbc``: encoder, checking decoder, fin mixing), :mod:`drivers.jitter`
(seeded delay / drop injection), :mod:`drivers.driver` (command -> limits -> frames, watchdog,
heartbeat, feedback) and :mod:`drivers.devices` (emulated ESC and fin servos with faults).
Submodules are imported on first use, so importing ``drivers.limits`` (as the controller
does) does not load cantools or numpy.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "limits": (
        "Limit",
        "LimitConfigError",
        "ThrusterLimits",
        "FinLimits",
        "ChannelState",
        "ThrusterState",
        "limit_thruster",
        "limit_fin",
    ),
    "codec": (
        "Ceilings",
        "hardware_ceilings",
        "CodecError",
        "Decoded",
        "DriverState",
        "FrameDecoder",
        "FrameEncoder",
        "load_database",
        "mix_fins",
        "unmix_fins",
    ),
    "jitter": (
        "JitterConfig",
        "JitterConfigError",
        "JitterSchedule",
        "JitterStats",
        "Released",
        "load_samples",
    ),
    "driver": (
        "ActuatorDriver",
        "ChannelFlags",
        "CommandResult",
        "DriverConfig",
        "DriverConfigError",
        "EscFaults",
        "Feedback",
        "FinFaults",
        "OutFrame",
    ),
    "devices": (
        "BankSnapshot",
        "DeviceBank",
        "DeviceConfig",
        "DeviceConfigError",
        "EscSnapshot",
        "FAULT_MODES",
        "FaultSpec",
        "FinSnapshot",
    ),
}
_WHERE = {name: mod for mod, names in _EXPORTS.items() for name in names}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module 'drivers' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{mod}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))
