"""Tests of drivers.driver: what reaches the wire never breaks a limit, watchdog, heartbeat,
rejection of garbage, counters, feedback, configuration.

The property tests decode every frame the driver puts out with an independent cantools
database (not only our decoder) and check, per frame id:
- |value| within the magnitude limit (ESC in [0, n_max] under sign policy ``forbid``);
- |Δvalue| <= rate_max * Δt + one wire resolution step between consecutive frames, where Δt
  is the time between the commands that produced them (``OutFrame.t_submit``); the first
  frame is credited ``max_dt`` from rest, as the limiter does.
Without jitter a frame is released at its command time, so Δt is also the spacing on the bus.
With jitter, what is guaranteed is: frames of one id are never reordered (counters strictly
increase, no decoder rejection), magnitudes hold, and the rate bound holds on command times
(a dropped frame makes the next step span a longer command interval; delays may bunch
frames on the bus, so the bound does not hold on release times).
"""

from __future__ import annotations

import math
from dataclasses import replace

import cantools
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from drivers.codec import (
    COUNTER_HORIZON,
    DBC_PATH,
    DriverState,
    FrameDecoder,
    FrameEncoder,
    hardware_ceilings,
    mix_fins,
    unmix_fins,
)
from drivers.driver import (
    CHANNELS,
    DEFAULT_FIN_MIX,
    ActuatorDriver,
    DriverConfig,
    DriverConfigError,
)
from drivers.jitter import JitterConfig
from drivers.limits import SIGN_POLICIES, FinLimits, Limit, ThrusterLimits

DB = cantools.database.load_file(str(DBC_PATH))  # independent of the codec's cached copy
ESC_ID = DB.get_message_by_name("ESC_Command").frame_id
FIN_IDS = tuple(DB.get_message_by_name(f"FIN{i}_Command").frame_id for i in (1, 2, 3, 4))
HB_ID = DB.get_message_by_name("Driver_Heartbeat").frame_id
RPM_RES = 0.1  # rev/min per bit (auv.dbc)
DEG_RES = 0.01  # deg per bit
EPS = 1e-6

SETTINGS = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def decode(frame):
    return DB.decode_message(frame.arbitration_id, frame.data, decode_choices=False)


def shell_run(drv, t0, events):
    """Drive ``drv`` like a shell would: poll at every deadline, run each event at its time.
    Events: (dt, "cmd", (n, ds, dr)) or (dt, "poll", None). Returns (frames, results, t)."""
    frames, results = [], []
    t = t0
    for dt, kind, payload in events:
        t_next = t + dt
        for _ in range(100_000):
            d = drv.next_deadline()
            if d > t_next:
                break
            t = max(d, t)
            frames += drv.poll(t)
        else:  # pragma: no cover
            raise AssertionError("next_deadline does not advance")
        t = t_next
        if kind == "cmd":
            results.append(drv.command(t, *payload))
        frames += drv.poll(t)
    return frames, results, t


# --------------------------------------------------------------------------- strategies

GARBAGE = [math.nan, math.inf, -math.inf, 1e308, -1e308, None, True, "1", 10**400, -0.0]
rpm_values = st.one_of(
    st.floats(-3000.0, 3000.0),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(GARBAGE),
    st.integers(-5000, 5000),
)
fin_values = st.one_of(
    st.floats(-1.5, 1.5),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(GARBAGE),
)
gaps = st.one_of(
    st.floats(0.0, 0.15),
    st.sampled_from([0.0, 0.1, 0.1, 0.1, 1e-6]),
    st.floats(0.25, 3.0),  # trips the watchdog
)
events = st.lists(
    st.one_of(
        st.tuples(gaps, st.just("cmd"), st.tuples(rpm_values, fin_values, fin_values)),
        st.tuples(gaps, st.just("poll"), st.none()),
    ),
    min_size=1,
    max_size=40,
)
CEIL = hardware_ceilings()
thruster_limits = st.builds(
    ThrusterLimits,
    n_max=st.one_of(st.floats(1.0, CEIL.n_max), st.just(1525.0), st.just(CEIL.n_max)),
    ndot_max=st.floats(1.0, 1e4),
    sign=st.sampled_from(SIGN_POLICIES),
    reverse_dwell=st.floats(0.0, 1.0),
    max_dt=st.floats(0.01, 1.0),
)
fin_limits = st.builds(
    FinLimits,
    delta_max=st.one_of(st.floats(0.01, CEIL.delta_max), st.just(CEIL.delta_max)),
    rate_max=st.floats(0.01, 5.0),
    max_dt=st.floats(0.01, 1.0),
)
configs = st.builds(
    DriverConfig,
    thruster=thruster_limits,
    fins=fin_limits,
    watchdog_timeout=st.floats(0.05, 1.0),
    neutral_period=st.floats(0.02, 0.3),
    heartbeat_period=st.floats(0.05, 0.5),
)
jitters = st.one_of(
    st.builds(JitterConfig, distribution=st.just("uniform"), low=st.just(0.0),
              high=st.floats(0.0, 0.3), drop_prob=st.floats(0.0, 0.5), seed=st.integers(0, 99)),
    st.builds(JitterConfig, distribution=st.just("normal"), mean=st.floats(0.0, 0.1),
              std=st.floats(0.001, 0.1), seed=st.integers(0, 99)),
    st.builds(JitterConfig, distribution=st.just("constant"), delay=st.floats(0.0, 0.2),
              ge_p_good_to_bad=st.floats(0.0, 0.5), ge_p_bad_to_good=st.floats(0.1, 1.0),
              seed=st.integers(0, 99)),
)


