"""How the reference's own clock runs against the controller's (docs/controller.md,
"Reference timing").

``fixed`` (the default, the paper's): the reference is evaluated at the controller's time,
t_ref = t, whatever the vehicle does — a vehicle that fell behind (a current it cannot beat,
a DVL outage, a restart) chases a point that keeps moving at the path speed.

``wait``: the reference's clock slows while the vehicle is behind it. With ``ex`` the
along-track error of the last step (positive: the reference is ahead),

    d t_ref / dt = 1                                     ex <= wait_error
                 = 1 - (ex - wait_error) / wait_span     wait_error < ex < wait_error + wait_span
                 = 0                                     beyond

so the reference point slows, and stops at wait_error + wait_span, until the vehicle has
closed up; it never runs faster than the clock (a vehicle ahead of its reference is brought
back by the surge law, as in ``fixed``). The desired states are those of the path at t_ref,
speed and turn rate included: the vehicle is still asked to fly the path at its speed, only
the point it tracks waits. An unknown error (a held sample: NaN) runs the clock at rate 1.

Pure and deterministic: the state is the one number t_ref, kept by the caller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

__all__ = ["TIMING_LAWS", "ReferenceTiming", "ReferenceClock", "TimingError",
           "timing_from_config"]

TIMING_LAWS = ("fixed", "wait")
_KEYS = ("timing", "wait_error", "wait_span")


class TimingError(ValueError):
    pass


@dataclass(frozen=True)
class ReferenceTiming:
    law: str = "fixed"
    wait_error: float = 0.5  # m of along-track error before the reference slows
    wait_span: float = 1.5  # m more, and it stops

    def __post_init__(self) -> None:
        if self.law not in TIMING_LAWS:
            raise TimingError(f"reference.timing must be one of {TIMING_LAWS}, got {self.law!r}")
        for k in ("wait_error", "wait_span"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) \
                    or not (math.isfinite(v) and v > 0):
                raise TimingError(f"reference.{k} must be a finite number > 0 (m), got {v!r}")

    def rate(self, ex: float) -> float:
        """d t_ref / dt for the along-track error ``ex`` (m)."""
        if self.law == "fixed" or not math.isfinite(ex) or ex <= self.wait_error:
            return 1.0
        return max(0.0, 1.0 - (ex - self.wait_error) / self.wait_span)

    def advance(self, t_ref: float, ex: float, dt: float) -> float:
        """The reference time one period ``dt`` on, given the last step's ``ex``."""
        return t_ref + dt * self.rate(ex)


class ReferenceClock:
    """t_ref step by step: ``at(t, ex)`` with the step's time and the along-track error of
    the step before (NaN for none). ``fixed``: t_ref = t exactly; ``wait``: starts at the first
    step's t, then advances by the time since the last step at the rate of ``ex``."""

    def __init__(self, timing: ReferenceTiming):
        self.timing = timing
        self.t: float | None = None  # the last step's time
        self.t_ref = math.nan

    def at(self, t: float, ex: float) -> float:
        if self.timing.law == "fixed" or self.t is None:
            self.t_ref = t
        else:
            self.t_ref = self.timing.advance(self.t_ref, ex, max(0.0, t - self.t))
        self.t = t
        return self.t_ref


def timing_from_config(cfg: Mapping[str, Any]) -> tuple[ReferenceTiming, dict[str, Any]]:
    """Split a ``[reference]`` table into its timing and the path's own keys."""
    path = {k: v for k, v in cfg.items() if k not in _KEYS}
    kw = {"law" if k == "timing" else k: cfg[k] for k in _KEYS if k in cfg}
    return ReferenceTiming(**kw), path
