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
from dataclasses import replace
from pathlib import Path
from typing import Any

from controller.tde import Command, ControllerParams, Status, initial_memory, step
from controller.timing import ReferenceClock
from hil.params.declarations import ParamTable, controller_table
from hil.rig.node import RigNode
from hil.scenario.initial import initial_state, trimmed_surge
from hil.stats import LATENCY_MAX, LATENCY_MIN, Samples
from plant.sensors import Measurement

__all__ = ["ControllerNode", "run_controller", "APPLIED_WAIT"]

APPLIED_WAIT = 0.5  # s of wall time a lockstep step waits for the driver's applied message

_MEAS = Measurement._fields
_DIAG = ("ex", "ey", "ez", "h_u", "h_q", "h_r", "hf_u", "hf_q", "hf_r", "tau_u", "tau_q", "tau_r")


# samples a restarted controller passes up while it waits for the driver's first feedback
# (at 50 Hz in a wall run, every step in lockstep): then it joins from 0 if none came
JOIN_WAIT_SAMPLES = 5


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


class ControllerNode(RigNode):
    """The step runs in whichever callback completes its inputs (nav, and in lockstep the
    driver's ``applied`` for the previous step), under ``lock``; no callback waits."""

    name = "controller"

    def __init__(self, scn: Any, run_dir: Path | None = None, duration: float | None = None,
                 wait_recorder: bool = False):
        super().__init__(scn, run_dir, duration, wait_recorder)
        self.cp: ControllerParams = scn.controller
        self.ref = scn.reference
        self.ref_clock = ReferenceClock(scn.timing)  # where on the path each step tracks
        self.ex = math.nan  # the last step's along-track error (the clock's input)
        s0, act0 = initial_state(scn, self.ref.desired(0.0))
        self.cp = replace(self.cp, surge=trimmed_surge(scn, s0, act0))
        self.mem = initial_memory(self.cp, n0=act0.n, delta_s0=act0.delta_s,
                                  delta_r0=act0.delta_r)
        self.lock = threading.Condition()
        self.nav: dict[str, Any] | None = None  # the sample waiting for its step
        self.t_nav = 0.0  # monotonic time it arrived
        self.applied: Command | None = None  # what the driver put on the bus for applied_k
        self.applied_k = -1
        self.last_k = -1  # the last step taken
        self.feedback: dict[str, Any] | None = None  # the driver's latest measured actuators
        self.join_waits = 0  # samples passed up by a joining controller waiting for feedback
        self.steps = 0
        # wall clock: nav published -> its command published
        self.reaction = Samples(lo=LATENCY_MIN, hi=LATENCY_MAX)
        # wall clock: nav published -> received by this node
        self.arrival = Samples(lo=LATENCY_MIN, hi=LATENCY_MAX)

    # -- parameters: a set lands under the step lock and acts from the next step ----------
    def param_table(self) -> ParamTable:
        return controller_table(self.cp, self._commit)

    def _commit(self, cp: ControllerParams, _changed: dict) -> None:
        self.cp = cp

    @property
    def param_lock(self) -> Any:
        return self.lock

    def param_where(self) -> tuple[int, float]:
        return self.last_k + 1, (self.last_k + 1) * self.period

    # -- inputs ---------------------------------------------------------------------------
    def activate(self) -> None:
        self.node.subscribe("plant", "nav", self.on_nav)
        self.node.subscribe("driver", "applied", self.on_applied)
        self.node.subscribe("driver", "feedback", self.on_feedback)

    def on_feedback(self, msg: dict[str, Any]) -> None:
        """The actuators' measured state: where a controller that joins a run (a restart)
        starts its memory from."""
        with self.lock:
            self.feedback = msg

    def on_nav(self, nav: dict[str, Any]) -> None:
        with self.lock:
            if nav["k"] <= self.last_k:  # a replay, or a sample overtaken by a newer one
                self.node.count("nav_out_of_order")
                return
        if not self.lockstep:  # the first hop of the chain: nav published -> received here
            self.arrival.add(time.monotonic() - nav["t_pub"])
        with self.lock:
            if self.nav is not None:
                # the previous sample never got its step: this one takes its place, but not
                # its wait for the driver's answer (a wait restarted by every new sample
                # would never end while the plant steps at the pace of that wait)
                self.node.count("nav_overrun")
            else:
                self.t_nav = time.monotonic()
            self.nav = nav
            self.control()

    def on_applied(self, msg: dict[str, Any]) -> None:
        vals = (msg["n"], msg["delta_s"], msg["delta_r"])
        ok = msg["accepted"] and all(math.isfinite(v) for v in vals)
        with self.lock:
            self.applied = Command(*vals) if ok else None
            self.applied_k = msg["k"]
            self.control()

    # -- the step -------------------------------------------------------------------------
    def ready(self) -> bool:
        """Lockstep: the driver's answer to our last command (deterministic anti-windup)
        has arrived, or waited for long enough."""
        if not self.lockstep or self.last_k < 0 or self.applied_k >= self.last_k:
            return True
        if time.monotonic() - self.t_nav >= APPLIED_WAIT:
            self.node.count("lockstep.applied_timeouts")
            return True
        return False

    def control(self) -> None:
        """Step on the pending nav sample if it may go (under the lock)."""
        nav = self.nav
        if nav is None or not self.ready():
            return
        self.nav = None
        k = nav["k"]
        if self.last_k < 0 and k > 0:  # joined a run under way (restarted): the TDE memory
            # starts from the actuators as they are, not from the scenario's t=0 — once they
            # are known: the nav subscription may match before the feedback's does, and a
            # memory from 0 rpm commands the thruster down from where it is (a few samples
            # passed up cost less than that)
            fb = self.feedback
            if (fb is None or not _finite(fb.get("n"))) and self.join_waits < JOIN_WAIT_SAMPLES:
                self.join_waits += 1
                self.node.count("join_waits_feedback")
                return
            self._join(k)
        self.apply_scheduled(nav["t"])
        meas = Measurement(*(nav[f] for f in _MEAS))
        applied = self.applied if self.applied_k == self.last_k >= 0 else None
        t_ref = self.ref_clock.at(nav["t"], self.ex)
        cmd, diag, self.mem = step(meas, self.ref.desired(t_ref), self.cp, self.mem, applied)
        self.ex = diag.ex
        if diag.status & Status.DVL_DEAD_RECKONING:
            self.node.count("dvl.dead_reckoning")
        if diag.status & Status.DVL_REJECTED:
            self.node.count("dvl.rejected")
        self.last_k = k
        self.steps += 1
        self.node.publish("command", k=k, t=nav["t"], t_ref=t_ref, n=cmd.n, delta_s=cmd.delta_s,
                          delta_r=cmd.delta_r, status=diag.status, t_nav_pub=nav["t_pub"],
                          **{f: getattr(diag, f) for f in _DIAG})
        if not self.lockstep:
            self.reaction.add(time.monotonic() - nav["t_pub"])

    def _join(self, k: int) -> None:
        fb = self.feedback or {}
        act = [fb.get(f) for f in ("n", "delta_s", "delta_r")]
        act = [v if _finite(v) else 0.0 for v in act]
        self.mem = initial_memory(self.cp, n0=act[0], delta_s0=act[1], delta_r0=act[2])
        self.node.count("joined_mid_run")
        self.node.stats["joined_at_k"] = k

    def spin_once(self) -> bool:
        with self.lock:
            self.control()  # a lockstep step whose applied message is overdue
        self.node.stop.wait(0.05)
        return True

    def update_diag(self) -> None:
        self.node.stats["steps"] = self.steps
        self.node.stats.update(self.arrival.percentiles("latency_nav_to_controller_s"))
        self.node.stats.update(self.reaction.percentiles("reaction_nav_to_command_s"))


def run_controller(scn: Any, run_dir: Path | None = None, duration: float | None = None,
                   wait_recorder: bool = False) -> int:
    return ControllerNode(scn, run_dir, duration, wait_recorder).run()
