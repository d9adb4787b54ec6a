"""The ``[rig]`` section of a scenario: who talks to whom, and how."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

from hil.transport.session import node_endpoints
from hil.transport.topics import NODES


class RigConfigError(ValueError):
    pass


@dataclass(frozen=True)
class RestartPolicy:
    """``[rig.restart] NODE = "on-failure"`` (or a table ``{policy = "on-failure", limit = 3,
    backoff = 0.1}``): the launcher starts the node again when it dies or hangs, at most
    ``limit`` times, ``backoff`` s after each failure (doubled for each failure in a row
    within 30 s of its start: hil.rig.supervisor.BACKOFF_RESET_S). The default is short: while
    a controller or driver is down the vehicle is in neutral, and every 0.1 s of it is speed
    lost (a node failing at once again and again still meets ``limit`` within a second)."""

    policy: str = "no"  # no | on-failure
    limit: int = 3
    backoff: float = 0.1


def restart_policy(node: str, value: Any) -> RestartPolicy:
    where = f"rig.restart.{node}"
    if node not in NODES:
        raise RigConfigError(f"{where}: not a rig node (one of {', '.join(NODES)})")
    d = {"policy": value} if isinstance(value, str) else value
    if not isinstance(d, Mapping) or set(d) - {"policy", "limit", "backoff"}:
        raise RigConfigError(f"{where} must be \"no\", \"on-failure\" or a table of policy, "
                             f"limit, backoff; got {value!r}")
    if node == "plant":
        raise RigConfigError(f"{where}: the plant is the simulation; starting it again would "
                             f"start the run over (restart the controller, driver or devices)")
    pol = RestartPolicy(**dict(d))
    if pol.policy not in ("no", "on-failure"):
        raise RigConfigError(f"{where}.policy must be no or on-failure, got {pol.policy!r}")
    if isinstance(pol.limit, bool) or not isinstance(pol.limit, int) or not 1 <= pol.limit <= 100:
        raise RigConfigError(f"{where}.limit must be an integer in 1..100, got {pol.limit!r}")
    if isinstance(pol.backoff, bool) or not isinstance(pol.backoff, (int, float)) \
            or not 0.0 <= pol.backoff <= 60.0:
        raise RigConfigError(f"{where}.backoff must be in [0, 60] s, got {pol.backoff!r}")
    return pol


@dataclass(frozen=True)
class RigConfig:
    """The ``[rig]`` section of a scenario: who talks to whom, and how."""

    vehicle: str = "auv1"
    clock: str = "lockstep"  # lockstep | wall
    time_scale: float = 1.0  # wall clock only: simulated seconds per real second
    zenoh_port: int = 7450  # plant, controller, driver, devices listen on port, port+1, ...
    zenoh_host: str = "127.0.0.1"
    zenoh_config: str = ""  # a JSON5 file for multi-host set-ups (endpoints, routers, auth)
    zenoh: Mapping[str, Any] = field(default_factory=dict)  # KEY=VALUE overrides
    can: Mapping[str, Any] = field(default_factory=dict)  # hil.transport.can.BusConfig fields
    driver: Mapping[str, Any] = field(default_factory=dict)  # drivers.driver.DriverConfig
    jitter: Mapping[str, Any] = field(default_factory=dict)  # drivers.jitter.JitterConfig
    devices: Mapping[str, Any] = field(default_factory=dict)  # drivers.devices.DeviceConfig
    capture: bool = True  # write the CAN frames of the run to can.log
    secure: str = ""  # a secure-profile directory (hil secure init): auth + param ACL
    restart: Mapping[str, Any] = field(default_factory=dict)  # NODE = RestartPolicy

    def __post_init__(self) -> None:
        if not self.vehicle or "/" in self.vehicle or "*" in self.vehicle:
            raise RigConfigError(f"rig.vehicle must be a plain name, got {self.vehicle!r}")
        if self.clock not in ("lockstep", "wall"):
            raise RigConfigError(f"rig.clock must be lockstep or wall, got {self.clock!r}")
        if not (isinstance(self.time_scale, (int, float)) and self.time_scale > 0):
            raise RigConfigError(f"rig.time_scale must be > 0, got {self.time_scale!r}")
        for k in ("zenoh", "can", "driver", "jitter", "devices", "restart"):
            if not isinstance(getattr(self, k), Mapping):
                raise RigConfigError(f"rig.{k} must be a table (e.g. rig.{k}.KEY=VALUE), got "
                                     f"{getattr(self, k)!r}")
        for node, v in self.restart.items():
            restart_policy(node, v)  # raises for a bad one
        if not isinstance(self.secure, str):
            raise RigConfigError(f"rig.secure must be a directory path, got {self.secure!r}")
        if not (isinstance(self.zenoh_port, int) and 1024 <= self.zenoh_port <= 65535 - 8):
            raise RigConfigError(f"rig.zenoh_port must be a port number, got {self.zenoh_port!r}")

    def restart_of(self, node: str) -> RestartPolicy:
        v = self.restart.get(node)
        return RestartPolicy() if v is None else restart_policy(node, v)

    def endpoints(self) -> dict[str, str]:
        # the secure profile runs every link over mutual TLS (hil/transport/secure.py)
        return node_endpoints(self.zenoh_port, NODES, self.zenoh_host,
                              "tls" if self.secure else "tcp")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "RigConfig":
        known = set(cls.__dataclass_fields__)
        bad = sorted(set(d) - known)
        if bad:
            raise RigConfigError(f"unknown rig key(s): {', '.join(bad)}")
        return cls(**dict(d))
