"""A rig process's Zenoh side: one session, a liveliness token, decoded and counted
subscriptions, publishers, counters and stats for the diag message, a stop flag.

Every rig node (``hil.rig.node.RigNode``), the launcher, ``hil status`` and the parameter client
join the rig through a :class:`Participant`.
"""

from __future__ import annotations

import threading
import time
import traceback
from typing import TYPE_CHECKING, Any, Callable, Mapping

from hil.transport.auth import REPLAY_WINDOW, ReplayGuard, Signer
from hil.transport.messages import MESSAGES, TopicDecoder, decode, encode
from hil.transport.session import open_session
from hil.transport.topics import NODES, alive_key, topic

if TYPE_CHECKING:
    from hil.scenario.rig import RigConfig


class Participant:
    """One rig process's Zenoh side. Use as a context manager (a session left open hangs exit)."""

    def __init__(self, name: str, rig: RigConfig, listen: bool = True,
                 auth_key: bytes | None = None):
        """``auth_key``: the run key (hil.transport.auth): sign what this participant
        publishes, accept on its subscriptions only what the rig signed."""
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
        self.signer = Signer(auth_key) if auth_key else None
        self._reports: list[float] = []  # times of the last rejection reports (rate limit)

    # -- context -------------------------------------------------------------------------
    def __enter__(self) -> "Participant":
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
        payload = encode(t.message, values, **kw)
        pub = self.publisher(self.name, name)
        if self.signer is None:
            pub.put(payload)
        else:
            pub.put(payload, attachment=self.signer.sign(t.key(self.vehicle), payload))

    def diag_message(self, t: float) -> dict[str, Any]:
        """The ``diag`` message of this participant now: state, counters (its own and the
        decoder's drops), stats."""
        with self._lock:
            counters = {**self.counters, **self.decoder.counters()}
            stats = dict(self.stats)
        return {"t": t, "node": self.name, "state": self.state,
                "counters": {k: float(v) for k, v in counters.items()},
                "stats": {k: float(v) for k, v in stats.items()}}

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

        signer = self.signer
        guard = ReplayGuard(REPLAY_WINDOW)  # a second copy of a signed message is refused

        def on_sample(sample: Any) -> None:
            try:
                payload = sample.payload.to_bytes()
                if signer is not None:
                    att = sample.attachment
                    mac = None if att is None else att.to_bytes()
                    if not signer.verify(key, payload, mac):
                        self._refuse(label, msg_type, payload,
                                     "no_mac" if mac is None else "bad_mac")
                        return
                    assert mac is not None
                    if guard.replayed(mac):
                        self._refuse(label, msg_type, payload, "replayed")
                        return
                msg = self.decoder(label, msg_type, payload)
                if msg is not None:
                    callback(msg)
            except Exception:
                self.count(f"callback_errors.{label}")
                with self._lock:
                    self.last_error = traceback.format_exc(limit=3)

        self._subs.append(self.session.declare_subscriber(key, on_sample))

    REPORTS_PER_S = 20  # rejection reports a second at most (a flood is counted, not echoed)

    def _refuse(self, label: str, msg_type: str, payload: bytes, reason: str) -> None:
        """A message not from the rig on one of our inputs: counted, reported, dropped."""
        self.count(f"auth.rejected.{label}")
        now = self._report_slot()
        if now is None:  # a flood: counted only, not decoded for a report
            return
        try:
            k = int(decode(msg_type, payload).get("k", -1))
        except Exception:
            k = -1
        self._report(now, label, reason, k, len(payload))

    def report_rejected(self, label: str, reason: str, k: int = -1, size: int = 0) -> None:
        """Put a refused input on ``<node>/rejected`` (the recording shows what, and why):
        at most REPORTS_PER_S a second, the rest counted as ``auth.unreported``."""
        now = self._report_slot()
        if now is not None:
            self._report(now, label, reason, k, size)

    def _report_slot(self) -> float | None:
        """The time of a report that may go out now, or None (counted as unreported)."""
        now = time.monotonic()
        with self._lock:
            self._reports = [t for t in self._reports if now - t < 1.0]
            if len(self._reports) >= self.REPORTS_PER_S or self.name not in NODES:
                self.counters["auth.unreported"] = self.counters.get("auth.unreported", 0) + 1
                return None
            self._reports.append(now)
        return now

    def _report(self, now: float, label: str, reason: str, k: int, size: int) -> None:
        try:
            self.publish("rejected", t=now, topic=label, reason=reason, k=k, size=size)
        except Exception:
            self.count("auth.report_errors")