# --------------------------------------------------------------------------- properties


def check_wire(cfg, frames, results, *, jitter):
    """The wire-level guarantees (see the module docstring)."""
    th, fl = cfg.thruster, cfg.fins
    n_lo = 0.0 if th.sign == "forbid" else -th.n_max
    d_max = math.degrees(fl.delta_max)
    rate = {ESC_ID: th.ndot_max, **{i: math.degrees(fl.rate_max) for i in FIN_IDS}}
    res = {ESC_ID: RPM_RES, **{i: DEG_RES for i in FIN_IDS}}
    credit = {ESC_ID: th.max_dt, **{i: fl.max_dt for i in FIN_IDS}}
    accepted = [r.t for r in results if r.accepted]
    t_first = accepted[0] if accepted else None
    last: dict[int, tuple[float, float]] = {}
    ours = FrameDecoder()
    last_counter: dict[int, int] = {}
    last_t: dict[int, float] = {}
    aliased = 0
    for f in frames:
        assert len(f.data) == 8
        sig = decode(f)
        got = ours.decode(f.arbitration_id, f.data, f.t_release)
        # the 4-bit counter aliases when a multiple of 16 frames of one id were dropped in a
        # row (jitter bursts): the receiver then must reject it as a repeat — unless the id
        # was silent for longer than the counter can tell (COUNTER_HORIZON: it starts afresh);
        # otherwise accept
        prev_t = last_t.get(f.arbitration_id)
        last_t[f.arbitration_id] = f.t_release
        fresh = prev_t is not None and f.t_release - prev_t > COUNTER_HORIZON
        if last_counter.get(f.arbitration_id) == sig["Counter"] and not fresh:
            assert jitter and got is None
            aliased += 1
        else:
            assert got is not None
            last_counter[f.arbitration_id] = sig["Counter"]
        if not jitter:
            assert f.t_release == f.t_submit
        else:
            assert f.t_release >= f.t_submit
        if f.arbitration_id == HB_ID:
            assert f.kind == "heartbeat"
            assert sig["State"] in (0, 1, 2, 3)
            assert 0 <= sig["Limit_Flags"] <= 31
            continue
        assert f.kind in ("command", "neutral")
        assert sig["Enable"] == 1
        fid = f.arbitration_id
        if fid == ESC_ID:
            v = sig["RPM_Setpoint"]
            assert n_lo - EPS <= v <= th.n_max + EPS, (v, th)
        else:
            v = sig["Angle"]
            assert abs(v) <= d_max + EPS, (v, d_max)
        if fid in last:
            v0, t0 = last[fid]
            assert f.t_submit >= t0  # never reordered
            bound = rate[fid] * (f.t_submit - t0) + res[fid] + EPS
            gap = max(cfg.watchdog_timeout + cfg.neutral_period, cfg.status_timeout)
            if f.t_submit - t0 > gap and abs(v - v0) > bound:
                # a gap on the wire longer than a live driver is silent: the driver may have
                # been stalled (the caller did not poll), and then its limiter restarted from
                # the devices' safe output, 0, at its first output after the gap (whose frame
                # the jitter may have dropped) — the one other way this frame is right
                v0, bound = 0.0, rate[fid] * (f.t_submit - t0 - gap) + res[fid] + EPS
        else:
            assert t_first is not None and f.t_submit >= t_first
            bound = rate[fid] * (credit[fid] + f.t_submit - t_first) + res[fid] + EPS
            v0 = 0.0
        assert abs(v - v0) <= bound, (fid, v0, v, bound)
        last[fid] = (v, f.t_submit)
    assert ours.counters["bad_counter"] == aliased
    if not jitter:
        assert ours.counters["counter_gap"] == 0


@SETTINGS
@given(cfg=configs, t0=st.one_of(st.just(0.0), st.floats(-100.0, 1e4)), evs=events)
def test_wire_never_breaks_a_limit(cfg, t0, evs):
    drv = ActuatorDriver(cfg)
    frames, results, _ = shell_run(drv, t0, evs)
    check_wire(cfg, frames, results, jitter=False)
    # garbage commands produce no frame: 5 command frames per accepted command, nothing else
    n_cmd = sum(1 for f in frames if f.kind == "command")
    assert n_cmd == 5 * sum(r.accepted for r in results)
    # the applied values are what is on the wire
    for r in results:
        if r.accepted:
            assert (r.delta_s, r.delta_r) == unmix_fins(*r.fins)
    c = drv.counters
    event(f"watchdog trips: {min(c['watchdog.trips'], 2)}")
    event(f"rejected: {min(len(results) - c['commands.accepted'], 2)}")
    event(f"rate limited: {c['limits.thruster.rate'] > 0}")
    assert c["commands.received"] == len(results)
    assert c["commands.accepted"] == sum(r.accepted for r in results)
    assert c["frames.sent"] == len(frames) == c["frames.produced"]


@SETTINGS
@given(cfg=configs, jit=jitters, evs=events)
def test_wire_with_jitter_keeps_order_and_limits_on_command_times(cfg, jit, evs):
    drv = ActuatorDriver(cfg, jitter=jit)
    frames, results, t = shell_run(drv, 0.0, evs)
    frames += drv.poll(t + 5.0)  # release what is pending
    check_wire(cfg, frames, results, jitter=True)
    c = drv.counters
    event(f"dropped by jitter: {c['frames.dropped_jitter'] > 0}")
    assert c["frames.sent"] == len(frames)
    assert c["frames.sent"] + c["frames.dropped_jitter"] <= c["frames.produced"]


