"""Tests of drivers.devices: dynamics (against plant.actuators.lag_rate), the device watchdog,
every fault mode as seen in the status frames, and the in-memory loop
ActuatorDriver -> frames -> DeviceBank -> status frames -> ActuatorDriver.on_frame."""

from __future__ import annotations

import math

import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codec import DBC_PATH, DriverState, FrameDecoder, FrameEncoder, unmix_fins
from drivers.devices import (
    FAULT_MODES,
    DeviceBank,
    DeviceConfig,
    DeviceConfigError,
    FaultSpec,
)
from drivers.driver import ActuatorDriver
from plant.actuators import ActuatorParams, lag_rate

DB = cantools.database.load_file(str(DBC_PATH))
ID = {m.name: m.frame_id for m in DB.messages}
NAME = {v: k for k, v in ID.items()}
TAU_N, TAU_F = 0.3, 0.1
FIN_RATE = math.radians(30.0)
FIN_MAX = math.radians(13.6)
RAD_RES = math.radians(0.01)


def cmd_all(bank, enc, t, n=0.0, angle=0.0, fins=None, enable=True):
    """Send ESC + FIN1..4 commands at t (fins: 4 angles, default all = angle)."""
    bank.on_frame(t, *enc.encode_esc_command(n, enable))
    for i, a in enumerate(fins or (angle,) * 4):
        bank.on_frame(t, *enc.encode_fin_command(i + 1, a, enable))


def run(bank, enc, t0, t1, dt=0.01, cmd_period=0.1, **cmd):
    """Command every cmd_period (None: never) and poll every dt from t0 to t1; returns
    [(t, name, cantools-decoded signals)] of the status frames."""
    out = []
    t, next_cmd = t0, t0
    while t <= t1 + 1e-9:
        if cmd_period is not None and t >= next_cmd - 1e-9:
            cmd_all(bank, enc, t, **cmd)
            next_cmd += cmd_period
        for fid, data in bank.poll(t):
            out.append((t, NAME[fid], data))
        t = round(t + dt, 9)
    return out


def signals(frames, name):
    return [(t, DB.decode_message(ID[name], data, decode_choices=False))
            for t, n, data in frames if n == name]


# --------------------------------------------------------------------------- dynamics


def test_esc_follows_a_step_with_the_lag_of_plant_actuators():
    bank, enc = DeviceBank(t0=0.0), FrameEncoder()
    frames = run(bank, enc, 0.0, 1.0, dt=0.02, n=1000.0)
    esc = signals(frames, "ESC_Status")
    assert len(esc) == 51  # every 0.02 s from boot
    for t, s in esc:
        expect = lag_rate(0.0, 1000.0, TAU_N, math.inf, t)
        assert s["RPM"] == pytest.approx(expect, abs=0.05 + 1e-9)
    assert bank.snapshot().esc.n == pytest.approx(1000.0 * (1 - math.exp(-1.0 / TAU_N)), rel=1e-12)
    # one time constant: 63.2 %
    bank2 = DeviceBank(t0=0.0)
    bank2.on_frame(0.0, *enc.encode_esc_command(1000.0, True))
    bank2.advance(TAU_N)
    assert bank2.snapshot().esc.n == pytest.approx(1000.0 * (1 - math.exp(-1.0)), rel=1e-12)
    # current and voltage follow the n^3 model, temperature rises with current
    s_last = esc[-1][1]
    cur = 0.1 + 3.0 * (bank.snapshot().esc.n / 1500.0) ** 3
    assert s_last["Current"] == pytest.approx(cur, abs=0.006)
    assert s_last["Voltage"] == pytest.approx(24.0 - 0.1 * cur, abs=0.006)
    assert bank.snapshot().esc.temperature > 20.0


