"""The launcher's fault injector: a scenario's ``[[fault]]`` list fired at its simulated times.

Each fault fires once the plant's recorded time reaches its ``t`` (lockstep or wall: the
launcher watches ``plant/truth``), on its own thread, and is announced on
``hil/<vehicle>/launcher/fault`` (so it is in ``run.mcap``, in order with what it caused, and
in ``summary.json`` ``faults``):

- ``kill``: SIGKILL to the node's process;
- ``stop``: SIGSTOP, then SIGCONT after ``duration`` (announced as ``cont``; the injector
  continues a stopped node whatever happens, before the launcher stops the rig);
- ``restart``: the launcher stops the node (SIGTERM: its clean stop) and starts it again at
  once (hil.rig.supervisor.Supervisor.restart_node), as ``[rig.restart]`` would after a
  failure; the summary lists it under ``restarts``;
- ``garbage``: unsigned junk on a node input's key at ``rate`` for ``duration`` — bytes that are
  no message, a message of the wrong shape, a well-formed one full of NaN, and 70 kB of zeros;
- ``flood``: at ``rate`` for ``duration``, alternately a forgery of the key's last genuine
  message (a step number 10^6 ahead, its timestamps 1,000 s old, a MAC that is not the run's)
  and a replay of that message as it was, MAC and all;
- ``foreign_frames``: another node on the CAN bus at ``rate`` for ``duration``: a second
  driver's ESC commands (-1,798 and 1,990 rev/min, past the vehicle's limits both ways),
  well-formed ESC statuses that lie (one of ``LIES``, 1,100 rev/min apart, whichever is
  farther from the ESC's latest own status on the bus: a lie that matters), ESC statuses
  with a bad CRC-8, one ESC status repeated (a stuck counter), or junk (random standard ids
  off the rig's DBC, random lengths and bytes: a burst);
- ``sensor``: announced only; the plant applies it at exactly ``t`` (plant.sensors.Sensors);
- ``bus_down``: ``ip link set dev CHANNEL down``, and ``up`` after ``duration`` wall seconds
  (announced as ``bus_up``; the injector brings it up whatever happens, before the launcher
  stops the rig). A socketcan rig only (hil.scenario.loader refuses it otherwise).

A paced fault's ``rate`` and ``duration`` are of simulated time (in lockstep the messages due
in a step go out together as the step begins, so a fault lasts as long in a sim that runs
faster than real time); a ``stop``'s ``duration`` is wall seconds (a stopped node holds the
lockstep clock). What each paced fault really sent is in ``summary.json`` ``fault_sent``.

Bounded by construction: every fault lasts at most ``MAX_DURATION`` at most ``MAX_RATE``
(hil.scenario.faults), and ends with the run.
"""

from __future__ import annotations

import math
import os
import random
import signal
import threading
import time
from typing import Any, Callable

import msgpack

from hil.scenario.faults import LIES, FaultSpec
from hil.transport.auth import MAC_BYTES
from hil.transport.messages import MESSAGES, decode, encode

FORGED_K_AHEAD = 10**6  # a flood's forged step numbers: far ahead of the genuine ones
FORGED_AGE_S = 1000.0  # and its forged timestamps this old
GARBAGE_LARGE = 70_000  # bytes of the largest junk sample (larger than any message of the rig)
LOCKSTEP_POLL_S = 0.002  # how often a paced fault looks at the plant's time in lockstep

__all__ = ["FaultInjector"]


class FaultInjector:
    """Fires ``specs`` on ``session`` (the launcher's), against the processes in ``pids``."""

    def __init__(self, specs: tuple[FaultSpec, ...], session: Any, rig: Any,
                 pids: Callable[[str], int | None], sim_time: Callable[[], float],
                 done: threading.Event,
                 restart: Callable[[str, str], None] | None = None,
                 signer: Any = None) -> None:
        """``restart(node, why)`` stops a node and starts it again (the launcher's);
        ``signer`` (the run's hil.transport.auth.Signer) signs the announcements, so the
        recording holds them as the rig's own."""
        self.specs, self.session, self.rig = specs, session, rig
        self.pids, self.sim_time, self.done = pids, sim_time, done
        self.restart, self.signer = restart, signer
        self.key = f"hil/{rig.vehicle}/launcher/fault"
        self.stopped: set[int] = set()  # pids this injector SIGSTOPped and has not continued
        self.downed: set[str] = set()  # CAN interfaces it took down and has not brought up
        self.errors: list[str] = []
        # what each paced fault (garbage, flood, foreign_frames) really sent, and over how
        # long: a burst the machine could not keep up with says so here
        self.sent: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        # each flooded key's latest genuine sample (what a flood forges and replays from),
        # subscribed now, before the rig runs, and kept until the session closes: a
        # subscriber declared or undeclared mid-run in this session, beside the recorder's
        # wildcard one, loses a message in flight to the recorder now and then (measured:
        # docs/environment.md, the Zenoh traps)
        self._latest: dict[str, tuple[bytes, bytes | None]] = {}
        self._subs = [session.declare_subscriber(key, self._source(key)) for key in
                      sorted({f"hil/{rig.vehicle}/{s.key}" for s in specs
                              if s.kind == "flood"})]

    def _source(self, key: str) -> Callable[[Any], None]:
        def on(sample: Any) -> None:
            att = sample.attachment
            payload, mac = sample.payload.to_bytes(), None if att is None else att.to_bytes()
            if self.signer is None or self.signer.verify(key, payload, mac):
                self._latest[key] = (payload, mac)  # the rig's own, not a flood's forgeries
        return on

    def run(self) -> None:
        """Until the run ends: each fault at its time (the plant's time, polled at 50 Hz)."""
        for spec in self.specs:
            while not self.done.is_set() and self.sim_time() < spec.t:
                self.done.wait(0.02)
            if self.done.is_set():
                return
            th = threading.Thread(target=self._fire, args=(spec,), daemon=True,
                                  name=f"fault-{spec.kind}")
            th.start()
            self._threads.append(th)

    def finish(self) -> None:
        """Continue any node still stopped (it could not stop otherwise), bring up any CAN
        interface still down, and wait for the faults' threads."""
        self.done.set()
        with self._lock:
            left = list(self.stopped)
            self.stopped.clear()
            links = list(self.downed)
            self.downed.clear()
        for pid in left:
            _signal(pid, signal.SIGCONT)
        for channel in links:  # a run that ends mid-outage leaves the interface as it found it
            try:
                _link(channel, "up")
            except Exception as e:
                self.errors.append(f"bus_down: {channel} not brought up again: {e}")
        for th in self._threads:
            th.join(timeout=5.0)

    # -- the faults ---------------------------------------------------------------------------
    def _announce(self, kind: str, node: str, detail: str) -> None:
        try:
            payload = encode("fault", t=float(self.sim_time()), kind=kind, node=node,
                             detail=detail, t_unix=time.time())
            self._put(self.key, payload, None if self.signer is None
                      else self.signer.sign(self.key, payload))
        except Exception as e:  # the run goes on; the summary says the record is missing
            self.errors.append(f"{kind}: announce failed: {e}")

    def _put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        """One message on ``key``, blocking rather than dropped when Zenoh's queue is full:
        what ``fault_sent`` counts as sent is what the rig was offered."""
        import zenoh

        self.session.put(key, payload, attachment=attachment,
                         congestion_control=zenoh.CongestionControl.BLOCK)

    def _fire(self, spec: FaultSpec) -> None:
        try:
            getattr(self, f"_{spec.kind}")(spec)
        except Exception as e:
            self.errors.append(f"{spec.kind} at t = {spec.t:g}: {e}")

    def _kill(self, spec: FaultSpec) -> None:
        pid = self.pids(spec.node)
        self._announce("kill", spec.node, spec.describe())
        if pid:
            _signal(pid, signal.SIGKILL)

    def _stop(self, spec: FaultSpec) -> None:
        pid = self.pids(spec.node)
        if not pid:
            return
        self._announce("stop", spec.node, spec.describe())
        with self._lock:
            self.stopped.add(pid)
        _signal(pid, signal.SIGSTOP)
        self.done.wait(spec.duration)  # the run may end first: finish() continues it
        with self._lock:
            if pid not in self.stopped:
                return
            self.stopped.discard(pid)
        _signal(pid, signal.SIGCONT)
        self._announce("cont", spec.node, f"SIGCONT {spec.node}")

    def _bus_down(self, spec: FaultSpec) -> None:
        channel = str(dict(self.rig.can).get("channel", ""))
        with self._lock:
            self.downed.add(channel)
        try:
            _link(channel, "down")  # raises with ip's own message: recorded in fault_errors
        except Exception:
            with self._lock:
                self.downed.discard(channel)
            raise
        self._announce("bus_down", "", spec.describe())
        self.done.wait(spec.duration)
        with self._lock:
            if channel not in self.downed:  # finish() brought it up already
                return
            self.downed.discard(channel)
        _link(channel, "up")
        self._announce("bus_up", "", f"CAN interface {channel} up")

    def _restart(self, spec: FaultSpec) -> None:
        if self.restart is None:
            raise RuntimeError("restart: this injector has no launcher to restart a node")
        self._announce("restart", spec.node, spec.describe())
        self.restart(spec.node, "fault: restart")

    def _sensor(self, spec: FaultSpec) -> None:
        self._announce("sensor", "plant", spec.describe())  # the plant applies it, at t

    def _flood(self, spec: FaultSpec) -> None:
        node, name = spec.key.split("/")
        mt = MESSAGES[_message_of(node, name)]
        key = f"hil/{self.rig.vehicle}/{spec.key}"
        end = time.monotonic() + 2.0  # one genuine message to forge from
        while key not in self._latest and time.monotonic() < end and \
                not self.done.wait(0.01):
            pass
        if key not in self._latest:
            raise RuntimeError(f"flood: no genuine message on {spec.key} in 2 s")
        rng = random.Random(f"{spec.t}:{spec.key}")
        self._announce("flood", "", spec.describe())

        def send(i: int) -> None:
            payload, att = self._latest[key]
            if i % 2:  # a replay, as it was
                self._put(key, payload, att)
                return
            forged = decode(mt.name, payload)
            if "k" in forged:
                forged["k"] = int(forged["k"]) + FORGED_K_AHEAD
            for ts in ("t_pub", "t_nav_pub"):
                if ts in forged:
                    forged[ts] = time.monotonic() - FORGED_AGE_S
            self._put(key, encode(mt.name, forged), rng.randbytes(MAC_BYTES))

        self._paced(spec, send)

    def _garbage(self, spec: FaultSpec) -> None:
        node, name = spec.key.split("/")
        mt = MESSAGES[_message_of(node, name)]
        nan = {f.name: {"f": math.nan, "F": math.nan, "i": -1, "b": True, "s": "x", "m": {},
                        "l": [math.nan] * 4}[f.kind] for f in mt.fields}
        junk = [b"\xc1\xc1\xc1", msgpack.packb({"garbage": 1}), msgpack.packb([mt.name]),
                encode(mt.name, nan), b"\x00" * GARBAGE_LARGE]
        key = f"hil/{self.rig.vehicle}/{spec.key}"
        self._announce("garbage", "", spec.describe())
        self._paced(spec, lambda i: self._put(key, junk[i % len(junk)]))

    def _foreign_frames(self, spec: FaultSpec) -> None:
        from drivers.codec import FrameDecoder, FrameEncoder
        from hil.transport.can.bus import open_bus
        from hil.transport.can.config import BusConfig

        enc = FrameEncoder()  # another node's: valid CRC-8, its own rolling counters
        dec = FrameDecoder()
        rng = random.Random(f"{spec.t}:{spec.payload}")
        pool: list[int] = []
        if spec.payload == "junk":
            from drivers.codec import load_database

            own = {m.frame_id for m in load_database().messages}
            pool = [i for i in range(0x800) if i not in own]
        real = [0.0]  # the ESC's latest speed on the bus (its own statuses)
        lie_lo, lie_hi = LIES  # a lie is the one far from the truth

        def lie() -> float:
            return lie_lo if abs(real[0] - lie_lo) > abs(real[0] - lie_hi) else lie_hi

        stuck: list[tuple[int, bytes]] = []

        def frame(i: int) -> tuple[int, bytes]:
            if spec.payload == "second_driver":
                return enc.encode_esc_command(-1798.0 if i % 2 == 0 else 1990.0, True)
            if spec.payload == "lie":
                return enc.encode_esc_status(lie(), 1.0, 24.0, 25.0)
            if spec.payload == "bad_crc":
                fid, data = enc.encode_esc_status(lie(), 1.0, 24.0, 25.0)
                return fid, bytes(data[:7]) + bytes([data[7] ^ 0x5A])
            if spec.payload == "junk":
                return rng.choice(pool), rng.randbytes(rng.randrange(9))
            if not stuck:  # bad_counter: one frame, one counter, again and again
                stuck.append(enc.encode_esc_status(lie(), 1.0, 24.0, 25.0))
            return stuck[0]

        def listen(bus: Any, timeout: float = 0.0) -> None:
            """Drain what is waiting (``timeout``: wait that long for the first ESC status);
            the ESC's own statuses tell where it is."""
            heard, end = False, time.monotonic() + timeout
            while True:
                f = bus.recv(max(0.0, end - time.monotonic()) if not heard else 0.0)
                if f is None:
                    return
                got = dec.dbc_signals(f.arbitration_id, f.data, f.is_extended_id)
                if got is not None and got[0] == "ESC_Status" and \
                        abs(got[1]["RPM"] - lie_lo) > 0.05 and abs(got[1]["RPM"] - lie_hi) > 0.05:
                    real[0], heard = float(got[1]["RPM"]), True

        self._announce("foreign_frames", "", spec.describe())
        status = spec.payload in ("lie", "bad_crc", "bad_counter")
        with open_bus(BusConfig.from_dict({**dict(self.rig.can), "pace": False})) as bus:
            if status:  # the first lie too is the one far from the ESC's real speed
                listen(bus, timeout=1.0)

            def send(i: int) -> None:
                if status:
                    listen(bus)
                bus.send(*frame(i))

            self._paced(spec, send)

    def _paced(self, spec: FaultSpec, send: Callable[[int], Any]) -> None:
        """``send(i)`` ``duration * rate`` times, over ``duration`` s of simulated time: on the
        wall clock at ``rate * time_scale`` per real second, evenly; in lockstep, by the
        plant's steps (the messages due in a step go out together as it begins: the sim
        may run faster or slower than real time, and the fault lasts as long in it)."""
        n, sent = int(spec.duration * spec.rate), 0
        t0, t0_unix = time.monotonic(), time.time()
        lockstep = self.rig.clock == "lockstep"
        s0 = self.sim_time()  # the plant's time as the first goes out (not t: a fault may
        # have waited for a genuine message to forge, or for a status to lie about)
        period = 1.0 / (spec.rate * self.rig.time_scale)
        try:
            while sent < n:
                if lockstep:  # due: those up to the plant's time (the first at once)
                    due = min(n, int((self.sim_time() - s0) * spec.rate + 1e-9) + 1)
                    if due <= sent:
                        if self.done.wait(LOCKSTEP_POLL_S):
                            return
                        continue
                else:
                    due = sent + 1
                    wait = t0 + sent * period - time.monotonic()
                    # behind the pace (a burst): send at once, without a wait per frame
                    if (self.done.wait(wait) if wait > 0 else self.done.is_set()):
                        return
                while sent < due:
                    if self.done.is_set():
                        return
                    send(sent)
                    sent += 1
        finally:
            with self._lock:
                self.sent.append({"t": spec.t, "kind": spec.kind, "key": spec.key,
                                  "payload": spec.payload, "detail": spec.describe(),
                                  "planned": n, "sent": sent, "t_unix": t0_unix,
                                  "seconds": round(time.monotonic() - t0, 3),
                                  # the rig's (simulated) time of the first and the last
                                  "t_rig": s0, "t_rig_end": self.sim_time()})


def _link(channel: str, state: str) -> None:
    """``ip link set dev CHANNEL up|down`` (a socketcan interface; needs CAP_NET_ADMIN)."""
    import subprocess

    if not channel or channel.startswith("-") or "/" in channel:
        raise ValueError(f"not an interface name: {channel!r}")
    r = subprocess.run(["ip", "link", "set", "dev", channel, state], capture_output=True,
                       text=True, timeout=10)
    if r.returncode != 0:
        raise RuntimeError(f"ip link set dev {channel} {state}: "
                           f"{(r.stderr or r.stdout).strip() or f'exit {r.returncode}'}")


def _message_of(node: str, name: str) -> str:
    from hil.transport.topics import topic

    return topic(node, name).message


def _signal(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass
