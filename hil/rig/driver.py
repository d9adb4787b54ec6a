"""``hil node driver``: controller commands from Zenoh -> limits -> jitter -> CAN frames, and the
CAN status frames back to Zenoh as actuator feedback. A thin shell around
``drivers.driver.ActuatorDriver`` (pure, time passed in).

Wall clock: a command is limited, encoded and put on the bus as soon as it arrives; a loop
polls the driver at its deadlines (jitter releases, watchdog neutral frames, heartbeat).

Lockstep: time is the plant's clock. On tick k the driver takes command k (or, if none comes
within ``COMMAND_WAIT`` of wall time, nothing: its watchdog then runs on simulated time), sends
the step's frames with the heartbeat last — the devices' end-of-step mark — waits for the
devices' status frames of that step and publishes ``feedback`` for step k (:class:`Lockstep`).

Protocol: ``[rig.driver.protocol]`` (``esc`` = dbc | dronecan | vesc, ``fins`` = dbc |
dronecan, and the ``dronecan`` / ``vesc`` tables; see drivers/protocol.py, docs/protocols.md)
picks what the driver speaks to each device; the emulated devices read the same table.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Protocol

from drivers.driver import ActuatorDriver
from hil.params.declarations import ParamTable, driver_table
from hil.rig.node import RigNode
from hil.runtime import sleep_until
from hil.scenario.actuation import driver_config, protocol_profile
from hil.scenario.initial import initial_state
from hil.stats import LATENCY_MAX, LATENCY_MIN, Samples
from hil.transport.can.bus import CanBus, open_bus
from hil.transport.can.capture import CaptureWriter
from hil.transport.can.config import node_bus_config

__all__ = ["DriverNode", "Lockstep", "run_driver", "COMMAND_WAIT", "STATUS_WAIT"]

FEEDBACK_PERIOD = 0.02  # s between feedback messages in wall mode (status frames at 50 Hz)
COMMAND_WAIT = 0.5  # s of wall time a lockstep tick waits for its command
STATUS_WAIT = 0.5  # s of wall time a lockstep step waits for the devices' status frames
# s of wall time a lockstep driver stopping mid-run waits for the plant's next tick before it
# ramps to neutral at once (the plant is gone, or stopped)
LOCKSTEP_TICK_WAIT = 1.0
STATUS_IDS = frozenset({0, 1, 2, 3, 4})  # devices (ESC, FIN1..4) heard from in a lockstep step
STOP_BUDGET_ORPHAN = 1.5  # s of neutral ramp when the supervisor is gone (the node exits < 2 s)


class DriverNode(RigNode):
    name = "driver"

    def __init__(self, scn: Any, run_dir: Path | None = None, duration: float | None = None,
                 wait_recorder: bool = False):
        super().__init__(scn, run_dir, duration, wait_recorder)
        self.cfg, self.jit = driver_config(scn)
        _, act0 = initial_state(scn, scn.reference.desired(0.0))
        # lockstep: the heartbeat is the devices' end-of-step mark, so it must not be delayed
        # into the next step; command frames are (a frame released during step k goes out with
        # step k + 1's frames and acts from t_k+1 — delays are rounded up to the control step)
        self.drv = ActuatorDriver(self.cfg, jitter=self.jit, initial=tuple(act0),
                                  protocol=protocol_profile(scn),
                                  jitter_heartbeat=not self.lockstep)
        self.lock = threading.RLock()  # re-entered by a scheduled parameter set inside a step
        self.next_k = 0  # the first step a parameter set made now acts on
        self.last_fb = -math.inf  # wall: when feedback was last published
        # wall clock: nav published -> first frame of its command
        self.latencies = Samples(lo=LATENCY_MIN, hi=LATENCY_MAX)
        # wall clock: nav published -> its command received here
        self.arrivals = Samples(lo=LATENCY_MIN, hi=LATENCY_MAX)
        self.bus: CanBus | None = None
        self.capture: CaptureWriter | None = None
        self.stepper: Lockstep | None = None
        self._rx: threading.Thread | None = None

    def configure(self) -> None:
        # in lockstep the bus time is simulated: frames go out unpaced (a step has 6 + 5 frames)
        self.bus = open_bus(node_bus_config(self.rig.can, self.lockstep))
        self.watch_link(self.bus)
        if self.run_dir and self.rig.capture:
            # under the launcher, which starts each run's can.log afresh, a restarted driver
            # appends to its predecessor's capture; run alone, a node starts its own
            self.capture = CaptureWriter(self.run_dir / "can.log",
                                         append=self.supervisor_pid > 0)

    # -- parameters: limits and jitter act from the next command on ----------------------
    def param_table(self) -> ParamTable:
        return driver_table(self.cfg, self.jit, self._commit)

    def _commit(self, obj: Any, _changed: dict) -> None:
        new_cfg, new_jit = obj
        self.drv.set_limits(new_cfg.thruster, new_cfg.fins)
        self.drv.set_jitter(new_jit)

    @property
    def param_lock(self) -> Any:
        return self.lock

    def param_where(self) -> tuple[int, float]:
        k = self.next_k
        return k, (k * self.period if self.lockstep else self.clock.now())

    # -- the bus ----------------------------------------------------------------------------
    def send(self, frames: list, t_nav_pub: float | None = None) -> None:
        """The frames on the bus (and in the capture), heartbeat last: in lockstep it tells
        the devices the step is complete."""
        assert self.bus is not None
        first = True
        for fr in sorted(frames, key=lambda f: f.kind == "heartbeat"):
            if math.isnan(self.bus.send(fr.arbitration_id, fr.data, fr.is_extended_id)):
                continue  # not on the wire (the link is down): counted by the bus, not captured
            if first and t_nav_pub is not None:
                # end-to-end: plant state published -> first frame of its command on the bus
                self.latencies.add(time.monotonic() - t_nav_pub)
                first = False
            if self.capture:
                self.capture.write_sent(fr.arbitration_id, fr.data, fr.is_extended_id)

    def apply(self, now: float, msg: dict[str, Any]) -> tuple[list, dict[str, Any]]:
        """The command through the driver core: its frames, and the ``applied`` message
        (published after the frames are on the bus: the bus is the critical path)."""
        drv = self.drv
        # wall clock: a command older than max_command_age (a stalled driver's backlog, a
        # stalled chain) is refused; lockstep commands are timed by the plant's clock
        age = None if self.lockstep else time.monotonic() - msg["t_nav_pub"]
        res = drv.command(now, msg["n"], msg["delta_s"], msg["delta_r"], seq=msg["k"], age=age)
        applied = {"k": msg["k"], "t": now, "n": res.n, "delta_s": res.delta_s,
                   "delta_r": res.delta_r, "lim_n": int(res.flags_n), "lim_s": int(res.flags_s),
                   "lim_r": int(res.flags_r), "accepted": res.accepted, "state": drv.state_name}
        if not res.accepted:  # every command refused is in the recording, with why
            self.node.report_rejected("controller/command", res.reason, int(msg["k"]))
        return drv.poll(now), applied

    def collect_status(self, t_end_step: float, stopping: bool = False) -> bool:
        """Lockstep: read the devices' status frames of the step on the stepping thread
        (no hand-off to a receiver thread: a step is one chain of wake-ups shorter) until
        every device is heard from or ``STATUS_WAIT`` has passed. Frames that arrive
        between steps wait in the socket and count for the next step. ``stopping``: read
        them while the node stops too (its ramp to neutral, in step with the plant)."""
        assert self.bus is not None
        seen: set[int] = set()
        end = time.monotonic() + STATUS_WAIT
        while stopping or not self.node.stop.is_set():
            left = end - time.monotonic()
            if left <= 0:
                return False
            f = self.bus.recv(min(left, 0.05))
            if f is None:
                continue
            if self.capture:
                self.capture.write(f, rx=True)
            with self.lock:
                ev = self.drv.receive(t_end_step, f.arbitration_id, f.data, f.is_extended_id)
                self._report_conflict(ev, f)
            if ev.heard is not None:
                seen.add(ev.heard)
                if seen >= STATUS_IDS:
                    return True
        return False

    def receive(self) -> None:
        """Wall clock (a thread): the devices' status frames as they come, feedback at 50 Hz."""
        assert self.bus is not None
        while not self.node.stop.is_set():
            f = self.bus.recv(0.05)
            if f is None:
                continue
            if self.capture:
                self.capture.write(f, rx=True)
            with self.lock:
                now = self.clock.now()
                ev = self.drv.receive(now, f.arbitration_id, f.data, f.is_extended_id,
                                      arrived=now - f.age)
                self._report_conflict(ev, f)
                fb = None
                if now - self.last_fb >= FEEDBACK_PERIOD:
                    self.last_fb = now
                    fb = self.drv.feedback(now).as_message(now)
            if fb is not None:
                self.node.publish("feedback", fb)

    def _report_conflict(self, ev: Any, f: Any) -> None:
        """One line in the log for the first frame of another transmitter on our ids."""
        if ev.outcome != "conflict" or self.drv.counters["bus.conflict_frames"] != 1:
            return
        policy = self.drv.config.on_bus_conflict
        ident = f"0x{f.arbitration_id:08X}" if f.is_extended_id else f"0x{f.arbitration_id:03X}"
        sys.stderr.write(
            f"driver: BUS CONFLICT at t = {self.drv.bus_conflict:.3f} s: frame {ident} on the "
            f"driver's own ids, not sent by it — another transmitter commands the devices; "
            f"policy {policy!r}"
            + (": commands refused, ramping to neutral\n" if policy == "neutral" else "\n"))
        sys.stderr.flush()

    # -- the lifecycle ------------------------------------------------------------------------
    def activate(self) -> None:
        node = self.node
        if self.lockstep:
            self.stepper = Lockstep(self, threading.Condition(self.lock))
        node.subscribe("controller", "command", self.on_command)
        if self.stepper is not None:
            node.subscribe("plant", "clock", self.stepper.on_clock)
        else:
            self._rx = threading.Thread(target=self.receive, name="driver-rx", daemon=True)
            self._rx.start()
        node.state = self.drv.state_name

    def on_command(self, msg: dict[str, Any]) -> None:
        if self.stepper is not None:
            self.stepper.on_command(msg)
            return
        arrived = time.monotonic()
        with self.lock:  # frames leave in the core's order: taken and sent under one lock
            self.apply_scheduled(msg["t"])
            frames, applied = self.apply(self.clock.now(), msg)
            self.next_k = msg["k"] + 1
            self.node.state = self.drv.state_name
            # the chain's latencies only from accepted commands (their age is bounded): a
            # forged or stale timestamp never enters the statistics
            self.send(frames, msg["t_nav_pub"] if applied["accepted"] else None)
        if applied["accepted"]:
            self.arrivals.add(arrived - msg["t_nav_pub"])  # nav published -> its command here
        self.node.publish("applied", applied)

    def spin_once(self) -> bool:
        if self.stepper is not None:
            self.stepper.run_once()
            return True
        now = self.clock.now()
        with self.lock:
            frames = self.drv.poll(now)
            deadline = self.drv.next_deadline()
            self.node.state = self.drv.state_name
            self.send(frames)  # under the lock, as on_command's: no reordering
        self.clock.sleep_until(min(deadline, now + 0.01), self.node.stop)
        return True

    def deactivate(self) -> None:
        if self._rx is not None:
            self._rx.join(timeout=1.0)
        self.neutral_ramp()

    def neutral_ramp(self) -> None:
        """The run's last frames are neutral: from the end of the run (or a lost supervisor)
        the driver sends neutral through the limiter until every output is 0 — at most
        the config's ``neutral_time`` (STOP_BUDGET_ORPHAN s without a supervisor: the devices'
        own watchdogs take over from there). Lockstep ramps in simulated time, at once."""
        drv = self.drv
        budget = drv.config.neutral_time
        if self.supervisor_lost:
            budget = min(budget, STOP_BUDGET_ORPHAN)
        with self.lock:
            t0 = self.next_k * self.period if self.lockstep else self.clock.now()
            drv.stop(t0)
        st = self.stepper
        if st is not None and not self.supervisor_lost and st.running():
            # stopped mid-run (a restart) while the plant still runs: the ramp goes out one
            # step per tick, as the devices take it, not at once (a burst would queue ahead
            # of whatever the next driver sends); until neutral, the plant's last tick, or
            # no tick for LOCKSTEP_TICK_WAIT
            end = time.monotonic() + budget + LOCKSTEP_TICK_WAIT
            while not drv.at_neutral and st.running() and time.monotonic() < end:
                if not st.run_once(wait=LOCKSTEP_TICK_WAIT, stopping=True):
                    break
            if drv.at_neutral:
                self.node.count("stop.neutral_reached")
                return
            t0 = self.next_k * self.period
        t = t0
        while not drv.at_neutral and t - t0 <= budget * (1 if self.lockstep else
                                                           self.rig.time_scale):
            with self.lock:
                frames = drv.poll(t)
                deadline = drv.next_deadline()
            self.send(frames)
            if self.lockstep:
                t = max(deadline, t + 1e-6)
            else:
                sleep_until(self.clock.monotonic_at(min(deadline, t + 0.01)))
                t = self.clock.now()
        with self.lock:
            self.send(drv.poll(t))  # the frames due at the end (a last heartbeat)
        self.node.count("stop.neutral_reached" if drv.at_neutral else "stop.neutral_cut_short")

    def update_diag(self) -> None:
        assert self.bus is not None
        with self.lock:
            self.node.counters.update(self.drv.counters)
            if self.drv.bus_conflict is not None:
                self.node.stats["bus_conflict_t"] = self.drv.bus_conflict
            self.node.stats.update({f"bus.{k}": v for k, v in self.bus.stats().items()})
            self.node.stats.update(self.latencies.percentiles("latency_nav_to_can_s"))
            self.node.stats.update(self.arrivals.percentiles("latency_nav_to_driver_s"))
            self.node.state = self.drv.state_name

    def cleanup(self) -> None:
        if self.capture:
            self.capture.close()
        if self.bus is not None:
            if self.run_dir:
                drv = self.drv
                jitter = drv.jitter_stats.as_dict() if hasattr(drv.jitter_stats, "as_dict") \
                    else {}
                (self.run_dir / "driver-counters.json").write_text(json.dumps(
                    {"counters": drv.counters, "bus": self.bus.stats(), "jitter": jitter,
                     **self.latencies.percentiles("latency_nav_to_can_s")},
                    indent=2, default=float) + "\n")
            self.bus.close()


