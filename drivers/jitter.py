"""Timing jitter, latency and drop injection for CAN frames: pure, seeded, time passed in.

A :class:`JitterSchedule` sits between a frame producer and a bus (or a simulated device):
``submit(frame_id, t, payload)`` draws the frame's delay and drop decision, ``pop_due(now)``
returns the frames whose release time has come, in release order. It reads no clock, so the
same code runs on wall time, scaled time or a simulation step (``next_release()`` says when
to wake up or where to split a step).

Ordering: frames of one id are never released out of submission order. A frame whose release
time comes after a newer frame of the same id was already released is dropped as ``stale``
(a late command must not undo a newer one), which is what a receiver checking counters
would do anyway.

Random stream (determinism). The schedule draws from one stream of uniforms U1, U2, ... in
[0, 1): the successive doubles of ``numpy.random.Generator(PCG64(seed))`` (fetched in blocks;
the block size does not change the values). Each ``submit`` consumes a fixed number of them,
set by the config in force, in this order:

1. Gilbert-Elliott on (``ge_p_good_to_bad > 0``): one for the state transition, one for the
   loss decision in the bad state (both drawn even when not needed);
2. ``drop_prob > 0``: one for the random drop;
3. a random distribution (uniform, normal, lognormal, empirical): one for the delay, by
   inverse CDF (drawn even for a frame that is dropped).

``none`` and ``constant`` with drops off draw nothing. So the same seed and the same sequence
of ``submit`` / ``set_config`` calls give the same schedule, whatever the ``pop_due`` calls.
``set_config`` keeps the generator (the new config's ``seed`` is ignored), the pending queue
and the Gilbert-Elliott state (reset to good if the new config turns it off).
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from dataclasses import dataclass, field, fields
from os import PathLike
from statistics import NormalDist
from typing import Any, Callable, NamedTuple

import numpy as np

__all__ = [
    "DISTRIBUTIONS",
    "DISTRIBUTION_PARAMS",
    "JitterConfigError",
    "JitterConfig",
    "JitterStats",
    "JitterSchedule",
    "Released",
    "load_samples",
]

DISTRIBUTIONS = ("none", "constant", "uniform", "normal", "lognormal", "empirical")

# Parameters each distribution uses; any other distribution parameter must keep its default.
DISTRIBUTION_PARAMS = {
    "none": (),
    "constant": ("delay",),
    "uniform": ("low", "high"),
    "normal": ("mean", "std"),
    "lognormal": ("median", "sigma"),
    "empirical": ("samples",),
}
_ALL_PARAMS = ("delay", "low", "high", "mean", "std", "median", "sigma", "samples")
_MIN_MEAN_OVER_STD = -20.0  # beyond this the truncated normal is numerically all at 0
_MAX_SIGMA = 10.0
_BLOCK = 1024  # uniforms fetched per generator call
_TINY_U = 2.0**-54  # replaces U = 0 where the inverse CDF needs an open interval


class JitterConfigError(ValueError):
    """A jitter configuration that cannot be used (the message says which field and why)."""


def _real(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise JitterConfigError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise JitterConfigError(f"{name} must be finite, got {value!r}")
    return v


def _probability(name: str, value: Any) -> float:
    v = _real(name, value)
    if not 0.0 <= v <= 1.0:
        raise JitterConfigError(f"{name} must be in [0, 1], got {value!r}")
    return v


@dataclass(frozen=True)
class JitterConfig:
    """Delay distribution and drop model. All times in seconds.

    - ``none``: no delay. ``constant``: ``delay``.
    - ``uniform``: on [``low``, ``high``].
    - ``normal``: ``mean``, ``std``, truncated at 0 — the conditional law given delay >= 0
      (what resampling negative draws would give), sampled by inverse CDF with one draw.
    - ``lognormal``: median ``median`` (= e^mu) and shape ``sigma``.
    - ``empirical``: drawn with replacement from ``samples`` (see :func:`load_samples`).

    Drops: ``drop_prob`` independent per frame; Gilbert-Elliott bursts (off by default):
    per frame the channel moves good->bad with ``ge_p_good_to_bad`` and bad->good with
    ``ge_p_bad_to_good``, then a frame in the bad state is lost with ``ge_drop_bad``
    (mean bad-run length 1/ge_p_bad_to_good frames).
    """

    distribution: str = "none"
    delay: float = 0.0
    low: float = 0.0
    high: float = 0.0
    mean: float = 0.0
    std: float = 0.0
    median: float = 0.0
    sigma: float = 0.0
    samples: tuple[float, ...] = ()
    drop_prob: float = 0.0
    ge_p_good_to_bad: float = 0.0
    ge_p_bad_to_good: float = 1.0
    ge_drop_bad: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        d = self.distribution
        if not isinstance(d, str) or d not in DISTRIBUTIONS:
            raise JitterConfigError(f"distribution must be one of {DISTRIBUTIONS}, got {d!r}")
        try:
            samples = tuple(_real(f"samples[{i}]", x) for i, x in enumerate(self.samples))
        except TypeError:
            raise JitterConfigError(
                f"samples must be a sequence of delays, got {self.samples!r}"
            ) from None
        object.__setattr__(self, "samples", samples)
        defaults = {f.name: f.default for f in fields(self)}
        for name in _ALL_PARAMS:
            value = getattr(self, name)
            if name != "samples":
                _real(name, value)
            if name not in DISTRIBUTION_PARAMS[d] and value != defaults[name]:
                used = ", ".join(DISTRIBUTION_PARAMS[d]) or "no parameters"
                raise JitterConfigError(
                    f"{name} is not used by distribution {d!r} (it uses {used})"
                )
        if d == "constant" and self.delay < 0:
            raise JitterConfigError(f"delay must be >= 0 s, got {self.delay!r}")
        if d == "uniform" and not 0 <= self.low <= self.high:
            raise JitterConfigError(
                f"uniform needs 0 <= low <= high, got low={self.low!r}, high={self.high!r}"
            )
        if d == "normal":
            if self.std <= 0:
                raise JitterConfigError(
                    f"normal needs std > 0 (use 'constant' for no spread), got {self.std!r}"
                )
            if self.mean / self.std < _MIN_MEAN_OVER_STD:
                raise JitterConfigError(
                    f"normal: mean/std = {self.mean / self.std:.3g} < {_MIN_MEAN_OVER_STD}: "
                    "truncated at 0 this is a delay of 0"
                )
        if d == "lognormal":
            if self.median <= 0:
                raise JitterConfigError(f"lognormal needs median > 0 s, got {self.median!r}")
            if not 0 <= self.sigma <= _MAX_SIGMA:
                raise JitterConfigError(
                    f"lognormal needs 0 <= sigma <= {_MAX_SIGMA}, got {self.sigma!r}"
                )
        if d == "empirical":
            if not samples:
                raise JitterConfigError("empirical needs a non-empty samples tuple")
            if min(samples) < 0:
                raise JitterConfigError(f"samples must be >= 0 s, got {min(samples)!r}")
        _probability("drop_prob", self.drop_prob)
        g2b = _probability("ge_p_good_to_bad", self.ge_p_good_to_bad)
        b2g = _probability("ge_p_bad_to_good", self.ge_p_bad_to_good)
        _probability("ge_drop_bad", self.ge_drop_bad)
        if g2b > 0 and b2g == 0:
            raise JitterConfigError(
                "ge_p_bad_to_good must be > 0 when ge_p_good_to_bad > 0 "
                "(the bad state would never end)"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)):
            raise JitterConfigError(f"seed must be an int, got {self.seed!r}")
        if self.seed < 0:
            raise JitterConfigError(f"seed must be >= 0, got {self.seed!r}")

    @property
    def burst_enabled(self) -> bool:
        return self.ge_p_good_to_bad > 0.0


def load_samples(path: str | PathLike[str]) -> tuple[float, ...]:
    """Delays in seconds from a text/CSV file: one per line (first comma-separated field),
    ``#`` starts a comment, blank lines are skipped. Raises JitterConfigError on bad lines."""
    out = []
    with open(path, encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, 1):
            text = line.split("#", 1)[0].strip()
            if not text:
                continue
            first = text.split(",", 1)[0].strip()
            try:
                v = float(first)
            except ValueError:
                raise JitterConfigError(
                    f"{path}:{lineno}: not a delay in seconds: {first!r} "
                    "(comment out headers with '#')"
                ) from None
            if not (math.isfinite(v) and v >= 0):
                raise JitterConfigError(f"{path}:{lineno}: delay must be finite and >= 0: {v!r}")
            out.append(v)
    if not out:
        raise JitterConfigError(f"{path}: no delays found")
    return tuple(out)