def test_esc_own_ramp_limit():
    cfg = DeviceConfig(actuators=ActuatorParams(thruster_rate=1000.0))
    bank, enc = DeviceBank(cfg, t0=0.0), FrameEncoder()
    for k in range(13):  # the same setpoint every 0.1 s (each frame advances the bank)
        bank.on_frame(0.1 * k, *enc.encode_esc_command(1500.0, True))
        if k == 6:
            assert bank.snapshot().esc.n == pytest.approx(600.0)  # the ramp: 1000 rpm/s
    assert bank.snapshot().esc.n == pytest.approx(lag_rate(0.0, 1500.0, TAU_N, 1000.0, 1.2))
    assert bank.snapshot().esc.n == pytest.approx(1200.0)  # end of the ramp: error = rate*tau
    bank.advance(0.9)  # an earlier time is ignored
    assert bank.snapshot().t == pytest.approx(1.2)


def test_servo_rate_limit_lag_and_mechanical_stop():
    bank, enc = DeviceBank(t0=0.0), FrameEncoder()
    target = math.radians(10.0)
    frames = run(bank, enc, 0.0, 0.6, dt=0.005, angle=target)
    fin = signals(frames, "FIN3_Status")
    for t, s in fin:
        expect = lag_rate(0.0, target, TAU_F, FIN_RATE, t)
        assert math.radians(s["Angle"]) == pytest.approx(expect, abs=RAD_RES / 2 + 1e-12)
    # 30 deg/s: the first 0.1 s is a pure ramp to 3 deg
    bank2 = DeviceBank(t0=0.0)
    cmd_all(bank2, enc, 0.0, angle=target)
    bank2.advance(0.1)
    assert bank2.snapshot().fins[0].angle == pytest.approx(math.radians(3.0), rel=1e-12)
    slopes = np.diff([math.radians(s["Angle"]) for _, s in fin]) / 0.02
    assert slopes.max() <= FIN_RATE * (1 + 1e-9) + RAD_RES / 0.02
    # a command beyond the stop: the fin stops at 13.6 deg
    frames = run(bank, enc, 0.605, 2.0, dt=0.02, angle=math.radians(40.0))
    angles = [s["Angle"] for _, s in signals(frames, "FIN1_Status")]
    assert max(angles) <= 13.6 + 1e-9
    assert angles[-1] == pytest.approx(13.6, abs=0.02)
    assert bank.snapshot().fins[0].target == pytest.approx(FIN_MAX)


step_times = st.lists(st.floats(0.0, 0.4), min_size=1, max_size=30)


@settings(max_examples=200, deadline=None)
@given(
    cmds=st.lists(st.tuples(st.floats(0.0, 3.0), st.floats(-2000.0, 2000.0),
                            st.floats(-0.78, 0.78)), min_size=1, max_size=6),
    steps=step_times,
)
def test_dynamics_do_not_depend_on_the_step_size(cmds, steps):
    """The same commands, advanced in arbitrary steps or only at the events, give the same
    positions (watchdog expiry inside a step included)."""
    cmds = sorted(cmds)
    t_end = cmds[-1][0] + sum(steps)
    enc_a, enc_b = FrameEncoder(), FrameEncoder()
    a, b = DeviceBank(t0=0.0), DeviceBank(t0=0.0)
    grid = np.cumsum(steps)
    k = 0
    for t_c, n, ang in cmds:
        while k < len(grid) and grid[k] < t_c:
            a.advance(float(grid[k]))
            k += 1
        cmd_all(a, enc_a, t_c, n=n, angle=ang)
        cmd_all(b, enc_b, t_c, n=n, angle=ang)
    for g in grid[k:]:
        a.advance(float(g))
    a.advance(t_end)
    b.advance(t_end)
    sa, sb = a.snapshot(), b.snapshot()
    assert sa.esc.n == pytest.approx(sb.esc.n, rel=1e-9, abs=1e-9)
    assert sa.esc.watchdog == sb.esc.watchdog
    for fa, fb in zip(sa.fins, sb.fins):
        assert fa.angle == pytest.approx(fb.angle, rel=1e-9, abs=1e-12)
        assert abs(fa.angle) <= FIN_MAX + 1e-12
    assert sa.esc.temperature == pytest.approx(sb.esc.temperature, abs=0.5)


