"""The driver's lockstep stepping (``hil.rig.driver.Lockstep``) in one process: a real
``ActuatorDriver`` and a real ``DeviceBank`` with the frames passed in memory, the Zenoh side a
recorder of what would be published. No subprocess, no session, no sleeps: each step is
started by the test's own command or clock tick."""

from __future__ import annotations

import threading
from typing import Any

import pytest

from drivers.devices import DeviceBank
from drivers.driver import ActuatorDriver
from hil.rig.driver import Lockstep
from hil.scenario.actuation import device_config, driver_config, protocol_profile
from hil.scenario.initial import initial_state
from hil.scenario.loader import load_scenario

L = 0.1  # s, the scenario's control period


class FakeParticipant:
    """What Lockstep publishes and counts, recorded."""

    def __init__(self) -> None:
        self.stop = threading.Event()
        self.state = "init"
        self.counters: dict[str, float] = {}
        self.published: list[tuple[str, dict[str, Any]]] = []

    def count(self, name: str, n: float = 1) -> None:
        self.counters[name] = self.counters.get(name, 0) + n

    def publish(self, name: str, values: dict[str, Any]) -> None:
        self.published.append((name, values))

    def of(self, name: str) -> list[dict[str, Any]]:
        return [v for n, v in self.published if n == name]


class Host:
    """The driver node's side of a step, with the devices answering in memory."""

    def __init__(self) -> None:
        scn = load_scenario("figure8", {"rig": {"clock": "lockstep"}})
        cfg, _ = driver_config(scn)
        _, act0 = initial_state(scn, scn.reference.desired(0.0))
        self.drv = ActuatorDriver(cfg, initial=tuple(act0), protocol=protocol_profile(scn),
                                  jitter_heartbeat=False)
        self.bank = DeviceBank(device_config(scn), seed=1, t0=0.0, initial=act0,
                               protocol=protocol_profile(scn))
        self.node = FakeParticipant()
        self.period = L
        self.next_k = 0
        self.sent: list[list[Any]] = []  # the frames of each send, in order
        self.scheduled: list[float] = []
        self.step_t = 0.0
        self.answer = True  # the devices reply with their status

    def apply(self, now: float, msg: dict[str, Any]) -> tuple[list, dict[str, Any]]:
        res = self.drv.command(now, msg["n"], msg["delta_s"], msg["delta_r"], seq=msg["k"])
        return self.drv.poll(now), {"k": msg["k"], "t": now, "n": res.n,
                                    "accepted": res.accepted}

    def send(self, frames: list) -> None:
        self.sent.append(list(frames))
        for f in frames:
            if not self.bank.is_step_mark(f.arbitration_id, f.data, f.is_extended_id):
                self.bank.on_frame(self.step_t, f.arbitration_id, f.data, f.is_extended_id)

    def collect_status(self, t_end: float, stopping: bool = False) -> bool:
        if not self.answer:
            return False
        self.bank.advance(t_end)
        for f in self.bank.poll_frames(t_end):
            self.drv.receive(t_end, f.arbitration_id, f.data, f.is_extended_id)
        return True

    def apply_scheduled(self, t: float) -> None:  # the first thing of every step
        self.scheduled.append(t)
        self.step_t = t


def _command(k: int, n: float = 1200.0) -> dict[str, Any]:
    return {"k": k, "t": k * L, "n": n, "delta_s": 0.02, "delta_r": -0.01}


@pytest.fixture
def host_and_stepper() -> tuple[Host, Lockstep]:
    host = Host()
    return host, Lockstep(host, threading.Condition(threading.RLock()), command_wait=0.2)


def test_a_command_starts_its_step_and_its_feedback_follows(host_and_stepper):
    host, step = host_and_stepper
    step.on_clock({"k": 0, "t": 0.0, "dt": L, "stop": False})
    step.on_command(_command(0))
    step.run_once()
    frames = host.sent[-1]
    kinds = [f.kind for f in frames]  # the five commands and the end-of-step heartbeat
    assert len(frames) == 6 and kinds.count("heartbeat") == 1
    assert host.scheduled == [0.0] and host.next_k == 1 and step.done_k == 0
    (applied,) = host.node.of("applied")
    assert applied["k"] == 0 and applied["accepted"]
    (fb,) = host.node.of("feedback")
    assert fb["k"] == 0 and fb["t"] == pytest.approx(L) and not fb["stale"]
    assert host.node.counters == {}


def test_steps_run_in_order_and_a_late_command_is_counted_not_stepped(host_and_stepper):
    host, step = host_and_stepper
    for k in (1, 0):  # out of order: the lower k goes first
        step.on_command(_command(k))
    step.run_once()
    step.run_once()
    assert [m["k"] for m in host.node.of("feedback")] == [0, 1]
    step.on_command(_command(1, n=900.0))  # its step already ran
    assert host.node.counters["lockstep.late_commands"] == 1
    step.run_once(wait=0.0)  # nothing due: no step
    assert len(host.node.of("feedback")) == 2


def test_a_tick_without_its_command_runs_the_watchdog_on_simulated_time(host_and_stepper):
    host, step = host_and_stepper
    step.on_command(_command(0))
    step.run_once()
    for k in range(1, 5):  # the controller falls silent: 0.4 s of simulated time
        step.on_clock({"k": k, "t": k * L, "dt": L, "stop": False})
        step.run_once()
    assert host.node.counters["lockstep.command_timeouts"] == 4
    assert [m["k"] for m in host.node.of("feedback")] == [0, 1, 2, 3, 4]
    assert host.drv.state_name == "neutral_watchdog"  # 0.3 s without a valid command


def test_the_last_tick_sends_but_waits_for_no_status(host_and_stepper):
    host, step = host_and_stepper
    host.answer = False  # a status wait would count a timeout
    step.on_clock({"k": 0, "t": 0.0, "dt": L, "stop": True})
    step.on_command(_command(0))
    step.run_once()
    assert len(host.sent) == 1 and host.node.of("feedback") == []
    assert "lockstep.status_timeouts" not in host.node.counters


def test_silent_devices_are_counted_and_the_step_still_closes(host_and_stepper):
    host, step = host_and_stepper
    host.answer = False
    step.on_command(_command(0))
    step.run_once()
    assert host.node.counters["lockstep.status_timeouts"] == 1
    assert [m["k"] for m in host.node.of("feedback")] == [0]