# --------------------------------------------------------------------------- watchdog


def run_commands(drv, t_end, dt=0.1, n=1500.0, ds=0.1, dr=-0.1, t=0.0):
    frames = []
    while t < t_end - 1e-9:
        drv.command(t, n, ds, dr)
        frames += drv.poll(t)
        t = round(t + dt, 9)
    return frames, t


def test_watchdog_sends_neutral_through_the_limiter_within_timeout_plus_one_period():
    cfg = DriverConfig()
    drv = ActuatorDriver(cfg)
    run_commands(drv, 3.0)  # last command at 2.9; the thruster reached 1500 rpm at 2.5
    t_last = 2.9
    n0 = drv.outputs[0]
    assert n0 > 1000
    t, neutral = t_last, []
    while t < t_last + 5.0:
        t = drv.next_deadline()
        for f in drv.poll(t):
            if f.kind == "neutral":
                neutral.append(f)
    assert drv.state is DriverState.NEUTRAL_WATCHDOG
    assert drv.counters["watchdog.trips"] == 1
    first = neutral[0].t_release
    t_trip = t_last + cfg.watchdog_timeout
    assert t_trip - 1e-9 <= first <= t_trip + cfg.neutral_period
    esc = [(f.t_release, decode(f)["RPM_Setpoint"]) for f in neutral if f.arbitration_id == ESC_ID]
    # a ramp down at ndot_max (not a step), re-sent every neutral_period, then held at 0
    assert esc[0][1] == pytest.approx(n0 - cfg.thruster.ndot_max * (first - t_last), abs=RPM_RES)
    for (ta, a), (tb, b) in zip(esc, esc[1:]):
        assert tb - ta == pytest.approx(cfg.neutral_period)
        assert 0 <= a - b <= cfg.thruster.ndot_max * (tb - ta) + RPM_RES
    assert esc[-1][1] == 0.0
    fins = [decode(f)["Angle"] for f in neutral if f.arbitration_id == FIN_IDS[2]]
    assert fins[-1] == 0.0
    hb = [decode(f)["State"] for f in drv.poll(t + 2 * cfg.heartbeat_period)
          if f.kind == "heartbeat"]
    assert hb and set(hb) == {int(DriverState.NEUTRAL_WATCHDOG)}


def test_watchdog_resumes_only_on_a_fresh_valid_command():
    drv = ActuatorDriver()
    run_commands(drv, 2.0)
    drv.poll(2.5)  # tripped (last command at 1.9)
    assert drv.state is DriverState.NEUTRAL_WATCHDOG
    n_before = drv.outputs[0]
    r = drv.command(2.55, math.nan, 0.0, 0.0)  # garbage does not resume
    assert not r.accepted
    drv.poll(2.55)
    assert drv.state is DriverState.NEUTRAL_WATCHDOG
    r = drv.command(2.6, 1500.0, 0.0, 0.0)
    assert r.accepted
    assert drv.state is DriverState.ACTIVE
    assert drv.counters["watchdog.recoveries"] == 1
    # from where the ramp-down was, at the rate limit: no jump
    assert abs(r.n - n_before) <= 500.0 * 0.1 + RPM_RES
    frames = drv.poll(2.6)
    assert {f.kind for f in frames} == {"command", "heartbeat"}  # no neutral after resuming
    assert drv.next_deadline() == pytest.approx(2.7)  # the next heartbeat; watchdog at 2.9


def test_init_sends_only_heartbeats_and_no_watchdog_before_the_first_command():
    drv = ActuatorDriver()
    assert drv.next_deadline() == -math.inf
    kinds = []
    t = 0.0
    while t < 2.0:
        kinds += [f.kind for f in drv.poll(t)]
        t = drv.next_deadline()
    assert set(kinds) == {"heartbeat"}
    assert drv.state is DriverState.INIT
    assert drv.counters["watchdog.trips"] == 0


# --------------------------------------------------------------------------- garbage, counters


@pytest.mark.parametrize(
    "args, reason",
    [
        ((math.nan, 0.0, 0.0), "nonfinite"),
        ((1000.0, math.inf, 0.0), "nonfinite"),
        ((1000.0, 0.0, -math.inf), "nonfinite"),
        ((10**400, 0.0, 0.0), "nonfinite"),
        ((None, 0.0, 0.0), "absent"),
        ((1000.0, None, 0.0), "absent"),
        ((True, 0.0, 0.0), "type"),
        (("1000", 0.0, 0.0), "type"),
        ((1000.0, 0.0, [0.1]), "type"),
    ],
)
def test_garbage_is_rejected_counted_and_sends_nothing(args, reason):
    drv = ActuatorDriver()
    drv.command(0.0, 800.0, 0.05, 0.02)
    drv.poll(0.0)
    before = drv.outputs
    r = drv.command(0.05, *args)
    assert not r.accepted and r.reason == reason
    assert (r.n, r.delta_s, r.delta_r) == before == drv.outputs
    assert Limit.NONFINITE in r.flags.combined
    assert [f.kind for f in drv.poll(0.05)] == []
    assert drv.counters[f"rejected.{reason}"] == 1
    assert drv.counters["commands.accepted"] == 1
    # the heartbeat reports the rejection
    hb = [f for f in drv.poll(0.1) if f.kind == "heartbeat"]
    assert decode(hb[0])["Limit_Flags"] & int(Limit.NONFINITE)
    # the watchdog keeps running from the last valid command (t = 0)
    drv.poll(0.3)
    assert drv.state is DriverState.NEUTRAL_WATCHDOG