def test_actuators_is_a_pure_read_at_any_later_time():
    bank, enc = DeviceBank(t0=0.0), FrameEncoder()
    cmd_all(bank, enc, 0.0, n=1200.0, fins=(0.05, 0.07, 0.1, 0.12))
    a_mid = bank.actuators(0.2)
    a_end = bank.actuators(0.9)  # crosses the watchdog expiry at 0.5
    assert bank.snapshot().t == 0.0
    bank.advance(0.2)
    assert tuple(bank.actuators(0.2)) == tuple(a_mid)
    bank.advance(0.9)
    s = bank.snapshot()
    assert a_end.n == pytest.approx(s.esc.n, rel=1e-12)
    assert (a_end.delta_s, a_end.delta_r) == pytest.approx(unmix_fins(*(f.angle for f in s.fins)))
    assert s.esc.watchdog
    assert tuple(bank.actuators(0.1)) == tuple(bank.actuators(0.9))  # earlier: last state


# --------------------------------------------------------------------------- watchdog, commands


def test_device_watchdog_goes_to_safe_output_and_clears_on_a_fresh_command():
    bank, enc = DeviceBank(t0=0.0), FrameEncoder()
    frames = run(bank, enc, 0.0, 1.0, n=1000.0, angle=math.radians(8.0))  # last cmd at 1.0
    frames += run(bank, enc, 1.01, 5.0, cmd_period=None)
    esc = signals(frames, "ESC_Status")
    fin = signals(frames, "FIN2_Status")
    assert not any(s["Fault_Watchdog"] for t, s in esc if t < 1.5 - 1e-9)
    assert all(s["Fault_Watchdog"] for t, s in esc if t >= 1.5 + 1e-9)
    assert all(s["Fault_Watchdog"] for t, s in fin if t >= 1.5 + 1e-9)
    assert bank.counters["watchdog.esc.trips"] == 1
    snap = bank.snapshot()
    assert snap.esc.target == 0.0 and snap.fins[1].target == 0.0
    assert esc[-1][1]["RPM"] < 0.5 and fin[-1][1]["Angle"] == 0.0
    # the spin-down is the ESC's own lag from where it was at expiry
    n_exp = [s["RPM"] for t, s in esc if abs(t - 1.5) < 1e-9][0]
    n_2 = [s["RPM"] for t, s in esc if abs(t - 2.0) < 1e-9][0]
    assert n_2 == pytest.approx(n_exp * math.exp(-0.5 / TAU_N), abs=0.1)
    frames = run(bank, enc, 5.01, 5.1, n=500.0)
    assert not signals(frames, "ESC_Status")[-1][1]["Fault_Watchdog"]
    assert bank.snapshot().esc.setpoint == 500.0


def test_watchdog_from_boot_without_any_command():
    bank = DeviceBank()
    frames = run(bank, FrameEncoder(), 10.0, 11.0, cmd_period=None)
    wd = [(t, s["Fault_Watchdog"]) for t, s in signals(frames, "FIN4_Status")]
    assert all(not w for t, w in wd if t < 10.5 - 1e-9) and all(w for t, w in wd if t >= 10.5)


def test_disabled_command_is_a_neutral_setpoint():
    bank, enc = DeviceBank(t0=0.0), FrameEncoder()
    cmd_all(bank, enc, 0.0, n=1000.0, angle=0.1)
    cmd_all(bank, enc, 0.1, n=1000.0, angle=0.1, enable=False)
    s = bank.snapshot()
    assert s.esc.setpoint == 0.0 and all(f.setpoint == 0.0 for f in s.fins)
    assert not s.esc.watchdog  # a disabled command is a valid command


