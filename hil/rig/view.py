"""``hil view``: the live rig in Foxglove — a bridge from the rig's Zenoh topics to the Foxglove
WebSocket protocol (the ``foxglove-sdk`` package's server).

It joins a running rig as a connect-only Zenoh peer (like ``hil status``: no port of its own,
no liveliness token, so it attaches to any rig — lockstep, wall, or one with real hardware in
it) and serves, on ``ws://HOST:PORT`` (127.0.0.1:8765 by default):

- every registry topic (hil.transport.topics) on a channel named by its key
  (``hil/<vehicle>/plant/nav``) with the JSON schema ``run.mcap`` records it with
  (:func:`hil.rig.recorder.message_schema`: one source, so a layout made on a recording works
  live and the other way round); ``/can`` with the DBC-decoded frames (the recorder's
  :class:`~hil.rig.recorder.CanRecords`), read off the rig's bus while a client subscribes;
- ``/log`` (``foxglove.Log``): nodes up, gone (died or stopped) and hung, node states, every
  parameter set (accepted or refused, with the reason), limit hits, stale feedback, faults
  the launcher injected, messages a node refused;
- a 3-D scene: ``/tf`` (``foxglove.FrameTransform``: ``world`` (NED) -> ``vehicle`` from the
  true state, and ``map`` (z up, for display) -> ``world``), ``/scene``
  (``foxglove.SceneUpdate``: the vehicle's body and its four fins posed by the true state and
  the actuator state, the reference path as a line strip, the desired point, the water
  current as an arrow, the vehicle's trail);
- ``/view/diag``: the bridge's own diagnostics (the ``diag`` schema), once a second.

Message times are the rig's simulated time (``t`` of each message; topics without one carry the
latest simulated time seen), and the server's time (Foxglove's time capability) is broadcast
from the plant's clock, so a lockstep run shows simulated, not wall, time.

The Parameters panel is the live parameter service: parameters are ``<node>.<name>``
(``controller.K_y``); get, set and subscribe go to ``hil/<vehicle>/param/<node>`` through
:class:`hil.params.client.ParamClient` — the nodes' own validation, all or nothing per request
(a request names one node's parameters: a node's set is atomic, two nodes' sets could not be),
versions and audit (``who`` names the Foxglove client). A refused set leaves every value as it
was and says why on ``/log`` and in the client's status bar. ``read_only`` (the secure
profile's read-only users) refuses every set with that reason; values then come from the
parameter events the view sees.

It never blocks the rig: the Zenoh callbacks only hand the raw sample to a bounded queue (a full
queue drops and counts, ``drop.queue``); one worker thread takes what arrived every
``BATCH_S`` (one wake-up for many messages, not one each), decodes, encodes and logs to the
SDK, which never blocks either: each client has its own outbox of ``BACKLOG`` messages, the
oldest dropped when a client does not read (the SDK reports that once per client, counted as
``clients.outbox_full``). A channel is sent at most ``max_rate`` messages a wall second
(``MAX_RATE`` by default; /can per frame id): above every rate of a wall-clock run (feedback,
the fastest, is 50 Hz), so only a run faster than real time (lockstep) is thinned for the
viewer — what was left out is counted (``decimated.<channel>``) and ``run.mcap`` has every
one. Every message the events on /log need is decoded (clock, applied, feedback, the states,
parameter sets...); nav, truth and command beyond the rate are left out unread, their MAC
not checked, nor decoded (``THINNED``: the scene, the trail and the time take a sample now and
then; the trail's points are then further apart; a forgery among them is the recorder's to
count). A forgery never takes a share of the rate. ``max_rate`` 0 takes and sends every
message.

What nobody watches is not received: the topics of every step but the clock (``ON_DEMAND``:
nav, truth, command, applied, feedback) are subscribed only while a client's subscriptions
need them (their own channel; /scene or /tf: truth and command; /log: all five, for limit
hits, stale feedback and hangs), so a view without a client costs a lockstep run the clock's
one message a step. A hang is judged only on topics subscribed, from their first message.
"""

from __future__ import annotations

import json
import logging
import math
import os
import socket
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Iterable

from hil.params.service import ParamServiceError, default_who
from hil.rig.node import SUPERVISOR_ENV, SUPERVISOR_POLL
from hil.rig.plant import LOCKSTEP_TIMEOUT
from hil.rig.recorder import CAN_SCHEMA, CAN_TOPIC, CanRecords, message_schema, to_json
from hil.rig.supervisor import HANG_PERIODS, HANG_RULES
from hil.rig.view_defaults import DEFAULT_PORT, MAX_RATE, max_rate_ok
from hil.transport.auth import REPLAY_WINDOW, ReplayGuard, Signer
from hil.transport.messages import TopicDecoder, json_safe
from hil.transport.session import undeclare_all
from hil.transport.topics import NODES, TOPICS, alive_key

__all__ = ["ViewBridge", "ViewError", "CHANNELS", "DEFAULT_PORT", "MAX_RATE", "QUEUE_MAX",
           "BACKLOG", "channel_topics", "param_name", "split_param_name"]

QUEUE_MAX = 4096  # samples between the Zenoh callbacks and the worker; beyond: dropped, counted
BATCH_S = 0.01  # s between two turns of the worker (it takes everything that arrived)
BURST = 10  # messages a channel may send at once above max_rate (jitter of a wall run)
# topics whose every message the view does not need (their channel, the time, the scene, the
# trail, the desired point take a sample now and then): beyond max_rate they are left out
# before decoding. The others are decoded whole (the events on /log: the clock's last tick,
# limit hits, stale feedback, states, parameter sets...), their channels thinned on sending.
THINNED = frozenset({"nav", "truth", "command"})
# topics of every step that the view subscribes to only while a client asks for something that
# needs them (their channel; /scene or /tf: truth and command; /log: all, for limit hits,
# stale feedback and hangs): a view nobody watches costs a lockstep run one message a step,
# the plant's clock (the time, the run's end), plus the low-rate topics
ON_DEMAND = frozenset({"nav", "truth", "command", "applied", "feedback"})
FOR_SCENE = frozenset({"truth", "command"})  # the pose, the trail and the desired point
BACKLOG = 256  # messages the SDK holds for a client that does not read (then drops the oldest)
SCENE_HZ = 10.0  # wall-clock rate of the scene updates at most
TRAIL_HZ = 2.0  # ... and of the trail in them (up to TRAIL_POINTS points: 1 ms to build)
TF_HZ = 50.0  # wall-clock rate of the vehicle's transform at most
TIME_HZ = 50.0  # wall-clock rate of the server-time broadcast at most
STATIC_EVERY_S = 2.0  # the reference path and the display frame, again (late subscribers)
TRAIL_POINTS = 1200  # vehicle positions in the trail (bounded)
TRAIL_STEP_M = 0.25  # a trail point every this many metres of travel
EVENTS_PER_S = 20  # /log lines a second at most (a flood is counted, not echoed)
DIAG_PERIOD = 1.0  # s between two /view/diag messages
HANG_CHECK_S = 0.25  # s between two looks for a hung node (and at what clients watch)
PARAM_TIMEOUT = 3.0  # s for a node's parameter service to answer

