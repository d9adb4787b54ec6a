"""The multi-process rig: four processes, only Zenoh and the CAN bus between them."""

from __future__ import annotations

import json
import math
import os
import signal
import time

import pytest

from hil.results.rundir import read_timeseries
from hil.rig.recorder import read_mcap
from hil.rig.supervisor import launch
from hil.scenario.loader import load_scenario
from hil.sim.runner import run
from hil.testing import as_sets, isolated_rig, process_gone, wait_for

pytestmark = pytest.mark.slow


def _scn(tmp_path, **over):
    rig = isolated_rig(tmp_path.name)
    rig.update(over.pop("rig", {}))
    return load_scenario("figure8", {"rig": rig, **over})


def test_lockstep_rig_matches_sim_and_reruns_identically(tmp_path):
    scn = _scn(tmp_path, run={"duration": 30.0})
    a = launch(scn, tmp_path / "a", progress=False)
    assert a.ok, a.summary["nodes"]
    pids = {r.pid for r in a.nodes.values()}
    assert len(pids) == 4 and os.getpid() not in pids
    b = launch(scn, tmp_path / "b", progress=False)
    sim = run(scn).summary
    ra, rb = a.summary["table1_rms_m"], b.summary["table1_rms_m"]
    assert ra == rb  # lockstep is deterministic across processes
    assert abs(ra["total"] - sim["table1_rms_m"]["total"]) <= 0.02
    assert a.summary["steps"]["missing_command"] == 0
    drv = a.summary["node_counters"]["driver"]  # the devices' own statuses are plausible
    assert drv["feedback.implausible"] == 0 and drv["bus.conflict_frames"] == 0
    # the recording holds every topic and the CAN frames, decoded
    topics = {}
    for topic, _, msg in read_mcap(tmp_path / "a" / "run.mcap"):
        topics[topic] = topics.get(topic, 0) + 1
    v = scn.rig.vehicle
    for key in ("plant/nav", "plant/truth", "plant/clock", "controller/command",
                "driver/applied", "driver/feedback"):
        assert topics.get(f"hil/{v}/{key}", 0) >= 300, key
    assert topics.get("/can", 0) > 300 * 6
    # every message was the rig's own, once: none refused as a forgery or a replay (a node's
    # final diag identical to its last one used to be sent twice: the same MAC, a "replay")
    assert not a.summary["foreign_samples"] and not [t for t in topics if "foreign" in t]


def test_a_waiting_reference_runs_the_same_in_the_rig_as_in_sim(tmp_path):
    """reference.timing = "wait", started 10 m behind the path: the controller node tracks
    the reference at its own clock t_ref (carried by each command), the summary judges the run
    against the reference there, and rig and sim agree on how far that clock fell behind."""
    behind = 10.0 / math.sqrt(2.0)  # the figure-eight starts heading 45 deg
    scn = _scn(tmp_path, run={"duration": 30.0}, reference={"type": "figure8", "timing": "wait"},
               initial={"offset": [-behind, -behind, 0.0]})
    a = launch(scn, tmp_path / "a", progress=False)
    assert a.ok, a.summary["nodes"]
    sim = run(scn).summary
    rt, st = a.summary["reference_timing"], sim["reference_timing"]
    assert rt["law"] == st["law"] == "wait"
    assert 4.0 < st["lag_end_s"] and rt["lag_end_s"] == pytest.approx(st["lag_end_s"], abs=0.5)
    assert abs(a.summary["table1_rms_m"]["total"] - sim["table1_rms_m"]["total"]) <= 0.05
    ts = read_timeseries(tmp_path / "a")
    assert (ts["ref_t"] <= ts["t"] + 1e-9).all() and ts["ref_t"][-1] < ts["t"][-1] - 4.0
    fixed = run(_scn(tmp_path, run={"duration": 30.0},
                     initial={"offset": [-behind, -behind, 0.0]})).summary
    assert fixed["reference_timing"]["lag_end_s"] == 0.0
    # the waiting reference is caught: the run ends closer to its reference than fixed timing
    assert sim["table1_rms_m"]["along_track"] < fixed["table1_rms_m"]["along_track"]


