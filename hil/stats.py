"""The rig's one percentile, and bounded sample windows for the nodes' diagnostics.

Every percentile the rig reports (node diag stats, ``summary.json``, ``hil sweep``'s
``points.csv``, the benchmarks) is :func:`percentile`: linear interpolation between the two
closest ranks (Hyndman & Fan type 7, numpy's and pandas' default), so "p99" means the same in
every output.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from typing import Iterable, Sequence

__all__ = ["percentile", "percentiles", "Samples", "PerMinute", "WINDOW", "LATENCY_MIN",
           "LATENCY_MAX"]

WINDOW = 5000  # samples a node keeps per statistic (bounded memory at any rate)
# a latency between two processes of this host outside these bounds is implausible (a forged
# or skewed timestamp): counted, not averaged
LATENCY_MIN = -0.001  # s: monotonic clocks of one host agree; a little for rounding
LATENCY_MAX = 10.0  # s


def percentile(xs: Iterable[float], q: float, *, presorted: bool = False) -> float:
    """The ``q``-quantile (0 <= q <= 1) of ``xs`` by linear interpolation between the closest
    ranks; NaN for no data."""
    if not 0.0 <= q <= 1.0:
        raise ValueError(f"q must be in [0, 1], got {q!r}")
    s: Sequence[float] = xs if presorted and isinstance(xs, Sequence) else sorted(xs)
    n = len(s)
    if n == 0:
        return math.nan
    h = (n - 1) * q
    lo = math.floor(h)
    hi = min(lo + 1, n - 1)
    return s[lo] + (h - lo) * (s[hi] - s[lo])


def percentiles(name: str, xs: Iterable[float], n: int | None = None) -> dict[str, float]:
    """``name.p50``, ``name.p99``, ``name.max`` and ``name.n`` (how many samples were ever
    seen: ``n``, or the length of ``xs``) for diag stats; empty for no data."""
    s = sorted(xs)
    if not s:
        return {}
    return {f"{name}.p50": percentile(s, 0.5, presorted=True),
            f"{name}.p99": percentile(s, 0.99, presorted=True), f"{name}.max": s[-1],
            f"{name}.n": float(len(s) if n is None else n)}


class Samples:
    """The last ``window`` samples of one statistic and the count of all of them: a long run
    keeps a fixed amount of memory, and its percentiles describe the recent window (thread-safe).
    A sample outside ``[lo, hi]`` (or NaN) is implausible: counted, never kept."""

    def __init__(self, window: int = WINDOW, lo: float = -math.inf, hi: float = math.inf
                 ) -> None:
        self._q: deque[float] = deque(maxlen=window)
        self._lock = threading.Lock()  # added to from Zenoh callbacks, read by the diag timer
        self.lo, self.hi = lo, hi
        self.count = 0
        self.implausible = 0

    def add(self, x: float) -> bool:
        """Keep ``x`` if plausible; False (and counted) if not."""
        with self._lock:
            if not self.lo <= x <= self.hi:
                self.implausible += 1
                return False
            self._q.append(x)
            self.count += 1
            return True

    def __len__(self) -> int:
        return len(self._q)

    def percentiles(self, name: str) -> dict[str, float]:
        with self._lock:
            xs, n, bad = list(self._q), self.count, self.implausible
        out = percentiles(name, xs, n)
        if bad:
            out[f"{name}.implausible"] = float(bad)
        return out


class PerMinute:
    """One statistic per window of ``period`` seconds of the caller's clock (a minute by
    default): the open window's samples, and for each closed one a row ``{"minute", "n",
    "p50", "p99", "max"}`` — memory of one window plus four numbers a minute (thread-safe)."""

    def __init__(self, period: float = 60.0) -> None:
        if not period > 0:
            raise ValueError(f"period must be > 0, got {period!r}")
        self.period = period
        self._start: float | None = None
        self._i = 0
        self._cur: list[float] = []
        self._rows: list[dict[str, float]] = []
        self._lock = threading.Lock()

    def _row(self) -> dict[str, float]:
        s = sorted(self._cur)
        return {"minute": float(self._i), "n": float(len(s)),
                "p50": percentile(s, 0.5, presorted=True),
                "p99": percentile(s, 0.99, presorted=True), "max": s[-1]}

    def add(self, now: float, x: float) -> None:
        with self._lock:
            if self._start is None:
                self._start = now
            i = int((now - self._start) // self.period)
            if i != self._i:
                if self._cur:
                    self._rows.append(self._row())
                self._i, self._cur = i, []
            self._cur.append(x)

    def rows(self) -> list[dict[str, float]]:
        """The closed windows' rows, and the open one's (``"partial": 1.0``) if it has any."""
        with self._lock:
            out = list(self._rows)
            if self._cur:
                out.append({**self._row(), "partial": 1.0})
            return out
