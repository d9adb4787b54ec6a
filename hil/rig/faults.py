"""The launcher's fault injector: a scenario's ``[[fault]]`` list fired at its simulated times.

Each fault fires once the plant's recorded time reaches its ``t`` (lockstep or wall: the
launcher watches ``plant/truth``), on its own thread, and is announced on
``hil/<vehicle>/launcher/fault`` (so it is in ``run.mcap``, in order with what it caused, and
in ``summary.json`` ``faults``):

- ``kill``: SIGKILL to the node's process;
- ``stop``: SIGSTOP, then SIGCONT after ``duration`` (announced as ``cont``; the injector
  continues a stopped node whatever happens, before the launcher stops the rig);
- ``garbage``: unsigned junk on a node input's key at ``rate`` for ``duration`` — bytes that are
  no message, a message of the wrong shape, and a well-formed one full of NaN;
- ``foreign_frames``: another node on the CAN bus at ``rate`` for ``duration``: a second
  driver's ESC commands (-1,798 and 1,990 rev/min, past the vehicle's limits both ways),
  well-formed ESC statuses that lie (1,500 rev/min), ESC statuses with a bad CRC-8, or one
  ESC status repeated (a stuck counter).

Bounded by construction: every fault lasts at most ``MAX_DURATION`` at most ``MAX_RATE``
(hil.scenario.faults), and ends with the run.
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time
from typing import Any, Callable

import msgpack

from hil.scenario.faults import FaultSpec
from hil.transport.messages import MESSAGES, encode

__all__ = ["FaultInjector"]


class FaultInjector:
    """Fires ``specs`` on ``session`` (the launcher's), against the processes in ``pids``."""

    def __init__(self, specs: tuple[FaultSpec, ...], session: Any, rig: Any,
                 pids: Callable[[str], int | None], sim_time: Callable[[], float],
                 done: threading.Event) -> None:
        self.specs, self.session, self.rig = specs, session, rig
        self.pids, self.sim_time, self.done = pids, sim_time, done
        self.key = f"hil/{rig.vehicle}/launcher/fault"
        self.stopped: set[int] = set()  # pids this injector SIGSTOPped and has not continued
        self.errors: list[str] = []
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []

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
        """Continue any node still stopped (it could not stop otherwise) and wait for the
        faults' threads."""
        self.done.set()
        with self._lock:
            left = list(self.stopped)
            self.stopped.clear()
        for pid in left:
            _signal(pid, signal.SIGCONT)
        for th in self._threads:
            th.join(timeout=5.0)

    # -- the faults ---------------------------------------------------------------------------
    def _announce(self, kind: str, node: str, detail: str) -> None:
        try:
            self.session.put(self.key, encode("fault", t=float(self.sim_time()), kind=kind,
                                              node=node, detail=detail, t_unix=time.time()))
        except Exception as e:  # the run goes on; the summary says the record is missing
            self.errors.append(f"{kind}: announce failed: {e}")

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

    def _garbage(self, spec: FaultSpec) -> None:
        node, name = spec.key.split("/")
        mt = MESSAGES[_message_of(node, name)]
        nan = {f.name: {"f": math.nan, "F": math.nan, "i": -1, "b": True, "s": "x", "m": {},
                        "l": [math.nan] * 4}[f.kind] for f in mt.fields}
        junk = [b"\xc1\xc1\xc1", msgpack.packb({"garbage": 1}), msgpack.packb([mt.name]),
                encode(mt.name, nan)]
        key = f"hil/{self.rig.vehicle}/{spec.key}"
        self._announce("garbage", "", spec.describe())
        self._paced(spec, lambda i: self.session.put(key, junk[i % len(junk)]))

    def _foreign_frames(self, spec: FaultSpec) -> None:
        from drivers.codec import FrameEncoder
        from hil.transport.can.bus import open_bus
        from hil.transport.can.config import BusConfig

        enc = FrameEncoder()  # another node's: valid CRC-8, its own rolling counters
        stuck = enc.encode_esc_status(1500.0, 1.0, 24.0, 25.0)

        def frame(i: int) -> tuple[int, bytes]:
            if spec.payload == "second_driver":
                return enc.encode_esc_command(-1798.0 if i % 2 == 0 else 1990.0, True)
            if spec.payload == "lie":
                return enc.encode_esc_status(1500.0, 1.0, 24.0, 25.0)
            if spec.payload == "bad_crc":
                fid, data = enc.encode_esc_status(1500.0, 1.0, 24.0, 25.0)
                return fid, bytes(data[:7]) + bytes([data[7] ^ 0x5A])
            return stuck  # bad_counter: the same frame, the same counter, again and again

        self._announce("foreign_frames", "", spec.describe())
        with open_bus(BusConfig.from_dict({**dict(self.rig.can), "pace": False})) as bus:
            self._paced(spec, lambda i: bus.send(*frame(i)))

    def _paced(self, spec: FaultSpec, send: Callable[[int], Any]) -> None:
        period = 1.0 / spec.rate
        t0 = time.monotonic()
        n = int(spec.duration * spec.rate)
        for i in range(n):
            if self.done.wait(max(0.0, t0 + i * period - time.monotonic())):
                return
            send(i)


def _message_of(node: str, name: str) -> str:
    from hil.transport.topics import topic

    return topic(node, name).message


def _signal(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass
