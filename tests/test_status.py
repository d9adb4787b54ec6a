"""``hil status`` against a real ``hil launch`` (lockstep) and with no rig at all; the Monitor's
bookkeeping with hand-made samples (no Zenoh)."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from hil.cli import main as cli_main
from hil.rig.monitor import Monitor, collect, render_text
from hil.scenario.rig import RigConfig
from hil.testing import free_tcp_base
from hil.transport.messages import encode
from hil.transport.session import connect_only
from hil.transport.topics import NODES, TOPICS

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONUNBUFFERED="1")


def _hil(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True,
                          text=True, timeout=timeout, env=ENV, cwd=ROOT)


# running_rig (tests/conftest.py) is up before the first test: all four nodes alive and the
# plant stepping.


@pytest.mark.slow  # a `hil launch` (running_rig) and a `hil status` process
def test_status_json_sees_the_running_rig(running_rig):
    r = _hil("status", str(running_rig.scenario), "--json", "--duration", "2")
    assert r.returncode == 0, r.stdout + r.stderr
    s = json.loads(r.stdout)
    assert running_rig.proc.poll() is None, "the launch ended before the status window did"
    assert s["reached"] is True
    assert set(NODES) <= set(s["nodes_alive"])
    for n in NODES:
        node = s["nodes"][n]
        assert node["alive"] and node["appeared_s"] is not None and node["disappeared_s"] is None
        d = node["diag"]
        assert d is not None, f"no diag from {n}"
        assert isinstance(d["state"], str) and d["state"]
        assert isinstance(d["problems"], dict) and isinstance(d["stats"], dict)
    topics = s["topics"]
    assert set(topics) == {f"{t.node}/{t.name}" for t in TOPICS}
    # lockstep runs faster than real time: the 10 Hz topics arrive at (10 x speed) Hz
    for label in ("plant/nav", "controller/command", "plant/clock", "driver/applied"):
        t = topics[label]
        assert t["rate_hz"] > 5.0, (label, t)
        assert not t["stale"], (label, t)
        assert t["nominal_hz"] == 10.0
    assert topics["driver/feedback"]["rate_hz"] > 0
    assert s["speed"] is not None and s["speed"] > 1.0
    nav = topics["plant/nav"]
    assert nav["expected_hz"] == pytest.approx(10.0 * s["speed"])
    assert 0.5 * nav["expected_hz"] < nav["rate_hz"] < 2.0 * nav["expected_hz"]
    assert s["decode_errors"] == 0
    assert all(t["decode_errors"] == 0 for t in topics.values())
    assert s["endpoints"].split() == [f"tcp/127.0.0.1:{running_rig.base + i}" for i in range(4)]


@pytest.mark.slow  # a `hil launch` (running_rig)
def test_status_text_and_function(running_rig):
    from hil.scenario.loader import load_scenario

    rig = load_scenario(running_rig.scenario).rig
    t0 = time.monotonic()
    snap = collect(rig, 1.5)
    assert 1.4 < time.monotonic() - t0 < 10.0
    assert set(NODES) <= set(snap["nodes_alive"])
    text = render_text(snap)
    for n in NODES:
        assert n in text
    for t in TOPICS:
        assert f"{t.node}/{t.name}" in text
    assert "no rig node reachable" not in text
    rows = {ln.split()[0]: ln for ln in text.splitlines() if ln.split()[:1]
            and ln.split()[0] in {f"{t.node}/{t.name}" for t in TOPICS}}
    for label in ("plant/nav", "controller/command", "driver/applied"):
        assert rows[label].split()[-2] == "ok", rows[label]


@pytest.mark.slow  # a `hil launch` (running_rig) and a `hil status --watch` process
def test_status_watch_refreshes_until_sigint(running_rig):
    p = subprocess.Popen([sys.executable, "-m", "hil.cli", "status", str(running_rig.scenario),
                          "--watch", "--json", "--duration", "1"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
    got: queue.Queue = queue.Queue()
    def read_lines() -> None:
        try:
            for line in p.stdout:
                got.put(line)
        except ValueError:  # closed by communicate() at the end: nothing more to read
            pass

    reader = threading.Thread(target=read_lines, daemon=True)
    reader.start()
    lines = []
    try:
        while len(lines) < 2:  # the event: two refreshes printed, the watch loop is running
            lines.append(json.loads(got.get(timeout=60.0)))
    finally:
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=15.0)
    assert p.returncode == 0, err
    assert set(NODES) <= set(lines[-1]["nodes_alive"])


@pytest.mark.slow  # `hil status` processes
def test_status_no_rig_exits_1_quickly():
    base = free_tcp_base(4)
    t0 = time.monotonic()
    r = _hil("status", "--set", f"rig.zenoh_port={base}", "--duration", "1")
    took = time.monotonic() - t0
    assert r.returncode == 1, r.stdout + r.stderr
    assert f"no rig node reachable at tcp/127.0.0.1:{base}" in r.stdout
    assert took < 8.0
    r = _hil("status", "--set", f"rig.zenoh_port={base}", "--duration", "0.5", "--json")
    assert r.returncode == 1
    assert json.loads(r.stdout)["reached"] is False
    assert "no rig node reachable" in r.stderr


@pytest.mark.parametrize("args, what", [
    (["--duration", "0"], "--duration"),
    (["--duration", "nan"], "--duration"),
    (["no-such-scenario"], "scenario not found"),
    (["--vehicle", "a/b"], "rig.vehicle"),
    (["--set", "rig.zenoh_port=80"], "rig.zenoh_port"),
    (["--set", "rig.nonsense=1"], "rig"),
])
def test_status_user_errors_exit_2(capsys, args, what):
    assert cli_main(["status", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and what in err[0], err


def test_connect_only_never_listens():
    rig = RigConfig(zenoh={"listen/endpoints": ["tcp/127.0.0.1:7450"], "mode": "peer"})
    c = connect_only(rig)
    assert c.zenoh["listen/endpoints"] == [] and c.zenoh["mode"] == "peer"
    assert rig.zenoh["listen/endpoints"] == ["tcp/127.0.0.1:7450"]  # the original untouched


# --------------------------------------------------------------------------- no zenoh


class _Payload:
    def __init__(self, b: bytes):
        self._b = b

    def to_bytes(self) -> bytes:
        return self._b


def _sample(key: str, payload: bytes = b"", kind: str = "SampleKind.PUT"):
    return SimpleNamespace(key_expr=key, payload=_Payload(payload), kind=kind)


def test_monitor_bookkeeping_without_zenoh():
    mon = Monitor(session=None, vehicle="auv1", window=1.0)
    mon._on_alive(_sample("hil/auv1/alive/plant"))
    mon._on_alive(_sample("hil/auv1/alive/driver"))
    for k in range(20):
        mon._on_sample(_sample("hil/auv1/plant/clock", encode("clock", k=k, t=0.1 * k, dt=0.1,
                                                                stop=False)))
        time.sleep(0.01)  # real time is the subject: a rate and a speed over the wall clock
    mon._on_sample(_sample("hil/auv1/plant/nav", b"\x93garbage"))
    mon._on_sample(_sample("hil/auv1/plant/nav", encode("clock", k=0, t=0.0, dt=0.1,
                                                          stop=False)))  # wrong type
    mon._on_sample(_sample("hil/auv1/driver/diag", encode(
        "diag", t=1.0, node="driver", state="active",
        counters={"rejected.type": 2.0, "rejected.time": 0.0, "rx.controller/command": 5.0,
                  "lockstep.command_timeouts": 1.0},
        stats={"bus.load": 0.25})))
    mon._on_sample(_sample("hil/auv1/param/whatever", b"x"))
    mon._on_alive(_sample("hil/auv1/alive/driver", kind="SampleKind.DELETE"))
    snap = mon.snapshot()
    assert snap["reached"] and snap["nodes_alive"] == ["plant"]
    assert snap["nodes"]["driver"]["alive"] is False
    assert snap["nodes"]["driver"]["disappeared_s"] is not None
    assert [e["event"] for e in snap["nodes"]["driver"]["events"]] == ["up", "down"]
    assert snap["nodes"]["devices"]["appeared_s"] is None
    clock = snap["topics"]["plant/clock"]
    assert clock["messages_total"] == 20 and clock["rate_hz"] > 5 and not clock["stale"]
    assert snap["speed"] is not None and snap["speed"] > 0.5
    nav = snap["topics"]["plant/nav"]
    assert nav["decode_errors"] == 2 and nav["messages_total"] == 0 and nav["stale"]
    assert "clock" in nav["last_decode_error"]
    assert snap["decode_errors"] == 2 and snap["other_keys"] == 1
    d = snap["nodes"]["driver"]["diag"]
    assert d["state"] == "active"
    assert d["problems"] == {"lockstep.command_timeouts": 1.0, "rejected.type": 2.0}
    text = render_text({**snap, "endpoints": "tcp/127.0.0.1:1"})
    assert "rejected.type=2" in text and "last decode error" in text and "gone +" in text
    empty = Monitor(session=None, vehicle="auv1").snapshot()
    assert not empty["reached"]
    assert "no rig node reachable at x" in render_text({**empty, "endpoints": "x"})
