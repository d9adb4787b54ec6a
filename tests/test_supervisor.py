"""The launcher's supervision rules on their own (no processes: the clock and the node
processes are the test's)."""

from __future__ import annotations

import pytest

from hil.rig.supervisor import BACKOFF_RESET_S, Supervisor
from hil.scenario.loader import load_scenario


class _Dead:
    """A node process that has exited."""

    def poll(self):
        return 1

    def kill(self):
        pass

    def send_signal(self, sig):
        pass


class _Alive(_Dead):
    def poll(self):
        return None


def _supervisor(tmp_path, **rig):
    scn = load_scenario("figure8", {"rig": rig})
    return Supervisor(scn, tmp_path / "run", progress=False)


def test_the_restart_back_off_doubles_for_quick_failures_and_resets_after_a_good_run(tmp_path):
    sup = _supervisor(tmp_path, restart={"controller": {"policy": "on-failure", "limit": 10,
                                                         "backoff": 0.5}})
    r = sup.reports["controller"]
    started = []

    def start(name, scen_file, append_log=False):
        started.append(clock[0])
        sup.procs[name] = _Dead()
        sup.reports[name].t_start = clock[0]

    sup._start_node = start  # type: ignore[method-assign]
    sup.scen_file = tmp_path / "scenario.toml"
    sup.procs = {"controller": _Dead()}
    clock = [100.0]
    r.t_start = 99.0

    def fail_and_wait(after):  # it dies `after` s after its start: how long until the restart
        clock[0] = r.t_start + after
        r.failed = "killed by signal 9"
        t_fail = clock[0]
        sup._restart_failed(clock[0])  # schedules it
        while r.failed:
            clock[0] += 0.05
            sup._restart_failed(clock[0])
        return started[-1] - t_fail  # to the clock's 0.05 s step

    # dying at once, again and again: 0.5, 1, 2, 4 s
    assert [fail_and_wait(1.0) for _ in range(4)] == pytest.approx([0.5, 1.0, 2.0, 4.0],
                                                                    abs=0.06)
    # a restart that then ran well is not held to the failures of long ago
    assert fail_and_wait(BACKOFF_RESET_S + 1.0) == pytest.approx(0.5, abs=0.06)
    assert fail_and_wait(1.0) == pytest.approx(1.0, abs=0.06)
    assert r.restarts == 6 and [x["n"] for x in sup.restarts] == [1, 2, 3, 4, 5, 6]


def test_a_hang_is_counted_from_the_first_input_not_answered(tmp_path):
    """A lockstep controller whose nav paused for 2 s (the plant waited for a restarting
    driver) is not hung the moment nav comes back; it is when it then does not answer."""
    sup = _supervisor(tmp_path)
    sup.procs = {n: _Alive() for n in sup.reports}
    limit = sup._limit("controller/command")
    seen = {"controller/command": 10.0, "plant/nav": 10.0, "plant/truth": 12.0,
            "driver/applied": 12.0, "devices/diag": 12.0}
    seen["plant/nav"] = 12.0  # nav resumes after a 2 s pause; the command is 2 s old
    sup._check_hangs(12.05, seen)
    assert not sup.reports["controller"].failed
    seen.update({"plant/nav": 12.0 + limit, "plant/truth": 12.0 + limit})
    sup._check_hangs(12.0 + limit - 0.01, seen)  # still within its limit of that input
    assert not sup.reports["controller"].failed
    seen.update({"plant/truth": 12.2 + limit, "devices/diag": 12.2 + limit,
                 "driver/applied": 12.2 + limit})
    sup._check_hangs(12.2 + limit, seen)  # and now it has left it unanswered too long
    assert sup.reports["controller"].failed == "hung"
    # a node that answered every input is never hung for its input's silence
    sup2 = _supervisor(tmp_path)
    sup2.procs = {n: _Alive() for n in sup2.reports}
    sup2._check_hangs(20.0, {"controller/command": 10.0, "plant/nav": 10.0,
                             "plant/truth": 20.0, "driver/applied": 20.0,
                             "devices/diag": 20.0})
    assert not sup2.reports["controller"].failed