def test_bad_time_is_rejected():
    drv = ActuatorDriver()
    for t in (math.nan, math.inf, None):
        r = drv.command(t, 100.0, 0.0, 0.0)
        assert not r.accepted and r.reason == "time"
    assert drv.counters["rejected.time"] == 3
    with pytest.raises(ValueError):
        drv.poll(math.nan)


def test_numpy_and_int_inputs_are_accepted():
    np = pytest.importorskip("numpy")
    drv = ActuatorDriver()
    r = drv.command(np.float64(0.0), np.float32(100.0), np.int64(0), 0)
    assert r.accepted and r.n == 100.0


def test_limit_counters_per_channel():
    drv = ActuatorDriver()
    r = drv.command(0.0, 1900.0, -0.7, 0.0)  # n: magnitude + rate; stern planes: magnitude
    assert r.flags.thruster == Limit.MAGNITUDE | Limit.RATE
    assert r.flags.fin3 == r.flags.fin4 == Limit.MAGNITUDE
    assert r.flags.fin1 == r.flags.fin2 == Limit.NONE
    assert r.flags.channel_bits == 1 | 8 | 16
    r2 = drv.command(0.1, -10.0, 0.0, 0.0)  # n: sign (forbid) then rate; planes: rate back to 0
    assert r2.flags.thruster == Limit.SIGN | Limit.RATE
    assert r2.flags.fin3 == r2.flags.fin4 == Limit.RATE
    c = drv.counters
    assert c["limits.thruster.magnitude"] == 1
    assert c["limits.thruster.rate"] == 2
    assert c["limits.thruster.sign"] == 1
    assert c["limits.fin3.magnitude"] == c["limits.fin4.magnitude"] == 1
    assert c["limits.fin3.rate"] == c["limits.fin4.rate"] == 1
    assert c["limits.fin1.magnitude"] == c["limits.fin1.rate"] == 0
    assert c["commands.accepted"] == 2
    assert set(f"limits.{ch}.dwell" for ch in CHANNELS) <= set(c)
    frames = drv.poll(0.1)
    assert c["frames.sent"] == 10 + 1  # two commands and the first heartbeat
    hb = decode([f for f in frames if f.kind == "heartbeat"][0])
    assert hb["Limit_Flags"] == int(Limit.SIGN | Limit.RATE)  # of the last command
    assert hb["Limited_Channels"] == 1 | 8 | 16


def test_applied_values_are_the_wire_values_rounded_toward_zero():
    cfg = DriverConfig(thruster=ThrusterLimits(n_max=1234.56, ndot_max=1e4),
                       fins=FinLimits(delta_max=0.2, rate_max=5.0))
    drv = ActuatorDriver(cfg)
    r = drv.command(0.0, 2000.0, 0.7, -0.7)
    frames = {f.arbitration_id: decode(f) for f in drv.poll(0.0) if f.kind == "command"}
    assert frames[ESC_ID]["RPM_Setpoint"] == pytest.approx(r.n) == pytest.approx(1234.5)
    assert r.n <= 1234.56
    for k, fid in enumerate(FIN_IDS):
        assert math.radians(frames[fid]["Angle"]) == pytest.approx(r.fins[k], abs=1e-12)
        assert abs(r.fins[k]) <= 0.2
        assert abs(frames[fid]["Angle"]) == pytest.approx(11.45)  # 0.2 rad = 11.459 deg
    assert (r.delta_s, r.delta_r) == unmix_fins(*r.fins)
    assert r.delta_s > 0 > r.delta_r


# --------------------------------------------------------------------------- heartbeat, deadlines


def test_heartbeat_cadence_and_content():
    cfg = DriverConfig(heartbeat_period=0.1)
    drv = ActuatorDriver(cfg)
    times, states = [], []
    t = 0.0
    while t <= 1.0001:
        if abs(t - 0.5) < 1e-9:
            drv.command(t, 100.0, 0.0, 0.0)
        for f in drv.poll(t):
            if f.kind == "heartbeat":
                times.append(f.t_release)
                states.append(decode(f)["State"])
        t = round(t + 0.001, 6)
    # on the 0.1 s grid, to the 1 ms polling step (the grid accumulates float rounding)
    assert times == pytest.approx([0.1 * k for k in range(11)], abs=1.1e-3)
    assert states[:5] == [int(DriverState.INIT)] * 5
    assert states[5:8] == [int(DriverState.ACTIVE)] * 3
    assert states[-1] == int(DriverState.NEUTRAL_WATCHDOG)  # last command 0.5, timeout 0.3
    assert drv.counters["frames.heartbeat"] == 11


def test_next_deadline_lets_a_simulator_split_its_steps_exactly():
    drv = ActuatorDriver(jitter=JitterConfig(distribution="constant", delay=0.013))
    drv.poll(0.0)  # heartbeat at 0 (released at 0.013)
    assert drv.next_deadline() == pytest.approx(0.013)
    assert [f.kind for f in drv.poll(drv.next_deadline())] == ["heartbeat"]
    drv.command(0.05, 100.0, 0.0, 0.0)
    assert drv.next_deadline() == pytest.approx(0.063)
    frames = drv.poll(drv.next_deadline())
    assert len(frames) == 5 and all(f.t_release == pytest.approx(0.063) for f in frames)
    seen = []
    while True:  # heartbeats (0.1, 0.2, 0.3 and their releases), then the watchdog at 0.35
        t = drv.next_deadline()
        kinds = [f.kind for f in drv.poll(t)]
        seen.append((round(t, 9), kinds))
        if drv.state is DriverState.NEUTRAL_WATCHDOG:
            break
    assert seen == [(0.1, []), (0.113, ["heartbeat"]), (0.2, []), (0.213, ["heartbeat"]),
                    (0.3, []), (0.313, ["heartbeat"]), (0.35, [])]
    assert drv.next_deadline() == pytest.approx(0.35 + 0.013)
    assert {f.kind for f in drv.poll(drv.next_deadline())} == {"neutral"}
    assert drv.next_deadline() == pytest.approx(0.4)


