"""What only the outermost shell does: read the clock, sleep to a deadline, catch stop signals."""

from __future__ import annotations

import signal
import threading
import time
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


def install_stop_handlers(stop: threading.Event) -> None:
    """SIGTERM and SIGINT set ``stop`` (main thread only); the loops end and the session closes."""
    if threading.current_thread() is not threading.main_thread():
        return

    def handler(signum, frame):  # noqa: ARG001
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
