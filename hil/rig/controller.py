"""``hil node controller``: navigation samples from Zenoh -> ``controller.tde.step`` -> command.

One step per navigation sample, as on a vehicle whose control loop is triggered by its
navigation solution: in lockstep the sample's simulated time, on the wall clock as soon as it
arrives (the plant's 10 Hz timer sets the pace, with the real scheduling jitter; the reaction
time nav -> command is measured). The anti-windup feeds back what the driver really put on the
bus (``driver/applied``) for the previous step: in lockstep the step waits for it, on the wall
clock it is used when it has arrived."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import Any

from controller.tde import Command, initial_memory, step
from hil.params.declarations import controller_table
from hil.params.service import ParamServer, ScheduledSets
from hil.runtime import RigClock, install_stop_handlers
from hil.scenario.initial import initial_state
from hil.stats import percentiles as _percentiles
from hil.transport.participant import Node
from plant.sensors import Measurement

__all__ = ["run_controller", "APPLIED_WAIT"]

APPLIED_WAIT = 0.5  # s of wall time a lockstep step waits for the driver's applied message

_MEAS = Measurement._fields


def _diag_fields(diag: Any) -> dict[str, float]:
    return {k: getattr(diag, k) for k in ("ex", "ey", "ez", "h_u", "h_q", "h_r", "hf_u", "hf_q",
                                          "hf_r", "tau_u", "tau_q", "tau_r")}


def run_controller(scn: Any, run_dir: Path | None = None, duration: float | None = None) -> int:
    rig = scn.rig
    cp = scn.controller
    ref = scn.reference
    _, act0 = initial_state(scn, ref.desired(0.0))
    lock = threading.Condition()
    box: dict[str, Any] = {
        "mem": initial_memory(cp, n0=act0.n, delta_s0=act0.delta_s, delta_r0=act0.delta_r),
        "applied": None, "applied_k": -1, "nav": None, "t_nav": 0.0, "last_k": -1, "steps": 0,
        "cp": cp,
    }
    L = cp.period
    clock = RigClock(rig.time_scale)
    lockstep = rig.clock == "lockstep"
    reaction: list[float] = []  # wall clock: nav published -> its command published
    arrival: list[float] = []  # wall clock: nav published -> received by this node
    with Node("controller", rig) as node:
        install_stop_handlers(node.stop)
        # live parameters: a set lands under the step lock, i.e. between two steps, and acts
        # from the next one; scheduled changes take the same path at their step
        params = ParamServer(node, controller_table(cp, lambda obj, _: box.__setitem__("cp", obj)),
                             lock, lambda: (box["last_k"] + 1, (box["last_k"] + 1) * L))
        schedule = ScheduledSets(scn, "controller")

        def ready() -> bool:
            """Lockstep: the driver's answer to our last command (deterministic anti-windup)
            has arrived, or waited for long enough."""
            if not lockstep or box["last_k"] < 0 or box["applied_k"] >= box["last_k"]:
                return True
            if time.monotonic() - box["t_nav"] >= APPLIED_WAIT:
                node.count("lockstep.applied_timeouts")
                return True
            return False

        def control() -> None:
            """Step on the pending nav sample if it may go (called under the lock by whichever
            callback completes the inputs, or by the main loop after APPLIED_WAIT)."""
            nav = box["nav"]
            if nav is None or not ready():
                return
            box["nav"] = None
            k = nav["k"]
            for changes in schedule.due(nav["t"]):
                params.apply(changes, "schedule", "schedule")
            meas = Measurement(*(nav[f] for f in _MEAS))
            applied = box["applied"] if box["applied_k"] == box["last_k"] >= 0 else None
            cmd, diag, mem = step(meas, ref.desired(nav["t"]), box["cp"], box["mem"], applied)
            box["mem"] = mem
            box["last_k"] = k
            box["steps"] += 1
            node.publish("command", k=k, t=nav["t"], n=cmd.n, delta_s=cmd.delta_s,
                         delta_r=cmd.delta_r, status=diag.status, t_nav_pub=nav["t_pub"],
                         **_diag_fields(diag))
            if not lockstep:
                reaction.append(time.monotonic() - nav["t_pub"])

        def on_nav(nav: dict[str, Any]) -> None:
            if not lockstep:  # the first hop of the chain: nav published -> received here
                arrival.append(time.monotonic() - nav["t_pub"])
            with lock:
                if box["nav"] is not None:
                    node.count("nav_overrun")  # the previous sample never got its step
                box["nav"], box["t_nav"] = nav, time.monotonic()
                control()

        def on_applied(msg: dict[str, Any]) -> None:
            vals = (msg["n"], msg["delta_s"], msg["delta_r"])
            ok = msg["accepted"] and all(math.isfinite(v) for v in vals)
            with lock:
                box["applied"] = Command(*vals) if ok else None
                box["applied_k"] = msg["k"]
                control()

        node.subscribe("plant", "nav", on_nav)
        node.subscribe("driver", "applied", on_applied)
        node.state = "active"
        t_end = None if duration is None else time.monotonic() + duration

        def diag(final: bool = False) -> None:
            node.stats["steps"] = box["steps"]
            node.stats.update(_percentiles("latency_nav_to_controller_s", arrival))
            node.stats.update(_percentiles("reaction_nav_to_command_s", reaction))
            node.publish_diag(clock.now(), run_dir if final else None)

        next_diag = time.monotonic()
        while not node.stop.is_set():
            if t_end is not None and time.monotonic() >= t_end:
                break
            if time.monotonic() >= next_diag:
                diag()
                next_diag = time.monotonic() + 1.0
            with lock:
                control()  # a lockstep step whose applied message is overdue
            node.stop.wait(0.05)
        diag(final=True)  # the final counters, also to <run_dir>/controller-diag.json
        params.close()
    return 0