class Released(NamedTuple):
    """A frame leaving the schedule."""

    t_release: float
    frame_id: int
    payload: Any
    t_submit: float


@dataclass
class JitterStats:
    """Counters of a schedule; ``delays`` holds t_release - t_submit of released frames
    (the most recent ``maxlen``)."""

    submitted: int = 0
    released: int = 0
    dropped_random: int = 0
    dropped_burst: int = 0
    dropped_stale: int = 0
    delays: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))

    def as_dict(self) -> dict[str, int]:
        return {
            "submitted": self.submitted,
            "released": self.released,
            "dropped_random": self.dropped_random,
            "dropped_burst": self.dropped_burst,
            "dropped_stale": self.dropped_stale,
        }


def _delay_sampler(cfg: JitterConfig) -> Callable[[float], float] | None:
    """Inverse CDF u -> delay for random distributions; None for none/constant."""
    d = cfg.distribution
    if d == "uniform":
        low, span = cfg.low, cfg.high - cfg.low
        return lambda u: low + span * u
    if d == "normal":
        mean, std = cfg.mean, cfg.std
        inv = NormalDist().inv_cdf
        # P(delay >= 0) = Phi(mean/std), via erfc to keep precision when it is small.
        p_pos = 0.5 * math.erfc(-(mean / std) / math.sqrt(2.0))

        def normal(u: float) -> float:
            # W = Phi^-1(v Phi(m/s)) <= m/s, delay = m - s W >= 0; v in (0, 1).
            w = inv((u if u > 0.0 else _TINY_U) * p_pos)
            return max(0.0, mean - std * w)

        return normal
    if d == "lognormal":
        median, sigma = cfg.median, cfg.sigma
        inv = NormalDist().inv_cdf
        return lambda u: median * math.exp(sigma * inv(u if u > 0.0 else _TINY_U))
    if d == "empirical":
        samples = cfg.samples
        n = len(samples)
        return lambda u: samples[min(int(u * n), n - 1)]
    return None


