"""One registry of the rig's topics as data: key expression, message type, rate.

Keys are ``hil/<vehicle>/<node>/<topic>``; liveliness tokens ``hil/<vehicle>/alive/<node>``;
parameter services (queries) ``hil/<vehicle>/param/<node>[/<name>]`` (hil/params/service.py).
Staleness thresholds derive from the rates here, so no consumer hard-codes its own.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Topic", "TOPICS", "NODES", "key", "alive_key", "param_key", "topic", "stale_after"]

NODES = ("plant", "controller", "driver", "devices")


@dataclass(frozen=True)
class Topic:
    node: str  # publisher
    name: str
    message: str  # hil.transport.messages type
    rate_hz: float  # nominal publication rate (wall or simulated time)
    doc: str
    stale_periods: float = 3.0  # a consumer treats it as stale after this many periods

    def key(self, vehicle: str) -> str:
        return f"hil/{vehicle}/{self.node}/{self.name}"

    @property
    def stale_after(self) -> float:
        """Seconds without a message after which the topic counts as stale (never, for an
        event topic: rate 0)."""
        return self.stale_periods / self.rate_hz if self.rate_hz > 0 else float("inf")


TOPICS: tuple[Topic, ...] = (
    Topic("plant", "clock", "clock", 10.0, "lockstep tick: every node steps on it"),
    Topic("plant", "nav", "nav", 10.0, "navigation/sensor sample for the controller"),
    Topic("plant", "truth", "truth", 10.0, "true state, for recording and metrics"),
    Topic("controller", "command", "command", 10.0, "actuator request + diagnostics"),
    Topic("driver", "applied", "applied", 10.0, "what went on the bus, with limit flags"),
    Topic("driver", "feedback", "feedback", 50.0, "actuator state from the CAN status frames",
          stale_periods=10.0),
    *(Topic(n, "diag", "diag", 1.0, f"{n} diagnostics and counters", stale_periods=5.0)
      for n in NODES),
    *(Topic(n, "param", "param_event", 0.0, f"{n} parameter sets, accepted or refused "
            "(event topic)") for n in NODES),
    *(Topic(n, "rejected", "rejected", 0.0, f"messages {n} refused on its inputs: not from "
            "the rig (event topic)") for n in NODES),
    Topic("launcher", "fault", "fault", 0.0, "faults the launcher injected (event topic)"),
    *(Topic(n, "bus", "bus_event", 0.0, f"{n}'s CAN link down or back up (event topic)")
      for n in ("driver", "devices")),
)
_BY = {(t.node, t.name): t for t in TOPICS}


def topic(node: str, name: str) -> Topic:
    return _BY[(node, name)]


def key(vehicle: str, node: str, name: str) -> str:
    return _BY[(node, name)].key(vehicle)


def alive_key(vehicle: str, node: str = "*") -> str:
    return f"hil/{vehicle}/alive/{node}"


def param_key(vehicle: str, node: str = "*") -> str:
    return f"hil/{vehicle}/param/{node}"


def stale_after(node: str, name: str) -> float:
    return _BY[(node, name)].stale_after
