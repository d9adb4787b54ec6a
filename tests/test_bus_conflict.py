"""A second transmitter on the CAN bus: on the driver's own ids (bus_conflict), posing as a
device (status plausibility), commanding the devices past what they are built for (their
hardware ceilings). Pure cores, simulated time."""

from __future__ import annotations

import math

import pytest

from drivers.codec import FrameEncoder
from drivers.devices import DeviceBank, DeviceConfig
from drivers.driver import ActuatorDriver, DriverConfig, DriverConfigError
from hil.scenario.actuation import device_config, driver_config
from hil.scenario.loader import load_scenario
from plant.actuators import ActuatorParams


def _fly(drv, t0, t1, n=1000.0):
    """Commands at 10 Hz from t0 to t1; the frames the driver put on the bus."""
    out, k = [], int(round(t0 * 10))
    while k * 0.1 < t1 - 1e-9:
        t = k * 0.1
        drv.command(t, n, 0.05, 0.05, seq=k)
        out += drv.poll(t)
        k += 1
    return out


def test_a_foreign_command_on_the_drivers_ids_latches_a_conflict_and_neutral():
    drv = ActuatorDriver()
    _fly(drv, 0.0, 3.0)
    assert drv.bus_conflict is None and drv.outputs[0] > 500
    forger = FrameEncoder()  # another node's encoder: valid CRC, its own counter
    ev = drv.receive(3.05, *forger.encode_esc_command(-1798.0, True))
    assert ev.outcome == "conflict" and drv.bus_conflict == 3.05
    assert drv.counters["bus.conflict_frames"] == 1
    r = drv.command(3.1, 1000.0, 0.05, 0.05, seq=31)
    assert not r.accepted and r.reason == "bus_conflict"
    frames = []
    for k in range(31, 80):
        frames += drv.poll(k * 0.1)
        drv.command(k * 0.1, 1000.0, 0.05, 0.05, seq=k)
    assert drv.state_name == "neutral_watchdog" and drv.at_neutral  # ramped to rest
    assert frames and all(f.kind in ("neutral", "heartbeat") for f in frames)
    assert drv.counters["rejected.bus_conflict"] >= 49 - 1


def test_report_policy_counts_and_flags_but_keeps_commanding():
    drv = ActuatorDriver(DriverConfig(on_bus_conflict="report"))
    _fly(drv, 0.0, 1.0)
    forger = FrameEncoder()
    for i in range(5):
        drv.receive(1.0 + 0.01 * i, *forger.encode_fin_command(2, 0.2, True))
    assert drv.counters["bus.conflict_frames"] == 5 and drv.bus_conflict == 1.0
    assert drv.command(1.1, 1000.0, 0.05, 0.05, seq=11).accepted
    drv.poll(1.1)
    assert drv.state_name == "fault"  # reported, in the heartbeat too
    with pytest.raises(DriverConfigError, match="on_bus_conflict"):
        DriverConfig(on_bus_conflict="ignore")


def test_the_drivers_own_frames_echoed_back_are_not_a_conflict():
    """An interface that echoes our transmissions (some adapters do) is not a second
    sender; a replay of an older frame of ours is."""
    drv = ActuatorDriver()
    sent = _fly(drv, 0.0, 1.0)
    for f in sent[-6:]:
        assert drv.receive(1.0, f.arbitration_id, f.data).outcome == "echo"
    assert drv.bus_conflict is None and drv.counters["bus.echoes"] == 6
    old = next(f for f in sent if f.kind == "command")  # the first: long out of the window
    assert drv.receive(1.0, old.arbitration_id, old.data).outcome == "conflict"


def _esc_status(enc, rpm):
    return enc.encode_esc_status(rpm, 1.0, 24.0, 25.0)


def test_a_status_that_moves_faster_than_the_esc_can_is_not_used():
    drv = ActuatorDriver(DriverConfig(status_n_max=1525.0, status_ndot_max=1000.0))
    enc = FrameEncoder()
    for k in range(10):  # a genuine spin-up: 10 rpm per 20 ms = 500 rpm/s
        assert drv.receive(0.02 * k, *_esc_status(enc, 10.0 * k)).outcome == "accepted"
    ev = drv.receive(0.2, *_esc_status(enc, 1500.0))  # +1410 rpm in 20 ms
    assert ev.outcome == "implausible"
    assert drv.feedback(0.2).n == pytest.approx(90.0)  # the last plausible one stands
    assert drv.counters["feedback.implausible.esc.rate"] == 1
    ev = drv.receive(0.22, *_esc_status(enc, 1798.0))
    assert ev.outcome == "implausible" and drv.counters["feedback.implausible.esc.range"] == 1
    assert drv.receive(0.24, *_esc_status(enc, 1790.0)).outcome == "implausible"  # range
    # the reference is the last status *used* (90 rpm), not the last one heard (1790 rpm)
    assert drv.receive(0.26, *_esc_status(enc, 0.0)).outcome == "accepted"
    assert drv.receive(0.28, *_esc_status(enc, 5.0)).outcome == "accepted"


