"""What only the outermost shell does: read the clock, sleep to a deadline, catch stop signals."""

from __future__ import annotations

import os
import signal
import threading
import time
import weakref
from typing import Callable

SPIN_BEFORE = 200e-6  # s: sleep until this long before a deadline, then busy-wait


def sleep_until(
    deadline: float,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    spin: float = SPIN_BEFORE,
    stop: threading.Event | None = None,
) -> float:
    """Wait until ``clock() >= deadline``: sleep to ``spin`` s before it, busy-wait the rest
    (a plain sleep wakes ~155 µs late here, this ~3 µs). With ``stop``, the sleep is a wait on
    it (at most 50 ms at a time) and a set ``stop`` returns at once. Returns the clock at
    wake-up. The one deadline sleep of the rig (CAN pacing, the nodes' timers)."""
    while True:
        now = clock()
        rem = deadline - now
        if rem <= 0.0 or (stop is not None and stop.is_set()):
            return now
        if rem > spin:
            if stop is None:
                sleep(rem - spin)
            else:
                stop.wait(min(rem - spin, 0.05))


class RigClock:
    """Wall time (monotonic, optionally scaled) starting at ``t0`` of simulated time."""

    def __init__(self, scale: float = 1.0, t0: float = 0.0):
        self.scale = scale
        self._m0 = time.monotonic()
        self.t0 = t0

    def now(self) -> float:
        return self.t0 + (time.monotonic() - self._m0) * self.scale

    def monotonic_at(self, t: float) -> float:
        """The ``time.monotonic()`` at which this clock reads ``t``."""
        return self._m0 + (t - self.t0) / self.scale

    def sleep_until(self, t: float, stop: threading.Event) -> None:
        """Until the clock reads ``t`` (or ``stop`` is set): :func:`sleep_until`."""
        sleep_until(self.monotonic_at(t), stop=stop)


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)
_STOPS: weakref.WeakSet[threading.Event] = weakref.WeakSet()  # the events a stop signal sets
_WAKEUP: list[int] = []  # the wakeup pipe's write end, once installed


def install_stop_handlers(stop: threading.Event) -> None:
    """SIGTERM and SIGINT set ``stop`` (main thread only); the loops end and the session closes.

    Not from the Python handler: it runs in the main thread between two bytecodes, and
    ``Event.set`` takes the event's lock — which the main thread holds for a few bytecodes in
    each ``stop.wait()`` (the loops call it hundreds of times a second). A signal in that
    window deadlocked the handler on its own thread: the flag never set, the node deaf to
    SIGTERM until SIGKILL (a driver at the end of a run, 1 in about 12 runs of a restart
    scenario). Instead the interpreter's C handler writes the signal's number to a pipe
    (``signal.set_wakeup_fd``: safe in any thread, whatever the main thread is doing) and a
    thread of ours reads it and sets ``stop``; the Python handler does nothing."""
    if threading.current_thread() is not threading.main_thread():
        return
    _STOPS.add(stop)
    if not _WAKEUP:  # one pipe and one reader a process, for every event registered
        r, w = os.pipe()
        os.set_blocking(w, False)

        def watch() -> None:
            while True:
                try:
                    got = os.read(r, 64)
                except OSError:
                    return
                if not got:
                    return
                if any(b in STOP_SIGNALS for b in got):
                    for ev in list(_STOPS):
                        ev.set()

        threading.Thread(target=watch, name="stop-signals", daemon=True).start()
        _WAKEUP.append(w)
    signal.set_wakeup_fd(_WAKEUP[0], warn_on_full_buffer=False)

    def handler(signum, frame):  # noqa: ARG001 - the wakeup fd carries it; nothing here may block
        pass

    for s in STOP_SIGNALS:
        signal.signal(s, handler)
