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
