"""The thin shell every rig process shares: a Zenoh session, a liveliness token, decoded and
counted subscriptions, publishers, a stop flag set by SIGTERM/SIGINT, periodic diagnostics.

The shell reads the clock (``RigClock``); the pure cores it drives never do.
"""

from __future__ import annotations

import json
import signal
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from .messages import MESSAGES, TopicDecoder, encode, json_safe
from .topics import NODES, alive_key, topic
from .zsession import node_endpoints, open_session

__all__ = ["RigConfig", "RigConfigError", "Node", "RigClock", "install_stop_handlers",
           "percentiles", "final_diag_path"]


def final_diag_path(run_dir: Path, node: str) -> Path:
    """Where a node leaves its last counters and stats as it stops (``Node.publish_diag``)."""
    return Path(run_dir) / f"{node}-diag.json"


class RigConfigError(ValueError):
    pass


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
    can: Mapping[str, Any] = field(default_factory=dict)  # hil.canbus.BusConfig fields
    driver: Mapping[str, Any] = field(default_factory=dict)  # drivers.driver.DriverConfig
    jitter: Mapping[str, Any] = field(default_factory=dict)  # drivers.jitter.JitterConfig
    devices: Mapping[str, Any] = field(default_factory=dict)  # drivers.devices.DeviceConfig
    capture: bool = True  # write the CAN frames of the run to can.log
    secure: str = ""  # a secure-profile directory (hil secure init): auth + param ACL

    def __post_init__(self) -> None:
        if not self.vehicle or "/" in self.vehicle or "*" in self.vehicle:
            raise RigConfigError(f"rig.vehicle must be a plain name, got {self.vehicle!r}")
        if self.clock not in ("lockstep", "wall"):
            raise RigConfigError(f"rig.clock must be lockstep or wall, got {self.clock!r}")
        if not (isinstance(self.time_scale, (int, float)) and self.time_scale > 0):
            raise RigConfigError(f"rig.time_scale must be > 0, got {self.time_scale!r}")
        for k in ("zenoh", "can", "driver", "jitter", "devices"):
            if not isinstance(getattr(self, k), Mapping):
                raise RigConfigError(f"rig.{k} must be a table (e.g. rig.{k}.KEY=VALUE), got "
                                     f"{getattr(self, k)!r}")
        if not isinstance(self.secure, str):
            raise RigConfigError(f"rig.secure must be a directory path, got {self.secure!r}")
        if not (isinstance(self.zenoh_port, int) and 1024 <= self.zenoh_port <= 65535 - 8):
            raise RigConfigError(f"rig.zenoh_port must be a port number, got {self.zenoh_port!r}")

    def endpoints(self) -> dict[str, str]:
        return node_endpoints(self.zenoh_port, NODES, self.zenoh_host)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "RigConfig":
        known = set(cls.__dataclass_fields__)
        bad = sorted(set(d) - known)
        if bad:
            raise RigConfigError(f"unknown rig key(s): {', '.join(bad)}")
        return cls(**dict(d))


class RigClock:
    """Wall time (monotonic, optionally scaled) starting at ``t0`` of simulated time."""

    def __init__(self, scale: float = 1.0, t0: float = 0.0):
        self.scale = scale
        self._m0 = time.monotonic()
        self.t0 = t0

    def now(self) -> float:
        return self.t0 + (time.monotonic() - self._m0) * self.scale

    def sleep_until(self, t: float, stop: threading.Event) -> None:
        """Sleep to ~0.2 ms before ``t``, then spin (measured: 3 us late at p50 here)."""
        while not stop.is_set():
            left = (t - self.now()) / self.scale
            if left <= 0:
                return
            if left > 0.0003:
                stop.wait(min(left - 0.0002, 0.05))


def install_stop_handlers(stop: threading.Event) -> None:
    """SIGTERM and SIGINT set ``stop`` (main thread only); the loops end and the session closes."""
    if threading.current_thread() is not threading.main_thread():
        return

    def handler(signum, frame):  # noqa: ARG001
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