def test_a_device_that_really_jumped_is_believed_after_a_streak_of_consistent_statuses():
    drv = ActuatorDriver(DriverConfig(status_n_max=1525.0, status_ndot_max=1000.0))
    enc = FrameEncoder()
    for k in range(5):
        drv.receive(0.02 * k, *_esc_status(enc, 0.0))
    # the ESC rebooted into a running state (a trip, a brown-out): 1200 rpm, steady
    got = [drv.receive(0.1 + 0.02 * k, *_esc_status(enc, 1200.0)).outcome for k in range(20)]
    # the jump, then statuses agreeing with it for 0.3 s (STATUS_STREAK_S): believed then
    assert got[:15] == ["implausible"] * 15 and got[-4:] == ["accepted"] * 4
    assert drv.feedback(0.5).n == pytest.approx(1200.0)
    # a burst of self-consistent forgeries (their own counter, in order) all at one moment is
    # never believed, however long; the device's own next status ends it
    forger = FrameEncoder()
    burst = [drv.receive(0.5, *_esc_status(forger, 300.0)).outcome for _ in range(50)]
    assert "accepted" not in burst and drv.feedback(0.5).n == pytest.approx(1200.0)
    # a forger that outnumbers the device 5 to 1 (as in lockstep: five of its statuses a
    # step against the ESC's one), for seconds: its self-consistent lies are never used
    # step, or two to one, for seconds (long enough for a reference that only the statuses
    # used refresh to age until the lie is within the ESC's reach of it): never used
    import random

    pattern = random.Random(3)  # or as many as the forger got in, step by step (0 to 4)
    for ratio in (5, 2, 1, None):
        drv3 = ActuatorDriver(DriverConfig(status_n_max=1525.0, status_ndot_max=1000.0))
        dev, forger = FrameEncoder(), FrameEncoder()
        used = []
        for step in range(60):
            t = 0.1 * step
            if step >= 10:
                for _ in range(pattern.choice((0, 1, 2, 4)) if ratio is None else ratio):
                    drv3.receive(t, *_esc_status(forger, 387.0))
            drv3.receive(t, *_esc_status(dev, 1200.0 + step))
            used.append(drv3.feedback(t).n)
        assert 387.0 not in used and used[-1] is not None, ratio
    # a forger whose counter runs with the ESC's, each lie just ahead of the ESC's status
    # with the same counter (1 in 16 starts: the shipped lying-status scenario met it), and a
    # stall of the whole machine after which the forger catches up in a burst: no lie used,
    # the ESC's own speed is the feedback again once the forger stops
    for stall in (0.0, 1.0):
        for lead in range(16):
            drv4 = ActuatorDriver(DriverConfig(status_n_max=1525.0, status_ndot_max=1000.0))
            dev, forger = FrameEncoder(), FrameEncoder()
            for _ in range(lead):
                _esc_status(forger, 0.0)
            used, t = [], 0.0
            for k in range(300):
                t = 0.02 * k + (stall if k >= 100 else 0.0)
                if k == 100:  # after the stall: the forger's 50 missed statuses at once
                    for j in range(50):
                        drv4.receive(t - 0.01 + 1e-4 * j, *_esc_status(forger, 387.3))
                if 50 <= k < 150:
                    drv4.receive(t - 0.005, *_esc_status(forger, 387.3))
                drv4.receive(t, *_esc_status(dev, 1360.0))
                used.append(drv4.feedback(t).n)
            assert 387.3 not in used and used[-1] == pytest.approx(1360.0), (stall, lead)
    # a lone wild frame between good ones never starts a streak that lands
    drv2 = ActuatorDriver(DriverConfig(status_n_max=1525.0, status_ndot_max=1000.0))
    enc2 = FrameEncoder()
    seen = []
    for k in range(30):
        v = 1400.0 if k % 2 else 0.0
        drv2.receive(0.02 * k, *_esc_status(enc2, v))
        seen.append(drv2.feedback(0.02 * k).n)
    assert 1400.0 not in seen and drv2.counters["feedback.implausible.esc.rate"] == 15