def test_jitter_at_run_time():
    drv = ActuatorDriver()
    with pytest.raises(DriverConfigError):
        drv.set_jitter({"distribution": "uniform", "low": 1.0, "high": 0.5})
    with pytest.raises(DriverConfigError):
        drv.set_jitter("uniform")
    assert drv.jitter == JitterConfig()
    drv.set_jitter({"distribution": "constant", "delay": 0.5})
    drv.command(0.0, 100.0, 0.0, 0.0)
    assert [f.kind for f in drv.poll(0.0)] == []
    drv.set_jitter(None)
    drv.command(0.1, 100.0, 0.0, 0.0)
    # the newer frames may not overtake the delayed ones: those become stale and are dropped
    frames = drv.poll(0.1)
    assert len([f for f in frames if f.kind == "command"]) == 5
    frames = drv.poll(0.6)
    assert [f for f in frames if f.kind == "command"] == []
    assert drv.counters["frames.dropped_jitter"] == 6  # 5 commands + heartbeat at 0


# --------------------------------------------------------------------------- seq


def test_seq_rejects_duplicates_counts_gaps_and_accepts_a_restart_after_the_watchdog():
    drv = ActuatorDriver()
    assert drv.command(0.0, 100.0, 0.0, 0.0, seq=5).accepted
    r = drv.command(0.1, 200.0, 0.0, 0.0, seq=5)
    assert not r.accepted and r.reason == "stale_seq"
    assert drv.command(0.2, 200.0, 0.0, 0.0, seq=8).accepted
    assert drv.counters["commands.seq_gap"] == 1
    assert drv.command(0.25, 200.0, 0.0, 0.0, seq="9").reason == "bad_seq"
    drv.poll(0.6)
    assert drv.state is DriverState.NEUTRAL_WATCHDOG
    assert drv.command(0.7, 200.0, 0.0, 0.0, seq=0).accepted  # controller restarted
    assert drv.counters["rejected.stale_seq"] == 1


# --------------------------------------------------------------------------- config, limits


def test_limits_beyond_the_hardware_ceilings_are_refused():
    assert CEIL.n_max == 2000.0
    assert CEIL.delta_max == pytest.approx(math.radians(45.0))
    with pytest.raises(DriverConfigError, match=r"thruster\.n_max.*ceiling 2000"):
        DriverConfig(thruster=ThrusterLimits(n_max=2000.5))
    with pytest.raises(DriverConfigError, match=r"fins\.delta_max.*ceiling"):
        DriverConfig(fins=FinLimits(delta_max=math.radians(46.0)))
    DriverConfig(thruster=ThrusterLimits(n_max=2000.0), fins=FinLimits(delta_max=CEIL.delta_max))
    drv = ActuatorDriver()
    old = drv.config
    with pytest.raises(DriverConfigError, match="ceiling"):
        drv.set_limits(thruster=ThrusterLimits(n_max=3000.0))
    with pytest.raises(DriverConfigError, match="ceiling"):
        drv.set_limits(thruster=ThrusterLimits(n_max=1000.0), fins={"delta_max": 1.0})
    with pytest.raises(DriverConfigError, match="n_max"):
        drv.set_limits(thruster={"n_max": -1.0})
    with pytest.raises(DriverConfigError, match="unknown"):
        drv.set_limits(fins={"delta_maxx": 0.1})
    assert drv.config is old


def test_set_limits_takes_effect_on_the_next_command_by_a_ramp():
    drv = ActuatorDriver()
    run_commands(drv, 4.0, n=1500.0)
    assert drv.outputs[0] == 1500.0
    drv.set_limits(thruster=ThrusterLimits(n_max=1000.0))
    assert drv.config.thruster.n_max == 1000.0
    r = drv.command(4.0, 1500.0, 0.0, 0.0)
    assert r.n == pytest.approx(1450.0)  # rate wins: no step below the old output
    assert r.flags.thruster == Limit.MAGNITUDE | Limit.RATE
    _, t = run_commands(drv, 6.0, t=4.1, n=1500.0)
    assert drv.outputs[0] == 1000.0


@pytest.mark.parametrize(
    "d, match",
    [
        ({"watchdog_timeout": 0.0}, "watchdog_timeout"),
        ({"heartbeat_period": -1}, "heartbeat_period"),
        ({"status_timeout": math.nan}, "status_timeout"),
        ({"neutral_period": "0.1"}, "neutral_period"),
        ({"watchdog": 0.3}, "unknown driver config keys"),
        ({"thruster": {"n_max": 1000.0, "nmax": 1}}, "unknown thruster keys"),
        ({"thruster": {"n_max": 0.0}}, "thruster: n_max"),
        ({"fins": {"rate_max": math.inf}}, "fins: rate_max"),
        ({"fins": 3}, "fins must be"),
        ({"fin_mix": [[0, 1], [0, 1], [1, 0]]}, "fin_mix"),
        ({"fin_mix": [[0, 1], [0, 1], [0, 1], [0, 1]]}, "rank 2"),
        ({"fin_mix": [[0, 1], [0, 1], [1, 0], [1, math.nan]]}, "finite"),
    ],
)
def test_config_errors_name_the_field(d, match):
    with pytest.raises(DriverConfigError, match=match):
        DriverConfig.from_dict(d)