class Node:
    """One rig process's Zenoh side. Use as a context manager (a session left open hangs exit)."""

    def __init__(self, name: str, rig: RigConfig, listen: bool = True):
        self.name = name
        self.rig = rig
        self.vehicle = rig.vehicle
        eps = rig.endpoints()
        mine = [eps[name]] if (listen and name in eps) else []
        others = [e for n, e in eps.items() if n != name]
        # The rig's own processes wait for what they need explicitly (liveliness of the peers,
        # a matching subscriber before the first put), so their session need not wait for
        # scouted peers at open (zenoh's 0.5 s); a client that queries at once keeps it.
        rig_process = name in NODES or name == "launcher"
        over = {"open/return_conditions/connect_scouted": False} if rig_process else {}
        over.update(rig.zenoh)
        if rig.secure and rig_process:
            from .secure import node_overrides  # what the scenario's zenoh keys say wins

            over = {**node_overrides(rig.secure, rig.vehicle, listening=bool(mine)), **over}
        self.session = open_session(mine, others, rig.zenoh_config or None, over)
        self.stop = threading.Event()
        self.decoder = TopicDecoder()
        self.counters: dict[str, float] = {}
        self.stats: dict[str, float] = {}
        self.state = "init"
        self.last_error = ""
        self._pubs: dict[str, Any] = {}
        self._subs: list[Any] = []
        self._lock = threading.Lock()
        self._token = self.session.liveliness().declare_token(alive_key(self.vehicle, name)) \
            if name in NODES else None

    # -- context -------------------------------------------------------------------------
    def __enter__(self) -> "Node":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        try:
            if self._token is not None:
                self._token.undeclare()
                self._token = None
        except Exception:
            pass
        self.session.close()

    # -- counters ------------------------------------------------------------------------
    def count(self, name: str, n: float = 1) -> None:
        with self._lock:
            self.counters[name] = self.counters.get(name, 0) + n

    # -- publishing ----------------------------------------------------------------------
    def publisher(self, node: str, name: str):
        key = topic(node, name).key(self.vehicle)
        pub = self._pubs.get(key)
        if pub is None:
            import zenoh

            pub = self.session.declare_publisher(
                key, encoding=zenoh.Encoding("application/msgpack"),
                congestion_control=zenoh.CongestionControl.BLOCK)
            self._pubs[key] = pub
        return pub

    def publish(self, name: str, values: Mapping[str, Any] | None = None, /, **kw: Any) -> None:
        """Publish on one of this node's own topics."""
        t = topic(self.name, name)
        self.publisher(self.name, name).put(encode(t.message, values, **kw))

    def publish_diag(self, t: float, final_to: Path | None = None) -> None:
        """Publish counters and stats; ``final_to`` (the run directory, at the end of the run)
        also writes them to ``<node>-diag.json`` there: a put just before the session closes
        may never leave, and a lockstep lap can be shorter than the 1 s diag period."""
        with self._lock:
            counters = {**self.counters, **self.decoder.counters()}
            stats = dict(self.stats)
        msg = {"t": t, "node": self.name, "state": self.state,
               "counters": {k: float(v) for k, v in counters.items()},
               "stats": {k: float(v) for k, v in stats.items()}}
        if final_to is not None:  # the file first: it is the record that cannot be lost
            try:
                final_diag_path(final_to, self.name).write_text(
                    json.dumps(json_safe(msg), indent=1) + "\n")
            except OSError:  # a full disk must not fail the node's shutdown
                msg["counters"]["diag.write_errors"] = 1.0
        self.publish("diag", msg)

    def wait_matching(self, node: str, name: str, timeout: float) -> bool:
        """Wait until someone subscribes to our topic (early puts are lost otherwise)."""
        pub = self.publisher(node, name)
        end = time.monotonic() + timeout
        while time.monotonic() < end and not self.stop.is_set():
            if pub.matching_status.matching:
                return True
            time.sleep(0.01)
        return False

    def alive_nodes(self, timeout: float = 1.0) -> set[str]:
        """Names of the nodes whose liveliness token this session sees now (a zenoh error
        means nobody answered: the empty set)."""
        out = set()
        try:
            for reply in self.session.liveliness().get(alive_key(self.vehicle, "*"),
                                                       timeout=timeout):
                try:
                    out.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
                except Exception:
                    pass
        except Exception:
            pass
        return out

    # -- subscribing ---------------------------------------------------------------------
    def subscribe(self, node: str, name: str, callback: Callable[[dict[str, Any]], None]) -> None:
        """Decode, count and hand valid messages to ``callback``; bad ones are counted and
        dropped, and an exception in the callback is counted, never raised into zenoh."""
        t = topic(node, name)
        key = t.key(self.vehicle)
        label = f"{node}/{name}"
        msg_type = t.message
        assert msg_type in MESSAGES

        def on_sample(sample: Any) -> None:
            try:
                payload = sample.payload.to_bytes()
                msg = self.decoder(label, msg_type, payload)
                if msg is not None:
                    callback(msg)
            except Exception:
                self.count(f"callback_errors.{label}")
                with self._lock:
                    self.last_error = traceback.format_exc(limit=3)

        self._subs.append(self.session.declare_subscriber(key, on_sample))


def percentiles(name: str, xs: list[float]) -> dict[str, float]:
    """p50/p99/max of the last 5,000 samples, as ``name.p50`` ... (for diag stats)."""
    if not xs:
        return {}
    s = sorted(xs[-5000:])
    pick = lambda q: s[min(len(s) - 1, int(q * (len(s) - 1) + 0.5))]  # noqa: E731
    return {f"{name}.p50": pick(0.5), f"{name}.p99": pick(0.99), f"{name}.max": s[-1],
            f"{name}.n": float(len(xs))}
