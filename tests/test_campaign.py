"""Fault campaigns: [[fault]] and [expect] in scenario files, hil test and its JUnit XML."""

from __future__ import annotations

import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from dataclasses import replace
from pathlib import Path

import pytest

from hil.campaign.expect import _esc_within_hardware, _frames_within_limits, evaluate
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
    c = _frames_within_limits(tmp_path, driver_config(scn)[0])
    assert not c.ok and "ESC_Command 1600 rpm at 2.000" in c.evidence
    rec = McapRecorder(tmp_path / "run.mcap")
    for t, rpm in ((1, 300.0), (2, -120.0)):  # a forward-only ESC turning backwards
        rec.write_can(*enc.encode_esc_status(rpm, 1.0, 24.0, 25.0), int(t * 1e9))
    rec.close()
    c = _esc_within_hardware(tmp_path, device_config(scn))
    assert not c.ok and "-120 rpm" in c.evidence and "[0, 1525]" in c.evidence


@pytest.mark.slow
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
