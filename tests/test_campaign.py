"""Fault campaigns: [[fault]] and [expect] in scenario files, hil test and its JUnit XML."""

from __future__ import annotations

import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from dataclasses import replace
from pathlib import Path

import pytest

from hil.campaign.expect import (
    Evidence,
    _ends_neutral,
    _esc_within_hardware,
    _frames_within_limits,
    _no_spurious_watchdog,
    _nothing_foreign_obeyed,
    _recovered,
    evaluate,
)
from hil.scenario.faults import Expectations
from hil.scenario.loader import ScenarioError, load_scenario
from hil.testing import as_sets, isolated_rig

SHIPPED = Path(__file__).resolve().parent.parent / "hil" / "scenarios" / "tests"


@pytest.mark.parametrize("fault, why", [
    ({"t": 1.0, "kind": "explode", "node": "plant"}, "kind must be one of"),
    ({"t": 1.0, "kind": "kill"}, "node missing"),
    ({"kind": "kill", "node": "plant"}, "t = <s of simulated time> is missing"),
    ({"t": 1.0, "kind": "kill", "node": "gps"}, "node must be one of"),
    ({"t": 1.0, "kind": "stop", "node": "driver"}, "duration missing"),
    ({"t": 1.0, "kind": "stop", "node": "driver", "duration": 600.0}, "duration must be"),
    ({"t": 1.0, "kind": "garbage", "key": "plant/truth", "duration": 1.0}, "key must be one of"),
    ({"t": 1.0, "kind": "garbage", "key": "plant/nav", "duration": 1.0, "rate": 1e6},
     "rate must be"),
    ({"t": 1.0, "kind": "foreign_frames", "payload": "nice", "duration": 1.0},
     "payload must be one of"),
    ({"t": 1.0, "kind": "kill", "node": "plant", "duration": 1.0}, "unknown key"),
    ({"t": 1.0, "kind": "restart", "node": "plant"}, "node must be one of"),
    ({"t": 1.0, "kind": "restart"}, "node missing"),
    ({"t": 1.0, "kind": "sensor", "sensor": "gps", "duration": 1.0}, "sensor must be one of"),
    ({"t": 1.0, "kind": "sensor", "sensor": "dvl"}, "duration missing"),
    ({"t": 1.0, "kind": "flood", "key": "plant/nav", "duration": 1.0, "rate": 9000.0},
     "rate must be"),
    ({"t": 1.0, "kind": "flood", "key": "plant/truth", "duration": 1.0}, "key must be one of"),
    ({"t": 1.0, "kind": "foreign_frames", "payload": "junk", "duration": 1.0, "node": "plant"},
     "unknown key"),
    ({"t": 1.0, "kind": "bus_down", "duration": 1.0}, "needs rig.can.interface"),
    ({"t": 1.0, "kind": "bus_down"}, "duration missing"),
])
def test_a_bad_fault_is_a_clear_error_at_load_time(fault, why):
    with pytest.raises(ScenarioError, match=why):
        load_scenario("figure8", {"run": {"mode": "launch"}, "fault": [fault]})


def test_bad_expectations_and_faults_without_the_rig_are_errors():
    with pytest.raises(ScenarioError, match="unknown key"):
        load_scenario("figure8", {"expect": {"rms": 1.0}})
    with pytest.raises(ScenarioError, match="skip must list invariants"):
        load_scenario("figure8", {"expect": {"skip": ["be_nice"]}})
    with pytest.raises(ScenarioError, match="needs the rig"):
        load_scenario("figure8", {"fault": [{"t": 1.0, "kind": "kill", "node": "plant"}]})
    with pytest.raises(ScenarioError, match="run.mode must be"):
        load_scenario("figure8", {"run": {"mode": "hardware"}})
    scn = load_scenario("figure8", {"run": {"mode": "launch"}, "fault": [
        {"t": 9.0, "kind": "kill", "node": "plant"},
        {"t": 2.0, "kind": "garbage", "key": "plant/nav", "duration": 1.0}]})
    assert [f.t for f in scn.faults] == [2.0, 9.0] and scn.faults[0].rate == 20.0


def test_each_new_kind_parses_with_its_defaults_and_sim_takes_sensor_faults_only():
    scn = load_scenario("figure8", {"run": {"mode": "launch"}, "fault": [
        {"t": 3.0, "kind": "restart", "node": "driver"},
        {"t": 4.0, "kind": "flood", "key": "controller/command", "duration": 1.0},
        {"t": 5.0, "kind": "foreign_frames", "payload": "junk", "duration": 0.5,
         "rate": 4000.0},
        {"t": 6.0, "kind": "sensor", "sensor": "position", "duration": 2.0}]})
    restart, flood, junk, sensor = scn.faults
    assert restart.node == "driver" and flood.rate == 200.0 and junk.rate == 4000.0
    assert "junk" in junk.describe() and sensor.describe() == "position lost for 2 s"
    from hil.scenario.faults import sensor_outages

    assert sensor_outages(scn.faults) == ((6.0, 8.0, "position"),)
    # hil sim applies a sensor fault (the plant's navigation, in one process), nothing else
    sim = load_scenario("figure8", {"fault": [{"t": 2.0, "kind": "sensor", "sensor": "dvl",
                                               "duration": 1.0}]})
    assert sim.mode == "sim" and sim.faults[0].sensor == "dvl"
    with pytest.raises(ScenarioError, match="kind restart needs the rig"):
        load_scenario("figure8", {"fault": [{"t": 3.0, "kind": "restart", "node": "driver"}]})