def test_from_dict_and_defaults():
    cfg = DriverConfig.from_dict({
        "thruster": {"n_max": 1200.0, "ndot_max": 300.0},
        "fins": {"delta_max": 0.2},
        "watchdog_timeout": 0.5,
        "fin_mix": [[0, 1], [0, 1], [1, 0], [1, 0]],
    })
    assert cfg.thruster == ThrusterLimits(n_max=1200.0, ndot_max=300.0)
    assert cfg.fins == FinLimits(delta_max=0.2)
    assert cfg.watchdog_timeout == 0.5
    assert cfg.fin_mix == DEFAULT_FIN_MIX
    assert DriverConfig.from_dict({}) == DriverConfig()
    d = DriverConfig()
    assert (d.watchdog_timeout, d.heartbeat_period, d.status_timeout) == (0.3, 0.1, 0.5)
    assert d.thruster == ThrusterLimits() and d.fins == FinLimits()
    for ds, dr in [(0.1, -0.2), (0.0, 0.3)]:
        assert tuple(a * ds + b * dr for a, b in DEFAULT_FIN_MIX) == mix_fins(ds, dr)
    with pytest.raises(DriverConfigError):
        replace(d, thruster=3)
    import pickle
    e = pickle.loads(pickle.dumps(DriverConfigError("x")))
    assert isinstance(e, ValueError) and str(e) == "x"


def test_custom_fin_mix():
    # a lower rudder wired mirrored, and stern planes that also help the rudder
    mix = ((0.0, 1.0), (0.0, -1.0), (1.0, 0.5), (1.0, -0.5))
    drv = ActuatorDriver(DriverConfig(fin_mix=mix))
    r = drv.command(0.0, 0.0, 0.1, 0.04)
    assert r.fins == pytest.approx((0.04, -0.04, 0.12, 0.08), abs=2e-4)
    assert (r.delta_s, r.delta_r) == pytest.approx((0.1, 0.04), abs=2e-4)
    fb = drv.feedback(0.0)
    assert fb.delta_s is None and fb.delta_r is None
    r = drv.command(0.1, 0.0, 1.5e308, 1.5e308)  # beyond the DBC ceiling: garbage, rejected
    assert not r.accepted and r.reason == "out_of_range"
    r = drv.command(0.2, 0.0, 0.7, 0.7)  # within the ceiling, beyond the limit: limited
    assert r.accepted and r.flags.fin3 & Limit.MAGNITUDE


# --------------------------------------------------------------------------- feedback


def status_frames(enc, rpm=1000.0, angles=(0.01, 0.02, 0.03, 0.04), **esc_faults):
    out = [enc.encode_esc_status(rpm, 2.5, 23.7, 31.0, **esc_faults)]
    out += [enc.encode_fin_status(i + 1, a) for i, a in enumerate(angles)]
    return out


def test_feedback_from_status_frames_ages_and_stale():
    drv = ActuatorDriver()
    enc = FrameEncoder()
    fb = drv.feedback(0.0)
    assert fb.n is None and fb.delta_s is None and all(fb.stale) and fb.age == (None,) * 5
    for fid, data in status_frames(enc):
        fb = drv.on_frame(0.0, fid, data)
    assert fb.n == pytest.approx(1000.0)
    assert (fb.current, fb.voltage, fb.temperature) == pytest.approx((2.5, 23.7, 31.0))
    assert fb.fin_angles == pytest.approx((0.01, 0.02, 0.03, 0.04), abs=1e-4)
    assert fb.delta_s == pytest.approx(0.035, abs=1e-4)
    assert fb.delta_r == pytest.approx(0.015, abs=1e-4)
    assert not fb.any_stale and not fb.any_fault
    fb = drv.feedback(0.6)
    assert fb.age == pytest.approx((0.6,) * 5) and all(fb.stale)
    # a corrupted frame is rejected and counted; a command frame the driver did not send
    # is another transmitter on its ids (tests/test_bus_conflict.py)
    fid, data = enc.encode_esc_status(10.0, 0, 0, 0)
    bad = bytes(data[:7]) + bytes([data[7] ^ 1])
    assert drv.on_frame(0.7, fid, bad) is None
    assert drv.counters["rx.bad_checksum"] == 1
    assert drv.on_frame(0.7, *enc.encode_esc_command(0.0, True)) is None
    assert drv.counters["bus.conflict_frames"] == 1 and drv.bus_conflict == 0.7
    assert drv.on_frame(0.7, 0x7FF, bytes(8)) is None
    assert drv.counters["feedback.rejected"] == 2


