"""The client of the nodes' parameter services (``hil param``)."""

from __future__ import annotations

import threading
import time
from typing import Any, Callable, Iterable, Mapping

import msgpack

from hil.params.service import ParamServiceError, _pack, default_who
from hil.transport.topics import param_key


class ParamClient:
    """A connect-only peer that talks to the parameter services of a running rig."""

    def __init__(self, rig: Any, timeout: float = 3.0, who: str | None = None):
        from hil.transport.participant import Participant
        from hil.transport.session import connect_only, endpoints_text

        self.rig = rig
        self.vehicle = rig.vehicle
        self.timeout = timeout
        self.who = who or default_who()
        self._endpoints = endpoints_text(rig)
        self.node = Participant("param-client", connect_only(rig), listen=False)

    def __enter__(self) -> "ParamClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        self.node.close()

    def connected(self, wait: float = 1.0) -> bool:
        """Whether this session has a link to any peer (auth refusals are silent)."""
        end = time.monotonic() + wait
        while True:
            try:
                if list(self.node.session.info.peers_zid()):
                    return True
            except Exception:
                return False
            if time.monotonic() >= end:
                return False
            time.sleep(0.05)

    def _unreachable(self, what: str, node: str | None = None) -> ParamServiceError:
        if not self.connected(0.0):
            return ParamServiceError(
                f"{what}: no rig node reachable at {self._endpoints} — the rig is not running "
                f"there, or it refused this session (secure profile: give this user's "
                f"credentials file from hil secure init, --credentials FILE or "
                f"$HIL_ZENOH_CREDENTIALS)")
        alive = self.node.alive_nodes(min(self.timeout, 1.0))
        if (node is None and alive) or (node is not None and node in alive):
            return ParamServiceError(
                f"{what}: NOT ALLOWED — {node or 'the rig'} is running (its liveliness token "
                f"is seen) but did not answer: access control denies this user parameter "
                f"queries and sets (secure profile: only the tuning user may)")
        return ParamServiceError(
            f"{what}: connected to the rig, but {node or 'no node'} is not running "
            f"(live: {', '.join(sorted(alive)) or 'none'})")

    def query(self, key: str, op: str = "get", payload: dict[str, Any] | None = None,
              params: Mapping[str, str] | None = None) -> list[dict[str, Any]]:
        import zenoh

        sel = f"{key}?op={op}" + "".join(f";{k}={v}" for k, v in (params or {}).items())
        out = []
        kw: dict[str, Any] = {"timeout": self.timeout,
                              "consolidation": zenoh.ConsolidationMode.NONE}
        if payload is not None:
            kw["payload"] = _pack(payload)
            kw["encoding"] = zenoh.Encoding("application/msgpack")
        for reply in self.node.session.get(sel, **kw):
            try:
                ok = reply.ok
            except Exception:
                ok = None
            if ok is None:
                continue
            try:
                out.append(msgpack.unpackb(ok.payload.to_bytes(), raw=False))
            except Exception:
                continue
        return out

    def nodes(self) -> list[str]:
        """Nodes whose parameter service answers."""
        return sorted(r["node"] for r in self.query(param_key(self.vehicle, "*")))

    def get(self, node: str | None = None, names: Iterable[str] | None = None
            ) -> dict[str, dict[str, Any]]:
        key = param_key(self.vehicle, node or "*")
        params = {"names": ",".join(names)} if names else None
        replies = self.query(key, "get", params=params)
        if not replies:
            raise self._unreachable(f"get {key}", node)
        return {r["node"]: r for r in replies}

    def describe(self, node: str | None = None) -> dict[str, dict[str, Any]]:
        key = param_key(self.vehicle, node or "*")
        replies = self.query(key, "describe")
        if not replies:
            raise self._unreachable(f"describe {key}", node)
        return {r["node"]: r for r in replies}

    def set(self, node: str, values: Mapping[str, Any], expect_version: int | None = None
            ) -> dict[str, Any]:
        key = param_key(self.vehicle, node)
        replies = self.query(key, "set", {"values": dict(values), "expect_version":
                                          expect_version, "who": self.who})
        if not replies:
            raise self._unreachable(f"set {key}", node)
        return replies[0]

    def watch(self, callback: Callable[[dict[str, Any]], None], node: str = "*") -> Any:
        """Call ``callback(event)`` for every parameter event (decoded ``param_event``)."""
        from hil.transport.messages import TopicDecoder

        dec = TopicDecoder()
        lock = threading.Lock()

        def on_sample(sample: Any) -> None:
            msg = dec("param", "param_event", sample.payload.to_bytes())
            if msg is not None:
                with lock:
                    callback(msg)

        return self.node.session.declare_subscriber(f"hil/{self.vehicle}/{node}/param",
                                                    on_sample)