def test_an_input_answered_by_its_step_is_answered_whatever_order_they_arrived_in(tmp_path):
    """The launcher hears two nodes over two links: the controller's command k = 82 landed
    before the plant's nav 82 (by 1 ms), then the plant waited 2 s for a restarting driver
    and sent nav 83. The controller is not hung (nav 82 was answered: its step is there);
    it is once it leaves nav 83 unanswered past its limit."""
    sup = _supervisor(tmp_path)
    sup.procs = {n: _Alive() for n in sup.reports}
    limit = sup._limit("controller/command")
    seen = {"controller/command": 10.095, "plant/nav": 10.096, "plant/truth": 10.096,
            "driver/applied": 10.0, "devices/diag": 10.0}
    kseen = {"controller/command": 82, "plant/nav": 82}
    sup._check_hangs(11.0, seen, kseen)  # the plant waits: nothing is unanswered
    seen.update({"plant/nav": 12.096, "plant/truth": 12.096, "devices/diag": 12.0})
    kseen["plant/nav"] = 83
    sup._check_hangs(12.1, seen, kseen)
    assert not sup.reports["controller"].failed  # before: hung, 2 s "since nav 82"
    seen.update({"plant/truth": 12.2 + limit, "devices/diag": 12.2 + limit,
                 "driver/applied": 12.2 + limit, "plant/nav": 12.096 + limit - 0.01})
    sup._check_hangs(12.2 + limit, seen, kseen)
    assert sup.reports["controller"].failed == "hung"


def test_a_node_started_to_wait_for_the_recorder_publishes_nothing_before_its_link(tmp_path,
                                                                                   procs):
    """A node the launcher restarts (``--wait-recorder``) sends its first message only once
    the launcher's recorder is linked to it: peer links are direct, and what it sent to the
    other nodes before would be missing from the recording (the chaos soak met a restarted
    driver's feedback used by the plant and never recorded). A driver hearing an ESC's
    statuses publishes feedback at 50 Hz; with the flag, none before the recorder's token."""
    import threading

    from drivers.codec import FrameEncoder
    from hil.params.client import ParamClient
    from hil.results.rundir import write_scenario
    from hil.rig.node import RECORDER
    from hil.testing import isolated_rig, wait_for
    from hil.transport.can.bus import open_bus
    from hil.transport.can.config import BusConfig
    from hil.transport.participant import Participant
    from hil.transport.topics import alive_key

    scn = load_scenario("figure8", {"rig": {**isolated_rig(tmp_path.name), "clock": "wall"}})
    f = write_scenario(tmp_path, scn.raw)
    stop, sent = threading.Event(), [0]

    def esc() -> None:  # an ESC reporting at 50 Hz
        enc = FrameEncoder()
        with open_bus(BusConfig.from_dict({**scn.rig.can, "pace": False})) as bus:
            while not stop.wait(0.02):
                bus.send(*enc.encode_esc_status(0.0, 0.1, 24.0, 25.0))
                sent[0] += 1

    def params(pc: ParamClient) -> dict | None:
        try:
            return pc.get("driver")
        except Exception:  # not up yet
            return None

    th = threading.Thread(target=esc, daemon=True)
    th.start()
    try:
        with Participant("launcher", scn.rig) as obs:
            fbs: list = []
            obs.subscribe("driver", "feedback", fbs.append)
            procs.hil("node", "driver", str(f), "--run-dir", str(tmp_path), "--wait-recorder",
                      log=tmp_path / "driver.log")
            with ParamClient(scn.rig) as pc:  # its session is open and its services answer
                assert "driver" in wait_for(lambda: params(pc), 60.0, "its parameters")
            wait_for(lambda: "driver" in obs.alive_nodes(0.5), 60.0, "the driver alive")
            n0 = sent[0]  # 25 statuses more on its bus: without the wait, 25 feedbacks
            wait_for(lambda: sent[0] >= n0 + 25, 60.0, "25 more ESC statuses sent")
            assert fbs == []
            token = obs.session.liveliness().declare_token(alive_key(scn.rig.vehicle,
                                                                     RECORDER))
            try:
                wait_for(lambda: fbs, 60.0, "the driver's first feedback after the recorder")
            finally:
                token.undeclare()
    finally:
        stop.set()
        th.join(timeout=5)


