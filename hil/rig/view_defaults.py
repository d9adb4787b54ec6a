"""The live view's defaults, in a module of their own: the command line shows them without
importing the bridge (hil.rig.view), which pulls in the rig."""

DEFAULT_PORT = 8765  # hil view --port, hil launch --view
# messages a wall second per channel at most (hil view --max-rate): above every rate of a
# wall-clock run (feedback, the fastest, is 50 Hz), so only a run faster than real time is
# thinned for the viewer; 0 sends every message
MAX_RATE = 60.0