# the view's own channels (besides one per registry topic)
LOG_TOPIC, SCENE_TOPIC, TF_TOPIC, DIAG_TOPIC = "/log", "/scene", "/tf", "/view/diag"
CHANNELS = (CAN_TOPIC, LOG_TOPIC, SCENE_TOPIC, TF_TOPIC, DIAG_TOPIC)
DISPLAY_FRAME, WORLD_FRAME, VEHICLE_FRAME = "map", "world", "vehicle"
SOURCE_LOGGER = "foxglove.websocket.connected_client.send_lossy"  # the SDK's "outbox full"


class ViewError(ValueError):
    """A user error of ``hil view`` (exit status 2)."""


def channel_topics(vehicle: str) -> list[str]:
    """Every channel the bridge advertises for ``vehicle`` (registry topics by key, then the
    view's own)."""
    return [t.key(vehicle) for t in TOPICS] + list(CHANNELS)


def param_name(node: str, name: str) -> str:
    return f"{node}.{name}"


def split_param_name(full: Any) -> tuple[str, str] | None:
    """``controller.K_y`` -> (``controller``, ``K_y``); None if it names no rig node."""
    if not isinstance(full, str) or "." not in full:
        return None
    node, name = full.split(".", 1)
    return (node, name) if node in NODES and name else None