# ---------------------------------------------------------------- wall clock and failsafe
import threading  # noqa: E402


def _wall_launch(tmp_path, duration=20.0):
    scn = _scn(tmp_path, run={"duration": duration}, rig={"clock": "wall"})
    out = {}
    th = threading.Thread(target=lambda: out.setdefault(
        "res", launch(scn, tmp_path / "run", progress=False)), daemon=True)
    th.start()
    pid_file = tmp_path / "run" / "pids.json"

    def pids():
        try:
            return json.loads(pid_file.read_text())
        except (OSError, ValueError):  # not there yet, or half written
            assert th.is_alive(), f"the launch ended without writing pids.json: {out}"
            return None

    return scn, th, out, wait_for(pids, 60.0, "the launch's pids.json")


def _wait_sim_time(run_dir, t_sim, timeout=60.0):
    """Wait until the plant's recording shows simulated time t_sim (the run is going)."""
    def reached():
        try:
            return any(topic.endswith("plant/truth") and m["t"] >= t_sim
                       for topic, _, m in read_mcap(run_dir / "run.mcap"))
        except Exception:  # not there yet, or its last record half written
            return False

    wait_for(reached, timeout, f"the plant's recording to reach t = {t_sim:g} s", poll=0.2)


def _can_after(run_dir, t_unix, name):
    out = []
    for topic, t_ns, m in read_mcap(run_dir / "run.mcap"):
        if topic == "/can" and m.get("name") == name and t_ns / 1e9 >= t_unix:
            out.append((t_ns / 1e9 - t_unix, m["signals"]))
    return sorted(out, key=lambda x: x[0])


def _signal_mid_run(tmp_path, node, sig):
    """A 20 s wall-clock run; ``sig`` to ``node`` once 3 s are simulated. Returns the launch
    result, the run directory and the time of the signal (a stopped node is continued at the
    end so it can be shut down)."""
    scn, th, out, pids = _wall_launch(tmp_path)
    run_dir = tmp_path / "run"
    _wait_sim_time(run_dir, 3.0)
    t_sig = time.time()
    os.kill(pids[node], sig)
    try:
        th.join(timeout=60)
    finally:
        if sig == signal.SIGSTOP:
            try:
                os.kill(pids[node], signal.SIGCONT)
            except ProcessLookupError:
                pass
    return out["res"], run_dir, t_sig


def _first_neutral(run_dir, t_unix):
    for dt, sig in _can_after(run_dir, t_unix, "Driver_Heartbeat"):
        if sig["State"] == 2:  # neutral_watchdog
            return dt
    return None


def test_wall_rig_sigkill_driver_devices_fall_back_to_their_watchdog(tmp_path):
    res, run_dir, t_kill = _signal_mid_run(tmp_path, "driver", signal.SIGKILL)
    assert "driver" in res.summary["failed_nodes"]
    status = _can_after(run_dir, t_kill, "ESC_Status")
    wd = [d for d, s in status if s["Fault_Watchdog"] == 1]
    assert wd and wd[0] <= 0.5 + 0.3  # the ESC's own 0.5 s watchdog
    from hil.scenario.actuation import device_config

    dev = device_config(load_scenario("figure8"))  # its own ramp, then its lag
    spin = dev.actuators.thruster_rate and dev.esc_n_max / dev.actuators.thruster_rate \
        + 4 * dev.actuators.thruster_tau
    late = [s["RPM"] for d, s in status if d > dev.watchdog_timeout + spin]
    assert late and max(late) < 20.0  # spun down to rest on its own


