"""``hil node plant``: the vehicle simulator as a process. It integrates the same dynamics as
``hil sim`` and publishes navigation samples and the true state; it takes the actuator state
*measured* from the CAN status frames (``driver/feedback``), as it would on a bench with real
ESC and servos — the actuator dynamics run in the emulated devices, never here.

Lockstep: the plant owns simulated time. Each step it publishes ``clock``, ``nav`` and ``truth``
for t_k, waits for the feedback of step k (the devices' state at t_k + L after running command
k), and integrates [t_k, t_k + L] with the actuator state interpolated linearly between the two
feedbacks (measured effect on the default run: 5e-5 m of total RMS against the exact
in-process dynamics). Wall: the same at the wall clock's pace, with the latest feedback held.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import Any

from hil.params.declarations import ParamTable, plant_table
from hil.rig.node import START_TIMEOUT, RigNode
from hil.runtime import RigClock
from hil.scenario.faults import sensor_outages
from hil.scenario.initial import initial_state
from hil.stats import PerMinute, Samples
from plant.actuators import Actuators
from plant.dynamics import STATE_NAMES, make_derivatives, rk4_step
from plant.sensors import Sensors

__all__ = ["PlantNode", "run_plant", "LOCKSTEP_TIMEOUT", "PEERS"]

LOCKSTEP_TIMEOUT = 2.0  # s of wall time to wait for a step's feedback before going on without
PEERS = ("controller", "driver", "devices")  # the plant starts stepping once these are up
DIAG_STEPS = 10  # steps between two diag messages


def _lerp(a: Actuators, b: Actuators, f: float) -> Actuators:
    return Actuators(a.n + f * (b.n - a.n), a.delta_s + f * (b.delta_s - a.delta_s),
                     a.delta_r + f * (b.delta_r - a.delta_r))


class PlantNode(RigNode):
    """Steps k = 0 .. K-1 of the scenario (one per :meth:`spin_once`), then ends the run."""

    name = "plant"
    diag_period = None  # a diag every DIAG_STEPS steps, with the step's time

    def __init__(self, scn: Any, run_dir: Path | None = None, duration: float | None = None,
                 wait_for: tuple[str, ...] = PEERS, start_timeout: float = START_TIMEOUT,
                 wait_recorder: bool = False):
        """``wait_recorder``: also wait for the launcher's recorder (:class:`RigNode`) and
        its subscription to ``truth``, so the recording starts with step 0 of every topic."""
        super().__init__(scn, run_dir, None, wait_recorder)
        self.wait_for, self.start_timeout = wait_for, start_timeout
        sim_duration = scn.duration if duration is None else min(duration, scn.duration)
        self.K = int(math.floor(sim_duration / self.period + 1e-9)) + 1  # steps to publish
        self.ref = scn.reference
        self.f = make_derivatives(scn.vehicle)
        self.substeps = scn.substeps
        self.current = scn.current
        self.sensors = Sensors(scn.sensors, scn.seed, self.period, sensor_outages(scn.faults))
        self.s, self.act = initial_state(scn, self.ref.desired(0.0))
        self.k = 0  # the next step
        self.t_diag = 0.0
        self.fb_lock = threading.Condition()
        self.fb: dict[str, Any] | None = None  # the latest feedback message
        self.plock = threading.Lock()  # parameters: installed at the start of a step
        self.timeouts = 0
        self.lateness = Samples()  # wall clock: tick time - its deadline (real seconds)
        self.lateness_minutes = PerMinute()  # the same, a row per wall minute of the run
        self.t0_wall = time.monotonic()
        self._table: ParamTable | None = None

    # -- parameters (current, sensor noise): installed at the start of a step ------------
    def param_table(self) -> ParamTable:
        self._table = plant_table(self.scn)
        return self._table

    @property
    def param_lock(self) -> Any:
        return self.plock

    def param_where(self) -> tuple[int, float]:
        return self.k, self.k * self.period

    # -- inputs ---------------------------------------------------------------------------
    def on_feedback(self, msg: dict[str, Any]) -> None:
        if not all(math.isfinite(msg[k]) for k in ("n", "delta_s", "delta_r")):
            self.node.count("feedback_nonfinite")
            return
        with self.fb_lock:
            if self.fb is not None and msg["k"] < self.fb["k"]:  # lockstep: an older step's
                self.node.count("feedback_out_of_order")
                return
            self.fb = msg
            self.fb_lock.notify_all()

    def activate(self) -> int | None:
        self.node.subscribe("driver", "feedback", self.on_feedback)
        if not self._wait_peers() or (
                self.wait_recorder and not self.node.wait_matching("plant", "truth",
                                                                   self.start_timeout)):
            return 3
        self.clock = RigClock(self.rig.time_scale)  # t = 0 is now: the peers are ready
        self.t0_wall = time.monotonic()
        return None

    def _wait_peers(self) -> bool:
        """Wait until the other nodes' liveliness tokens are up and our topics have
        subscribers (a put right after the other side subscribed is lost)."""
        node = self.node
        end = time.monotonic() + self.start_timeout
        need = set(self.wait_for)
        while time.monotonic() < end and not node.stop.is_set():
            if need <= node.alive_nodes(1.0):
                break
            time.sleep(0.05)
        else:
            return False
        wants = [("plant", "nav")] if "controller" in need else []
        if "driver" in need or "devices" in need:
            wants.append(("plant", "clock"))
        return all(node.wait_matching(n, t, max(0.1, end - time.monotonic())) for n, t in wants)

    # -- the step -------------------------------------------------------------------------
    def spin_once(self) -> bool:
        node, k, L = self.node, self.k, self.period
        t = k * L
        if not self.lockstep:
            self.clock.sleep_until(t, node.stop)
            if node.stop.is_set():
                return False
            late = (self.clock.now() - t) / self.rig.time_scale
            self.lateness.add(late)
            self.lateness_minutes.add(time.monotonic(), late)
        self.apply_scheduled(t)
        with self.plock:  # a set from now on acts from step k + 1
            assert self._table is not None
            self.current, self.sensors.cfg = self._table.obj
            self.k = k + 1
        cur, s, act = self.current, self.s, self.act
        meas = self.sensors.measure(t, s, cur)
        last = k == self.K - 1
        # the critical path first (nav -> controller -> driver); truth is for the recorder
        node.publish("nav", k=k, t_pub=time.monotonic(), **meas._asdict())
        node.publish("clock", k=k, t=t, dt=L, stop=last)
        node.publish("truth", k=k, t=t, **dict(zip(STATE_NAMES, s)), cn=cur[0], ce=cur[1],
                     cd=cur[2], act_n=act.n, act_delta_s=act.delta_s, act_delta_r=act.delta_r)
        if last:
            return False
        a1 = self._feedback(k)
        sub = self.substeps
        h = L / sub
        for j in range(sub):
            lo, hi = _lerp(act, a1, j / sub), _lerp(act, a1, (j + 1) / sub)
            s = rk4_step(self.f, s, lo, _lerp(act, a1, (j + 0.5) / sub), hi, cur, h)
        self.s, self.act = s, a1
        if not math.isfinite(s[0] + s[1] + s[2] + s[6]):
            node.state = "fault"
            node.count("plant_diverged")
            return False
        if k % DIAG_STEPS == 0:
            wall = time.monotonic() - self.t0_wall
            node.stats.update({"t": t, "k": k, "real_time_factor": t / wall if wall else 0.0})
            self.t_diag = t
            self.publish_diag()
        return True

    def _feedback(self, k: int) -> Actuators:
        """The actuator state at the end of step k: lockstep waits for feedback k (up to
        LOCKSTEP_TIMEOUT, then holds the last); wall takes the latest."""
        if self.lockstep:
            end = time.monotonic() + LOCKSTEP_TIMEOUT
            with self.fb_lock:
                while not self.node.stop.is_set() and (self.fb is None or self.fb["k"] < k):
                    left = end - time.monotonic()
                    if left <= 0:
                        break
                    self.fb_lock.wait(min(left, 0.1))
                fb = self.fb
            if fb is None or fb["k"] < k:
                self.timeouts += 1
                self.node.count("lockstep_feedback_timeouts")
                return self.act
        else:
            with self.fb_lock:
                fb = self.fb
            if fb is None:
                return self.act
        return Actuators(fb["n"], fb["delta_s"], fb["delta_r"])

    def update_diag(self) -> None:
        self.node.stats.update(self.lateness.percentiles("tick_lateness_s"))
        self.node.stats["lockstep_timeouts"] = self.timeouts

    def final_extra(self) -> dict[str, Any]:
        return {"per_minute": {"tick_lateness_s": self.lateness_minutes.rows()}}

    def deactivate(self) -> None:
        self.t_diag = self.K * self.period

    def diag_time(self) -> float:
        return self.t_diag


def run_plant(scn: Any, run_dir: Path | None = None, duration: float | None = None,
              wait_for: tuple[str, ...] = PEERS, start_timeout: float = 20.0,
              wait_recorder: bool = False) -> int:
    return PlantNode(scn, run_dir, duration, wait_for, start_timeout, wait_recorder).run()