def test_bad_command_frames_are_rejected_and_counted():
    bank, enc = DeviceBank(t0=0.0), FrameEncoder()
    fid, data = enc.encode_esc_command(1000.0, True)
    assert bank.on_frame(0.0, fid, data[:7] + bytes([data[7] ^ 0x55])) is None
    assert bank.on_frame(0.0, fid, data[:6]) is None
    assert bank.on_frame(0.0, 0x123, data) is None
    assert bank.on_frame(0.0, fid, data, is_extended_id=True) is None
    assert bank.on_frame(0.0, fid, data) == "esc"
    assert bank.on_frame(0.01, fid, data) is None  # a repeat: same counter
    assert bank.on_frame(0.02, *enc.encode_heartbeat("active")) is None
    c = bank.counters
    assert (c["rx.bad_checksum"], c["rx.bad_dlc"], c["rx.unknown_id"], c["rx.bad_counter"]) \
        == (1, 1, 2, 1)
    assert c["rx.esc.commands"] == 1 and c["rx.heartbeat"] == 1
    assert bank.snapshot().esc.setpoint == pytest.approx(1000.0)


# --------------------------------------------------------------------------- fault modes


def test_fault_stuck():
    bank, enc = DeviceBank(t0=0.0), FrameEncoder()
    run(bank, enc, 0.0, 0.2, n=1000.0, angle=math.radians(10.0))
    bank.set_fault("fin3", "stuck", t=0.2)
    bank.set_fault("esc", "stuck")
    frozen = bank.snapshot().fins[2].angle
    n_frozen = bank.snapshot().esc.n
    frames = run(bank, enc, 0.21, 1.0, n=1500.0, angle=math.radians(-10.0))
    fin3, fin4 = signals(frames, "FIN3_Status"), signals(frames, "FIN4_Status")
    assert all(math.radians(s["Angle"]) == pytest.approx(frozen, abs=RAD_RES) for _, s in fin3)
    assert all(s["Fault_Stuck"] for _, s in fin3)
    assert not any(s["Fault_Stuck"] for _, s in fin4)
    assert fin4[-1][1]["Angle"] < -9.0
    esc = signals(frames, "ESC_Status")
    assert all(s["RPM"] == pytest.approx(n_frozen, abs=0.05) and s["Fault_Stall"] for _, s in esc)
    a = bank.actuators(1.0)
    assert a.delta_s == pytest.approx(0.5 * (frozen + bank.snapshot().fins[3].angle))
    bank.set_fault("fin3", "stuck", silent=True)
    frames = run(bank, enc, 1.01, 1.1, angle=0.0)
    assert not any(s["Fault_Stuck"] for _, s in signals(frames, "FIN3_Status"))
    bank.set_fault("fin3", "none")
    run(bank, enc, 1.11, 2.0, angle=0.0)
    assert bank.snapshot().fins[2].angle == pytest.approx(0.0, abs=1e-3)


def test_fault_no_reply_still_accepts_commands():
    bank, enc = DeviceBank(DeviceConfig(faults={"fin2": "no_reply"}), t0=0.0), FrameEncoder()
    frames = run(bank, enc, 0.0, 1.0, angle=0.1)
    assert not signals(frames, "FIN2_Status")
    assert len(signals(frames, "FIN1_Status")) == 51
    assert bank.snapshot().fins[1].setpoint == pytest.approx(0.1, abs=RAD_RES)
    assert bank.counters["status.fin2.suppressed"] == 51


