"""The parameter service over Zenoh: a queryable per node, an audit event per set, a client.

Keys (``hil/<vehicle>/param/<node>``, see hil/topics.py ``param_key``):

- ``get hil/<v>/param/<node>`` (or ``?op=get;names=a,b``) -> the node's values and version;
  ``hil/<v>/param/<node>/<name>`` -> one value; ``hil/<v>/param/*`` -> every node answers.
- ``?op=describe`` -> the declarations (type, unit, range, effect, doc) with the values.
- ``?op=set`` with a msgpack payload ``{"values": {name: value}, "expect_version": int|nil,
  "who": str}`` -> ``{"outcome": "accepted"|"refused", "version", "k", "t", "old", "new",
  "refused": {name: reason}}``. Every set gets a reply, and an event on
  ``hil/<v>/<node>/param`` (message ``param_event``), which the launcher records in the MCAP.

Replies are msgpack maps with ``"proto": 1``. A malformed request is answered with a refusal
naming what is wrong; nothing in a request can raise into the node.
"""

from __future__ import annotations

import getpass
import os
import socket
import threading
import time
from typing import Any, Callable, Iterable, Mapping

import msgpack

from .params import ParamTable
from .topics import param_key

__all__ = ["PROTO", "ParamServer", "ParamClient", "ParamServiceError", "default_who",
           "MAX_REQUEST"]

PROTO = 1
MAX_REQUEST = 16 * 1024  # bytes: a larger set payload is refused unread
OPS = ("get", "describe", "set")


class ParamServiceError(RuntimeError):
    """The client could not get an answer (the message says what to check)."""


def default_who() -> str:
    try:
        user = getpass.getuser()
    except Exception:
        user = "unknown"
    return f"{user}@{socket.gethostname()}:{os.getpid()}"


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _scalar_map(d: Mapping[str, Any]) -> dict[str, Any]:
    return {str(k): (v if v is None or isinstance(v, (bool, int, float, str)) else str(v))
            for k, v in d.items()}