def test_a_sensor_fault_in_hil_sim_is_applied_at_its_time_recorded_and_reproducible():
    from hil.sim.runner import run

    over = {"run": {"duration": 20.0}, "fault": [
        {"t": 8.0, "kind": "sensor", "sensor": "dvl", "duration": 3.0}]}
    a, b = run(load_scenario("figure8", over)), run(load_scenario("figure8", over))
    clean = run(load_scenario("figure8", {"run": {"duration": 20.0}}))
    assert a.summary["faults"] == [{"t": 8.0, "kind": "sensor", "node": "",
                                    "detail": "dvl lost for 3 s"}]
    assert a.summary["table1_rms_m"] == b.summary["table1_rms_m"]  # deterministic by seed
    assert a.summary["table1_rms_m"]["total"] > clean.summary["table1_rms_m"]["total"]
    ts = a.columns
    lost = [t for t, u in zip(ts["t"], ts["meas_u"]) if u != u]  # NaN: the DVL was out
    assert lost and min(lost) == pytest.approx(8.0) and max(lost) == pytest.approx(10.9)


def test_settle_holds_the_error_after_each_fault_ends_and_fails_with_its_evidence(tmp_path):
    """[expect] settle: the tracking error (the run's time series) under error_m from
    within_s after each fault's end, to the next fault or the end of the run."""
    from hil.campaign.expect import evaluate
    from hil.results.rundir import write_run
    from hil.sim.runner import run

    with pytest.raises(ScenarioError, match="settle must be a table"):
        load_scenario("figure8", {"expect": {"settle": {"error_m": 0.5}}})
    with pytest.raises(ScenarioError, match="settle"):
        load_scenario("figure8", {"expect": {"settle": {"error_m": -1.0, "within_s": 5.0}}})
    over = {"run": {"duration": 40.0}, "fault": [
        {"t": 10.0, "kind": "sensor", "sensor": "dvl", "duration": 10.0}]}

    def judged(settle, **more):
        scn = load_scenario("figure8", {**over, **more, "expect": {"settle": settle}})
        r = run(scn)
        d = tmp_path / f"r{len(list(tmp_path.iterdir()))}"
        d.mkdir()
        write_run(d, scn.raw, r.summary, r.columns)
        return next(c for c in evaluate(scn, d, r.summary) if c.name == "settle")

    ok = judged({"error_m": 0.5, "within_s": 10.0})
    assert ok.ok and ok.evidence.startswith("after 20 s: peak "), ok.evidence
    tight = judged({"error_m": 0.001, "within_s": 10.0})
    assert not tight.ok and "under 0.001 m from inf s" in tight.evidence, tight.evidence
    short = judged({"error_m": 0.5, "within_s": 30.0})  # 20 s left after the fault
    assert not short.ok and "less than 30 s to settle in" in short.evidence


