"""``hil node driver``: controller commands from Zenoh -> limits -> jitter -> CAN frames, and the
CAN status frames back to Zenoh as actuator feedback. A thin shell around
``drivers.driver.ActuatorDriver`` (pure, time passed in).

Wall clock: a command is limited, encoded and put on the bus as soon as it arrives; a loop
polls the driver at its deadlines (jitter releases, watchdog neutral frames, heartbeat).

Lockstep: time is the plant's clock. On tick k the driver takes command k (or, if none comes
within ``COMMAND_WAIT`` of wall time, nothing: its watchdog then runs on simulated time), sends
the step's frames with the heartbeat last — the devices' end-of-step mark — waits for the
devices' status frames of that step and publishes ``feedback`` for step k.

Protocol: ``[rig.driver.protocol]`` (``esc`` = dbc | dronecan | vesc, ``fins`` = dbc |
dronecan, and the ``dronecan`` / ``vesc`` tables; see drivers/protocol.py, docs/protocols.md)
picks what the driver speaks to each device; the emulated devices read the same table.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path
from typing import Any

from drivers.driver import ActuatorDriver
from hil.params.declarations import driver_table
from hil.params.service import ParamServer, ScheduledSets
from hil.runtime import RigClock, install_stop_handlers
from hil.scenario.actuation import driver_config, protocol_profile
from hil.scenario.initial import initial_state
from hil.stats import percentiles as _percentiles
from hil.transport.can.bus import open_bus
from hil.transport.can.capture import CaptureWriter
from hil.transport.can.config import BusConfig
from hil.transport.participant import Node

FEEDBACK_PERIOD = 0.02  # s between feedback messages in wall mode (status frames at 50 Hz)


COMMAND_WAIT = 0.5  # s of wall time a lockstep tick waits for its command


STATUS_WAIT = 0.5  # s of wall time a lockstep step waits for the devices' status frames


def run_driver(scn: Any, run_dir: Path | None = None, duration: float | None = None) -> int:
    rig = scn.rig
    cfg, jit = driver_config(scn)
    _, act0 = initial_state(scn, scn.reference.desired(0.0))
    lockstep = rig.clock == "lockstep"
    # lockstep: the heartbeat is the devices' end-of-step mark, so it must not be delayed
    # into the next step; command frames are (a frame released during step k goes out with
    # step k + 1's frames and acts from t_k+1 — delays are rounded up to the control step)
    drv = ActuatorDriver(cfg, jitter=jit, initial=tuple(act0), protocol=protocol_profile(scn),
                         jitter_heartbeat=not lockstep)
    status_ids = {0, 1, 2, 3, 4}  # devices (ESC, FIN1..4) heard from in a lockstep step
    lock = threading.RLock()  # re-entered by a scheduled parameter set inside a step
    clock = RigClock(rig.time_scale)
    # in lockstep the bus time is simulated: frames go out unpaced (a step has 6 + 5 frames)
    bus = open_bus(BusConfig.from_dict({**rig.can, "pace": rig.can.get("pace", not lockstep)}))
    capture = CaptureWriter(run_dir / "can.log") if (run_dir and rig.capture) else None
    latencies: list[float] = []  # wall clock: nav published -> first frame of its command
    arrivals: list[float] = []  # wall clock: nav published -> its command received here
    with bus, Node("driver", rig) as node:
        install_stop_handlers(node.stop)
        st: dict[str, Any] = {"last_fb": -math.inf, "next_k": 0}

        def commit(obj: Any, _changed: dict) -> None:
            new_cfg, new_jit = obj
            drv.set_limits(new_cfg.thruster, new_cfg.fins)
            drv.set_jitter(new_jit)

        def where() -> tuple[int, float]:
            k = st["next_k"]
            return k, (k * scn.controller.period if lockstep else clock.now())

        # live parameters: limits and jitter act from the next command on
        params = ParamServer(node, driver_table(cfg, jit, commit), lock, where)
        schedule = ScheduledSets(scn, "driver")

        def scheduled(t: float) -> None:
            for changes in schedule.due(t):
                params.apply(changes, "schedule", "schedule")

        def send(frames: list, t_nav_pub: float | None = None) -> None:
            # the heartbeat goes last: in lockstep it tells the devices the step is complete
            first = True
            for fr in sorted(frames, key=lambda f: f.kind == "heartbeat"):
                bus.send(fr.arbitration_id, fr.data, fr.is_extended_id)
                if first and t_nav_pub is not None:
                    # end-to-end: plant state published -> first frame of its command on the bus
                    latencies.append(time.monotonic() - t_nav_pub)
                    first = False
                if capture:
                    capture.write_sent(fr.arbitration_id, fr.data, fr.is_extended_id)

        def apply(now: float, msg: dict[str, Any]) -> tuple[list, dict[str, Any]]:
            """The command through the driver core: its frames, and the ``applied`` message
            (published after the frames are on the bus: the bus is the critical path)."""
            res = drv.command(now, msg["n"], msg["delta_s"], msg["delta_r"], seq=msg["k"])
            applied = {"k": msg["k"], "t": now, "n": res.n, "delta_s": res.delta_s,
                       "delta_r": res.delta_r, "lim_n": int(res.flags_n),
                       "lim_s": int(res.flags_s), "lim_r": int(res.flags_r),
                       "accepted": res.accepted, "state": drv.state_name}
            return drv.poll(now), applied

        def on_command(msg: dict[str, Any]) -> None:
            if step is not None:
                step.on_command(msg)
                return
            # nav published -> its command here (the chain's second hop ends)
            arrivals.append(time.monotonic() - msg["t_nav_pub"])
            with lock:  # frames leave in the core's order: taken and sent under one lock
                scheduled(msg["t"])
                frames, applied = apply(clock.now(), msg)
                st["next_k"] = msg["k"] + 1
                node.state = drv.state_name
                send(frames, msg["t_nav_pub"])
            node.publish("applied", applied)

        def receive() -> None:
            """Wall clock: the devices' status frames as they come, feedback at 50 Hz."""
            while not node.stop.is_set():
                f = bus.recv(0.05)
                if f is None:
                    continue
                if capture:
                    capture.write(f, rx=True)
                with lock:
                    now = clock.now()
                    drv.receive(now, f.arbitration_id, f.data, f.is_extended_id)
                    fb = None
                    if now - st["last_fb"] >= FEEDBACK_PERIOD:
                        st["last_fb"] = now
                        fb = drv.feedback(now).as_message(now)
                if fb is not None:
                    node.publish("feedback", fb)

        def collect_status(t_end_step: float) -> bool:
            """Lockstep: read the devices' status frames of the step on the stepping thread
            (no hand-off to a receiver thread: a step is one chain of wake-ups shorter) until
            every device is heard from or ``STATUS_WAIT`` has passed. Frames that arrive
            between steps wait in the socket and count for the next step."""
            seen: set[int] = set()
            end = time.monotonic() + STATUS_WAIT
            while not node.stop.is_set():
                left = end - time.monotonic()
                if left <= 0:
                    return False
                f = bus.recv(min(left, 0.05))
                if f is None:
                    continue
                if capture:
                    capture.write(f, rx=True)
                with lock:
                    ev = drv.receive(t_end_step, f.arbitration_id, f.data, f.is_extended_id)
                if ev.heard is not None:
                    seen.add(ev.heard)
                    if seen >= status_ids:
                        return True
            return False

        step = _Lockstep(node, threading.Condition(lock), st, drv, apply, send, collect_status,
                         scn.controller.period, scheduled) if lockstep else None
        node.subscribe("controller", "command", on_command)
        if step is not None:
            node.subscribe("plant", "clock", step.on_clock)
        rx = None
        if not lockstep:
            rx = threading.Thread(target=receive, name="driver-rx", daemon=True)
            rx.start()

        def diag(final: bool = False) -> None:
            with lock:
                node.counters.update(drv.counters)
                node.stats.update({f"bus.{k}": v for k, v in bus.stats().items()})
                node.stats.update(_percentiles("latency_nav_to_can_s", latencies))
                node.stats.update(_percentiles("latency_nav_to_driver_s", arrivals))
                node.state = drv.state_name
            node.publish_diag(clock.now(), run_dir if final else None)

        node.state = drv.state_name
        next_diag = time.monotonic()
        t_end = None if duration is None else time.monotonic() + duration
        try:
            while not node.stop.is_set():
                if t_end is not None and time.monotonic() >= t_end:
                    break
                if step is not None:
                    step.run_once()
                else:
                    now = clock.now()
                    with lock:
                        frames = drv.poll(now)
                        deadline = drv.next_deadline()
                        node.state = drv.state_name
                        send(frames)  # under the lock, as on_command's: no reordering
                    clock.sleep_until(min(deadline, now + 0.01), node.stop)
                if time.monotonic() >= next_diag:
                    diag()
                    next_diag = time.monotonic() + 1.0
        finally:
            node.stop.set()
            if rx is not None:
                rx.join(timeout=1.0)
            try:
                diag(final=True)  # the final counters, also to <run_dir>/driver-diag.json
            except Exception:
                pass
            params.close()
            if capture:
                capture.close()
            if run_dir:
                (run_dir / "driver-counters.json").write_text(json.dumps(
                    {"counters": drv.counters, "bus": bus.stats(),
                     "jitter": drv.jitter_stats.as_dict() if hasattr(drv.jitter_stats, "as_dict")
                     else {}, **_percentiles("latency_nav_to_can_s", latencies)},
                    indent=2, default=float) + "\n")
    return 0


