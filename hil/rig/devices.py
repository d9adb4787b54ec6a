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

from drivers.devices import DeviceBank
from hil.params.declarations import devices_table
from hil.params.service import ParamServer, ScheduledSets
from hil.runtime import RigClock, install_stop_handlers
from hil.scenario.actuation import device_config
from hil.scenario.initial import initial_state
from hil.transport.can.bus import open_bus
from hil.transport.can.config import BusConfig
from hil.transport.participant import Node


def run_devices(scn: Any, run_dir: Path | None = None, duration: float | None = None) -> int:
    rig = scn.rig
    _, act0 = initial_state(scn, scn.reference.desired(0.0))
    lockstep = rig.clock == "lockstep"
    from hil.scenario.actuation import protocol_profile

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
        # live fault modes: a set is queued and installed between two steps by this loop
        # (lockstep: before the first command frame of a step, or after its heartbeat)
        plock = threading.RLock()
        pend: dict[str, Any] = {"faults": None, "in_step": False}

        def commit(obj: Any, changed: dict) -> None:
            devs = {name.split(".")[0] for name in changed}
            pend["faults"] = {**(pend["faults"] or {}), **{d: obj[d] for d in devs}}

        def where() -> tuple[int, float]:
            if lockstep:
                k = last_hb_k + (2 if pend["in_step"] else 1)
                return k, k * period
            return -1, clock.now()

        params = ParamServer(node, devices_table(bank.config, commit), plock, where)
        schedule = ScheduledSets(scn, "devices")

        def install(t: float) -> None:
            with plock:
                faults, pend["faults"] = pend["faults"], None
            for dev, spec in (faults or {}).items():
                try:
                    bank.set_fault(dev, spec.mode, t=t, **spec.params())
                except Exception:
                    node.count("param.install_errors")

        def on_clock(msg: dict[str, Any]) -> None:
            with lock:
                tick["t"], tick["k"] = msg["t"], msg["k"]
                lock.notify_all()

        if lockstep:
            node.subscribe("plant", "clock", on_clock)

        def diag(t: float, final: bool = False) -> None:
            node.counters.update(bank.counters)
            node.stats.update({f"bus.{k}": v for k, v in bus.stats().items()})
            node.publish_diag(t, run_dir if final else None)

        node.state = "active"
        next_diag = time.monotonic()
        t_end = None if duration is None else time.monotonic() + duration
        now = bank_t if lockstep else clock.now()
        while not node.stop.is_set():
            if t_end is not None and time.monotonic() >= t_end:
                break
            if lockstep:
                if not pend["in_step"]:
                    for changes in schedule.due((last_hb_k + 1) * period):
                        params.apply(changes, "schedule", "schedule")
                    install(bank_t)
                f = bus.recv(0.05)
                if f is not None and not bank.is_step_mark(f.arbitration_id, f.data,
                                                           f.is_extended_id):
                    with plock:
                        pend["in_step"] = True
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
                    with plock:
                        pend["in_step"] = False
                now = bank_t
            else:
                now = clock.now()
                for changes in schedule.due(now):
                    params.apply(changes, "schedule", "schedule")
                install(now)
                wait = max(0.0, min(bank.next_deadline() - now, 0.01)) / rig.time_scale
                f = bus.recv(wait)
                now = clock.now()
                if f is not None:
                    bank.on_frame(now, f.arbitration_id, f.data, f.is_extended_id)
                bank.advance(now)
                for fr in bank.poll_frames(now):
                    bus.send(fr.arbitration_id, fr.data, fr.is_extended_id)
            if time.monotonic() >= next_diag:
                diag(now)
                next_diag = time.monotonic() + 1.0
        diag(now, final=True)  # the final counters, also to <run_dir>/devices-diag.json
        params.close()
    return 0
