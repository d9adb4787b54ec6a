"""One of each helper: the KEY=VALUE syntax of every option, the percentile, the deadline sleep."""

from __future__ import annotations

import math
import os
import threading

import numpy as np
import pytest

from hil.cli import _parser
from hil.cli.can import bus_config_from_args
from hil.cli.common import _rig_overrides
from hil.options import OptionError, parse_assignments, parse_value
from hil.runtime import RigClock, sleep_until
from hil.scenario.loader import ScenarioError, parse_overrides
from hil.stats import Samples, percentile, percentiles
from hil.transport.can.config import BusConfig, BusConfigError
from hil.transport.session import ZenohConfigError, parse_zenoh_overrides


@pytest.mark.parametrize("text, value", [
    ("0.3", 0.3), ("7", 7), ("0x10", 16), ("true", True), ('"a b"', "a b"), ("[1, 2]", [1, 2]),
    ('["tcp/127.0.0.1:7450"]', ["tcp/127.0.0.1:7450"]), ("{ a = 1 }", {"a": 1}),
    ("paper", "paper"), ("vcan0", "vcan0"), ("500k", "500k"), ("ff01::1234", "ff01::1234"),
])
def test_a_value_is_toml_or_the_bare_word(text, value):
    assert parse_value(text) == value
    assert parse_assignments([f"k={text}"], "--x") == [("k", value)]


def test_every_key_value_option_reads_the_same_syntax():
    ap = _parser()
    a = ap.parse_args(["launch", "--set", "current.speed=0.2", "--set", "controller.attitude=paper",
                       "--zenoh", "transport/link/tx/lease=500",
                       "--zenoh", 'connect/endpoints=["tcp/127.0.0.1:9"]'])
    over = _rig_overrides(a)
    assert over["current"] == {"speed": 0.2}
    assert over["controller"] == {"attitude": "paper"}
    assert over["rig"]["zenoh"] == {"transport/link/tx/lease": 500,
                                    "connect/endpoints": ["tcp/127.0.0.1:9"]}
    b = ap.parse_args(["can", "dump", "--bus", "interface=virtual", "--bus", "port=43114",
                       "--bus", "pace=false", "--bus", "bitrate=500k"])
    assert bus_config_from_args(b) == BusConfig(interface="virtual", port=43114, pace=False,
                                                bitrate=500_000)


@pytest.mark.parametrize("call, error", [
    (lambda: parse_overrides(["novalue"]), ScenarioError),
    (lambda: parse_zenoh_overrides(["=1"]), ZenohConfigError),
    (lambda: bus_config_from_args(_parser().parse_args(["can", "dump", "--bus", "port"])),
     BusConfigError),
    (lambda: parse_assignments(["x"], "--x"), OptionError),
])
def test_a_missing_equals_sign_is_a_clear_error(call, error):
    with pytest.raises(error, match="KEY=VALUE"):
        call()


@pytest.mark.parametrize("n", [1, 2, 3, 16, 101])
def test_the_percentile_is_linear_between_ranks_like_numpy(n):
    xs = list(np.random.default_rng(n).normal(size=n))
    for q in (0.0, 0.05, 0.5, 0.95, 0.99, 1.0):
        assert percentile(xs, q) == pytest.approx(float(np.percentile(xs, 100 * q)), abs=1e-12)
    assert math.isnan(percentile([], 0.5))
    with pytest.raises(ValueError):
        percentile(xs, 1.5)


def test_samples_keep_a_bounded_window_and_count_everything():
    s = Samples(window=100)
    for i in range(1000):
        s.add(float(i))
    assert len(s) == 100 and s.count == 1000
    p = s.percentiles("x")
    assert p["x.n"] == 1000 and p["x.max"] == 999.0
    assert p["x.p50"] == pytest.approx(percentile(range(900, 1000), 0.5))
    assert percentiles("x", []) == {}


def test_sleep_until_with_a_fake_clock_and_a_stop_flag():
    now = [0.0]
    slept = []

    def sleep(dt):
        slept.append(dt)
        now[0] += dt

    def clock():
        now[0] += 1e-6  # every read costs a little time, as a real clock's does
        return now[0]

    assert sleep_until(1.0, clock=clock, sleep=sleep, spin=0.001) >= 1.0
    assert slept and slept[0] == pytest.approx(1.0 - 0.001, abs=1e-5)  # slept to the spin
    stop = threading.Event()
    stop.set()
    t = RigClock(scale=1.0)
    t0 = t.now()
    t.sleep_until(t0 + 60.0, stop)  # a set stop returns at once, not in a minute
    assert t.now() - t0 < 30.0


def test_reserved_ports_lie_below_the_ephemeral_range_and_never_overlap():
    from hil.testing import _ephemeral_low, reserve_ports

    blocks = [reserve_ports(4) for _ in range(20)]
    ports = [b + i for b in blocks for i in range(4)]
    singles = [reserve_ports(1) for _ in range(30)]  # blocks of other sizes: no port shared
    assert len(set(ports + singles)) == len(ports) + len(singles)
    assert all(20000 <= p < _ephemeral_low() for p in ports + singles)


@pytest.mark.slow  # starts a process
def test_a_block_locked_by_another_process_is_not_handed_out(tmp_path, monkeypatch):
    """Two test runs on one host: the other run's lock file keeps its block."""
    import subprocess
    import sys

    import hil.testing as t

    monkeypatch.setattr(t, "LOCK_DIR", tmp_path)
    monkeypatch.setattr(t, "_ephemeral_low", lambda: 20010)  # room for two blocks of 4 only
    holder = subprocess.Popen(  # the other run holds ports 20000..20003
        [sys.executable, "-c", "import fcntl, sys; fs = [open(p, 'w') for p in sys.argv[1:]]; "
         "[fcntl.flock(f, fcntl.LOCK_EX) for f in fs]; print('held', flush=True); "
         "sys.stdin.read()", *(str(tmp_path / f"port-{p}.lock") for p in range(20000, 20004))],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"  # the event: the locks are taken
        assert t.reserve_ports(4, tries=200) in (20004, 20005)  # the only blocks left
        with pytest.raises(RuntimeError, match="no free block"):
            t.reserve_ports(4, tries=50)  # one of them is ours now, 20000.. the other's
    finally:
        holder.stdin.close()
        holder.wait(timeout=10)


def test_a_process_is_gone_when_it_is_a_zombie_or_reaped_not_before(monkeypatch):
    import subprocess
    import sys
    from pathlib import Path

    from hil import testing
    child = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"],
                             stdin=subprocess.PIPE)
    try:
        assert not testing.process_gone(child.pid)
        child.stdin.close()  # it exits; not yet reaped: a zombie
        testing.wait_for(lambda: testing.process_gone(child.pid), 20.0, "the child to exit")
        assert Path(f"/proc/{child.pid}").exists()  # still a zombie, and counted as gone
    finally:
        child.wait()
    assert testing.process_gone(child.pid)

    def reaped_while_reading(self, *a, **k):  # what /proc does when the process goes mid-read
        raise ProcessLookupError(3, "No such process")
    monkeypatch.setattr(Path, "read_text", reaped_while_reading)
    assert testing.process_gone(os.getpid())
