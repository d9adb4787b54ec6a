"""``hil node devices``: the emulated thruster ESC and fin servos on the CAN bus. A thin shell
around ``drivers.devices.DeviceBank`` (pure, time passed in). It speaks only CAN to the driver;
on Zenoh it shows a liveliness token, its diagnostics and — in lockstep — reads the clock.

Lockstep: command frames received during step k act from t_k; the driver's heartbeat closes
the step, and the devices then run their dynamics to t_k + L and answer with their status."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

from drivers.devices import DeviceBank
from hil.params.declarations import ParamTable, devices_table
from hil.rig.node import RigNode
from hil.scenario.actuation import device_config, protocol_profile
from hil.scenario.initial import initial_state
from hil.transport.can.bus import CanBus, open_bus
from hil.transport.can.config import node_bus_config

__all__ = ["DevicesNode", "run_devices", "DRAIN_MAX"]

DRAIN_MAX = 2000  # frames taken in one pass (~0.25 s of a 1 Mbit/s bus): the status timers run


class DevicesNode(RigNode):
    name = "devices"

    def __init__(self, scn: Any, run_dir: Path | None = None, duration: float | None = None,
                 wait_recorder: bool = False):
        super().__init__(scn, run_dir, duration, wait_recorder)
        _, act0 = initial_state(scn, scn.reference.desired(0.0))
        self.bank = DeviceBank(device_config(scn), seed=scn.seed,
                               t0=0.0 if self.lockstep else None, initial=act0,
                               protocol=protocol_profile(scn))
        self.bus: CanBus | None = None
        self.tick_lock = threading.Condition()
        self.tick_t, self.tick_k = 0.0, -1  # lockstep: the plant's latest clock tick
        self.last_hb_k = -1  # lockstep: the last step closed by the driver's heartbeat
        self.bank_t = 0.0  # lockstep: the time the devices have run to
        self.now = 0.0  # the devices' time at the last pass of the loop
        self.drain_peak = 0  # wall clock: most frames taken from the bus in one pass
        # live fault modes: a set is queued and installed between two steps by the loop
        # (lockstep: before the first command frame of a step, or after its heartbeat)
        self.plock = threading.RLock()
        self.pending: dict[str, Any] | None = None
        self.in_step = False

    def configure(self) -> None:
        # in lockstep the bus time is simulated: frames go out unpaced (a step has 6 + 5 frames)
        self.bus = open_bus(node_bus_config(self.rig.can, self.lockstep))
        self.watch_link(self.bus)

    # -- parameters -------------------------------------------------------------------------
    def param_table(self) -> ParamTable:
        return devices_table(self.bank.config, self._commit)

    def _commit(self, obj: Any, changed: dict) -> None:
        devs = {name.split(".")[0] for name in changed}
        self.pending = {**(self.pending or {}), **{d: obj[d] for d in devs}}

    @property
    def param_lock(self) -> Any:
        return self.plock

    def param_where(self) -> tuple[int, float]:
        if self.lockstep:
            k = self.last_hb_k + (2 if self.in_step else 1)
            return k, k * self.period
        return -1, self.clock.now()

    def install(self, t: float) -> None:
        """Fault modes set since the last step, from ``t`` on."""
        with self.plock:
            faults, self.pending = self.pending, None
        for dev, spec in (faults or {}).items():
            try:
                self.bank.set_fault(dev, spec.mode, t=t, **spec.params())
            except Exception:
                self.node.count("param.install_errors")

    # -- inputs -------------------------------------------------------------------------------
    def activate(self) -> None:
        if self.lockstep:
            self.node.subscribe("plant", "clock", self.on_clock)

    def on_clock(self, msg: dict[str, Any]) -> None:
        with self.tick_lock:
            if msg["k"] <= self.tick_k:  # not after the latest: time does not run back
                self.node.count("clock_out_of_order")
                return
            self.tick_t, self.tick_k = msg["t"], msg["k"]
            self.tick_lock.notify_all()

    def _send_status(self, t: float) -> None:
        assert self.bus is not None
        for fr in self.bank.poll_frames(t):
            self.bus.send(fr.arbitration_id, fr.data, fr.is_extended_id)

    # -- the loop -------------------------------------------------------------------------------
    def spin_once(self) -> bool:
        if self.lockstep:
            self._lockstep_once()
        else:
            self._wall_once()
        return True

    def _lockstep_once(self) -> None:
        assert self.bus is not None
        bank, period = self.bank, self.period
        if not self.in_step:
            self.apply_scheduled((self.last_hb_k + 1) * period)
            self.install(self.bank_t)
        f = self.bus.recv(0.05)
        if f is not None and not bank.is_step_mark(f.arbitration_id, f.data, f.is_extended_id):
            with self.plock:
                self.in_step = True
            bank.on_frame(self.bank_t, f.arbitration_id, f.data, f.is_extended_id)  # from t_k
        elif f is not None:
            with self.tick_lock:
                # the step's clock tick travels over Zenoh and may arrive after the driver's
                # frames: wait for it, and close each step once
                self.tick_lock.wait_for(
                    lambda: self.tick_k > self.last_hb_k or self.node.stop.is_set(),
                    timeout=1.0)
                fresh = self.tick_k > self.last_hb_k
                t, self.last_hb_k = self.tick_t, max(self.last_hb_k, self.tick_k)
            if fresh:
                self.bank_t = t + period
                bank.advance(self.bank_t)
                self._send_status(self.bank_t)
            else:
                self.node.count("lockstep.heartbeat_without_tick")
            with self.plock:
                self.in_step = False
        self.now = self.bank_t

    def _wall_once(self) -> None:
        assert self.bus is not None
        bank, clock = self.bank, self.clock
        now = clock.now()
        self.apply_scheduled(now)
        self.install(now)
        wait = max(0.0, min(bank.next_deadline() - now, 0.01)) / self.rig.time_scale
        f = self.bus.recv(wait)
        now = clock.now()
        n = 0
        while f is not None:  # every frame waiting, before the dynamics and status go on: a
            bank.on_frame(now, f.arbitration_id, f.data, f.is_extended_id)  # burst of junk
            n += 1  # must not push a genuine command out of the socket buffer
            f = self.bus.recv(0.0) if n < DRAIN_MAX else None
        if n > self.drain_peak:
            self.drain_peak = n
        bank.advance(now)
        self._send_status(now)
        self.now = now

    def update_diag(self) -> None:
        assert self.bus is not None
        self.node.counters.update(self.bank.counters)
        self.node.stats.update({f"bus.{k}": v for k, v in self.bus.stats().items()})
        self.node.stats["drain_peak_frames"] = self.drain_peak  # most frames in one pass

    def diag_time(self) -> float:
        return self.now

    def cleanup(self) -> None:
        if self.bus is not None:
            self.bus.close()


def run_devices(scn: Any, run_dir: Path | None = None, duration: float | None = None,
                wait_recorder: bool = False) -> int:
    return DevicesNode(scn, run_dir, duration, wait_recorder).run()