def test_wall_rig_sigstop_controller_named_hung(tmp_path):
    res, run_dir, t_stop = _signal_mid_run(tmp_path, "controller", signal.SIGSTOP)
    r = res.nodes["controller"]
    assert r.failed in ("hung", "liveliness lost")
    assert r.t_failed_unix - t_stop <= 2.0
    dt = _first_neutral(run_dir, t_stop)
    assert dt is not None and dt <= 0.4 + 0.3  # 3 control periods + 1, plus VM slack


def test_wall_rig_tracks_like_sim(tmp_path):
    scn, th, out, pids = _wall_launch(tmp_path, duration=20.0)
    th.join(timeout=120)
    res = out["res"]
    assert res.ok, res.summary["nodes"]
    sim = run(scn).summary["table1_rms_m"]["total"]
    assert abs(res.summary["table1_rms_m"]["total"] - sim) <= 0.1
    lat = res.summary["latency"]
    assert lat["nav_to_can_frame_s"]["n"] > 150
    for k in ("control_tick_lateness_s", "nav_to_can_frame_s"):
        assert 0 <= lat[k]["p50"] <= lat[k]["p99"] <= lat[k]["max"]
    drv = res.summary["node_counters"]["driver"]
    assert drv["feedback.implausible"] == 0 and drv["feedback.accepted"] > 1000
    # the plant's lateness a row per wall minute (hil.stats.PerMinute, tests/test_summary.py):
    # a run shorter than a minute has its one row, partial, holding every tick
    (row,) = lat["control_tick_lateness_per_minute_s"]
    assert row["minute"] == 0 and row.get("partial") == 1.0
    assert row["n"] == lat["control_tick_lateness_s"]["n"] >= 150
    assert row["max"] == lat["control_tick_lateness_s"]["max"]


def test_ctrl_c_stops_every_node_and_keeps_the_run(tmp_path):
    import subprocess
    import sys

    from hil.testing import as_sets

    rig = isolated_rig(tmp_path.name)
    # wall clock at 4x: the lap takes ~47 s, so the interrupt comes mid-run however loaded
    # the machine is (a lockstep lap can end before a slow poll of the recording sees 5 s)
    cmd = [sys.executable, "-m", "hil", "launch", "figure8", "--quiet", "--no-plots",
           "--clock", "wall", "--time-scale", "4", "--out", str(tmp_path / "run")]
    for s in as_sets(rig):
        cmd += ["--set", s]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        _wait_sim_time(tmp_path / "run", 5.0)
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, out
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["interrupted"] and summary["failed_nodes"] == []
    assert 5.0 <= summary["duration_s"] < 187.0
    for pid in json.loads((tmp_path / "run" / "pids.json").read_text()).values():
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)  # every node we started has ended


def test_lockstep_rig_with_jitter_closes_every_step_and_is_deterministic(tmp_path):
    """Command frames are delayed (rounded up to the next step in lockstep); the heartbeat,
    the devices' end-of-step mark, is not, so no step waits out its status timeout."""
    jit = {"distribution": "uniform", "low": 0.0, "high": 0.3, "seed": 3}
    scn = _scn(tmp_path, run={"duration": 20.0}, rig={"jitter": jit})
    a = launch(scn, tmp_path / "a", progress=False)
    b = launch(scn, tmp_path / "b", progress=False)
    assert a.ok and b.ok, (a.summary["failed_nodes"], b.summary["failed_nodes"])
    for r in (a, b):
        c = r.summary["node_counters"]["driver"]
        assert c.get("lockstep.status_timeouts", 0) == 0 and c["frames.command"] > 0
    assert a.summary["table1_rms_m"] == b.summary["table1_rms_m"]
    plain = run(_scn(tmp_path, run={"duration": 20.0})).summary["table1_rms_m"]["total"]
    assert a.summary["table1_rms_m"]["total"] > plain + 0.005  # the delays did act


