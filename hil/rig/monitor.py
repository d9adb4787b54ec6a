"""``hil status``: who is up on a running rig and how its topics are doing (the rig's
``ros2 node list`` + ``ros2 topic hz``).

It joins the rig as a connect-only Zenoh peer (``Participant("status", rig, listen=False)``:
no port of its own, no liveliness token, multicast scouting off like every rig session) on
the endpoints of the scenario's ``[rig]`` section, and for ``--duration`` seconds watches

- the nodes' liveliness tokens (``hil/<vehicle>/alive/*``): who is up, when each appeared or went;
- every topic of :data:`hil.transport.topics.TOPICS`: rate over the window against the
  registry's nominal rate (times the rig's speed, measured from ``plant/clock``: lockstep
  runs faster than real time), age of the last message, decode errors, stale per the
  registry's ``stale_after``;
- each node's latest ``diag``: state, its non-zero drop/error/reject/timeout counters, stats.

Exit status: 0 if at least one node answered, 1 if none did ("no rig node reachable at ..."),
2 for a user error (one ``error: ...`` line).
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from typing import Any, Mapping

from hil.transport.messages import TopicDecoder, json_safe
from hil.transport.session import connect_only, endpoints_text, undeclare_all
from hil.transport.topics import NODES, TOPICS, alive_key

PROBLEM_WORDS = ("drop", "error", "reject", "timeout")


# stats shown first in the table (all of them are in --json)
_STAT_PREFERENCE = ("real_time_factor", "t", "steps", "bus.load", "latency_nav_to_can_s.p50",
                    "tick_lateness_s", "lockstep_timeouts", "bus.frames_sent")


_MAX_TIMES = 100_000  # arrival times kept per topic (bounds memory at any rate)


class StatusError(ValueError):
    """A user error of ``hil status`` (exit status 2)."""


def _problem(name: str) -> bool:
    low = name.lower()
    return any(w in low for w in PROBLEM_WORDS)


class Monitor:
    """Subscribes to a vehicle's topics and liveliness tokens on an open session and keeps
    what :meth:`snapshot` needs. Callbacks only record (cheap, never raise into zenoh)."""

    def __init__(self, session: Any, vehicle: str, window: float = 2.0):
        self.session = session
        self.vehicle = vehicle
        self.window = float(window)
        self.t_start = time.monotonic()
        self._lock = threading.Lock()
        self._by_key = {t.key(vehicle): t for t in TOPICS}
        self._times: dict[str, deque] = {f"{t.node}/{t.name}": deque(maxlen=_MAX_TIMES)
                                         for t in TOPICS}
        self._count: dict[str, int] = {k: 0 for k in self._times}
        self._last: dict[str, float] = {}
        self._clock: deque = deque(maxlen=_MAX_TIMES)  # (wall monotonic, simulated t)
        self._diag: dict[str, tuple[float, dict]] = {}
        self._alive: dict[str, bool] = {}
        self._events: dict[str, list[tuple[float, str]]] = {}
        self._at_start: set[str] = set()
        self.decoder = TopicDecoder()
        self.callback_errors = 0
        self.other_keys = 0
        self._subs: list[Any] = []

    # -- set-up ----------------------------------------------------------------------------
    def start(self, get_timeout: float = 1.0) -> None:
        pattern = alive_key(self.vehicle, "*")
        self._subs.append(self.session.liveliness().declare_subscriber(
            pattern, self._on_alive, history=True))
        self._subs.append(self.session.declare_subscriber(f"hil/{self.vehicle}/**",
                                                          self._on_sample))
        try:
            replies = list(self.session.liveliness().get(pattern, timeout=get_timeout))
        except Exception:  # a zenoh error here only means: nobody answered
            replies = []
        now = time.monotonic()
        with self._lock:
            for r in replies:
                try:
                    name = str(r.ok.key_expr).rsplit("/", 1)[-1]
                except Exception:
                    continue
                self._at_start.add(name)
                if not self._alive.get(name):
                    self._alive[name] = True
                    self._events.setdefault(name, []).append((now - self.t_start, "up"))
            # tokens the history delivered before the get returned were up at start too
            self._at_start.update(n for n, up in self._alive.items() if up)

    def close(self) -> None:
        undeclare_all(self._subs)

    # -- callbacks -------------------------------------------------------------------------
    def _on_alive(self, sample: Any) -> None:
        try:
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            up = str(sample.kind).endswith("PUT")
            now = time.monotonic()
            with self._lock:
                if self._alive.get(name) != up:
                    self._alive[name] = up
                    self._events.setdefault(name, []).append(
                        (now - self.t_start, "up" if up else "down"))
        except Exception:
            self.callback_errors += 1

    def _on_sample(self, sample: Any) -> None:
        try:
            now = time.monotonic()
            t = self._by_key.get(str(sample.key_expr))
            if t is None:
                with self._lock:
                    self.other_keys += 1
                return
            label = f"{t.node}/{t.name}"
            payload = sample.payload.to_bytes()
            with self._lock:
                msg = self.decoder(label, t.message, payload)
                if msg is None:
                    return
                self._times[label].append(now)
                self._count[label] += 1
                self._last[label] = now
                if t.message == "clock":
                    self._clock.append((now, msg["t"]))
                elif t.message == "diag":
                    self._diag[t.node] = (now, msg)
        except Exception:
            self.callback_errors += 1

    # -- results ---------------------------------------------------------------------------
    def reached(self) -> bool:
        with self._lock:
            return bool(self._alive) or any(self._count.values()) or bool(self.decoder.errors)

    def snapshot(self, rig: Any = None, window: float | None = None) -> dict[str, Any]:
        """Everything seen, rates over the last ``window`` seconds (default: the monitor's)."""
        now = time.monotonic()
        w = self.window if window is None else float(window)
        with self._lock:
            since = now - self.t_start
            span = min(w, since) if since > 0 else w
            lo = now - w
            for q in list(self._times.values()) + [self._clock]:
                while q and (q[0][0] if isinstance(q[0], tuple) else q[0]) < lo - 1.0:
                    q.popleft()  # keep a second of slack; bounded anyway
            speed = _speed([c for c in self._clock if c[0] >= lo])
            if speed is None and rig is not None and rig.clock == "wall":
                speed_used = float(rig.time_scale)
            else:
                speed_used = speed
            topics: dict[str, Any] = {}
            for t in TOPICS:
                label = f"{t.node}/{t.name}"
                n = sum(1 for x in self._times[label] if x >= lo)
                last = self._last.get(label)
                age = None if last is None else now - last
                topics[label] = {
                    "key": t.key(self.vehicle), "message": t.message,
                    "rate_hz": n / span if span > 0 else 0.0, "messages_in_window": n,
                    "messages_total": self._count[label], "nominal_hz": t.rate_hz,
                    "expected_hz": None if speed_used is None else t.rate_hz * speed_used,
                    "age_s": age, "stale_after_s": t.stale_after,
                    # an event topic (rate 0, e.g. parameter sets) is never stale
                    "stale": t.rate_hz > 0 and (age is None or age > t.stale_after),
                    "decode_errors": self.decoder.errors.get(label, 0),
                    "last_decode_error": self.decoder.last_error.get(label, ""),
                }
            names = list(NODES) + sorted(set(self._alive) - set(NODES))
            nodes: dict[str, Any] = {}
            for name in names:
                ev = self._events.get(name, [])
                ups = [t for t, k in ev if k == "up"]
                downs = [t for t, k in ev if k == "down"]
                d = self._diag.get(name)
                diag = None
                if d is not None:
                    t_rx, msg = d
                    diag = {"t": msg["t"], "state": msg["state"], "age_s": now - t_rx,
                            "problems": {k: v for k, v in sorted(msg["counters"].items())
                                         if _problem(k) and v},
                            "counters": dict(msg["counters"]), "stats": dict(msg["stats"])}
                nodes[name] = {
                    "alive": bool(self._alive.get(name)),
                    "up_at_start": name in self._at_start,
                    "appeared_s": ups[0] if ups else None,
                    "disappeared_s": downs[-1] if downs and not self._alive.get(name) else None,
                    "events": [{"t_s": t, "event": k} for t, k in ev],
                    "diag": diag,
                }
            reached = bool(self._alive) or any(self._count.values()) \
                or bool(self.decoder.errors)
            return {
                "vehicle": self.vehicle, "window_s": span, "elapsed_s": since,
                "speed": speed, "reached": reached,
                "nodes_alive": sorted(n for n, up in self._alive.items() if up),
                "nodes": nodes, "topics": topics,
                "decode_errors": sum(self.decoder.errors.values()),
                "callback_errors": self.callback_errors, "other_keys": self.other_keys,
            }


def _speed(clock: list[tuple[float, float]]) -> float | None:
    """Simulated seconds per wall second, from the plant's clock ticks (None if too few)."""
    if len(clock) < 2:
        return None
    (w0, t0), (w1, t1) = clock[0], clock[-1]
    if w1 - w0 < 0.1 or t1 < t0:
        return None
    return (t1 - t0) / (w1 - w0)


def collect(rig: Any, duration: float = 2.0, handle_signals: bool = False) -> dict[str, Any]:
    """Open a connect-only session, watch for ``duration`` s, return the snapshot (the JSON
    of ``hil status --json``). ``handle_signals``: SIGTERM/SIGINT end the window early."""
    from hil.runtime import install_stop_handlers
    from hil.transport.participant import Participant

    with Participant("status", connect_only(rig), listen=False) as node:
        if handle_signals:
            install_stop_handlers(node.stop)
        mon = Monitor(node.session, rig.vehicle, duration)
        try:
            mon.start(get_timeout=min(1.0, duration))
            end = mon.t_start + duration
            while not node.stop.is_set():
                left = end - time.monotonic()
                if left <= 0:
                    break
                node.stop.wait(min(left, 0.1))
            snap = mon.snapshot(rig)
        finally:
            mon.close()
    snap["endpoints"] = endpoints_text(rig)
    return snap


def _fmt(v: Any, spec: str = ".1f", none: str = "-") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return none
    return format(v, spec)


def _age(v: float | None) -> str:
    if v is None:
        return "never"
    return f"{v * 1e3:.0f} ms" if v < 1.0 else f"{v:.1f} s"


def _stats_text(stats: Mapping[str, float], n: int = 4) -> str:
    keys = [k for k in _STAT_PREFERENCE if k in stats]
    keys += [k for k in sorted(stats) if k not in keys]
    return " ".join(f"{k}={stats[k]:.4g}" for k in keys[:n])


def render_text(snap: Mapping[str, Any]) -> str:
    out: list[str] = []
    sp = snap.get("speed")
    speed = f", rig at {sp:.1f}x real time" if sp else ""
    out.append(f"hil status: vehicle {snap['vehicle']} via {snap.get('endpoints', '?')} "
               f"(window {snap['window_s']:.1f} s{speed})")
    if not snap["reached"]:
        out.append(f"no rig node reachable at {snap.get('endpoints', '?')}")
        return "\n".join(out)
    out.append("")
    out.append(f"{'NODE':<11} {'ALIVE':<6} {'SINCE':<16} {'STATE':<17} {'DIAG AGE':<9} "
               f"PROBLEMS / STATS")
    for name, n in snap["nodes"].items():
        if n["alive"]:
            since = "start" if n["up_at_start"] else f"up +{n['appeared_s']:.2f} s"
        elif n["disappeared_s"] is not None:
            since = f"gone +{n['disappeared_s']:.2f} s"
        else:
            since = "never seen"
        d = n["diag"]
        state = d["state"] if d else "-"
        dage = _age(d["age_s"]) if d else "no diag"
        probs = ""
        if d:
            probs = " ".join(f"{k}={v:g}" for k, v in d["problems"].items()) or "no problems"
            st = _stats_text(d["stats"])
            probs = f"{probs}; {st}" if st else probs
        out.append(f"{name:<11} {'yes' if n['alive'] else 'NO':<6} {since:<16} {state:<17} "
                   f"{dage:<9} {probs}")
    out.append("")
    out.append(f"{'TOPIC':<20} {'RATE Hz':>9} {'NOMINAL':>8} {'EXPECTED':>9} {'AGE':>9} "
               f"{'STALE':>6} {'ERRORS':>7}")
    for label, t in snap["topics"].items():
        out.append(f"{label:<20} {_fmt(t['rate_hz']):>9} {_fmt(t['nominal_hz']):>8} "
                   f"{_fmt(t['expected_hz']):>9} {_age(t['age_s']):>9} "
                   f"{'STALE' if t['stale'] else 'ok':>6} {t['decode_errors']:>7}")
        if t["last_decode_error"]:
            out.append(f"{'':<20} last decode error: {t['last_decode_error']}")
    if snap.get("callback_errors"):
        out.append(f"status callback errors: {snap['callback_errors']}")
    return "\n".join(out)


def _dumps(snap: Mapping[str, Any], indent: int | None = 2) -> str:
    return json.dumps(json_safe(dict(snap)), indent=indent)