def test_fault_late_reply_delays_every_status_frame():
    delay = 0.1
    cfg = DeviceConfig(faults={"esc": {"mode": "late_reply", "delay": delay}})
    bank, enc = DeviceBank(cfg, t0=0.0), FrameEncoder()
    history = {}
    out = []
    t = 0.0
    while t <= 1.0:
        if abs(t * 10 - round(t * 10)) < 1e-6:
            cmd_all(bank, enc, t, n=1000.0)
        for fid, data in bank.poll(t):
            out.append((t, fid, data))
        history[round(t, 6)] = bank.snapshot().esc.n
        t = round(t + 0.01, 6)
    esc = [(t, DB.decode_message(fid, d)) for t, fid, d in out if fid == ID["ESC_Status"]]
    assert esc[0][0] == pytest.approx(delay)
    for t, s in esc:  # each frame carries the state of delay seconds earlier
        assert s["RPM"] == pytest.approx(history[round(t - delay, 6)], abs=0.05)
    n_fin1 = len([1 for _, fid, _ in out if NAME[fid] == "FIN1_Status"])
    assert len(esc) == n_fin1 - 5  # 0.1 s of ESC frames still queued
    assert bank.next_deadline() == pytest.approx(1.02)
    bank.set_fault("esc", "none")  # the queued, delayed frames are discarded
    assert bank.counters["status.esc.dropped_on_mode_change"] == 5


@pytest.mark.parametrize("kind, reasons", [
    ("checksum", {"bad_checksum"}),
    ("counter", {"bad_counter"}),
    ("random", {"bad_checksum", "bad_counter"}),
])
def test_fault_corrupt_status_is_rejected_by_a_frame_decoder(kind, reasons):
    bank, enc = DeviceBank(t0=0.0, seed=3), FrameEncoder()
    dec = FrameDecoder()
    good = run(bank, enc, 0.0, 0.1, n=800.0)
    for t, name, data in good:
        assert dec.decode(ID[name], data, t) is not None
    bank.set_fault("esc", "corrupt", corrupt=kind)
    bad = run(bank, enc, 0.11, 1.0, n=800.0)
    before = dict(dec.counters)
    for t, name, data in bad:
        d = dec.decode(ID[name], data, t)
        assert (d is None) == (name == "ESC_Status")
    got = {k for k in ("bad_checksum", "bad_counter") if dec.counters[k] > before[k]}
    assert got == reasons
    assert bank.counters["status.esc.corrupted"] == len(signals(bad, "ESC_Status"))
    bank.set_fault("esc", "none")
    frames = run(bank, enc, 1.01, 1.05, n=800.0)
    assert all(dec.decode(ID[n], d, t) is not None for t, n, d in frames)


def test_fault_corrupt_probability():
    bank, enc = DeviceBank(DeviceConfig(faults={"fin1": {"mode": "corrupt", "prob": 0.3}}),
                           seed=1, t0=0.0), FrameEncoder()
    frames = run(bank, enc, 0.0, 4.0)
    dec = FrameDecoder()
    fin1 = [dec.decode(ID[n], d, t) for t, n, d in frames if n == "FIN1_Status"]
    rejected = sum(d is None for d in fin1) / len(fin1)
    assert 0.15 < rejected < 0.45


def test_fault_overtemp_derates_then_cuts_and_sets_the_bit():
    bank, enc = DeviceBank(t0=0.0), FrameEncoder()
    run(bank, enc, 0.0, 2.0, n=1000.0)
    temp0 = bank.snapshot().esc.temperature
    bank.set_fault("esc", "overtemp", t=2.0, ramp=10.0)
    frames = run(bank, enc, 2.01, 12.0, n=1000.0)
    esc = signals(frames, "ESC_Status")
    t_derate = 2.0 + (70.0 - temp0) / 10.0
    t_cut = 2.0 + (80.0 - temp0) / 10.0
    temps = [s["Temperature"] for _, s in esc]
    assert all(b >= a for a, b in zip(temps, temps[1:]))
    for t, s in esc:
        if t < t_derate - 0.05:
            assert not s["Fault_Overtemp"]
        if t > t_derate + 0.05:
            assert s["Fault_Overtemp"]
    n_derated = [s["RPM"] for t, s in esc if t_derate + 0.9 < t < t_cut - 1e-6]
    assert n_derated and all(s == pytest.approx(500.0, abs=25.0) for s in n_derated[-3:])
    assert esc[-1][1]["RPM"] < 1.0  # cut
    assert esc[-1][1]["Temperature"] == 87.5  # the field saturates
    bank.set_fault("esc", "none")
    assert bank.snapshot().esc.target == 0.0  # still too hot