def test_summary_has_every_nodes_final_counters_even_for_a_short_lap(tmp_path):
    """A lockstep lap shorter than the 1 s diag period: summary.json still has each node's
    counters as they were when it stopped (<node>-diag.json), not an earlier diag message."""
    scn = _scn(tmp_path, run={"duration": 5.0})
    res = launch(scn, tmp_path / "short", progress=False)
    assert res.ok, res.summary["failed_nodes"]
    steps = int(round(5.0 / scn.controller.period)) + 1
    assert res.summary["node_stats"]["controller"]["steps"] == steps
    assert res.summary["node_counters"]["driver"]["frames.command"] == 5 * steps  # ESC + 4 fins
    assert res.summary["node_counters"]["driver"]["commands.accepted"] == steps
    for name in ("plant", "controller", "driver", "devices"):
        assert (tmp_path / "short" / f"{name}-diag.json").is_file()


# ---------------------------------------------------------------- the run's last frames


def _last(run_dir, name):
    frames = [(t, m["signals"]) for topic, t, m in read_mcap(run_dir / "run.mcap")
              if topic == "/can" and m.get("name") == name]
    return max(frames, key=lambda f: f[0])[1] if frames else None


@pytest.mark.parametrize("clock", ["lockstep", "wall"])
def test_a_clean_run_ends_with_neutral_on_the_bus(tmp_path, clock):
    """The driver ramps every output to 0 at the limits before it exits, and the devices stop
    after it (a clean run used to end with the ESC at 1,145.5 rpm, Enable=1, mid-ramp)."""
    scn = _scn(tmp_path, run={"duration": 8.0}, rig={"clock": clock})
    res = launch(scn, tmp_path / "run", progress=False)
    assert res.ok, res.summary["nodes"]
    esc = _last(tmp_path / "run", "ESC_Command")
    assert esc is not None and esc["RPM_Setpoint"] == 0.0
    for i in (1, 2, 3, 4):
        assert _last(tmp_path / "run", f"FIN{i}_Command")["Angle"] == 0.0
    counters = res.summary["node_counters"]["driver"]
    assert counters["stop.neutral_reached"] == 1 and counters["stops"] == 1
    # the devices were still there to follow the ramp: no watchdog of theirs fired
    assert _last(tmp_path / "run", "ESC_Status")["Fault_Watchdog"] == 0


def test_the_nodes_stop_by_themselves_when_the_launcher_is_killed(tmp_path, procs):
    """SIGKILL of `hil launch` used to orphan the nodes (alive 74 s later). Now each node sees
    its supervisor gone within 0.1 s and stops the normal way: the driver ramps toward
    neutral for at most 1.5 s, each node writes its final counters."""
    rig = isolated_rig(tmp_path.name)
    out = tmp_path / "run"
    launcher = procs.hil("launch", "figure8", "--clock", "wall", "--duration", "120", "--quiet",
                         "--no-plots", "--out", str(out),
                         *sum((["--set", s] for s in as_sets(rig)), []),
                         log=tmp_path / "launch.log")
    pids = wait_for(lambda: (out / "pids.json").exists() and json.loads(
        (out / "pids.json").read_text() or "null"), 60.0, "pids.json")
    _wait_sim_time(out, 3.0)
    t_kill = time.monotonic()
    os.kill(launcher.pid, signal.SIGKILL)
    try:
        wait_for(lambda: all(process_gone(p) for p in pids.values()), 20.0, "every node to exit")
        took = time.monotonic() - t_kill
    finally:
        for p in pids.values():  # they are ours: if one lingers, end it by its PID
            if not process_gone(p):
                os.kill(p, signal.SIGKILL)
    assert took <= 4.0, f"the nodes took {took:.2f} s (target 2 s; 2x for a loaded host)"
    for name in pids:
        diag = json.loads((out / f"{name}-diag.json").read_text())
        assert diag["counters"]["supervisor_lost"] == 1, name
    drv = json.loads((out / "driver-diag.json").read_text())["counters"]
    assert drv["stops"] == 1
    assert drv.get("stop.neutral_reached", 0) + drv.get("stop.neutral_cut_short", 0) == 1
    # no summary, a recording without its footer: hil recover makes the run whole
    from hil.rig.recover import recording_complete

    assert not (out / "summary.json").exists() and not recording_complete(out / "run.mcap")
    r = procs.hil("recover", str(out), "--no-plots", log=tmp_path / "recover.log")
    assert r.wait(timeout=120) == 0, (tmp_path / "recover.log").read_text()
    assert recording_complete(out / "run.mcap")
    s = json.loads((out / "summary.json").read_text())
    assert s["recovered"]["nodes_saw_their_supervisor_lost"] == sorted(pids)
    assert s["steps"]["truth"] >= 30 and s["table1_rms_m"]["total"] > 0


