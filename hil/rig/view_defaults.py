"""The live view's defaults and the check of its rate, in a module of their own: the command
line shows and checks them without importing the bridge (hil.rig.view), which pulls in the
rig."""

import math

DEFAULT_PORT = 8765  # hil view --port, hil launch --view
# messages a wall second per channel at most (hil view --max-rate): above every rate of a
# wall-clock run (feedback, the fastest, is 50 Hz), so only a run faster than real time is
# thinned for the viewer; 0 sends every message
MAX_RATE = 60.0


def max_rate_ok(hz: float) -> bool:
    """Whether ``hz`` is a rate the view takes: a number >= 0 (0: every message)."""
    return math.isfinite(hz) and hz >= 0
