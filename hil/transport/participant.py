"""The thin shell every rig process shares: a Zenoh session, a liveliness token, decoded and
counted subscriptions, publishers, a stop flag set by SIGTERM/SIGINT, periodic diagnostics.

The shell reads the clock (``RigClock``); the pure cores it drives never do.
"""

from __future__ import annotations

import json
import threading
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Mapping

from hil.results.rundir import final_diag_path
from hil.scenario.rig import RigConfig
from hil.transport.messages import MESSAGES, TopicDecoder, encode, json_safe
from hil.transport.session import open_session
from hil.transport.topics import NODES, alive_key, topic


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
            from hil.transport.secure import (
                node_overrides,  # what the scenario's zenoh keys say wins
            )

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