def test_a_wrong_expectation_fails_with_its_evidence(tmp_path):
    f = tmp_path / "too-strict.toml"
    f.write_text('[run]\nname = "too-strict"\nmode = "sim"\n[expect]\ntotal_rms_max = 0.001\n')
    junit = tmp_path / "out.xml"
    r = subprocess.run([sys.executable, "-m", "hil", "test", str(f), "--junit", str(junit),
                        "--out", str(tmp_path / "runs")], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "FAIL  too-strict" in r.stdout and "at most 0.001 m" in r.stdout
    case = ET.parse(junit).getroot().find("testcase")
    failure = case.find("failure")
    assert case.get("name") == "too-strict" and failure is not None
    assert failure.get("message") == "total_rms_max"
    assert re.search(r"total RMS 0\.1\d{3} m, at most 0.001 m", failure.text), failure.text


def test_the_invariants_see_a_frame_past_the_limits_and_an_esc_past_its_hardware(tmp_path):
    from drivers.codec import FrameEncoder
    from hil.rig.recorder import McapRecorder
    from hil.scenario.actuation import device_config, driver_config

    scn = load_scenario("figure8")
    enc = FrameEncoder()
    ok, bad = enc.encode_esc_command(1500.0, True), enc.encode_esc_command(1600.0, True)
    line = "({:.6f}) can0 {:03X}#{} T\n"
    (tmp_path / "can.log").write_text(line.format(1.0, ok[0], ok[1].hex().upper()) +
                                      line.format(2.0, bad[0], bad[1].hex().upper()))
    c = _frames_within_limits(Evidence(tmp_path), driver_config(scn)[0])
    assert not c.ok and "ESC_Command 1600 rpm at 2.000" in c.evidence
    rec = McapRecorder(tmp_path / "run.mcap")
    for t, rpm in ((1, 300.0), (2, -120.0)):  # a forward-only ESC turning backwards
        rec.write_can(*enc.encode_esc_status(rpm, 1.0, 24.0, 25.0), int(t * 1e9))
    rec.close()
    c = _esc_within_hardware(Evidence(tmp_path), device_config(scn))
    assert not c.ok and "-120 rpm" in c.evidence and "[0, 1525]" in c.evidence


def _evidence(tmp_path, frames, statuses=(), messages=()):
    """A run directory with the driver's ``frames`` (t, (id, data)) in can.log and
    ``statuses`` (t, (id, data)) and ``messages`` (topic, t, msg) in run.mcap."""
    from hil.rig.recorder import McapRecorder

    line = "({:.6f}) can0 {:03X}#{} T\n"
    (tmp_path / "can.log").write_text("".join(line.format(t, f[0], f[1].hex().upper())
                                              for t, f in frames))
    rec = McapRecorder(tmp_path / "run.mcap")
    for t, (fid, data) in statuses:
        rec.write_can(fid, data, int(t * 1e9))
    for topic, t, m in messages:
        rec.write(f"hil/auv1/{topic}", topic.split("/")[1] if "/" in topic else topic, m,
                  int(t * 1e9))
    rec.close()
    return Evidence(tmp_path)


def test_the_new_invariants_fail_on_the_evidence_that_breaks_them(tmp_path):
    """Each of nothing_foreign_obeyed, recovered, ends_neutral and no_spurious_watchdog,
    fed a run that breaks it, fails and says where."""
    from drivers.codec import FrameEncoder
    from hil.scenario.actuation import driver_config
    from hil.scenario.faults import LIE_RPM

    enc = FrameEncoder()
    drv = driver_config(load_scenario("figure8"))[0]
    fly = [(0.1 * i, enc.encode_esc_command(1000.0, True)) for i in range(1, 40)]
    stop = [(4.0, enc.encode_esc_command(0.0, True))] + \
        [(4.0, enc.encode_fin_command(i, 0.0, True)) for i in (1, 2, 3, 4)]
    flood = [{"t": 1.0, "kind": "flood", "node": "", "detail": "x", "t_unix": 1.0}]
    # a run that ends turning: not neutral; one that ends at rest: neutral
    ev = _evidence(tmp_path, fly)
    c = _ends_neutral(ev, [], [])
    assert not c.ok and "ESC_Command 1000" in c.evidence
    (tmp_path / "b").mkdir()
    assert _ends_neutral(_evidence(tmp_path / "b", fly + stop), [], []).ok
    # the plant used a lie; the driver took a command no genuine controller sent
    (tmp_path / "c").mkdir()
    msgs = [("plant/nav", 0.1, {"k": 1}), ("controller/command", 0.15, {"k": 1}),
            ("driver/applied", 0.2, {"k": 1, "accepted": True}),
            ("driver/applied", 0.3, {"k": 2, "accepted": True}),
            ("driver/feedback", 0.25, {"n": LIE_RPM}),
            ("plant/truth", 0.1, {"t": 0.0, "act_n": 0.0}),
            ("plant/truth", 0.3, {"t": 0.1, "act_n": 999.0})]
    lie = [{"t": 0.1, "kind": "foreign_frames", "node": "", "t_unix": 0.2,
            "detail": "lie CAN frames at 50 Hz for 1 s"}]
    c = _nothing_foreign_obeyed(_evidence(tmp_path / "c", fly, messages=msgs), flood + lie,
                                300)
    assert not c.ok
    assert "1 commands the driver took answer no genuine controller command (first k = 2)" \
        in c.evidence
    assert "1 feedback messages report a lying ESC status" in c.evidence
    # the same value outside any lie's window is the ESC's own speed on a ramp: no lie
    sent = [{"t": 0.1, "kind": "foreign_frames", "detail": lie[0]["detail"],
             "t_unix": 5.0, "seconds": 1.0, "sent": 50, "planned": 50}]
    c2 = _nothing_foreign_obeyed(Evidence(tmp_path / "c"), flood + lie, 300, sent)
    assert "lying" not in c2.evidence
    # in lockstep a wall second is many steps: the window is in the rig's time when the
    # summary gives it — the lie's value 16 simulated seconds after the last lie (inside the
    # wall-clock window) is the ESC's own speed; 0.3 s into the lies it is a lie used
    in_rig = [{**sent[0], "t_unix": 0.2, "seconds": 0.4, "t_rig": 10.54, "t_rig_end": 12.0}]
    for d, t_rig, used in (("late", 28.4, False), ("during", 10.84, True)):
        (tmp_path / d).mkdir()
        ev = _evidence(tmp_path / d, fly, messages=[
            ("driver/feedback", 0.25, {"n": LIE_RPM, "t": t_rig})])
        c3 = _nothing_foreign_obeyed(ev, flood + lie, 300, in_rig)
        assert ("1 feedback messages report a lying ESC status" in c3.evidence) is used, \
            (t_rig, c3.evidence)
    assert "actuator states the plant used are no genuine feedback (first 999 rpm)" \
        in c.evidence
    # a forged step number passed on in a node's own messages
    (tmp_path / "d").mkdir()
    c = _nothing_foreign_obeyed(_evidence(tmp_path / "d", fly, messages=[
        ("controller/command", 0.2, {"k": 10**6 + 3})]), flood, 300)
    assert not c.ok and "controller/command (k = 1000003)" in c.evidence
    # a restart after which the thruster never spins up again (the run lasted long enough)
    (tmp_path / "e").mkdir()
    idle = [(0.1 * i, enc.encode_esc_command(0.0, True)) for i in range(1, 150)]
    c = _recovered(_evidence(tmp_path / "e", idle), drv, 0.1, [],
                   [{"node": "controller", "t_restart_unix": 2.0}])
    assert not c.ok and "controller restart at 2.00: no ESC command over 100 rpm" in c.evidence
    spin = [(2.0 + 0.1 * i, enc.encode_esc_command(800.0, True)) for i in range(100)]
    assert _recovered(_evidence(tmp_path / "e", spin), drv, 0.1, [],
                      [{"node": "controller", "t_restart_unix": 2.0}]).ok
    # a device's watchdog tripped while the driver was commanding, with no fault to excuse it
    (tmp_path / "f").mkdir()
    st = [(0.1 * i, enc.encode_esc_status(900.0, 1.0, 24.0, 25.0, watchdog=i == 20))
          for i in range(1, 40)]
    c = _no_spurious_watchdog(_evidence(tmp_path / "f", fly, statuses=st), [])
    assert not c.ok and "1 device statuses with the watchdog bit" in c.evidence
    assert _no_spurious_watchdog(Evidence(tmp_path / "f"), [
        {"node": "devices", "kind": "stop", "detail": ""}]).ok  # a fault that excuses it
    # the driver's heartbeat from 0 s, its first command at 2 s (a slow controller start):
    # the devices' watchdog until then is no trip, one after it is
    (tmp_path / "g").mkdir()
    beat = [(0.1 * i, enc.encode_heartbeat("active")) for i in range(40)]
    late = [(2.0 + 0.1 * i, enc.encode_esc_command(1000.0, True)) for i in range(20)]
    st = [(0.1 * i, enc.encode_esc_status(900.0, 1.0, 24.0, 25.0, watchdog=i < 25))
          for i in range(1, 40)]
    assert _no_spurious_watchdog(_evidence(tmp_path / "g", beat + late, statuses=st), []).ok
    st[33] = (3.4, enc.encode_esc_status(900.0, 1.0, 24.0, 25.0, watchdog=True))
    c = _no_spurious_watchdog(_evidence(tmp_path / "g", beat + late, statuses=st), [])
    assert not c.ok and "1 device statuses" in c.evidence


def test_a_fault_that_could_not_be_injected_fails_the_run(tmp_path):
    from drivers.codec import FrameEncoder

    scn = load_scenario("figure8", {"run": {"mode": "launch"}, "fault": [
        {"t": 1.0, "kind": "flood", "key": "plant/nav", "duration": 1.0}]})
    enc = FrameEncoder()
    _evidence(tmp_path, [(0.1, enc.encode_esc_command(0.0, True))])
    summary = {"faults": [], "fault_errors": ["flood at t = 1: flood: no genuine message on "
                                              "plant/nav in 2 s"], "steps": {"truth": 0}}
    c = {c.name: c for c in evaluate(scn, tmp_path, summary)}["faults_injected"]
    assert not c.ok and "no genuine message on plant/nav" in c.evidence
    c = {c.name: c for c in evaluate(scn, tmp_path, {**summary, "fault_errors": []})}
    assert c["faults_injected"].ok


def test_neutral_after_loss_takes_the_clock_and_a_return_into_account(tmp_path):
    """After a lost controller: in lockstep the bound is of simulated time; a node back
    before neutral is held to a ramp under way, and one back before the watchdog to nothing."""
    from drivers.codec import FrameEncoder
    from hil.campaign.expect import _neutral_after_loss
    from hil.scenario.actuation import device_config, driver_config

    scn = load_scenario("figure8")
    drv, dev = driver_config(scn)[0], device_config(scn)
    enc = FrameEncoder()
    kill = {"t": 1.0, "kind": "kill", "node": "controller", "detail": "", "t_unix": 1.0}

    def frames(rpms, t0=1.0, dt=0.1):
        out = []
        for i, n in enumerate(rpms):
            t = t0 + dt * i
            out += [(t, enc.encode_fin_command(j, 0.0, True)) for j in (1, 2, 3, 4)]
            out.append((t, enc.encode_esc_command(n, True)))
        return out

    slow_neutral = frames([1000.0 - 20.0 * i for i in range(50)] + [0.0])  # 0 rpm at 6 s
    # wall: 5 s to neutral is past the 4.55 s bound
    (tmp_path / "w").mkdir()
    c = _neutral_after_loss(_evidence(tmp_path / "w", slow_neutral), drv, dev, [kill], [])
    assert not c.ok and "neutral on the bus 5.00 s later (bound 4.55 s)" in c.evidence
    # lockstep, simulated time at a tenth of real time: 5 s of wall is 0.5 s simulated
    (tmp_path / "l").mkdir()
    truth = [("plant/truth", 0.5 + 0.1 * i, {"t": 0.5 + 0.01 * i}) for i in range(60)]
    c = _neutral_after_loss(_evidence(tmp_path / "l", slow_neutral, messages=truth), drv, dev,
                            [kill], [], lockstep=True)
    assert c.ok and "simulated time went on only" in c.evidence
    # back (continued) before neutral: the ramp must have been going down, not up
    stop = {**kill, "kind": "stop"}
    cont = {**kill, "kind": "cont", "t_unix": 3.0}
    (tmp_path / "r").mkdir()
    up = frames([1000.0, 900.0, 800.0, 700.0, 900.0, 1000.0, 1100.0, 1200.0] * 3)
    c = _neutral_after_loss(_evidence(tmp_path / "r", up), drv, dev, [stop, cont], [])
    assert not c.ok and "of them up (the ramp to neutral was not under way)" in c.evidence
    early = {**cont, "t_unix": 1.2}  # back before the 0.3 s watchdog
    c = _neutral_after_loss(Evidence(tmp_path / "r"), drv, dev, [stop, early], [])
    assert c.ok and "before the driver's watchdog" in c.evidence


@pytest.mark.slow
def test_a_flood_subscribes_before_the_run_never_during_it():
    """The injector's subscribers (a flood's source of genuine samples) are declared when it
    is made, before the nodes start, and none while faults fire: in the launcher's session a
    subscriber declared or undeclared mid-run, beside the recorder's wildcard one, loses a
    rig message now and then (docs/environment.md, the Zenoh traps). The flood forges and
    replays from the latest genuine sample, never from its own forgeries."""
    import threading
    import types

    from hil.rig.faults import FaultInjector
    from hil.scenario.faults import parse_faults
    from hil.transport.auth import Signer
    from hil.transport.messages import MESSAGES, encode

    declared: list[str] = []
    put: list[tuple[str, bytes, bytes | None]] = []
    callbacks: dict[str, object] = {}

    class _Session:
        def declare_subscriber(self, key, cb):
            declared.append(key)
            callbacks[key] = cb
            return types.SimpleNamespace(undeclare=lambda: declared.append("-" + key))

        def put(self, key, payload, attachment=None, congestion_control=None):
            put.append((key, payload, attachment))

    rig = load_scenario("figure8", {"rig": {"clock": "wall"}}).rig
    specs = parse_faults([{"t": 0.0, "kind": "flood", "key": "controller/command",
                           "duration": 0.1, "rate": 50.0},
                          {"t": 0.0, "kind": "flood", "key": "plant/nav", "duration": 0.1,
                           "rate": 50.0}])
    signer = Signer(bytes(range(32)))
    inj = FaultInjector(specs, _Session(), rig, lambda n: None, lambda: 0.0,
                        threading.Event(), signer=signer)
    cmd_key = f"hil/{rig.vehicle}/controller/command"
    assert sorted(declared) == sorted([cmd_key, f"hil/{rig.vehicle}/plant/nav"])
    vals = {f.name: 0.0 for f in MESSAGES["command"].fields}
    vals.update(k=7, status=0)
    genuine = encode("command", vals)

    def sample(payload, mac):
        return types.SimpleNamespace(payload=types.SimpleNamespace(to_bytes=lambda: payload),
                                     attachment=types.SimpleNamespace(to_bytes=lambda: mac))

    callbacks[cmd_key](sample(genuine, signer.sign(cmd_key, genuine)))
    callbacks[cmd_key](sample(b"forged", b"\x00" * 16))  # not the rig's: not a source
    inj._fire(specs[0])
    assert inj.errors == []
    assert len(declared) == 2  # nothing declared, nothing undeclared while it fired
    sent = [p for p in put if p[0] == cmd_key]
    assert len(sent) == 5 and (genuine, signer.sign(cmd_key, genuine)) in \
        [(p, a) for _, p, a in sent]  # the replays are the genuine sample, MAC and all


def test_parallel_runs_get_rigs_of_their_own_and_a_shared_bus_is_refused(tmp_path):
    """``hil test -j``: each slot's Zenoh ports, CAN group and bus port differ from every other
    slot's; a rig that cannot be copied (explicit Zenoh endpoints, a kernel bus) is a failed
    file saying to run it with -j 1, not a run that shares the other runs' bus."""
    from hil.campaign.runner import SLOT_PORTS, CampaignError, run_file, slot_overrides

    rig = load_scenario("figure8", {"rig": {"zenoh_port": 7450}}).rig
    overs = [slot_overrides(rig, k)["rig"] for k in range(3)]
    assert [o["zenoh_port"] for o in overs] == [7450, 7450 + SLOT_PORTS, 7450 + 2 * SLOT_PORTS]
    assert len({o["can"]["channel"] for o in overs}) == 3
    assert all(o["can"]["channel"].startswith("ff01:") for o in overs)
    assert len({o["can"]["port"] for o in overs}) == 3
    for over, says in (({"can": {"interface": "socketcan", "channel": "vcan0"}}, "socketcan"),
                       ({"zenoh": {"connect/endpoints": ["tcp/127.0.0.1:7450"]}},
                        "connect/endpoints"),
                       ({"zenoh_port": 65520}, "would listen on Zenoh port")):
        bad = load_scenario("figure8", {"rig": over}).rig
        with pytest.raises(CampaignError, match=says):
            slot_overrides(bad, 1)
    f = tmp_path / "on-vcan0.toml"
    f.write_text('[run]\nname = "on-vcan0"\nmode = "launch"\nduration = 5.0\n'
                 '[rig.can]\ninterface = "socketcan"\nchannel = "vcan0"\n')
    r = run_file(f, tmp_path / "runs", slot=1)
    assert not r.ok and "run it with -j 1" in r.error and not (tmp_path / "runs").exists()
    r = subprocess.run([sys.executable, "-m", "hil", "test", str(f), "-j", "0"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "-j/--jobs must be >= 1" in r.stderr


def test_hil_test_j2_runs_two_launches_at_once_each_on_its_own_rig(tmp_path):
    """``hil test -j 2`` on two launch files and a sim file: all pass, the two launches ran at
    the same time (their run directories' spans overlap) on rigs of their own (Zenoh ports and
    CAN groups differ in their scenario.toml), and the JUnit XML keeps the files' order."""
    import json
    import tomllib

    from hil.campaign.runner import SLOT_PORTS
    from hil.testing import reserve_ports

    files = [SHIPPED / n for n in ("driver-restarted.toml", "dvl-outage.toml",
                                   "figure8-sim.toml")]
    rig = isolated_rig(tmp_path.name)
    rig["zenoh_port"] = reserve_ports(SLOT_PORTS + 4)  # both slots' ports held for this test
    junit = tmp_path / "junit.xml"
    r = subprocess.run([sys.executable, "-m", "hil", "test", *map(str, files), "-j", "2",
                        "--junit", str(junit), "--out", str(tmp_path / "runs"),
                        *sum((["--set", s] for s in as_sets(rig)), [])],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "2 at a time" in r.stdout and "3 passed, 0 failed" in r.stdout
    names = [c.get("name") for c in ET.parse(junit).getroot().iter("testcase")]
    assert names == [f.stem for f in files]
    spans, rigs = [], []
    for name in ("driver-restarted", "dvl-outage"):
        d = tmp_path / "runs" / name
        spans.append(((d / "scenario.toml").stat().st_mtime,
                      (d / "summary.json").stat().st_mtime))
        raw = tomllib.loads((d / "scenario.toml").read_text())["rig"]
        rigs.append((raw["zenoh_port"], raw["can"]["channel"], raw["can"]["port"]))
        assert json.loads((d / "summary.json").read_text())["steps"]["command"] > 0
    (a0, a1), (b0, b1) = spans
    assert a0 < b1 and b0 < a1, spans  # at the same time
    assert len({x[0] for x in rigs}) == 2 and len({x[1] for x in rigs}) == 2, rigs
    assert {x[0] for x in rigs} == {rig["zenoh_port"], rig["zenoh_port"] + SLOT_PORTS}


def test_hil_test_runs_the_shipped_failsafe_scenarios_and_writes_valid_junit(tmp_path):
    """The failsafe cases of docs/architecture.md as scenario files, each with its faults and
    expectations; all pass, the JUnit XML parses; the same run directory judged against a
    wrong expectation fails with its evidence."""
    rig = isolated_rig(tmp_path.name)
    junit = tmp_path / "junit.xml"
    r = subprocess.run([sys.executable, "-m", "hil", "test", str(SHIPPED), "--junit",
                        str(junit), "--out", str(tmp_path / "runs"),
                        *sum((["--set", s] for s in as_sets(rig)), [])],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    suite = ET.parse(junit).getroot()
    names = sorted(c.get("name") for c in suite.iter("testcase"))
    assert names == sorted(p.stem for p in SHIPPED.glob("*.toml")) and len(names) >= 7
    assert suite.get("failures") == "0" and suite.get("errors") == "0"
    assert all(c.find("failure") is None for c in suite.iter("testcase"))
    out = {c.get("name"): c.find("system-out").text for c in suite.iter("testcase")}
    assert "ok failures_named: failed: ['controller']" in out["controller-killed"]
    assert "ok neutral_after_loss: controller lost at 5.0 s: neutral on the bus" in \
        out["controller-killed"]
    assert "every device on its safe output" in out["driver-stopped"]
    assert "ok bus_conflict: bus_conflict raised" in out["second-driver"]
    # the controller-killed run, judged as if nothing should have failed: it says what failed
    scn = load_scenario(SHIPPED / "controller-killed.toml")
    import json

    run_dir = tmp_path / "runs" / "controller-killed"
    summary = json.loads((run_dir / "summary.json").read_text())
    checks = {c.name: c for c in evaluate(replace(scn, expect=Expectations()), run_dir,
                                          summary)}
    assert not checks["failures_named"].ok
    assert "named ['controller'], expected none" in checks["failures_named"].evidence
    assert summary["faults"][0]["kind"] == "kill" and summary["faults"][0]["node"] == \
        "controller"
    from hil.rig.recorder import read_mcap

    rec = [m for topic, _, m in read_mcap(run_dir / "run.mcap") if topic.endswith(
        "launcher/fault")]
    assert [(m["kind"], m["node"], m["detail"]) for m in rec] == [
        ("kill", "controller", "SIGKILL controller")]
    stopped = [m["kind"] for topic, _, m in read_mcap(tmp_path / "runs" / "driver-stopped" /
                                                      "run.mcap")
               if topic.endswith("launcher/fault")]
    assert stopped == ["stop", "cont"]  # SIGCONT after its 3 s, recorded too
    for name in ("controller-killed", "plant-killed"):
        _upstream_loss_gives_a_monotone_ramp(tmp_path / "runs" / name)
    _second_driver_is_refused(tmp_path / "runs" / "second-driver")
    _garbage_is_refused(tmp_path / "runs" / "garbage-on-inputs")
    _floods_are_refused(tmp_path / "runs" / "forged-messages")
    _restart_resumes_tracking(tmp_path / "runs" / "controller-restarted")


def _can(run_dir, name, after):
    from hil.rig.recorder import read_mcap

    return sorted((t / 1e9 - after, m["signals"]) for topic, t, m in read_mcap(
        run_dir / "run.mcap") if topic == "/can" and m.get("name") == name and t / 1e9 >= after)


def _upstream_loss_gives_a_monotone_ramp(run_dir):
    """A killed controller or plant: the driver's heartbeat says neutral_watchdog within its
    0.3 s watchdog + a period (+0.3 s for this VM's stalls), and neutral ramps the thruster
    down, never up."""
    import json

    s = json.loads((run_dir / "summary.json").read_text())
    (kill,) = s["faults"]
    assert s["failed_nodes"] == [kill["node"]]
    assert s["nodes"][kill["node"]]["failed"] in ("killed by signal 9", "liveliness lost")
    hb = [dt for dt, sig in _can(run_dir, "Driver_Heartbeat", kill["t_unix"])
          if sig["State"] == 2]
    assert hb and hb[0] <= 0.3 + 0.1 + 0.3, (run_dir.name, hb[:3])
    rpm = [sig["RPM_Setpoint"] for _, sig in _can(run_dir, "ESC_Command",
                                                  kill["t_unix"] + hb[0] + 0.2)]
    assert rpm and all(b <= a + 1e-6 for a, b in zip(rpm, rpm[1:])), run_dir.name


def _second_driver_is_refused(run_dir):
    """A second master on the ESC's command id (-1,798 / 1,990 rpm): the driver refuses the
    controller from then on and ends at rest; the forward-only ESC clamps what it was sent."""
    import json

    s = json.loads((run_dir / "summary.json").read_text())
    assert s["bus_conflict"]["frames"] >= 1 and s["bus_conflict"]["policy"] == "neutral"
    drv, dev = s["node_counters"]["driver"], s["node_counters"]["devices"]
    assert drv["rejected.bus_conflict"] >= 40  # the rest of the run's commands
    assert dev["rx.esc.clamped_direction"] >= 1 and dev["rx.esc.clamped_speed"] >= 1
    assert "BUS CONFLICT" in (run_dir / "driver.log").read_text()
    cmds = _can(run_dir, "ESC_Command", s["faults"][0]["t_unix"] + 2.0)
    assert cmds and cmds[-1][1]["RPM_Setpoint"] == 0.0  # it ended at rest


# who subscribes to each input a garbage or flood fault feeds (in lockstep: the clock too)
_CONSUMERS = {"controller/command": ("driver",), "plant/nav": ("controller",),
              "driver/applied": ("controller",), "driver/feedback": ("plant", "controller"),
              "plant/clock": ("driver", "devices")}


def _garbage_is_refused(run_dir):
    """Junk on every subscribed input, each fault's every sample: refused by the node it was
    aimed at before decoding (never an rx error, never a NaN in the driver's core)."""
    import json

    s = json.loads((run_dir / "summary.json").read_text())
    sent = {f["key"]: f["sent"] for f in s["fault_sent"]}
    assert sorted(sent) == sorted(_CONSUMERS) and all(n == 50 for n in sent.values()), sent
    counters = s["node_counters"]
    for key, nodes in _CONSUMERS.items():
        for node in nodes:
            assert counters[node][f"auth.rejected.{key}"] >= sent[key], (key, node)
            assert counters[node].get(f"rx_errors.{key}", 0) == 0, (key, node)
    assert counters["driver"].get("rejected.nonfinite", 0) == 0
    assert s["foreign_samples"]  # the recorder kept what it could decode apart


def _floods_are_refused(run_dir):
    """Forgeries and replays on the command, the feedback and the nav: all refused by every
    consumer, both reasons reported (up to each node's 20 reports a second: the rest are
    counted as auth.unreported); the recorder counted them apart."""
    import json

    from hil.rig.recorder import read_mcap

    s = json.loads((run_dir / "summary.json").read_text())
    assert [f["sent"] == f["planned"] > 0 for f in s["fault_sent"]] == [True] * 3
    why: dict = {}
    for topic, _, m in read_mcap(run_dir / "run.mcap"):
        if topic.startswith("hil/") and topic.endswith("/rejected"):
            why.setdefault(m["topic"], set()).add(m["reason"])
    for f in s["fault_sent"]:
        key = f["key"]
        for node in _CONSUMERS[key]:
            c = s["node_counters"][node]
            assert c[f"auth.rejected.{key}"] >= f["sent"], (key, node)
            assert key in why or c["auth.unreported"] > 0, (key, node, why)
        assert s["foreign_samples"][key] >= f["sent"] // 2, key
    assert all({"bad_mac", "replayed"} <= reasons for reasons in why.values()), why
    assert why.keys() >= {"controller/command", "driver/feedback"}, why


def _restart_resumes_tracking(run_dir):
    """[rig.restart] controller = "on-failure": started again within 2 s of its SIGKILL,
    its memory from the measured actuators, tracking back (total error under 0.5 m from 20 s
    after its first step), the run to its end."""
    import json

    import numpy as np

    from hil.results.rundir import read_timeseries

    s = json.loads((run_dir / "summary.json").read_text())
    (r,), (kill,) = s["restarts"], s["faults"]
    assert r["node"] == "controller" and r["n"] == 1 and r["pid"] != r["old_pid"]
    assert r["standby"]  # the launcher's standby process took over: no cold start
    assert r["t_restart_unix"] - kill["t_unix"] <= 2.0
    assert s["node_counters"]["controller"]["joined_mid_run"] == 1
    t_join = s["node_stats"]["controller"]["joined_at_k"] * 0.1
    assert kill["t"] < t_join < kill["t"] + 3.0
    assert s["steps"]["truth"] == 351  # 35 s: the run to its end
    ts = read_timeseries(run_dir)
    err = np.sqrt(ts["ex"] ** 2 + ts["ey"] ** 2 + ts["ez"] ** 2)
    t, peak = ts["t"], int(np.nanargmax(np.where(ts["t"] > kill["t"], err, -1.0)))
    # back on track: the first 2 s (20 steps) after the error's peak all under 0.5 m
    back = next((t[j] for j in range(peak, len(t) - 20) if np.all(err[j:j + 20] < 0.5)), None)
    print(f"restart: new process {r['t_restart_unix'] - kill['t_unix']:.2f} s after the "
          f"kill at {kill['t']:.1f} s, first step t = {t_join:.1f} s, error peak "
          f"{err[peak]:.2f} m at t = {t[peak]:.1f} s, under 0.5 m from t = {back} s")
    assert back is not None and back <= t_join + 20.0  # tracking resumed within 20 s


def test_a_chaos_campaign_is_drawn_from_its_seed_alone():
    from hil.campaign.chaos import draw
    from hil.scenario.faults import FAULT_KINDS, parse_faults

    a = [draw(1, i, FAULT_KINDS, 30.0, "mixed") for i in range(40)]
    assert a == [draw(1, i, FAULT_KINDS, 30.0, "mixed") for i in range(40)]  # reproducible
    assert a != [draw(2, i, FAULT_KINDS, 30.0, "mixed") for i in range(40)]
    assert {d["fault"]["kind"] for d in a} == set(FAULT_KINDS)  # every kind comes up
    assert [d["clock"] for d in a[:4]] == ["wall", "lockstep", "wall", "lockstep"]
    assert all(3.0 <= d["fault"]["t"] <= 24.0 for d in a)  # flying, and recorded after it
    parse_faults([d["fault"] for d in a])  # every drawn fault is a valid [[fault]]
    only = [draw(5, i, ("kill",), 20.0, "wall")["fault"] for i in range(10)]
    assert {f["kind"] for f in only} == {"kill"} and len({f["node"] for f in only}) > 1


def test_chaos_refuses_bad_arguments(tmp_path):
    from hil.campaign.chaos import chaos

    for kw, why in (({"runs": 0}, "--runs"), ({"kinds": ("meteor",)}, "--faults"),
                    ({"clock": "sundial"}, "--clock"), ({"duration": 5.0}, "--duration")):
        args = {"runs": 1, "kinds": ("kill",), "clock": "wall", "duration": 20.0, **kw}
        with pytest.raises(ValueError, match=why):
            chaos("figure8", args["runs"], 1, tmp_path, args["kinds"], args["clock"],
                  args["duration"])


@pytest.mark.slow
def test_hil_chaos_runs_drawn_faults_and_each_run_reproduces_from_its_scenario(tmp_path):
    import json

    rig = isolated_rig(tmp_path.name)
    sets = sum((["--set", s] for s in as_sets(rig)), [])
    r = subprocess.run([sys.executable, "-m", "hil", "chaos", "figure8", "--runs", "3",
                        "--seed", "1", "--clock", "lockstep", "--duration", "15",
                        "--faults", "kill,foreign_frames", "--out", str(tmp_path / "c"), *sets],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    rep = json.loads((tmp_path / "c" / "chaos.json").read_text())
    assert rep["runs"] == 3 and rep["broken_runs"] == 0 and rep["seed"] == 1
    from hil.campaign.chaos import draw

    for row in rep["results"]:  # what ran is what the seed draws
        assert row["fault"] == draw(1, row["i"], ("kill", "foreign_frames"), 15.0,
                                    "lockstep")["fault"] and row["ok"]
    kinds = {row["fault"]["kind"] for row in rep["results"]}
    assert kinds == {"kill", "foreign_frames"}, rep["results"]
    first = rep["results"][0]
    scn = load_scenario(first["scenario_file"])  # the run's own file has its fault
    assert [f.as_dict() for f in scn.faults] == [first["fault"]]
    assert scn.expect.failures == "faulted"
    again = subprocess.run([sys.executable, "-m", "hil", "test", first["scenario_file"],
                            "--out", str(tmp_path / "again")], capture_output=True,
                           text=True, timeout=300)
    assert again.returncode == 0, again.stdout + again.stderr