def test_two_senders_of_one_status_interleaved_are_implausible_a_lost_frame_is_not():
    drv = ActuatorDriver(DriverConfig(status_n_max=1525.0, status_ndot_max=1000.0))
    dev, forger = FrameEncoder(), FrameEncoder()
    for _ in range(7):
        forger.encode_esc_status(0.0, 0, 0, 0)  # out of step with the device's counter
    out = []
    for k in range(40):
        t = 0.02 * k
        if k == 5:
            dev.encode_esc_status(100.0, 1.0, 24.0, 25.0)  # one frame lost on the way
        else:
            out.append(drv.receive(t, *_esc_status(dev, 100.0)).outcome)
    # one jump (a lost frame): the frame after it waits for the next to confirm the sequence,
    # not a fault; the stream goes on
    assert out.count("out_of_sequence") == 1 and out.count("accepted") == len(out) - 1
    assert out[5] == "out_of_sequence" and drv.counters["feedback.out_of_sequence.esc"] == 1
    assert not any(k.startswith("feedback.implausible") and v for k, v in drv.counters.items())
    # a forger whose values look right (101 rpm): its counter gives it away — none of its
    # frames is ever used, and the stream is implausible within a few frames
    got = [drv.receive(1.0 + 0.01 * k, *_esc_status(src, v)).outcome
           for k in range(20) for src, v in ((dev, 100.0), (forger, 101.0))]
    assert "accepted" not in got[1::2] and got[8:].count("accepted") == 0
    assert drv.counters["feedback.implausible.esc.counter"] >= 30
    # one with values far off is refused on its first frame, by the ESC's physics
    drv2 = ActuatorDriver(DriverConfig(status_n_max=1525.0, status_ndot_max=1000.0))
    seen = []
    for k in range(20):
        for src, v in ((dev, 100.0), (forger, 1200.0)):
            drv2.receive(2.0 + 0.01 * k, *_esc_status(src, v))
            seen.append(drv2.feedback(2.0 + 0.01 * k).n)
    assert 1200.0 not in seen and drv2.counters["feedback.implausible.esc.rate"] >= 1


def test_the_esc_obeys_no_command_past_its_hardware():
    bank = DeviceBank(DeviceConfig(esc_n_max=1525.0, esc_reverse=False,
                                   actuators=ActuatorParams(thruster_rate=1000.0)))
    enc = FrameEncoder()
    bank.on_frame(0.0, *enc.encode_esc_command(-1798.0, True))
    bank.advance(2.0)
    assert bank.snapshot().esc.n == 0.0 and bank.counters["rx.esc.clamped_direction"] == 1
    for k in range(80):  # 1990 rpm (the field holds 2000) at 10 Hz, for 8 s
        bank.on_frame(2.0 + 0.1 * k, *enc.encode_esc_command(1990.0, True))
        if k == 5:
            assert bank.snapshot().esc.n <= 1000.0 * 0.5 + 1e-6  # its own ramp: 1000 rpm/s
    bank.advance(10.0)
    assert bank.snapshot().esc.n == pytest.approx(1525.0, abs=1.0)
    assert bank.counters["rx.esc.clamped_speed"] == 80


def test_the_scenario_configures_the_devices_and_the_plausibility_from_one_source():
    scn = load_scenario("figure8")
    dev, drv = device_config(scn), driver_config(scn)[0]
    thr = scn.controller.thruster
    assert (dev.esc_n_max, dev.esc_reverse) == (thr.n_max, thr.sign != "forbid")
    assert dev.actuators.thruster_rate == 2.0 * thr.ndot_max
    assert (drv.status_n_max, drv.status_ndot_max, drv.status_fin_max, drv.status_fin_rate) \
        == (dev.esc_n_max, dev.actuators.thruster_rate, dev.actuators.fin_max,
            dev.actuators.fin_rate)
    own = load_scenario("figure8", {"rig": {"devices": {
        "esc_n_max": 1200.0, "esc_reverse": True, "actuators": {"thruster_rate": 300.0}}}})
    d2 = device_config(own)
    assert (d2.esc_n_max, d2.esc_reverse, d2.actuators.thruster_rate) == (1200.0, True, 300.0)
    assert driver_config(own)[0].status_n_max == 1200.0
    assert math.isinf(DriverConfig().status_ndot_max)  # a bare driver checks no physics