class ParamServer:
    """One node's side. ``lock`` is the node's step lock (a set lands between two steps);
    ``where()`` (called under the lock) gives ``(k, t)`` of the first step the change acts on.
    """

    def __init__(self, node: Any, table: ParamTable, lock: Any,
                 where: Callable[[], tuple[int, float]]):
        self.node = node
        self.table = table
        self.lock = lock
        self.where = where
        self.key = param_key(node.vehicle, node.name)
        self.sets = {"accepted": 0, "refused": 0}
        self._queryable = node.session.declare_queryable(f"{self.key}/**", self._on_query)

    def close(self) -> None:
        try:
            self._queryable.undeclare()
        except Exception:
            pass

    # -- applying (live sets and scheduled ones take this one path) ---------------------
    def apply(self, changes: Any, who: str, source: str, expect_version: Any = None,
              allow_restart: bool = False) -> dict[str, Any]:
        with self.lock:
            res = self.table.set(changes, expect_version=expect_version,
                                 allow_restart=allow_restart)
            k, t = self.where()
            values = dict(self.table.values)
        out = {"proto": PROTO, "node": self.node.name, **res.as_dict(), "k": int(k),
               "t": float(t), "who": who, "source": source}
        self.sets[out["outcome"]] += 1
        self.node.count(f"param.{out['outcome']}")
        try:
            self.node.publish("param", t=float(t), k=int(k), node=self.node.name, who=who[:200],
                              source=source, outcome=out["outcome"], version=res.version,
                              old=_scalar_map(res.old), new=_scalar_map(res.new),
                              refused={k_[:60]: v[:300] for k_, v in res.refused.items()},
                              values=_scalar_map(values))
        except Exception:
            self.node.count("param.event_errors")
        return out

    # -- the queryable -------------------------------------------------------------------
    def _on_query(self, query: Any) -> None:
        try:
            with query:
                reply = self._answer(query)
                qk = str(query.key_expr)
                query.reply(qk if "*" not in qk else self.key, _pack(reply))
        except Exception:
            self.node.count("param.query_errors")

    def _answer(self, query: Any) -> dict[str, Any]:
        try:
            params = dict(query.parameters)
        except Exception:
            params = {}
        qk = str(query.key_expr)
        suffix = qk[len(self.key) + 1:] if qk.startswith(self.key + "/") else ""
        op = params.get("op", "get")
        base = {"proto": PROTO, "node": self.node.name}
        if op not in OPS:
            return {**base, "outcome": "refused", "refused": {
                "*": f"unknown op {str(op)[:40]!r} (one of {', '.join(OPS)})"}}
        if op == "set":
            return self._set(query, base)
        with self.lock:
            version = self.table.version
            k, t = self.where()
            if op == "describe":
                return {**base, "version": version, "k": k, "t": t,
                        "params": self.table.describe()}
            names: list[str] | None = None
            if suffix and "*" not in suffix:
                names = [suffix]
            elif params.get("names"):
                names = [n for n in params["names"].split(",") if n]
            unknown = [n for n in names or () if n not in self.table.specs]
            if unknown:
                return {**base, "outcome": "refused", "version": version, "refused": {
                    n[:60]: f"unknown parameter of {self.node.name}" for n in unknown}}
            return {**base, "outcome": "ok", "version": version, "k": k, "t": t,
                    "values": self.table.get(names)}

    def _set(self, query: Any, base: dict[str, Any]) -> dict[str, Any]:
        def refuse(why: str) -> dict[str, Any]:
            with self.lock:
                version = self.table.version
            self.node.count("param.malformed")
            return {**base, "outcome": "refused", "version": version, "refused": {"*": why}}

        payload = query.payload
        if payload is None:
            return refuse("a set needs a msgpack payload {values: {name: value}}")
        data = payload.to_bytes()
        if len(data) > MAX_REQUEST:
            return refuse(f"request of {len(data)} bytes exceeds {MAX_REQUEST}")
        try:
            req = msgpack.unpackb(data, raw=False, strict_map_key=True)
        except Exception as e:
            return refuse(f"payload is not msgpack ({type(e).__name__})")
        if not isinstance(req, dict) or not isinstance(req.get("values"), dict):
            return refuse("payload must be a map with a 'values' map of name -> value")
        extra = set(req) - {"values", "expect_version", "who"}
        if extra:
            return refuse(f"unknown request field(s): {', '.join(sorted(map(str, extra)))[:80]}")
        who = req.get("who")
        who = who if isinstance(who, str) and who else "anonymous"
        return self.apply(req["values"], who[:200], "live", req.get("expect_version"))


class ParamClient:
    """A connect-only peer that talks to the parameter services of a running rig."""

    def __init__(self, rig: Any, timeout: float = 3.0, who: str | None = None):
        from .node import Node
        from .status import connect_only, endpoints_text

        self.rig = rig
        self.vehicle = rig.vehicle
        self.timeout = timeout
        self.who = who or default_who()
        self._endpoints = endpoints_text(rig)
        self.node = Node("param-client", connect_only(rig), listen=False)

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
                f"there, or it refused this session (secure profile: check the user and "
                f"password, e.g. HIL_ZENOH_USER / HIL_ZENOH_PASSWORD or --credentials)")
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
        from .messages import TopicDecoder

        dec = TopicDecoder()
        lock = threading.Lock()

        def on_sample(sample: Any) -> None:
            msg = dec("param", "param_event", sample.payload.to_bytes())
            if msg is not None:
                with lock:
                    callback(msg)

        return self.node.session.declare_subscriber(f"hil/{self.vehicle}/{node}/param",
                                                    on_sample)


class ScheduledSets:
    """The scenario's ``[[schedule]]`` changes that concern one node, as parameter sets, due
    by simulated time (applied through :meth:`ParamServer.apply`, like a live set)."""

    def __init__(self, scn: Any, node: str):
        from .params import scenario_changes

        self.items: list[tuple[float, dict[str, Any]]] = []
        for t, flat in getattr(scn, "schedule_sets", ()):
            per_node, _ = scenario_changes(flat)
            if node in per_node:
                self.items.append((float(t), per_node[node]))
        self.items.sort(key=lambda it: it[0])

    def due(self, t: float) -> list[dict[str, Any]]:
        """Changes whose time has come at step time ``t`` (as ``hil sim`` applies them)."""
        out = []
        while self.items and self.items[0][0] <= t + 1e-9:
            out.append(self.items.pop(0)[1])
        return out