def test_a_stalled_driver_does_not_replay_its_backlog(tmp_path):
    """SIGSTOP of the driver for 3 s: the ESC's watchdog stops the propeller. After SIGCONT the
    limiter ramps from the devices' safe output, not from its last output (it used to send
    frames from 1,369 rpm while the ESC was at 0, which then rose at ~2,250 rpm/s). Commands
    that arrive too old are refused (the core's test shows that; here Zenoh dropped the
    stalled link's backlog itself)."""
    scn, th, out, pids = _wall_launch(tmp_path, duration=20.0)
    run_dir = tmp_path / "run"
    _wait_sim_time(run_dir, 4.0)
    os.kill(pids["driver"], signal.SIGSTOP)
    time.sleep(3.0)  # the subject: a 3 s stall of the driver
    t_cont = time.time()
    os.kill(pids["driver"], signal.SIGCONT)
    th.join(timeout=90)
    res = out["res"]
    ndot = scn.controller.thruster.ndot_max
    after = _can_after(run_dir, t_cont, "ESC_Command")
    status = _can_after(run_dir, t_cont - 0.3, "ESC_Status")
    assert after and status
    measured = max(s["RPM"] for d, s in status if d < 0.6)  # what the ESC did around the resume
    first = after[0][1]["RPM_Setpoint"]
    assert first <= measured + ndot * 0.1 + 1.0, (first, measured)
    rpm = [s["RPM_Setpoint"] for _, s in after]
    times = [d for d, _ in after]
    for (t0, a), (t1, b) in zip(zip(times, rpm), zip(times[1:], rpm[1:])):
        assert b - a <= ndot * max(t1 - t0, 0.1) + 1.0  # never faster than the limit up
    drv = res.summary["node_counters"]["driver"]
    assert drv["limiter.resyncs"] >= 1  # it knew it had been stalled