def test_a_node_that_does_not_stop_leaves_its_threads_stacks_in_its_log(tmp_path, procs):
    """A node writes every thread's stack to its log on SIGUSR1 and runs on; the launcher
    sends it to a node that did not exit within its grace, before SIGKILL (a node stuck in a
    native call never runs its Python SIGTERM handler: the dump says where it is)."""
    import signal
    import subprocess
    import sys

    from hil.results.rundir import write_scenario
    from hil.rig.supervisor import _reap
    from hil.testing import isolated_rig, wait_for
    from hil.transport.participant import Participant

    scn = load_scenario("figure8", {"rig": {**isolated_rig(tmp_path.name), "clock": "wall"}})
    f = write_scenario(tmp_path, scn.raw)
    log = tmp_path / "devices.log"
    p = procs.hil("node", "devices", str(f), "--run-dir", str(tmp_path), log=log)
    with Participant("launcher", scn.rig) as obs:
        wait_for(lambda: "devices" in obs.alive_nodes(0.5), 60.0, "the devices alive")
    p.send_signal(signal.SIGUSR1)
    # the main thread's stack, down to the lifecycle's loop (the dump is written as it goes)
    wait_for(lambda: "in _spin" in log.read_text(errors="replace"), 60.0, "the stack dump")
    assert "Thread 0x" in log.read_text(errors="replace") and p.poll() is None
    # a process that ignores SIGTERM: the dump, then SIGKILL
    code = ("import faulthandler, signal, time\n"
            "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
            "faulthandler.register(signal.SIGUSR1, all_threads=True)\n"
            "print('up', flush=True)\n"
            "def stuck():\n    time.sleep(600)\n"
            "stuck()\n")
    stuck_log = tmp_path / "stuck.log"
    with open(stuck_log, "wb") as out:
        q = subprocess.Popen([sys.executable, "-c", code], stdout=out, stderr=subprocess.STDOUT)
    wait_for(lambda: "up" in stuck_log.read_text(), 60.0, "the stuck process up")
    q.terminate()
    _reap([q], 0.2)
    assert q.returncode == -signal.SIGKILL
    assert 'in stuck' in stuck_log.read_text()


def test_a_standby_node_runs_only_when_told_and_a_restart_takes_it(tmp_path, procs):
    """``hil node NAME --standby`` loads everything, then waits: closed without "go" it ends
    having never run (no final diag); told "go" it is the node. The launcher keeps one for
    each node it may restart and a restart takes it (``restarts[].standby``)."""
    import subprocess

    from hil.results.rundir import write_scenario
    from hil.testing import isolated_rig, wait_for
    from hil.transport.participant import Participant

    scn = load_scenario("figure8", {"rig": {**isolated_rig(tmp_path.name), "clock": "wall"}})
    f = write_scenario(tmp_path, scn.raw)
    idle = procs.hil("node", "devices", str(f), "--run-dir", str(tmp_path / "a"), "--standby",
                     stdin=subprocess.PIPE)
    idle.stdin.close()
    assert idle.wait(timeout=60) == 0
    assert not (tmp_path / "a" / "devices-diag.json").exists()
    told = procs.hil("node", "devices", str(f), "--run-dir", str(tmp_path / "b"), "--standby",
                     stdin=subprocess.PIPE)
    with Participant("launcher", scn.rig) as obs:
        told.stdin.write(b"go\n")
        told.stdin.close()
        wait_for(lambda: "devices" in obs.alive_nodes(0.5), 60.0, "the standby running")
    told.terminate()
    assert told.wait(timeout=60) == 0 and (tmp_path / "b" / "devices-diag.json").exists()
    # the launcher's: one per node it may restart, none for the others
    sup = _supervisor(tmp_path, restart={"controller": "on-failure"})
    assert sup._may_restart() == ["controller"]
    sup2 = Supervisor(load_scenario("figure8", {"run": {"mode": "launch"}, "fault": [
        {"t": 1.0, "kind": "restart", "node": "driver"}]}), tmp_path / "r2", progress=False)
    assert sup2._may_restart() == ["driver"]


def test_a_stop_signal_in_the_stop_events_own_locked_window_still_stops(tmp_path):
    """SIGTERM arriving while the main thread holds the stop event's lock (the few bytecodes
    of each ``stop.wait()`` that hold it: the loops call it hundreds of times a second): the
    handler returns at once and ``stop`` is set — before, the handler's ``stop.set()`` waited
    for the lock its own thread held, and the node never stopped (seen once as a driver
    SIGKILLed at the end of a run)."""
    import subprocess
    import sys

    code = ("import os, signal, threading, time\n"
            "from hil.runtime import install_stop_handlers\n"
            "stop = threading.Event()\n"
            "install_stop_handlers(stop)\n"
            "with stop._cond:  # the window inside Event.wait() that holds the lock\n"
            "    os.kill(os.getpid(), signal.SIGTERM)\n"
            "    for _ in range(1000):  # bytecodes: the Python handler runs among them\n"
            "        pass\n"
            "    print('handler returned', flush=True)\n"
            "print('stopped', stop.wait(30), flush=True)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stdout.splitlines() == ["handler returned", "stopped True"], (r.stdout, r.stderr)