def test_fault_bus_silence_neither_accepts_nor_replies():
    bank, enc = DeviceBank(t0=0.0), FrameEncoder()
    run(bank, enc, 0.0, 0.5, angle=0.05)
    bank.set_fault("fin1", "bus_silence")
    frames = run(bank, enc, 0.51, 2.0, angle=0.1)
    assert not signals(frames, "FIN1_Status")
    s = bank.snapshot()
    assert s.fins[0].setpoint == pytest.approx(0.05, abs=RAD_RES)  # the new ones never arrived
    assert s.fins[0].watchdog and s.fins[0].target == 0.0  # its own watchdog still runs
    assert s.fins[1].setpoint == pytest.approx(0.1, abs=RAD_RES)
    assert bank.counters["rx.fin1.silenced"] == 15
    bank.set_fault("fin1")
    frames = run(bank, enc, 2.01, 2.3, angle=0.1)
    fin1 = signals(frames, "FIN1_Status")
    assert fin1 and not fin1[-1][1]["Fault_Watchdog"]
    # 16 frames went unheard, so the first one after the silence repeats the 4-bit counter
    # of the last one accepted: after 1.5 s without a frame of its id (> the decoder's
    # counter horizon) its counter starts afresh instead of being taken for a repeat
    assert bank.counters["rx.bad_counter"] == 0
    assert bank.counters["rx.counter_resync"] == 1
    assert bank.snapshot().fins[0].setpoint == pytest.approx(0.1, abs=RAD_RES)


def test_fault_errors():
    bank = DeviceBank()
    with pytest.raises(DeviceConfigError, match="unknown device"):
        bank.set_fault("fin5", "stuck")
    with pytest.raises(DeviceConfigError, match="fault mode"):
        bank.set_fault("esc", "on_fire")
    with pytest.raises(DeviceConfigError, match="not a parameter"):
        bank.set_fault("esc", "stuck", delay=0.1)
    with pytest.raises(DeviceConfigError, match="unexpected keyword|delays"):
        bank.set_fault("esc", "late_reply", delays=0.1)
    with pytest.raises(DeviceConfigError, match="delay"):
        bank.set_fault("esc", "late_reply")
    with pytest.raises(DeviceConfigError, match="esc only"):
        bank.set_fault("fin1", "overtemp")
    with pytest.raises(DeviceConfigError, match="corrupt"):
        bank.set_fault("esc", "corrupt", corrupt="some")
    with pytest.raises(DeviceConfigError, match="unknown device"):
        DeviceConfig(faults={"thruster": "stuck"})
    assert bank.faults == {d: FaultSpec() for d in ("esc", "fin1", "fin2", "fin3", "fin4")}
    assert set(FAULT_MODES) == {"none", "stuck", "no_reply", "late_reply", "corrupt",
                                "overtemp", "bus_silence"}


def test_config_validation_and_from_dict():
    with pytest.raises(DeviceConfigError, match="esc_status_period"):
        DeviceConfig(esc_status_period=0.0)
    with pytest.raises(DeviceConfigError, match="derate_temp"):
        DeviceConfig(derate_temp=90.0, cutoff_temp=80.0)
    with pytest.raises(DeviceConfigError, match="unknown device config keys"):
        DeviceConfig.from_dict({"esc_period": 0.1})
    cfg = DeviceConfig.from_dict({"actuators": {"fin_tau": 0.05}, "watchdog_timeout": 1.0,
                                  "faults": {"fin2": "no_reply"}})
    assert cfg.actuators.fin_tau == 0.05 and cfg.watchdog_timeout == 1.0
    assert cfg.faults["fin2"] == FaultSpec("no_reply")


# --------------------------------------------------------------------------- end to end