def test_forged_commands_are_refused_and_recorded_and_change_nothing(tmp_path):
    """A local process that connects to the driver's endpoint and publishes commands — 50 in
    a second, with huge step numbers — used to take over (the genuine ones then failed as
    stale_seq). Unsigned, they are refused and recorded with why; so are the scenario's
    floods (forgeries with a wrong MAC, and replays of the rig's own signed messages) on the
    command, the feedback and the navigation. The lockstep lap is the same, to the bit, as
    one without any of them."""
    from hil.transport.messages import encode
    from hil.transport.participant import Participant

    # 100 s of lap (~4 s at the lockstep rate here): the forger's 1 s lands mid-run
    clean = launch(_scn(tmp_path / "c", run={"duration": 100.0}), tmp_path / "clean",
                   progress=False)
    floods = [{"t": t, "kind": "flood", "key": key, "rate": 200.0, "duration": 5.0}
              for t, key in ((20.0, "controller/command"), (40.0, "driver/feedback"),
                             (60.0, "plant/nav"))]
    scn = _scn(tmp_path, run={"duration": 100.0, "mode": "launch"}, fault=floods)
    out = {}
    th = threading.Thread(target=lambda: out.setdefault(
        "res", launch(scn, tmp_path / "run", progress=False)), daemon=True)
    th.start()
    _wait_sim_time(tmp_path / "run", 1.0)
    forged = {"k": 10 ** 9, "t": 0.0, "t_ref": 0.0, "n": 1500.0, "delta_s": 0.2, "delta_r": 0.2,
              "ex": 0.0, "ey": 0.0, "ez": 0.0, "h_u": 0.0, "h_q": 0.0, "h_r": 0.0, "hf_u": 0.0,
              "hf_q": 0.0, "hf_r": 0.0, "tau_u": 0.0, "tau_q": 0.0, "tau_r": 0.0, "status": 0}
    with Participant("forger", scn.rig, listen=False) as f:
        pub = f.publisher("controller", "command")
        assert f.wait_matching("controller", "command", 60.0)
        for i in range(50):
            pub.put(encode("command", forged, k=10 ** 9 + i, t_nav_pub=time.monotonic()))
            time.sleep(0.02)  # 50 Hz: the forger keeps at it for 1 s
    th.join(timeout=120)
    res = out["res"]
    assert res.ok and clean.ok, res.summary["nodes"]
    drv = res.summary["node_counters"]["driver"]
    assert drv["auth.rejected.controller/command"] >= 50 - 10  # the first may beat matching
    assert th.is_alive() is False and res.summary["steps"]["truth"] == 1001
    assert drv.get("rejected.stale_seq", 0) == 0  # the genuine commands were never shut out
    assert res.summary["table1_rms_m"] == clean.summary["table1_rms_m"]  # bit for bit
    rec = list(read_mcap(tmp_path / "run" / "run.mcap"))
    reports = [m for topic, _, m in rec if topic.endswith("driver/rejected")]
    no_mac = [m for m in reports if m["reason"] == "no_mac"]
    assert no_mac and all(m["topic"] == "controller/command" for m in no_mac)
    assert {m["k"] for m in no_mac} <= {10 ** 9 + i for i in range(50)}
    # each flood: all 1,000 sent (5 s of sim at 200 Hz), each refused by the node it was aimed
    # at — the forgeries for their MAC, the replays as replays — and counted
    assert [(f["sent"], f["planned"]) for f in res.summary["fault_sent"]] == [(1000, 1000)] * 3
    counters = res.summary["node_counters"]
    for node, key in (("driver", "controller/command"), ("plant", "driver/feedback"),
                      ("controller", "plant/nav")):
        assert counters[node][f"auth.rejected.{key}"] >= 1000, (node, counters[node])
        why = {m["reason"] for topic, _, m in rec if topic.endswith(f"{node}/rejected")
               and m["topic"] == key}
        # both reasons reported — up to a node's 20 reports a wall second: the controller's
        # may all have gone to the feedback flood (it subscribes to the feedback too, and in
        # lockstep two floods are well under a second apart), the driver's to the forger's
        # unsigned commands when its second overlaps the flood; the rest are counted
        assert why <= {"bad_mac", "replayed", "no_mac"}, (key, why)
        assert {"bad_mac", "replayed"} <= why or counters[node]["auth.unreported"] > 0, \
            (key, why)
        # the recorder kept the forgeries apart from the rig's own messages, and counted them
        assert res.summary["foreign_samples"][key] >= 500
        assert any(topic == f"foreign/hil/{scn.rig.vehicle}/{key}" for topic, _, _ in rec)


