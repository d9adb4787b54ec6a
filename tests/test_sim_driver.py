"""hil sim's ``driver`` command path: the CAN driver core and the emulated devices in simulated
time (issue 6, item 2)."""

import math

import numpy as np
import pytest

from hil.scenario.actuation import device_config, driver_config
from hil.scenario.loader import ScenarioError, load_scenario
from hil.sim.runner import DRIVER_COLUMNS, run
from plant.actuators import lag_rate

DRIVER = {"command_path": "driver"}


def _scn(duration=20.0, seed=1, jitter=None, **sections):
    over = {"run": {**DRIVER, "duration": duration, "seed": seed}, **sections}
    if jitter is not None:
        over["rig"] = {**over.get("rig", {}), "jitter": jitter}
    return load_scenario("figure8", over)


def test_default_is_direct_and_has_no_driver_columns():
    r = run(load_scenario("figure8", {"run": {"duration": 5.0}}))
    assert r.scenario.command_path == "direct" and r.summary["command_path"] == "direct"
    assert "driver" not in r.summary and not set(DRIVER_COLUMNS) & set(r.columns)


def test_bad_command_path_is_a_clear_error():
    with pytest.raises(ScenarioError, match="run.command_path must be one of direct, driver"):
        load_scenario("figure8", {"run": {"command_path": "can"}})


def test_driver_path_without_jitter_tracks_like_direct():
    """Same controller, same plant; the wire quantization (0.1 rpm, 0.01 deg), the driver's
    second limiter pass and the anti-windup on the wire values are the only differences."""
    drv = run(_scn(30.0))
    direct = run(load_scenario("figure8", {"run": {"duration": 30.0}}))
    assert drv.summary["command_path"] == "driver"
    a, b = drv.summary["table1_rms_m"]["total"], direct.summary["table1_rms_m"]["total"]
    assert a != b and abs(a - b) < 0.01 * b
    c = drv.summary["driver"]["counters"]
    assert c["commands.accepted"] == 301 and c["frames.dropped_jitter"] == 0
    assert drv.summary["driver"]["state"] == "active"
    assert c["feedback.accepted"] == 5 * 301  # every device's status, every step
    dc = drv.summary["devices"]["counters"]
    assert dc["rx.esc.commands"] == dc["rx.fin3.commands"] == 301
    # what went on the wire is the command on the DBC grid, never above it in magnitude
    n, wn = drv.columns["cmd_n"], drv.columns["wire_n"]
    assert np.all(np.abs(wn) <= np.abs(n) + 1e-9) and np.max(np.abs(wn - n)) <= 0.1 + 1e-9


def test_frames_act_from_their_release_time():
    """Constant 37 ms delay: the ESC setpoint of command k changes at t_k + 0.037, so the
    physical speed at t_{k+1} is the exact lag response to the old setpoint for 37 ms, then
    to the new one for 63 ms. Frames that acted at the step (the lockstep grid) would not
    satisfy this."""
    scn = _scn(20.0, jitter={"distribution": "constant", "delay": 0.037})
    r = run(scn)
    c = r.columns
    p = scn.actuators
    k = np.arange(5, len(c["t"]) - 1)
    pred = [lag_rate(lag_rate(c["act_n"][i], c["wire_n"][i - 1], p.thruster_tau,
                              p.thruster_rate, 0.037),
                     c["wire_n"][i], p.thruster_tau, p.thruster_rate, 0.1 - 0.037) for i in k]
    np.testing.assert_allclose(c["act_n"][k + 1], pred, rtol=0, atol=1e-6)
    undelayed = [lag_rate(c["act_n"][i], c["wire_n"][i], p.thruster_tau, p.thruster_rate, 0.1)
                 for i in k]
    assert np.max(np.abs(c["act_n"][k + 1] - undelayed)) > 0.1  # rpm: the delay is visible


def test_jitter_is_the_rigs_jitter_and_deterministic():
    jit = {"distribution": "uniform", "low": 0.002, "high": 0.08, "drop_prob": 0.1, "seed": 4}
    scn = _scn(20.0, jitter=jit)
    # the same settings object the rig's driver node builds from the scenario
    cfg, jc = driver_config(scn)
    assert jc.high == 0.08 and jc.drop_prob == 0.1 and jc.seed == 4
    a, b = run(scn), run(scn)
    assert a.summary["table1_rms_m"] == b.summary["table1_rms_m"]
    st = a.summary["driver"]["jitter"]
    # 6 frames a step (5 commands + heartbeat), about 10 % dropped at random
    assert st["submitted"] == 6 * 201
    assert 0.06 < st["dropped_random"] / st["submitted"] < 0.14
    other = run(_scn(20.0, jitter={**jit, "seed": 5}))
    assert other.summary["driver"]["jitter"]["dropped_random"] != st["dropped_random"]
    # the plant step splits at the releases but the integrator rate changes little
    fine = run(load_scenario("figure8", {"run": {**DRIVER, "duration": 20.0,
                                                 "plant_rate": 100.0},
                                         "rig": {"jitter": jit}}))
    d = np.sqrt(sum((fine.columns[q] - a.columns[q]) ** 2 for q in "xyz"))
    assert d.max() < 0.01


@pytest.mark.slow  # 40 s flown twice
def test_device_fault_reaches_the_driver_state():
    """A stuck stern-plane servo (rig.devices): the driver reports ``fault``; the plant flies
    the devices' real outputs, so tracking in depth suffers."""
    scn = _scn(40.0, rig={"devices": {"faults": {"fin3": "stuck", "fin4": "stuck"}}})
    assert device_config(scn).faults["fin3"].mode == "stuck"
    r = run(scn)
    assert r.summary["driver"]["state"] == "fault"
    ok = run(_scn(40.0))
    assert r.summary["table1_rms_m"]["vertical"] > 2 * ok.summary["table1_rms_m"]["vertical"]
    assert np.all(np.diff(r.columns["act_delta_s"][1:]) == 0.0)


def test_scheduled_limit_reaches_the_driver():
    r = run(_scn(30.0, schedule=[{"t": 10.0, "set": {"limits.n_max": 1200.0}}]))
    t, wn = r.columns["t"], r.columns["wire_n"]
    assert wn[t < 10.0].max() > 1250.0
    # the driver ramps down at its rate limit, then holds the new ceiling
    assert wn[t > 15.0].max() <= 1200.0 + 1e-9
    assert r.summary["driver"]["counters"]["limits.thruster.magnitude"] > 0
    assert math.isfinite(r.summary["table1_rms_m"]["total"])


@pytest.mark.parametrize("esc,fins", [("dronecan", "dronecan"), ("vesc", "dbc")])
def test_protocol_profiles_of_the_rig_run_in_process(esc, fins):
    """rig.driver.protocol reaches both cores (29-bit ids for DroneCAN and VESC, passed with
    their id kind); every status is heard, and tracking matches the DBC within 2 mm."""
    prof = run(_scn(30.0, rig={"driver": {"protocol": {"esc": esc, "fins": fins}}}))
    dbc = run(_scn(30.0))
    c = prof.summary["driver"]["counters"]
    assert prof.summary["driver"]["state"] == "active" and c["feedback.accepted"] == 5 * 301
    assert prof.summary["devices"]["counters"]["rx.esc.commands"] == 301
    a, b = prof.summary["table1_rms_m"]["total"], dbc.summary["table1_rms_m"]["total"]
    assert abs(a - b) < 0.002