def test_state_fault_on_device_fault_bit_or_stale_feedback():
    drv = ActuatorDriver(DriverConfig(watchdog_timeout=10.0))
    enc = FrameEncoder()
    drv.command(0.0, 100.0, 0.0, 0.0)
    for fid, data in status_frames(enc):
        drv.on_frame(0.0, fid, data)
    drv.poll(0.0)
    assert drv.state is DriverState.ACTIVE
    for fid, data in status_frames(enc, overtemp=True):
        drv.on_frame(0.1, fid, data)
    drv.poll(0.1)
    assert drv.state is DriverState.FAULT
    assert drv.feedback(0.1).esc_faults.overtemp
    for fid, data in status_frames(enc):
        drv.on_frame(0.2, fid, data)
    drv.poll(0.2)
    assert drv.state is DriverState.ACTIVE
    drv.command(0.5, 100.0, 0.0, 0.0)
    drv.poll(0.71)  # status last heard at 0.2, timeout 0.5
    assert drv.state is DriverState.FAULT
    hb = [decode(f)["State"] for f in drv.poll(0.85) if f.kind == "heartbeat"]
    assert hb == [int(DriverState.FAULT)]
    # faults are data: commands still go out
    assert drv.command(0.9, 200.0, 0.0, 0.0).accepted
    assert any(f.kind == "command" for f in drv.poll(0.9))


def test_message_helpers_for_the_shells():
    drv = ActuatorDriver(jitter={"distribution": "constant", "delay": 0.001})
    assert drv.state_name == "init"
    r = drv.command(0.0, 1900.0, 0.7, 0.0)
    assert drv.state_name == "active"
    assert r.flags_n == Limit.MAGNITUDE | Limit.RATE
    assert r.flags_s == Limit.MAGNITUDE and r.flags_r == Limit.NONE
    enc = FrameEncoder()
    drv.on_frame(0.0, *enc.encode_esc_status(900.0, 2.0, 23.0, 30.0, watchdog=True))
    drv.on_frame(0.0, *enc.encode_fin_status(3, 0.1, stuck=True))
    m = drv.feedback(0.01).as_message(0.01, k=7)
    assert set(m) == {"k", "t", "n", "delta_s", "delta_r", "fins", "current", "voltage",
                      "temperature", "faults", "stale"}
    assert m["k"] == 7 and m["t"] == 0.01 and m["n"] == pytest.approx(900.0)
    assert math.isnan(m["delta_s"]) and math.isnan(m["fins"][0])  # FIN4 / FIN1 never heard
    assert m["fins"][2] == pytest.approx(0.1, abs=1e-4)
    assert m["faults"] == {"esc": 16, "fin1": 0, "fin2": 0, "fin3": 1, "fin4": 0}
    assert m["stale"] is True
    with pytest.raises(DriverConfigError, match="jitter"):
        ActuatorDriver(jitter={"distribution": "nope"})


def test_unjittered_heartbeat_leaves_when_produced_commands_still_delayed():
    from drivers.driver import ActuatorDriver
    from drivers.jitter import JitterConfig

    jit = JitterConfig(distribution="constant", delay=0.05)
    for flag, hb_t in ((True, 0.05), (False, 0.0)):
        d = ActuatorDriver(jitter=jit, jitter_heartbeat=flag)
        d.command(0.0, 100.0, 0.0, 0.0, seq=0)
        first = d.poll(0.0)
        assert [f.kind for f in first] == ([] if flag else ["heartbeat"])
        later = d.poll(0.05)
        assert {f.kind for f in later} == ({"command", "heartbeat"} if flag else {"command"})
        hb = [f for f in first + later if f.kind == "heartbeat"][0]
        assert hb.t_release == hb_t
        assert d.counters["frames.heartbeat"] == 1
        assert d.counters["frames.sent"] == len(first + later)


# --------------------------------------------------------------------------- stops and stalls


def _esc_setpoints(frames):
    dec = FrameDecoder()
    out = []
    for f in frames:
        if f.arbitration_id == ESC_ID:
            out.append(dec.dbc_signals(f.arbitration_id, f.data)[1]["RPM_Setpoint"])
    return out


def test_a_command_older_than_max_command_age_is_refused_and_sends_nothing():
    drv = ActuatorDriver(DriverConfig(max_command_age=0.25))
    r = drv.command(0.0, 800.0, 0.0, 0.0, seq=0, age=0.01)
    assert r.accepted
    drv.poll(0.0)
    first = drv.outputs
    r = drv.command(0.1, 1200.0, 0.0, 0.0, seq=1, age=3.0)  # queued behind a 3 s stall
    assert not r.accepted and r.reason == "stale_age"
    assert drv.command(0.1, 1200.0, 0.0, 0.0, seq=2, age=math.nan).reason == "stale_age"
    assert drv.counters["rejected.stale_age"] == 2
    assert drv.outputs == first  # nothing of them reached the wire: only the heartbeat is due
    assert [f.kind for f in drv.poll(0.1)] == ["heartbeat"]
    assert drv.command(0.2, 1200.0, 0.0, 0.0, seq=3, age=0.05).accepted  # fresh: goes on


def test_stop_ramps_every_output_to_neutral_through_the_limiter_and_refuses_commands():
    cfg = DriverConfig(thruster=ThrusterLimits(ndot_max=500.0), watchdog_timeout=10.0)
    drv = ActuatorDriver(cfg, initial=(1200.0, 0.1, 0.0))
    t = 0.0
    drv.command(t, 1200.0, 0.1, 0.0, seq=0)
    frames = drv.poll(t)
    drv.stop(0.05)
    assert drv.state_name == "neutral_watchdog"
    assert drv.command(0.06, 1200.0, 0.1, 0.0, seq=1).reason == "stopped"
    t = 0.05
    while not drv.at_neutral and t < 10.0:
        frames += drv.poll(t)
        t = max(drv.next_deadline(), t + 1e-6)
    rpm = _esc_setpoints(frames)
    assert drv.at_neutral and rpm[-1] == 0.0 and drv.counters["stops"] == 1
    assert all(b <= a for a, b in zip(rpm, rpm[1:]))  # down, never up
    steps = [a - b for a, b in zip(rpm, rpm[1:])]
    assert max(steps) <= 500.0 * cfg.neutral_period + 0.2  # at the acceleration limit
    assert 2.3 <= t <= 2.6  # 1200 rpm at 500 rpm/s