class StepHost(Protocol):
    """What :class:`Lockstep` needs of its node (a :class:`DriverNode`, or a test's stand-in)."""

    node: Any
    drv: ActuatorDriver
    period: float
    next_k: int
    apply: Callable[[float, dict[str, Any]], tuple[list, dict[str, Any]]]
    send: Callable[..., None]
    collect_status: Callable[[float], bool]
    apply_scheduled: Callable[[float], None]


class Lockstep:
    """Lockstep stepping of the driver, on one thread. A step starts with its command (which
    carries k and t: no need to wait for the clock) or, when the controller is silent, with
    the clock tick plus ``COMMAND_WAIT`` (the watchdog then runs on simulated time); the
    step's frames go out, heartbeat last, then the devices' status frames are read on the
    same thread and ``feedback`` for step k is published.

    (Starting the step on the Zenoh thread that delivers the command, to save that hand-off,
    was measured: no difference in the real-time factor within the run-to-run spread.)"""

    def __init__(self, host: StepHost, cv: threading.Condition,
                 command_wait: float = COMMAND_WAIT) -> None:
        self.host, self.cv, self.command_wait = host, cv, command_wait
        self.cmd: dict[int, dict[str, Any]] = {}  # commands not yet stepped, by k
        self.tick: dict[str, Any] | None = None
        self.done_k = -1  # the last step started

    def on_clock(self, msg: dict[str, Any]) -> None:
        with self.cv:
            if self.tick is not None and msg["k"] <= self.tick["k"]:  # time does not run back
                self.host.node.count("lockstep.clock_out_of_order")
                return
            self.tick = msg
            self.cv.notify_all()

    def on_command(self, msg: dict[str, Any]) -> None:
        with self.cv:
            if msg["k"] <= self.done_k:
                self.host.node.count("lockstep.late_commands")  # its step ran without it
                return
            self.cmd[msg["k"]] = msg
            self.cv.notify_all()

    def _start(self, k: int, t: float, msg: dict[str, Any] | None
               ) -> tuple[list, dict[str, Any] | None, bool]:
        """Step k's scheduled changes, then its command (or none: the watchdog runs) through
        the driver core: its frames, its ``applied`` message and whether it is the last."""
        host = self.host
        for old in [j for j in self.cmd if j < k]:
            self.cmd.pop(old)
        host.apply_scheduled(t)
        frames, applied = (host.drv.poll(t), None) if msg is None else host.apply(t, msg)
        host.next_k = k + 1
        self.done_k = k
        tick = self.tick
        return frames, applied, tick is not None and tick["k"] == k and bool(tick["stop"])

    def run_once(self, wait: float = 0.1, stopping: bool = False) -> bool:
        """Wait for the next step (up to ``wait`` s) and run it; whether one ran.
        ``stopping``: the node is stopping (its stop event set) and steps on regardless — its
        ramp to neutral, one step per tick of a plant that is still running."""
        host, cv = self.host, self.cv
        node = host.node
        halt = (lambda: False) if stopping else node.stop.is_set
        with cv:
            due = lambda: (halt()  # noqa: E731
                           or any(j > self.done_k for j in self.cmd)
                           or (self.tick is not None and self.tick["k"] > self.done_k))
            cv.wait_for(due, timeout=wait)
            ready = [j for j in self.cmd if j > self.done_k]
            tick = self.tick
            if ready:
                k = min(ready)
                t, msg = self.cmd[k]["t"], self.cmd.pop(k)
            elif tick is not None and tick["k"] > self.done_k:
                k, t = tick["k"], tick["t"]
                cv.wait_for(lambda: halt() or k in self.cmd, timeout=self.command_wait)
                msg = self.cmd.pop(k, None)
                if msg is None:
                    node.count("lockstep.command_timeouts")
            else:
                return False
            frames, applied, stop = self._start(k, t, msg)
        host.send(frames)
        if applied is not None:
            node.publish("applied", applied)
        if stop:
            return True
        if not host.collect_status(t + host.period, stopping):
            node.count("lockstep.status_timeouts")
        with cv:
            fb = host.drv.feedback(t + host.period).as_message(t + host.period, k=k)
            node.state = host.drv.state_name
        node.publish("feedback", fb)
        return True

    def running(self) -> bool:
        """The plant still ticks: its last tick was not the run's last."""
        with self.cv:
            return self.tick is not None and not self.tick["stop"]


def run_driver(scn: Any, run_dir: Path | None = None, duration: float | None = None,
               wait_recorder: bool = False) -> int:
    return DriverNode(scn, run_dir, duration, wait_recorder).run()