class _Lockstep:
    """Lockstep stepping of the driver, on one thread. A step starts with its command (which
    carries k and t: no need to wait for the clock) or, when the controller is silent, with
    the clock tick plus ``COMMAND_WAIT`` (the watchdog then runs on simulated time); the
    step's frames go out, heartbeat last, then the devices' status frames are read on the
    same thread and ``feedback`` for step k is published.

    (Starting the step on the Zenoh thread that delivers the command, to save that hand-off,
    was measured: no difference in the real-time factor within the run-to-run spread.)"""

    def __init__(self, node: Node, cv: threading.Condition, st: dict, drv: ActuatorDriver,
                 apply: Any, send: Any, collect_status: Any, period: float,
                 scheduled: Any) -> None:
        self.node, self.cv, self.st, self.drv = node, cv, st, drv
        self.apply, self.send, self.collect_status = apply, send, collect_status
        self.period, self.scheduled = period, scheduled
        self.cmd: dict[int, dict[str, Any]] = {}  # commands not yet stepped, by k
        self.tick: dict[str, Any] | None = None
        self.done_k = -1  # the last step started

    def on_clock(self, msg: dict[str, Any]) -> None:
        with self.cv:
            self.tick = msg
            self.cv.notify_all()

    def on_command(self, msg: dict[str, Any]) -> None:
        with self.cv:
            if msg["k"] <= self.done_k:
                self.node.count("lockstep.late_commands")  # its step ran without it
                return
            self.cmd[msg["k"]] = msg
            self.cv.notify_all()

    def _start(self, k: int, t: float, msg: dict[str, Any] | None
               ) -> tuple[list, dict[str, Any] | None, bool]:
        """Step k's scheduled changes, then its command (or none: the watchdog runs) through
        the driver core: its frames, its ``applied`` message and whether it is the last."""
        for old in [j for j in self.cmd if j < k]:
            self.cmd.pop(old)
        self.scheduled(t)
        frames, applied = (self.drv.poll(t), None) if msg is None else self.apply(t, msg)
        self.st["next_k"] = k + 1
        self.done_k = k
        tick = self.tick
        return frames, applied, tick is not None and tick["k"] == k and bool(tick["stop"])

    def run_once(self) -> None:
        """Wait for the next step (up to 0.1 s) and run it."""
        node, cv = self.node, self.cv
        with cv:
            due = lambda: (node.stop.is_set()  # noqa: E731
                           or any(j > self.done_k for j in self.cmd)
                           or (self.tick is not None and self.tick["k"] > self.done_k))
            cv.wait_for(due, timeout=0.1)
            ready = [j for j in self.cmd if j > self.done_k]
            tick = self.tick
            if ready:
                k = min(ready)
                t, msg = self.cmd[k]["t"], self.cmd.pop(k)
            elif tick is not None and tick["k"] > self.done_k:
                k, t = tick["k"], tick["t"]
                cv.wait_for(lambda: node.stop.is_set() or k in self.cmd, timeout=COMMAND_WAIT)
                msg = self.cmd.pop(k, None)
                if msg is None:
                    node.count("lockstep.command_timeouts")
            else:
                return
            frames, applied, stop = self._start(k, t, msg)
        self.send(frames)
        if applied is not None:
            node.publish("applied", applied)
        if stop:
            return
        if not self.collect_status(t + self.period):
            node.count("lockstep.status_timeouts")
        with cv:
            fb = self.drv.feedback(t + self.period).as_message(t + self.period, k=k)
            node.state = self.drv.state_name
        node.publish("feedback", fb)