def test_end_to_end_driver_devices_driver():
    """Controller at 10 Hz until 3 s; the driver and the bank exchange frames in memory, each
    polled at its own deadlines. Feedback must match the devices' physical state. After 3 s
    the driver's watchdog ramps to neutral; at 4 s the driver falls silent altogether and the
    devices' own watchdog must bring the propeller to 0 rpm."""
    drv, bank = ActuatorDriver(), DeviceBank()
    T_CMD, T_SILENT, T_END = 3.0, 4.0, 8.0
    t, t_cmd = 0.0, 0.0
    setpoints = []  # (t, ESC setpoint as the bank received it)
    neutral_from = None
    t_last_cmd_frame = None
    esc_status = []
    checked = 0
    while t <= T_END:
        if t < T_CMD and t >= t_cmd - 1e-12:
            assert drv.command(t, 1200.0, math.radians(5.0), math.radians(-3.0)).accepted
            t_cmd += 0.1
        if t < T_SILENT:
            for f in drv.poll(t):
                if f.kind == "neutral" and neutral_from is None:
                    neutral_from = t
                bank.on_frame(t, f.arbitration_id, f.data)
                if f.kind != "heartbeat":
                    t_last_cmd_frame = t
                if f.kind == "neutral" and f.arbitration_id == ID["ESC_Command"]:
                    setpoints.append((t, bank.snapshot().esc.setpoint))
        for fid, data in bank.poll(t):
            fb = drv.on_frame(t, fid, data)
            if fid == ID["ESC_Status"]:
                esc_status.append((t, DB.decode_message(fid, data, decode_choices=False)))
        snap = bank.snapshot()
        fb = drv.feedback(t)
        if not any(fb.stale) and snap.t == t and abs(t / 0.02 - round(t / 0.02)) < 1e-6:
            # status just sampled: feedback = physical state to the wire resolution
            assert fb.n == pytest.approx(snap.esc.n, abs=0.05 + 1e-9)
            for a_fb, f in zip(fb.fin_angles, snap.fins):
                assert a_fb == pytest.approx(f.angle, abs=RAD_RES / 2 + 1e-12)
            act = bank.actuators(t)
            assert (fb.delta_s, fb.delta_r) == pytest.approx((act.delta_s, act.delta_r),
                                                             abs=RAD_RES)
            checked += 1
        deadlines = [bank.next_deadline(), T_END + 1.0]
        if t < T_SILENT:
            deadlines.append(drv.next_deadline())
        if t < T_CMD:
            deadlines.append(t_cmd)
        t = max(min(deadlines), t + 1e-9) if min(deadlines) <= t else min(deadlines)
    assert checked > 100
    # the driver's watchdog: neutral within timeout + one period of the last command (2.9)
    assert neutral_from is not None and neutral_from <= 2.9 + 0.3 + 0.1 + 1e-9
    assert drv.state is DriverState.NEUTRAL_WATCHDOG
    ramp = setpoints  # the ESC setpoint as received with each neutral frame
    assert len(ramp) >= 7
    for (ta, a), (tb, b) in zip(ramp, ramp[1:]):
        assert 0.0 <= a - b <= 500.0 * (tb - ta) + 0.1 + 1e-9  # rate-limited ramp down
    assert ramp[-1][1] > 0  # 4 s came before the ramp reached 0
    # the devices did not time out while the driver sent neutral; they do once it is silent
    t_expiry = t_last_cmd_frame + 0.5
    assert T_SILENT - 0.1 - 1e-9 <= t_last_cmd_frame < T_SILENT
    assert not [ti for ti, s in esc_status if s["Fault_Watchdog"] and ti < t_expiry - 1e-6]
    assert all(s["Fault_Watchdog"] for ti, s in esc_status if ti > t_expiry + 1e-6)
    assert esc_status[-1][1]["RPM"] < 0.5
    assert bank.snapshot().esc.n < 0.5 and bank.snapshot().esc.target == 0.0
    assert drv.feedback(T_END).esc_faults.watchdog
