"""The parameter service over Zenoh: a queryable per node, an audit event per set, a client.

Keys (``hil/<vehicle>/param/<node>``, see hil/transport/topics.py ``param_key``):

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
from typing import TYPE_CHECKING, Any, Callable, Mapping

import msgpack

from hil.transport.topics import param_key

if TYPE_CHECKING:  # the client side (hil param) must not load the declarations' cores
    from hil.params.declarations import ParamTable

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
            if qk != self.key:  # a set names one node's key exactly: no wildcard ever sets
                self.node.count("param.wildcard_sets")
                with self.lock:
                    version = self.table.version
                return {**base, "outcome": "refused", "version": version, "refused": {
                    "*": f"a set must name one node exactly ({self.key}), not {qk[:80]!r}"}}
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


class ScheduledSets:
    """The scenario's ``[[schedule]]`` changes that concern one node, as parameter sets, due
    by simulated time (applied through :meth:`ParamServer.apply`, like a live set)."""

    def __init__(self, scn: Any, node: str):
        from hil.params.declarations import scenario_changes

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