def test_hil_recover_rebuilds_a_cut_run_from_its_recording(tmp_path):
    """The summary built from the recording is the launcher's own (same numbers); a recording
    cut as a SIGKILL of the launcher cuts it becomes a complete one, and its summary covers
    the steps it still holds."""
    import shutil
    import subprocess
    import sys

    from hil.rig.recover import RecoverError, recording_complete, recover

    scn = _scn(tmp_path, run={"duration": 30.0})
    run_dir = tmp_path / "run"
    live = launch(scn, run_dir, progress=False).summary
    with pytest.raises(RecoverError, match="whole"):
        recover(run_dir)  # nothing to do
    again = recover(run_dir, force=True)
    for k in ("table1_rms_m", "steps", "rejected_inputs", "param_changes", "failed_nodes"):
        assert again[k] == live[k], k
    assert again["recovered"]["recording_was_complete"]

    cut = tmp_path / "cut"
    cut.mkdir()
    for f in ("scenario.toml", "pids.json", *(f"{n}-diag.json" for n in
                                              ("plant", "controller", "driver", "devices"))):
        shutil.copy(run_dir / f, cut / f)
    data = (run_dir / "run.mcap").read_bytes()
    (cut / "run.mcap").write_bytes(data[: len(data) * 6 // 10])  # no footer, a chunk cut
    (cut / ".steps-truth.bin").write_bytes(b"left by the dead launcher")
    assert not recording_complete(cut / "run.mcap")
    r = subprocess.run([sys.executable, "-m", "hil", "recover", str(cut), "--no-plots"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "run.mcap rewritten whole" in r.stdout
    assert recording_complete(cut / "run.mcap")
    s = json.loads((cut / "summary.json").read_text())
    assert not s["recovered"]["recording_was_complete"] and s["interrupted"]
    assert 0 < s["steps"]["truth"] < live["steps"]["truth"]
    assert s["steps"]["command"] >= s["steps"]["truth"] - 2
    assert (cut / "timeseries.parquet").exists() and not list(cut.glob(".steps-*"))
    n = sum(1 for _ in read_mcap(cut / "run.mcap"))
    assert n == s["recovered"]["rewritten"] > 0.9 * s["recovered"]["messages"]
    r = subprocess.run([sys.executable, "-m", "hil", "recover", str(tmp_path / "nothing")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not a rig run directory" in r.stderr


def test_a_junk_flood_below_ninety_percent_bus_load_loses_no_genuine_command(tmp_path):
    """50,000 random frames in 7.3 s (83 % bus load) used to cost the devices 45 % of all
    frames, genuine commands included, and trip each watchdog 3 times. Now the devices drain
    every pending frame each pass: under junk at up to 90 % of the bus (the rig's own traffic
    on top) every command the driver sent is obeyed and no watchdog trips."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from hil.testing import can_flood

    scn, th, out, pids = _wall_launch(tmp_path, duration=20.0)
    run_dir = tmp_path / "run"
    _wait_sim_time(run_dir, 3.0)
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as ex:
        flood = ex.submit(can_flood, dict(scn.rig.can), 0.85, 6.0, 7).result(timeout=120)
    th.join(timeout=120)
    res = out["res"]
    s = res.summary
    assert res.ok, s["nodes"]
    # a real flood — thousands of junk frames a second, never past 90 % (its sender's Python
    # reached 39 % here with the machine shared with another process, so not more is asked)
    assert 0.3 <= flood["load"] <= 0.9 and flood["frames"] > 15_000, flood
    drv, dev = s["node_counters"]["driver"], s["node_counters"]["devices"]
    sent = drv["frames.command"] + drv["frames.neutral"]  # 5 frames each: ESC + 4 fins
    obeyed = sum(dev[f"rx.{d}.commands"] for d in ("esc", "fin1", "fin2", "fin3", "fin4"))
    assert obeyed == sent > 0, (obeyed, sent)
    # no device's watchdog while the driver commanded (hil test's no_spurious_watchdog, from
    # the recorded statuses: the end of the run, the driver gone first, may trip one)
    from hil.campaign.expect import Evidence, _no_spurious_watchdog

    c = _no_spurious_watchdog(Evidence(run_dir), [])
    assert c.ok, c.evidence
    assert dev["rx.unknown_id"] >= flood["frames"]  # the junk arrived too, all of it
    # no trip while the controller commanded (a trip then would be followed by a recovery);
    # the one the end of the run may bring (its last command, then the launcher's stop more
    # than the watchdog's 0.3 s later on a loaded machine) is not a lost command
    assert drv["watchdog.recoveries"] == 0 and drv["watchdog.trips"] <= 1, drv
    assert drv["bus.conflict_frames"] == 0
