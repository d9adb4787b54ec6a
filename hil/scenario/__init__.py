"""Scenarios: the loader with its defaults (``loader``), the ``[rig]`` section (``rig``), the
actuator-side configurations (``actuation``) and the trimmed initial state (``initial``)."""
