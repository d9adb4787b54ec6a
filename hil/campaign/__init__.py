"""Fault campaigns and test automation: scenario files that inject faults and state what must
hold, checked from what the rig left on disk (``hil test``)."""