def test_leaving_neutral_the_thruster_ramps_from_where_the_esc_is_not_from_the_setpoint():
    """The controller lost: the driver ramps its setpoint down faster than the ESC's shaft
    slows (the ESC lags). A restarted controller's first command ramps from the speed the
    ESC reports, not from the ramped-down setpoint (a bumpless return); with no fresh status
    (older than status_timeout) from the setpoint, as before."""
    for fresh in (True, False):
        enc = FrameEncoder()
        cfg = DriverConfig(thruster=ThrusterLimits(ndot_max=500.0))
        drv = ActuatorDriver(cfg, initial=(1300.0, 0.0, 0.0))
        t = 0.0
        while t < 1.0 - 1e-9:  # flying at 1,300 rpm, the ESC reporting it at 50 Hz
            drv.command(t, 1300.0, 0.0, 0.0)
            drv.poll(t)
            for k in range(5):
                for fid, data in status_frames(enc, rpm=1300.0):
                    drv.on_frame(t + 0.02 * k, fid, data)
            t = round(t + 0.1, 9)
        # the commands stop; the watchdog ramps the setpoint at 500 rpm/s, the ESC lags
        esc = 1300.0
        while t < 3.0 - 1e-9:
            drv.poll(t)
            esc = max(esc - 250.0 * 0.1, 0.0)  # the shaft slows at half the ramp
            if fresh or t < 2.0:
                for fid, data in status_frames(enc, rpm=esc):
                    drv.on_frame(t, fid, data)
            t = round(t + 0.1, 9)
        assert drv.state is DriverState.NEUTRAL_WATCHDOG
        setpoint = drv.outputs[0]
        r = drv.command(t, 1300.0, 0.0, 0.0)
        # out of neutral (a device gone stale is a fault, reported)
        assert r.accepted and drv.state is (DriverState.ACTIVE if fresh else DriverState.FAULT)
        if fresh:  # from the ESC's 825 rpm, +50 in 0.1 s: not from the setpoint's ~450
            assert setpoint < esc - 300.0
            assert r.n == pytest.approx(esc + 50.0, abs=RPM_RES)
            assert drv.counters["watchdog.resumed_from_status"] == 1
        else:
            assert r.n == pytest.approx(setpoint + 50.0, abs=RPM_RES)
            assert drv.counters["watchdog.resumed_from_status"] == 0


def test_after_a_stall_the_limiter_ramps_from_the_devices_safe_output():
    """SIGSTOP of the driver: the ESC's own watchdog stopped the propeller meanwhile. The
    neutral that follows, and the next command, ramp from 0 rpm — not from the 1,300 rpm the
    driver last sent (which the ESC would chase at its own rate), and not from a status frame
    queued since the stall began (it says 1,300 too)."""
    enc = FrameEncoder()
    cfg = DriverConfig(thruster=ThrusterLimits(ndot_max=500.0))
    drv = ActuatorDriver(cfg, initial=(1300.0, 0.0, 0.0))
    drv.command(0.0, 1300.0, 0.0, 0.0, seq=0)
    drv.poll(0.0)
    assert drv.outputs[0] == pytest.approx(1300.0)
    # 3 s later the driver runs again; the status frames it reads first are the old ones
    for fid, data in status_frames(enc, rpm=1300.0):
        drv.on_frame(3.0, fid, data)
    frames = drv.poll(3.0)  # the watchdog trips: neutral, from the measured state
    assert drv.counters["watchdog.trips"] == 1 and drv.counters["limiter.resyncs"] == 1
    assert _esc_setpoints(frames) == [0.0]
    r = drv.command(3.1, 1300.0, 0.0, 0.0, seq=1)  # a restarted controller
    assert r.accepted and r.n == pytest.approx(50.0, abs=0.1)  # 500 rpm/s x 0.1 s from 0


def test_statuses_a_stalled_driver_reads_after_its_resync_are_known_old_by_their_arrival():
    """The same stall, with the queued status frames read just *after* the resync (the
    receiving thread drains its socket while the first neutral goes out): by their read time
    they are fresh, and the command that left neutral ramped from their 1,300 rpm while the
    ESC's own watchdog had it at 0 (tests/test_rig.py: 0 -> 1,398 rpm in one frame). By their
    arrival (the bus's receive timestamp) they are as old as the stall: the ramp starts
    from 0."""
    for arrived, expect in ((0.5, 50.0), (None, 1300.0)):
        enc = FrameEncoder()
        drv = ActuatorDriver(DriverConfig(thruster=ThrusterLimits(ndot_max=500.0)),
                             initial=(1300.0, 0.0, 0.0))
        drv.command(0.0, 1300.0, 0.0, 0.0, seq=0)
        drv.poll(0.0)
        assert _esc_setpoints(drv.poll(3.0)) == [0.0]  # stalled 3 s: resync, neutral from 0
        for fid, data in status_frames(enc, rpm=1300.0):  # queued at 0.5 s, read at 3.01
            drv.receive(3.01, fid, data, arrived=arrived)
        r = drv.command(3.1, 1300.0, 0.0, 0.0, seq=1)
        # with no arrival time the read time is all there is: the frames look fresh
        assert r.accepted and r.n == pytest.approx(expect, abs=0.1), arrived
        assert drv.counters["watchdog.resumed_from_status"] == (arrived is None)