# -- geometry (NED world, body x forward, y starboard, z down) ----------------------------------
def _quat_zyx(phi: float, theta: float, psi: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of the rotation R_z(psi) R_y(theta) R_x(phi): body -> world."""
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy)


def _finite(*vals: Any) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals)


class _Rate:
    """At most ``hz`` a second (wall clock)."""

    def __init__(self, hz: float) -> None:
        self.period, self.next = 1.0 / hz, 0.0

    def due(self, now: float, force: bool = False) -> bool:
        """Whether one is due now (``force``: it is, whatever the rate); the next from now."""
        if now < self.next and not force:
            return False
        self.next = now + self.period
        return True


class _Throttle:
    """At most ``hz`` messages a second per key, with a burst of BURST (a token bucket: a
    channel at its rate with jitter is never thinned); ``hz`` 0: every message."""

    def __init__(self, hz: float) -> None:
        self.hz = float(hz)
        self._buckets: dict[Any, list[float]] = {}  # key -> [tokens, time]

    def ready(self, key: Any, now: float) -> bool:
        """Whether :meth:`allow` would let a message through now (takes nothing)."""
        if self.hz <= 0:
            return True
        b = self._buckets.get(key)
        return b is None or b[0] + (now - b[1]) * self.hz >= 1.0

    def allow(self, key: Any, now: float) -> bool:
        if self.hz <= 0:
            return True
        b = self._buckets.get(key)
        if b is None:
            self._buckets[key] = [BURST - 1.0, now]
            return True
        tokens = min(float(BURST), b[0] + (now - b[1]) * self.hz)
        b[1] = now
        if tokens >= 1.0:
            b[0] = tokens - 1.0
            return True
        b[0] = tokens
        return False


class _Route:
    """What the worker needs of one registry topic, made once (not per message)."""

    __slots__ = ("key", "label", "message", "thin", "stamped", "handler", "sent", "decimated",
                 "foreign", "foreign_label")

    def __init__(self, bridge: "ViewBridge", t: Any) -> None:
        self.message = t.message
        self.key = t.key(bridge.vehicle)
        self.label = f"{t.node}/{t.name}"
        self.thin = t.name in THINNED and bridge.max_rate > 0
        self.stamped = t.rate_hz > 0 and t.name != "diag"  # its t is the simulated time
        self.handler = getattr(bridge, f"_on_{t.name}", _ignore)
        self.sent, self.decimated = f"sent.{self.key}", f"decimated.{self.key}"
        self.foreign, self.foreign_label = f"foreign.{self.label}", f"foreign/{self.label}"


class _OutboxCounter(logging.Handler):
    """Counts the SDK's "outbox for client ... full" reports (one per client that stopped
    reading: from then on the SDK drops that client's oldest messages)."""

    def __init__(self, bridge: "ViewBridge") -> None:
        super().__init__(logging.INFO)
        self.bridge = bridge

    def emit(self, record: logging.LogRecord) -> None:
        try:
            if "full" in record.getMessage():
                self.bridge.count("clients.outbox_full")
                self.bridge._event("view", "warning", f"a Foxglove client stopped reading: "
                                   f"{record.getMessage()} (its oldest messages are dropped "
                                   f"until it reads again)")
        except Exception:
            pass


class ViewBridge:
    """One live view of one rig. :meth:`start` opens the Zenoh session and the WebSocket
    server; :meth:`close` ends both. Thread-safe where it must be: Zenoh callbacks, the SDK's
    listener callbacks and the worker meet only at the queue and under ``_lock``."""

    def __init__(self, scn: Any, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 read_only: bool = False, user: str = "", auth_key: bytes | None = None,
                 run_dir: Path | None = None, queue_max: int = QUEUE_MAX,
                 backlog: int = BACKLOG, max_rate: float = MAX_RATE) -> None:
        self.scn, self.rig = scn, scn.rig
        self.vehicle = self.rig.vehicle
        self.host, self.port = host, int(port)
        self.read_only, self.user = bool(read_only), user
        self.run_dir = Path(run_dir) if run_dir else None
        self.backlog = int(backlog)
        self.lockstep = self.rig.clock == "lockstep"
        self.stop = threading.Event()
        if not max_rate_ok(max_rate):
            raise ViewError(f"max_rate must be a number >= 0 (0: every message), got "
                            f"{max_rate!r}")
        self.max_rate = float(max_rate)
        self._throttle = _Throttle(self.max_rate)
        # the hand-over from the Zenoh callbacks and the CAN reader to the worker: appends and
        # pops of a deque are atomic, and nobody waits on it (the worker looks every BATCH_S)
        self._q: deque = deque()
        self.queue_max = int(queue_max)
        self._lock = threading.Lock()
        self.counters: dict[str, float] = {}
        self.stats: dict[str, float] = {}
        self.state = "init"
        self.decoder = TopicDecoder()
        self.by_key = {t.key(self.vehicle): t for t in TOPICS}
        self._routes: dict[Any, _Route] = {}  # topic -> what the worker needs of it
        self.signer = Signer(auth_key) if auth_key else None
        self._guards: dict[str, ReplayGuard] = {}
        self.who_base = default_who()
        # what the worker keeps
        self.t_sim = 0.0  # latest simulated time seen (s)
        self.started = False  # the plant has stepped
        self.ended = False  # the plant's last tick (clock stop) has been seen
        self._last_seen: dict[str, float] = {}  # node/topic -> monotonic time
        self._alive: dict[str, bool] = {}
        self._hung: set[str] = set()
        self._states: dict[str, str] = {}
        self._stale = False
        self._events: deque = deque()  # times of the last /log lines (rate limit)
        self._trail: deque = deque(maxlen=TRAIL_POINTS)
        self._truth: dict[str, Any] | None = None
        self._t_ref: float | None = None  # the latest command's reference time
        self._desired: tuple[float, tuple[float, float, float]] | None = None  # (t_ref, point)
        self._lim_raw: dict[str, Any] = {}  # applied's last limit flags, per axis
        self._scene_rate, self._tf_rate = _Rate(SCENE_HZ), _Rate(TF_HZ)
        self._trail_rate = _Rate(TRAIL_HZ)
        self._trail_n = 0  # points ever added to the trail
        self._trail_sent = -1  # ... when it was last sent (-1: send it with the next scene)
        self._time_rate = _Rate(TIME_HZ)
        self._static_due = 0.0
        # parameters: last values per node (gets and events), names clients subscribed to
        self._values: dict[str, dict[str, Any]] = {}
        self._param_subs: set[str] = set()
        self._param_lock = threading.Lock()  # one parameter request at a time
        self._clients: dict[int, int] = {}  # client id -> its subscriptions
        self._path_points = self._reference_points()
        veh = scn.vehicle
        self.length = float(getattr(veh, "length", 1.6) or 1.6)
        self.diameter = float(getattr(veh, "diameter", 0.19) or 0.19)
        self.server: Any = None
        self.node: Any = None
        self.params: Any = None
        self._threads: list[threading.Thread] = []
        self._subs: list[Any] = []
        # the per-step topics subscribed on demand (name -> Zenoh subscriber), what clients
        # watch changed (the SDK's listener says so; the worker also looks every HANG_CHECK_S)
        self._demand_subs: dict[str, Any] = {}
        self._demand = {t.name: t for t in TOPICS if t.name in ON_DEMAND}
        self._demand_dirty = False
        self._outbox_handler: _OutboxCounter | None = None

    # -- counters ----------------------------------------------------------------------------
    def count(self, name: str, n: float = 1) -> None:
        with self._lock:
            self.counters[name] = self.counters.get(name, 0) + n

    def diag_message(self) -> dict[str, Any]:
        with self._lock:
            counters = {**self.counters, **self.decoder.counters()}
            stats = dict(self.stats)
            stats["clients.subscribed"] = float(len(self._clients))
            stats["queue.depth"] = float(len(self._q))
            stats["max_rate"] = self.max_rate
        return {"t": float(self.t_sim), "node": "view", "state": self.state,
                "counters": {k: float(v) for k, v in counters.items()},
                "stats": {k: float(v) for k, v in stats.items()}}

    # -- start / stop -----------------------------------------------------------------------
    def start(self) -> "ViewBridge":
        import foxglove
        from foxglove.channels import FrameTransformChannel, LogChannel, SceneUpdateChannel
        from foxglove.websocket import Capability

        from hil.params.client import ParamClient
        from hil.transport.participant import Participant
        from hil.transport.session import connect_only

        # the SDK logs through Python's logging from the level set once per process: INFO, for
        # its "outbox full" line; its other INFO lines (clients registered...) stay quiet
        logging.getLogger("foxglove").setLevel(logging.WARNING)
        sdk_log = logging.getLogger(SOURCE_LOGGER)
        sdk_log.setLevel(logging.INFO)
        self._outbox_handler = _OutboxCounter(self)
        sdk_log.addHandler(self._outbox_handler)
        foxglove.set_log_level("INFO")  # only the first call of a process has an effect
        self.ctx = foxglove.Context()
        self.channels: dict[str, Any] = {}
        for t in TOPICS:
            name, schema = message_schema(t.message)
            self.channels[t.key(self.vehicle)] = foxglove.Channel(
                t.key(self.vehicle), schema=foxglove.Schema(
                    name=name, encoding="jsonschema", data=json.dumps(schema).encode()),
                message_encoding="json", context=self.ctx)
        self.channels[CAN_TOPIC] = foxglove.Channel(CAN_TOPIC, schema=foxglove.Schema(
            name=CAN_SCHEMA["title"], encoding="jsonschema",
            data=json.dumps(CAN_SCHEMA).encode()), message_encoding="json", context=self.ctx)
        dname, dschema = message_schema("diag")
        self.channels[DIAG_TOPIC] = foxglove.Channel(DIAG_TOPIC, schema=foxglove.Schema(
            name=dname, encoding="jsonschema", data=json.dumps(dschema).encode()),
            message_encoding="json", context=self.ctx)
        self.log_ch = LogChannel(LOG_TOPIC, context=self.ctx)
        self.scene_ch = SceneUpdateChannel(SCENE_TOPIC, context=self.ctx)
        self.tf_ch = FrameTransformChannel(TF_TOPIC, context=self.ctx)
        self._foreign: dict[str, Any] = {}
        self.node = Participant("view", connect_only(self.rig), listen=False)
        try:
            self.params = ParamClient(self.rig, timeout=PARAM_TIMEOUT, who=self.who_base)
            for expr in self._always_keys():
                self._subs.append(self.node.session.declare_subscriber(expr, self._on_sample))
            self._subs.append(self.node.session.liveliness().declare_subscriber(
                alive_key(self.vehicle, "*"), self._on_alive, history=True))
            try:
                self.server = foxglove.start_server(
                    name=f"hil view {self.vehicle}", host=self.host, port=self.port,
                    capabilities=[Capability.Parameters, Capability.Time],
                    server_listener=_Listener(self), context=self.ctx,
                    message_backlog_size=self.backlog)
            except Exception as e:
                raise ViewError(f"cannot serve on {self.host}:{self.port}: {e}") from None
        except BaseException:
            self._close_sessions()
            raise
        self.port = int(self.server.port)
        self.state = "active"
        for target, name in ((self._work, "view-worker"), (self._read_can, "view-can")):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)
        if int(os.environ.get(SUPERVISOR_ENV, "0") or 0):
            th = threading.Thread(target=self._watch_supervisor, name="view-supervisor",
                                  daemon=True)
            th.start()
        return self

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _watch_supervisor(self) -> None:
        """Started by ``hil launch --view``: stop when the launcher is gone, as a node does."""
        parent = int(os.environ.get(SUPERVISOR_ENV, "0") or 0)
        while not self.stop.wait(SUPERVISOR_POLL):
            if os.getppid() != parent:
                self.count("supervisor_lost")
                self.state = "supervisor_lost"
                self.stop.set()

    def run(self) -> int:
        """Serve until :attr:`stop` is set (SIGTERM/SIGINT in ``hil view``), then close."""
        try:
            while not self.stop.wait(0.2):
                pass
        finally:
            self.close()
        return 0

    def close(self) -> None:
        self.stop.set()
        for th in self._threads:
            th.join(timeout=5.0)
        self._threads = []
        try:
            self.write_final_diag()
        finally:
            if self.server is not None:
                try:
                    self.server.stop()
                except Exception:
                    pass
                self.server = None
            self._close_sessions()
            if self._outbox_handler is not None:
                logging.getLogger(SOURCE_LOGGER).removeHandler(self._outbox_handler)
                self._outbox_handler = None

    def _always_keys(self) -> list[str]:
        """The key expressions subscribed for the bridge's whole life: every registry topic
        not on demand, one expression per topic name (``hil/<vehicle>/*/diag``...)."""
        names = sorted({t.name for t in TOPICS if t.name not in ON_DEMAND})
        return [f"hil/{self.vehicle}/*/{n}" for n in names]

    def _wanted(self) -> set[str]:
        """The on-demand topics what the clients subscribed to needs now."""
        want = {n for n, t in self._demand.items()
                if self.channels[t.key(self.vehicle)].has_sinks()}
        if self.scene_ch.has_sinks() or self.tf_ch.has_sinks():
            want |= FOR_SCENE
        if self.log_ch.has_sinks():
            want |= ON_DEMAND  # limit hits, stale feedback, hangs
        return want

    def _update_subscriptions(self) -> None:
        """Subscribe to the on-demand topics that are wanted, and leave those no longer
        wanted (the worker's thread: Zenoh's own callbacks never declare). A topic's silence
        is judged only while it is subscribed, from its first message after."""
        self._demand_dirty = False
        want = self._wanted()
        for name, t in self._demand.items():
            label = f"{t.node}/{t.name}"
            sub = self._demand_subs.get(name)
            if name in want and sub is None:
                self._last_seen.pop(label, None)
                if name == "applied":  # the flags and staleness as from now
                    self._lim_raw = {}
                elif name == "feedback":
                    self._stale = False
                self._demand_subs[name] = self.node.session.declare_subscriber(
                    t.key(self.vehicle), self._on_sample)
                self.count("subscriptions.declared")
            elif name not in want and sub is not None:
                undeclare_all([self._demand_subs.pop(name)])
                self._last_seen.pop(label, None)
        with self._lock:
            self.stats["subscriptions.on_demand"] = float(len(self._demand_subs))

    def _close_sessions(self) -> None:
        undeclare_all(self._subs)
        undeclare_all(list(self._demand_subs.values()))
        self._demand_subs.clear()
        for c in (self.params, self.node):
            if c is not None:
                try:
                    c.close()
                except Exception:
                    pass
        self.params = self.node = None

    def write_final_diag(self) -> None:
        if self.run_dir is None:
            return
        from hil.results.rundir import final_diag_path

        try:
            final_diag_path(self.run_dir, "view").write_text(
                json.dumps(json_safe(self.diag_message()), indent=1) + "\n")
        except OSError:
            pass

    # -- Zenoh callbacks: hand over, never block ---------------------------------------------
    def _put(self, item: tuple) -> None:
        if len(self._q) >= self.queue_max:
            self.count("drop.queue")
        else:
            self._q.append(item)

    def _on_sample(self, sample: Any) -> None:
        try:
            t = self.by_key.get(str(sample.key_expr))
            if t is None:
                return
            att = sample.attachment
            self._put(("z", t, sample.payload.to_bytes(), None if att is None else
                       att.to_bytes(), time.monotonic()))
        except Exception:
            self.count("callback_errors")

    def _on_alive(self, sample: Any) -> None:
        try:
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            self._put(("alive", name, str(sample.kind).endswith("PUT"), time.monotonic()))
        except Exception:
            self.count("callback_errors")

    # -- the CAN side: read while someone watches /can ----------------------------------------
    def _read_can(self) -> None:
        from hil.transport.can.bus import open_bus
        from hil.transport.can.config import BusConfig

        bus = None
        try:
            while not self.stop.is_set():
                if not self.channels[CAN_TOPIC].has_sinks():
                    if bus is not None:
                        bus.close()
                        bus = None
                    self.stop.wait(0.2)
                    continue
                if bus is None:
                    try:
                        bus = open_bus(BusConfig.from_dict({**self.rig.can, "pace": False}))
                    except Exception as e:
                        self.count("can.open_errors")
                        self._event("view", "error", f"cannot open the rig's CAN bus for "
                                    f"{CAN_TOPIC}: {e}")
                        self.stop.wait(5.0)
                        continue
                f = bus.recv(0.1)
                if f is None:
                    continue
                while f is not None:  # what queued up since the last turn, then a pause
                    self._put(("can", f.arbitration_id, bytes(f.data), bool(f.is_extended_id),
                               time.monotonic()))
                    f = bus.recv(0.0)
                self.stop.wait(BATCH_S)
        finally:
            if bus is not None:
                bus.close()

    # -- the worker ---------------------------------------------------------------------------
    def _work(self) -> None:
        can_records = CanRecords()
        next_diag = time.monotonic()
        next_hang = time.monotonic()
        lag: deque = deque(maxlen=2048)
        depth_max = 0
        q = self._q
        can_ch = self.channels[CAN_TOPIC]
        while not self.stop.wait(BATCH_S):
            now = time.monotonic()
            depth_max = max(depth_max, len(q))
            while q:
                item = q.popleft()
                lag.append(now - item[-1])
                try:
                    if item[0] == "z":
                        self._handle(item[1], item[2], item[3], item[4])
                    elif item[0] == "can":
                        if not can_ch.has_sinks():
                            continue
                        if self._throttle.allow(("can", item[1]), item[4]):
                            self._log_json(CAN_TOPIC, can_records(item[1], item[2], item[3]))
                        else:
                            self.count(f"decimated.{CAN_TOPIC}")
                    elif item[0] == "alive":
                        self._handle_alive(item[1], item[2])
                except Exception:
                    self.count("worker_errors")
            now = time.monotonic()
            try:
                if now >= next_hang or self._demand_dirty:
                    next_hang = now + HANG_CHECK_S
                    self._update_subscriptions()
                    self._check_hangs(now)
                if now >= self._static_due:
                    self._static_due = now + STATIC_EVERY_S
                    self._publish_static()
                if now >= next_diag:
                    next_diag = now + DIAG_PERIOD
                    if lag:
                        ordered = sorted(lag)
                        with self._lock:
                            self.stats["lag_s.p50"] = ordered[len(ordered) // 2]
                            self.stats["lag_s.max"] = ordered[-1]
                            self.stats["queue.depth_max"] = float(depth_max)
                    self._log_json(DIAG_TOPIC, self.diag_message())
            except Exception:
                self.count("worker_errors")

    def _log_json(self, topic: str, msg: dict[str, Any]) -> None:
        ch = self.channels[topic]
        if ch.has_sinks():
            ch.log(to_json(msg), log_time=self._ns(self.t_sim))
            self.count(f"sent.{topic}")

    @staticmethod
    def _ns(t: float) -> int:
        return max(0, int(round(t * 1e9))) if math.isfinite(t) else 0

    def _handle(self, t: Any, payload: bytes, mac: bytes | None, now: float) -> None:
        r = self._routes.get(t)
        if r is None:
            r = self._routes[t] = _Route(self, t)
        key = r.key
        if r.thin and not self._throttle.ready(key, now):
            self.count(r.decimated)  # beyond the rate: left out unread (nothing needs it)
            return
        if self.signer is not None and not self._genuine(key, payload, mac):
            self.count(r.foreign)  # (before the rate's share is taken: forgeries take none)
            msg = self.decoder(r.foreign_label, r.message, payload)
            if msg is not None:
                self._event(t.node, "warning", f"a message on {r.label} not signed by the "
                            f"rig (or a replay): shown on foreign/{key}")
                self._log_foreign(key, r.message, msg)
            return
        if r.thin:
            self._throttle.allow(key, now)
        msg = self.decoder(r.label, r.message, payload)
        if msg is None:
            return
        self._last_seen[r.label] = now
        ts = msg.get("t")
        stamped = r.stamped and _finite(ts)
        if stamped:
            self.t_sim = float(ts)
        ch = self.channels[key]
        if ch.has_sinks():
            if r.thin or self._throttle.allow(key, now):
                ch.log(to_json(msg), log_time=self._ns(float(ts) if stamped else self.t_sim))
                self.count(r.sent)
            else:
                self.count(r.decimated)
        r.handler(t.node, msg, now)

    def _genuine(self, key: str, payload: bytes, mac: bytes | None) -> bool:
        assert self.signer is not None
        if not self.signer.verify(key, payload, mac):
            return False
        guard = self._guards.get(key)
        if guard is None:
            guard = self._guards[key] = ReplayGuard(REPLAY_WINDOW)
        return mac is not None and not guard.replayed(mac)

    def _log_foreign(self, key: str, message_type: str, msg: dict[str, Any]) -> None:
        import foxglove

        ch = self._foreign.get(key)
        if ch is None:
            name, schema = message_schema(message_type)
            ch = self._foreign[key] = foxglove.Channel(
                f"foreign/{key}", schema=foxglove.Schema(name=name, encoding="jsonschema",
                                                         data=json.dumps(schema).encode()),
                message_encoding="json", context=self.ctx)
        ch.log(to_json(msg), log_time=self._ns(self.t_sim))

    # -- per topic ------------------------------------------------------------------------------
    def _on_clock(self, node: str, msg: dict[str, Any], now: float) -> None:
        self.started = True
        if msg.get("stop"):
            self.ended = True
        self._broadcast_time(now)

    def _on_nav(self, node: str, msg: dict[str, Any], now: float) -> None:
        self.started = True
        self._broadcast_time(now)

    def _broadcast_time(self, now: float) -> None:
        if self.server is not None and self._time_rate.due(now):
            self.server.broadcast_time(self._ns(self.t_sim))

    def _on_truth(self, node: str, msg: dict[str, Any], now: float) -> None:
        if not _finite(msg["x"], msg["y"], msg["z"], msg["phi"], msg["theta"], msg["psi"]):
            self.count("scene.nonfinite_truth")
            return
        self._truth = msg
        p = (msg["x"], msg["y"], msg["z"])
        if not self._trail or math.dist(self._trail[-1], p) >= TRAIL_STEP_M:
            self._trail.append(p)
            self._trail_n += 1
        if self._tf_rate.due(now) and self.tf_ch.has_sinks():
            self._publish_vehicle_tf(msg)
        if self._scene_rate.due(now) and self.scene_ch.has_sinks():
            self._publish_scene(msg, now)

    def _on_command(self, node: str, msg: dict[str, Any], now: float) -> None:
        t_ref = msg.get("t_ref")
        if _finite(t_ref):
            self._t_ref = float(t_ref)  # the desired point is found when the scene is drawn

    def _desired_point(self) -> tuple[float, float, float] | None:
        """The reference's point at the latest command's t_ref (None before one)."""
        if self._t_ref is None:
            return None
        if self._desired is None or self._desired[0] != self._t_ref:
            try:
                d = self.scn.reference.desired(self._t_ref)
                self._desired = (self._t_ref, (d.x, d.y, d.z))
            except Exception:
                self.count("scene.reference_errors")
                return None
        return self._desired[1]

    @staticmethod
    def _limit_names(flags: Any) -> tuple[str, ...]:
        from drivers.limits import Limit

        try:
            return tuple(Limit(int(flags)).names())
        except Exception:
            return ("flags " + str(flags),)

    def _on_applied(self, node: str, msg: dict[str, Any], now: float) -> None:
        for axis, f in (("n", "lim_n"), ("delta_s", "lim_s"), ("delta_r", "lim_r")):
            raw, was = msg[f], self._lim_raw.get(axis, 0)
            if raw == was:
                continue  # the flags as before (most steps: none): nothing to tell
            self._lim_raw[axis] = raw
            names = self._limit_names(raw)
            if names and names != self._limit_names(was):
                self.count("events.limit_hits")
                self._event("driver", "warning", f"limit hit on {axis}: {', '.join(names)} "
                            f"(command {msg['k']}, sent {msg[axis]:.4g})")

    def _on_feedback(self, node: str, msg: dict[str, Any], now: float) -> None:
        stale = bool(msg.get("stale"))
        if stale != self._stale:
            self._stale = stale
            self._event("driver", "warning" if stale else "info",
                        "actuator feedback stale: a device's status is older than its timeout"
                        if stale else "actuator feedback fresh again")

    def _on_diag(self, node: str, msg: dict[str, Any], now: float) -> None:
        state = str(msg.get("state", ""))
        was = self._states.get(node)
        self._states[node] = state
        if was is not None and state != was:
            self._event(node, "info" if state == "active" else "warning",
                        f"{node} state {was} -> {state}")
        elif was is None and state not in ("active", "init"):
            self._event(node, "warning", f"{node} state {state}")

    def _on_param(self, node: str, msg: dict[str, Any], now: float) -> None:
        n = msg["node"] if msg.get("node") in NODES else node
        if msg["outcome"] == "accepted":
            with self._lock:
                self._values[n] = dict(msg["values"])
                subs = set(self._param_subs)
            changes = ", ".join(f"{k} {msg['old'].get(k)!r} -> {v!r}"
                                for k, v in msg["new"].items())
            self._event(n, "info", f"{n}: parameters set by {msg['who']} ({msg['source']}): "
                        f"{changes}; version {msg['version']}, from step {msg['k']}")
            names = [param_name(n, k) for k in msg["new"] if param_name(n, k) in subs]
            if names and self.server is not None:
                self.server.publish_parameter_values(self._parameters(
                    n, {k: msg["values"][k] for k in msg["new"] if param_name(n, k) in names}))
        else:
            why = "; ".join(f"{k}: {v}" for k, v in msg["refused"].items())
            self._event(n, "error", f"{n}: parameter set by {msg['who']} ({msg['source']}) "
                        f"REFUSED, values unchanged: {why}", force=True)

    def _on_rejected(self, node: str, msg: dict[str, Any], now: float) -> None:
        self._event(node, "warning", f"{node} refused a message on {msg['topic']}: "
                    f"{msg['reason']} (step {msg['k']}, {msg['size']} bytes)")

    def _on_fault(self, node: str, msg: dict[str, Any], now: float) -> None:
        self._event(msg.get("node") or "launcher", "warning",
                    f"fault injected at t = {msg['t']:.2f} s: {msg['kind']} "
                    f"{msg.get('node') or ''} {msg['detail']}".strip())

    def _on_bus(self, node: str, msg: dict[str, Any], now: float) -> None:
        where = f"{msg['interface']} {msg['channel']}"
        if msg["state"] == "down":
            self._event(node, "error", f"{node}: CAN link {where} down ({msg['reason']}); "
                        "its watchdogs take over, the bus reopens itself", force=True)
        else:
            self._event(node, "info", f"{node}: CAN link {where} back up after "
                        f"{msg['down_s']:.2f} s", force=True)

    def _handle_alive(self, name: str, up: bool) -> None:
        if name not in NODES:
            return
        was = self._alive.get(name)
        self._alive[name] = up
        if up and not was:
            self._event(name, "info", f"{name} is up")
        elif not up and was:
            if self.ended:  # the plant's last tick was seen: the run is over
                self._event(name, "info", "plant finished the run" if name == "plant" else
                            f"{name} left after the run's end")
            else:
                self.count("events.node_gone")
                self._event(name, "error", f"{name} is gone: its liveliness token was lost "
                            f"(the process died, was stopped, or its link broke)", force=True)

    def _limit(self, label: str) -> float:
        from hil.transport.topics import topic

        node, name = label.split("/")
        limit = max(1.0, HANG_PERIODS / topic(node, name).rate_hz)
        if label == "plant/truth" and self.lockstep:
            limit += LOCKSTEP_TIMEOUT
        return limit

    def _watched(self, label: str) -> bool:
        """Whether the bridge is subscribed to ``label`` (``node/name``) now."""
        name = label.rsplit("/", 1)[-1]
        return name not in ON_DEMAND or name in self._demand_subs

    def _check_hangs(self, now: float) -> None:
        """The launcher's hang rule, as an observer sees it: a node's output silent for 10 of
        its periods while its input still flows (hil.rig.supervisor.HANG_RULES)."""
        if not self.started or self.ended:
            return
        for name, (out_t, in_t) in HANG_RULES.items():
            last = self._last_seen.get(out_t)
            if last is None or not self._alive.get(name, False):
                continue
            if not self._watched(out_t) or (in_t is not None and not self._watched(in_t)):
                continue  # (not subscribed: nobody watches /log)
            silent = now - last
            fed = in_t is None or (in_t in self._last_seen and
                                   now - self._last_seen[in_t] < self._limit(in_t))
            if silent > self._limit(out_t) and fed:
                if name not in self._hung:
                    self._hung.add(name)
                    self.count("events.node_hung")
                    self._event(name, "error", f"{name} hung: {out_t} silent for {silent:.1f} s"
                                + (f" while {in_t} flows" if in_t else ""), force=True)
            elif name in self._hung and silent < 1.0:
                self._hung.discard(name)
                self._event(name, "info", f"{name} speaks again ({out_t})")

    # -- /log --------------------------------------------------------------------------------
    def _event(self, name: str, level: str, text: str, force: bool = False) -> None:
        """A line on /log (at most EVENTS_PER_S a second, unless ``force``: the failures)."""
        from foxglove.messages import Log, LogLevel, Timestamp

        now = time.monotonic()
        with self._lock:
            while self._events and now - self._events[0] >= 1.0:
                self._events.popleft()
            if len(self._events) >= EVENTS_PER_S and not force:
                self.counters["drop.events"] = self.counters.get("drop.events", 0) + 1
                return
            self._events.append(now)
            self.counters["events"] = self.counters.get("events", 0) + 1
        ns = self._ns(self.t_sim)
        lvl = {"debug": LogLevel.Debug, "info": LogLevel.Info, "warning": LogLevel.Warning,
               "error": LogLevel.Error}[level]
        self.log_ch.log(Log(timestamp=Timestamp(ns // 1_000_000_000, ns % 1_000_000_000),
                            level=lvl, message=text, name=name), log_time=ns)

    # -- the scene ---------------------------------------------------------------------------
    def _reference_points(self) -> list[tuple[float, float, float]]:
        ref = self.scn.reference
        try:
            T = float(ref.duration)
            n = int(min(2000, max(2, ref.length / 0.5)))
            pts = []
            for i in range(n + 1):
                d = ref.desired(T * i / n)
                pts.append((d.x, d.y, d.z))
            return pts
        except Exception:
            return []

    def _ts(self, t: float) -> Any:
        from foxglove.messages import Timestamp

        ns = self._ns(t)
        return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)

    def _publish_static(self) -> None:
        """The display frame (z up) and the reference path: again every STATIC_EVERY_S, so a
        client that subscribed late has them."""
        from foxglove.messages import (
            Color,
            FrameTransform,
            LinePrimitive,
            LinePrimitiveLineType,
            Point3,
            Quaternion,
            SceneEntity,
            SceneUpdate,
            Vector3,
        )

        ts = self._ts(self.t_sim)
        if self.tf_ch.has_sinks():  # map: x north, y west, z up; world: NED
            self.tf_ch.log(FrameTransform(
                timestamp=ts, parent_frame_id=DISPLAY_FRAME, child_frame_id=WORLD_FRAME,
                translation=Vector3(x=0.0, y=0.0, z=0.0),
                rotation=Quaternion(x=1.0, y=0.0, z=0.0, w=0.0)), log_time=self._ns(self.t_sim))
        if self.scene_ch.has_sinks() and self._path_points:
            self.scene_ch.log(SceneUpdate(entities=[SceneEntity(
                timestamp=ts, frame_id=WORLD_FRAME, id="reference_path", lines=[LinePrimitive(
                    type=LinePrimitiveLineType.LineStrip, thickness=2.0, scale_invariant=True,
                    points=[Point3(x=x, y=y, z=z) for x, y, z in self._path_points],
                    color=Color(r=0.2, g=0.5, b=1.0, a=1.0))])]),
                log_time=self._ns(self.t_sim))

    def _publish_vehicle_tf(self, msg: dict[str, Any]) -> None:
        from foxglove.messages import FrameTransform, Quaternion, Vector3

        qx, qy, qz, qw = _quat_zyx(msg["phi"], msg["theta"], msg["psi"])
        self.tf_ch.log(FrameTransform(
            timestamp=self._ts(msg["t"]), parent_frame_id=WORLD_FRAME,
            child_frame_id=VEHICLE_FRAME, translation=Vector3(x=msg["x"], y=msg["y"], z=msg["z"]),
            rotation=Quaternion(x=qx, y=qy, z=qz, w=qw)), log_time=self._ns(msg["t"]))

    def _publish_scene(self, msg: dict[str, Any], now: float) -> None:
        """The scene: the vehicle, the desired point, the current; the trail (an entity of
        its own, which a client keeps until it is replaced) only when it grew, at most
        TRAIL_HZ."""
        from foxglove.messages import (
            ArrowPrimitive,
            Color,
            CubePrimitive,
            CylinderPrimitive,
            LinePrimitive,
            LinePrimitiveLineType,
            Point3,
            Pose,
            Quaternion,
            SceneEntity,
            SceneUpdate,
            SpherePrimitive,
            Vector3,
        )

        def pose(x: float, y: float, z: float, q: tuple[float, float, float, float]) -> Any:
            return Pose(position=Vector3(x=x, y=y, z=z),
                        orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))

        ts = self._ts(msg["t"])
        L, D = self.length, self.diameter
        ds = msg["act_delta_s"] if _finite(msg["act_delta_s"]) else 0.0
        dr = msg["act_delta_r"] if _finite(msg["act_delta_r"]) else 0.0
        body = Color(r=0.95, g=0.8, b=0.1, a=1.0)
        fin = Color(r=0.15, g=0.15, b=0.15, a=1.0)
        xt, span, chord, off = -0.42 * L, 0.7 * D, 0.08 * L, 0.5 * D + 0.35 * D
        axis_x = _quat_zyx(0.0, math.pi / 2, 0.0)  # a cylinder's axis (its z) along body x
        fins = [  # FIN1 upper, FIN2 lower rudder (about body z); FIN3 port, FIN4 stbd plane
            CubePrimitive(pose=pose(xt, 0.0, -off, _quat_zyx(0.0, 0.0, dr)),
                          size=Vector3(x=chord, y=0.01, z=span), color=fin),
            CubePrimitive(pose=pose(xt, 0.0, off, _quat_zyx(0.0, 0.0, dr)),
                          size=Vector3(x=chord, y=0.01, z=span), color=fin),
            CubePrimitive(pose=pose(xt, -off, 0.0, _quat_zyx(0.0, ds, 0.0)),
                          size=Vector3(x=chord, y=span, z=0.01), color=fin),
            CubePrimitive(pose=pose(xt, off, 0.0, _quat_zyx(0.0, ds, 0.0)),
                          size=Vector3(x=chord, y=span, z=0.01), color=fin)]
        entities = [SceneEntity(
            timestamp=ts, frame_id=VEHICLE_FRAME, id="vehicle", frame_locked=True,
            cylinders=[CylinderPrimitive(pose=pose(0.0, 0.0, 0.0, axis_x),
                                         size=Vector3(x=D, y=D, z=L), bottom_scale=0.6,
                                         top_scale=1.0, color=body)],
            spheres=[SpherePrimitive(pose=pose(L / 2, 0.0, 0.0, (0.0, 0.0, 0.0, 1.0)),
                                     size=Vector3(x=D * 0.9, y=D, z=D), color=body)],
            cubes=fins)]
        desired = self._desired_point()
        if desired is not None and _finite(*desired):
            entities.append(SceneEntity(
                timestamp=ts, frame_id=WORLD_FRAME, id="desired", spheres=[SpherePrimitive(
                    pose=pose(*desired, (0.0, 0.0, 0.0, 1.0)),
                    size=Vector3(x=0.3, y=0.3, z=0.3), color=Color(r=0.1, g=0.9, b=0.2, a=1.0))],
                lines=[LinePrimitive(
                    type=LinePrimitiveLineType.LineStrip, thickness=1.0, scale_invariant=True,
                    points=[Point3(x=msg["x"], y=msg["y"], z=msg["z"]),
                            Point3(x=desired[0], y=desired[1], z=desired[2])],
                    color=Color(r=0.1, g=0.9, b=0.2, a=0.6))]))
        cn, ce, cd = msg["cn"], msg["ce"], msg["cd"]
        if _finite(cn, ce, cd):
            speed = math.sqrt(cn * cn + ce * ce + cd * cd)
            arrows = []
            if speed > 1e-6:  # 10 s of drift, at least 0.5 m long
                length = max(0.5, 10.0 * speed)
                q = _quat_zyx(0.0, -math.atan2(cd, math.hypot(cn, ce)), math.atan2(ce, cn))
                arrows.append(ArrowPrimitive(
                    pose=pose(msg["x"], msg["y"], msg["z"] - 1.0, q), shaft_length=0.8 * length,
                    shaft_diameter=0.05, head_length=0.2 * length, head_diameter=0.15,
                    color=Color(r=0.0, g=0.8, b=0.9, a=0.9)))
            entities.append(SceneEntity(timestamp=ts, frame_id=WORLD_FRAME, id="current",
                                        arrows=arrows))
        if len(self._trail) >= 2 and self._trail_n != self._trail_sent and \
                self._trail_rate.due(now, force=self._trail_sent < 0):
            self._trail_sent = self._trail_n
            entities.append(SceneEntity(
                timestamp=ts, frame_id=WORLD_FRAME, id="trail", lines=[LinePrimitive(
                    type=LinePrimitiveLineType.LineStrip, thickness=2.0, scale_invariant=True,
                    points=[Point3(x=x, y=y, z=z) for x, y, z in self._trail],
                    color=Color(r=1.0, g=0.5, b=0.1, a=1.0))]))
        self.scene_ch.log(SceneUpdate(entities=entities), log_time=self._ns(msg["t"]))

    # -- parameters (called on the SDK's threads) ----------------------------------------------
    def _parameters(self, node: str, values: dict[str, Any]) -> list[Any]:
        import foxglove

        out = []
        for k, v in sorted(values.items()):
            full = param_name(node, k)
            if isinstance(v, float):
                out.append(foxglove.Parameter(full, value=v if math.isfinite(v) else None,
                                              type=foxglove.ParameterType.Float64
                                              if math.isfinite(v) else None))
            elif isinstance(v, (bool, int, str)):
                out.append(foxglove.Parameter(full, value=v))
            else:  # None: derived from the vehicle, shown unset
                out.append(foxglove.Parameter(full))
        return out

    def get_parameters(self, names: Iterable[str]) -> list[Any]:
        names = list(names)
        wanted: dict[str, set[str] | None] = {}
        if not names:
            wanted = {n: None for n in NODES}
        for full in names:
            got = split_param_name(full)
            if got is None:
                self.count("param.unknown_names")
                continue
            node, name = got
            if wanted.get(node, set()) is None:
                continue
            wanted.setdefault(node, set()).add(name)  # type: ignore[union-attr]
        out: list[Any] = []
        with self._param_lock:
            for node in sorted(wanted):
                values = self._node_values(node)
                if values is None:
                    continue
                sel = wanted[node]
                out += self._parameters(node, values if sel is None else
                                        {k: v for k, v in values.items() if k in sel})
        self.count("param.gets")
        return out

    def _node_values(self, node: str) -> dict[str, Any] | None:
        """The node's values from its service, else the last ones the view saw."""
        if not self.read_only:
            try:
                r = self.params.get(node)[node]
                with self._lock:
                    self._values[node] = dict(r["values"])
                return dict(r["values"])
            except (ParamServiceError, KeyError, TypeError):
                self.count("param.get_unanswered")
            except Exception:
                self.count("param.get_errors")
        with self._lock:
            v = self._values.get(node)
        return dict(v) if v is not None else None

    def set_parameters(self, client_id: int, params: list[Any]) -> list[Any]:
        """One request of the Parameters panel: one node's set, all or nothing. Returns the
        values after it (the unchanged values when refused)."""
        who = f"foxglove client {client_id} via hil view ({self.who_base})"
        by_node: dict[str, dict[str, Any]] = {}
        bad: list[str] = []
        for p in params:
            got = split_param_name(getattr(p, "name", None))
            if got is None:
                bad.append(str(getattr(p, "name", "?"))[:60])
                continue
            try:
                by_node.setdefault(got[0], {})[got[1]] = p.get_value()
            except Exception:
                bad.append(str(p.name)[:60])
        reason = ""
        if bad:
            reason = f"not a parameter of the rig: {', '.join(bad)} (names are node.name, " \
                     f"node one of {', '.join(NODES)})"
        elif len(by_node) != 1:
            reason = (f"a set names one node's parameters at a time (all or nothing), got "
                      f"{', '.join(sorted(by_node)) or 'none'}")
        elif self.read_only:
            reason = f"read-only view (credentials of {self.user or 'a read-only user'}): " \
                     f"parameters cannot be set from here"
        if reason:
            self.count("param.sets_refused")
            self._event("view", "error", f"parameter set by {who} REFUSED, values unchanged: "
                        f"{reason}", force=True)
            self._status(f"parameter set refused: {reason}")
            return self._current(by_node)
        node, values = next(iter(by_node.items()))
        with self._param_lock:
            self.params.who = who
            try:
                r = self.params.set(node, values)
            except ParamServiceError as e:
                self.count("param.sets_refused")
                self._event("view", "error", f"parameter set by {who} failed: {e}", force=True)
                self._status(f"parameter set failed: {e}")
                return self._current(by_node)
            finally:
                self.params.who = self.who_base
        if r.get("outcome") == "accepted":
            self.count("param.sets_accepted")
            with self._lock:
                self._values.setdefault(node, {}).update(r.get("new") or {})
            return self._current(by_node)
        self.count("param.sets_refused")
        why = "; ".join(f"{k}: {v}" for k, v in (r.get("refused") or {}).items())
        self._status(f"{node}: parameter set refused, values unchanged: {why}")
        # the node's own param event carries the refusal to /log (_on_param)
        return self._current(by_node)

    def _current(self, by_node: dict[str, dict[str, Any]]) -> list[Any]:
        out: list[Any] = []
        for node, values in by_node.items():
            cur = self._node_values(node) or {}
            out += self._parameters(node, {k: cur[k] for k in values if k in cur})
        return out

    def _status(self, text: str) -> None:
        if self.server is None:
            return
        from foxglove import StatusLevel

        try:
            self.server.publish_status(text[:1000], StatusLevel.Error)
        except Exception:
            self.count("status_errors")

    def subscribe_parameters(self, names: Iterable[str]) -> None:
        with self._lock:
            self._param_subs.update(n for n in names if isinstance(n, str))

    def unsubscribe_parameters(self, names: Iterable[str]) -> None:
        with self._lock:
            self._param_subs.difference_update(names)

    def client_seen(self, client_id: int, channel: str, up: bool) -> None:
        """A client subscribed to (``up``) or left ``channel`` (a disconnect leaves them all)."""
        with self._lock:
            n = self._clients.get(client_id, 0) + (1 if up else -1)
            if n > 0:
                self._clients[client_id] = n
            else:
                self._clients.pop(client_id, None)
            if up and channel in (SCENE_TOPIC, TF_TOPIC):
                self._static_due = 0.0  # the path and the display frame at once
                self._trail_sent = -1  # and the trail with the next scene
        self._demand_dirty = True  # the worker looks at what is wanted now