class JitterSchedule:
    """Delays, drops and releases frames; see the module docstring for the rules."""

    def __init__(self, config: JitterConfig, delay_history: int = 100_000) -> None:
        if not isinstance(config, JitterConfig):
            raise TypeError(f"config must be a JitterConfig, got {type(config).__name__}")
        self._rng = np.random.Generator(np.random.PCG64(config.seed))
        self._buf: list[float] = []
        self._pos = 0
        self._heap: list[tuple[float, int, int, Any, float]] = []
        self._seq = 0
        self._last_released: dict[int, int] = {}  # frame_id -> seq of its newest release
        self._bad = False  # Gilbert-Elliott state
        self.stats = JitterStats(delays=deque(maxlen=delay_history))
        self._apply(config)

    @property
    def config(self) -> JitterConfig:
        return self._cfg

    @property
    def pending(self) -> int:
        """Frames waiting (including ones that will turn out stale)."""
        return len(self._heap)

    def set_config(self, config: JitterConfig) -> None:
        """Switch the model at run time: pending frames keep their release times, new
        submits use ``config``; the random stream continues (``config.seed`` is ignored)."""
        if not isinstance(config, JitterConfig):
            raise TypeError(f"config must be a JitterConfig, got {type(config).__name__}")
        self._apply(config)

    def _apply(self, cfg: JitterConfig) -> None:
        self._cfg = cfg
        self._ge = cfg.burst_enabled
        if not self._ge:
            self._bad = False
        self._ge_g2b = cfg.ge_p_good_to_bad
        self._ge_b2g = cfg.ge_p_bad_to_good
        self._ge_loss = cfg.ge_drop_bad
        self._drop_p = cfg.drop_prob
        self._sampler = _delay_sampler(cfg)
        self._const = cfg.delay if cfg.distribution == "constant" else 0.0
        self._draws = self._ge or self._drop_p > 0.0 or self._sampler is not None

    def _u(self) -> float:
        pos = self._pos
        if pos >= len(self._buf):
            self._buf = self._rng.random(_BLOCK).tolist()
            pos = 0
        self._pos = pos + 1
        return self._buf[pos]

    def submit(self, frame_id: int, t: float, payload: Any = None) -> None:
        """Offer a frame at time ``t`` (s): it is dropped now, or queued for release."""
        if not math.isfinite(t):
            raise ValueError(f"submit time must be finite, got {t!r}")
        st = self.stats
        st.submitted += 1
        delay = self._const
        if self._draws:
            lost = None
            if self._ge:
                u_state, u_loss = self._u(), self._u()
                if self._bad:
                    self._bad = u_state >= self._ge_b2g
                else:
                    self._bad = u_state < self._ge_g2b
                if self._bad and u_loss < self._ge_loss:
                    lost = "burst"
            if self._drop_p > 0.0 and self._u() < self._drop_p and lost is None:
                lost = "random"
            if self._sampler is not None:
                delay = self._sampler(self._u())
            if lost == "burst":
                st.dropped_burst += 1
                return
            if lost == "random":
                st.dropped_random += 1
                return
        seq = self._seq
        self._seq = seq + 1
        heapq.heappush(self._heap, (t + delay, seq, frame_id, payload, t))

    def _discard_stale_top(self) -> None:
        heap, last = self._heap, self._last_released
        while heap:
            _, seq, fid, _, _ = heap[0]
            if seq < last.get(fid, -1):
                heapq.heappop(heap)
                self.stats.dropped_stale += 1
            else:
                return

    def next_release(self) -> float | None:
        """Earliest pending release time (s), or None when nothing is pending."""
        self._discard_stale_top()
        return self._heap[0][0] if self._heap else None

    def pop_due(self, now: float) -> list[Released]:
        """Frames with release time <= ``now``, in release order (ties: submission order)."""
        heap = self._heap
        if not heap or heap[0][0] > now:
            return []
        out: list[Released] = []
        last = self._last_released
        st = self.stats
        pop = heapq.heappop
        while heap and heap[0][0] <= now:
            t_rel, seq, fid, payload, t_sub = pop(heap)
            if seq < last.get(fid, -1):
                st.dropped_stale += 1
                continue
            last[fid] = seq
            out.append(Released(t_rel, fid, payload, t_sub))
            st.delays.append(t_rel - t_sub)
        st.released += len(out)
        return out
