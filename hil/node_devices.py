"""``hil node devices``: the emulated thruster ESC and fin servos on the CAN bus. A thin shell
around ``drivers.devices.DeviceBank`` (pure, time passed in). It speaks only CAN to the driver;
on Zenoh it shows a liveliness token, its diagnostics and — in lockstep — reads the clock.

Lockstep: command frames received during step k act from t_k; the driver's heartbeat closes
the step, and the devices then run their dynamics to t_k + L and answer with their status."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

from drivers.devices import DeviceBank, DeviceConfig

from .canbus import BusConfig, open_bus
from .node import Node, RigClock, install_stop_handlers
from .sim import initial_state

__all__ = ["run_devices", "device_config"]


def device_config(scn: Any) -> DeviceConfig:
    return DeviceConfig.from_dict({"actuators": scn.actuators, **scn.rig.devices})


def run_devices(scn: Any, run_dir: Path | None = None, duration: float | None = None) -> int:
    rig = scn.rig
    _, act0 = initial_state(scn, scn.reference.desired(0.0))
    lockstep = rig.clock == "lockstep"
    from .node_driver import protocol_profile

    bank = DeviceBank(device_config(scn), seed=scn.seed, t0=0.0 if lockstep else None,
                      initial=act0, protocol=protocol_profile(scn))
    period = scn.controller.period
    clock = RigClock(rig.time_scale)
    # in lockstep the bus time is simulated: frames go out unpaced (a step has 6 + 5 frames)
    bus = open_bus(BusConfig.from_dict({**rig.can, "pace": rig.can.get("pace", not lockstep)}))
    tick = {"t": 0.0, "k": -1}
    lock = threading.Condition()
    last_hb_k = -1
    bank_t = 0.0  # lockstep: the time the devices have run to
    with bus, Node("devices", rig) as node:
        install_stop_handlers(node.stop)

        def on_clock(msg: dict[str, Any]) -> None:
            with lock:
                tick["t"], tick["k"] = msg["t"], msg["k"]
                lock.notify_all()

        if lockstep:
            node.subscribe("plant", "clock", on_clock)
        node.state = "active"
        next_diag = time.monotonic()
        t_end = None if duration is None else time.monotonic() + duration
        while not node.stop.is_set():
            if t_end is not None and time.monotonic() >= t_end:
                break
            if lockstep:
                f = bus.recv(0.05)
                if f is not None and not bank.is_step_mark(f.arbitration_id, f.data,
                                                           f.is_extended_id):
                    bank.on_frame(bank_t, f.arbitration_id, f.data,
                                  f.is_extended_id)  # acts from t_k
                elif f is not None:
                    with lock:
                        # the step's clock tick travels over Zenoh and may arrive after the
                        # driver's frames: wait for it, and close each step once
                        lock.wait_for(lambda: tick["k"] > last_hb_k or node.stop.is_set(),
                                      timeout=1.0)
                        fresh = tick["k"] > last_hb_k
                        t, last_hb_k = tick["t"], max(last_hb_k, tick["k"])
                    if fresh:
                        bank_t = t + period
                        bank.advance(bank_t)
                        for fr in bank.poll_frames(bank_t):
                            bus.send(fr.arbitration_id, fr.data, fr.is_extended_id)
                    else:
                        node.count("lockstep.heartbeat_without_tick")
                now = bank_t
            else:
                now = clock.now()
                wait = max(0.0, min(bank.next_deadline() - now, 0.01)) / rig.time_scale
                f = bus.recv(wait)
                now = clock.now()
                if f is not None:
                    bank.on_frame(now, f.arbitration_id, f.data, f.is_extended_id)
                bank.advance(now)
                for fr in bank.poll_frames(now):
                    bus.send(fr.arbitration_id, fr.data, fr.is_extended_id)
            if time.monotonic() >= next_diag:
                node.counters.update(bank.counters)
                node.stats.update({f"bus.{k}": v for k, v in bus.stats().items()})
                node.publish_diag(now)
                next_diag = time.monotonic() + 1.0
    return 0