def _ignore(node: str, msg: dict[str, Any], now: float) -> None:
    return None


class _Listener:
    """The SDK's server listener: every callback guarded (bad client input is counted and
    answered, never raised into the server)."""

    def __init__(self, bridge: ViewBridge) -> None:
        self.b = bridge

    def on_subscribe(self, client: Any, channel: Any) -> None:
        try:
            self.b.count("clients.subscriptions")
            self.b.client_seen(int(client.id), str(channel.topic), True)
        except Exception:
            self.b.count("listener_errors")

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        try:
            self.b.client_seen(int(client.id), str(channel.topic), False)
        except Exception:
            self.b.count("listener_errors")

    def on_get_parameters(self, client: Any, param_names: list[str],
                          request_id: str | None = None) -> list[Any]:
        try:
            return self.b.get_parameters(param_names or [])
        except Exception:
            self.b.count("listener_errors")
            return []

    def on_set_parameters(self, client: Any, parameters: list[Any],
                          request_id: str | None = None) -> list[Any]:
        try:
            return self.b.set_parameters(int(client.id), list(parameters or []))
        except Exception:
            self.b.count("listener_errors")
            return []

    def on_parameters_subscribe(self, param_names: list[str]) -> None:
        try:
            self.b.subscribe_parameters(param_names or [])
        except Exception:
            self.b.count("listener_errors")

    def on_parameters_unsubscribe(self, param_names: list[str]) -> None:
        try:
            self.b.unsubscribe_parameters(param_names or [])
        except Exception:
            self.b.count("listener_errors")


def loopback(host: str) -> bool:
    try:
        return all(info[4][0].startswith("127.") or info[4][0] == "::1"
                   for info in socket.getaddrinfo(host, None))
    except OSError:
        return False
