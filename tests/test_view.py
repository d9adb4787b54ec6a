"""``hil view``: the live rig over the Foxglove WebSocket protocol — channels with the recording's
schemas, the scene, node events, the Parameters panel as the parameter service, bounded queues
and drops, the layout; and the protocol's reference client (@foxglove/ws-protocol, under node)
driving a wall-clock ``hil launch --view``."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
import threading
import time
import types
from pathlib import Path

import pytest

from hil.rig.recorder import CAN_SCHEMA, CAN_TOPIC, McapRecorder, message_schema
from hil.rig.view import (
    BURST,
    CHANNELS,
    MAX_RATE,
    ViewBridge,
    ViewError,
    _quat_zyx,
    _Throttle,
    channel_topics,
    split_param_name,
)
from hil.scenario.loader import load_scenario
from hil.testing import as_sets, isolated_rig, reserve_ports, wait_for
from hil.transport.messages import MESSAGES, encode
from hil.transport.participant import Participant
from hil.transport.topics import TOPICS

sys.path.insert(0, str(Path(__file__).resolve().parent))
from view_client import RawClient  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
JS = ROOT / "tests" / "js"
LAYOUT = ROOT / "docs" / "foxglove-layout.json"


class _Payload:
    def __init__(self, b: bytes) -> None:
        self.b = b

    def to_bytes(self) -> bytes:
        return self.b


class _Sample:
    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr, self.payload, self.attachment = key, _Payload(payload), None


def _nav(k: int) -> bytes:
    vals = {f.name: 0.0 for f in MESSAGES["nav"].fields}
    vals.update(k=k, t=k * 0.1, x=float(k), t_pub=time.monotonic())
    return encode("nav", vals)


@pytest.fixture
def bridge(tmp_path):
    """A bridge on its own ports, with no rig behind it (nothing answers on Zenoh)."""
    scn = load_scenario("figure8", {"rig": isolated_rig(tmp_path.name)})
    b = ViewBridge(scn, port=0, run_dir=tmp_path, max_rate=0).start()  # every message
    try:
        yield b
    finally:
        b.close()


# ----------------------------------------------------------------------------- in-process


def test_channels_carry_the_recordings_schemas(bridge, tmp_path):
    """Every registry topic (by its key, as run.mcap names it), /can and the view's own
    channels are advertised; each JSON schema is the recording's, byte for byte."""
    c = RawClient("127.0.0.1", bridge.port)
    try:
        info = c.recv_json_until("serverInfo")
        assert {"parameters", "time"} <= set(info["capabilities"])
        adv = {ch["topic"]: ch for ch in c.recv_json_until("advertise")["channels"]}
    finally:
        c.close()
    assert set(adv) == set(channel_topics("auv1"))
    rec = McapRecorder(tmp_path / "x.mcap")
    for t in TOPICS:
        vals = {f.name: {"f": 0.0, "F": 0.0, "i": 0, "b": False, "s": "", "m": {}, "l": [],
                         "v": {}}[f.kind] for f in MESSAGES[t.message].fields}
        rec.write(t.key("auv1"), t.message, vals, 1)
    rec.write_can(0x200, bytes(8), 1)
    rec.close()
    from mcap.reader import make_reader

    with open(tmp_path / "x.mcap", "rb") as f:
        summ = make_reader(f).get_summary()
    recorded = {ch.topic: summ.schemas[ch.schema_id] for ch in summ.channels.values()}
    for t in TOPICS:
        ch = adv[t.key("auv1")]
        name, schema = message_schema(t.message)
        assert ch["schemaName"] == name == recorded[t.key("auv1")].name
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
        assert json.loads(ch["schema"]) == schema == json.loads(recorded[t.key("auv1")].data)
    assert json.loads(adv[CAN_TOPIC]["schema"]) == CAN_SCHEMA == json.loads(
        recorded[CAN_TOPIC].data)
    assert adv["/scene"]["schemaName"] == "foxglove.SceneUpdate"
    assert adv["/tf"]["schemaName"] == "foxglove.FrameTransform"
    assert adv["/log"]["schemaName"] == "foxglove.Log"


def test_zenoh_callbacks_never_wait_and_count_what_they_drop(tmp_path):
    """The callback only hands the sample to a bounded queue: with nobody taking from it, the
    queue fills at its bound and every further sample is dropped and counted, at once."""
    scn = load_scenario("figure8", {"rig": isolated_rig(tmp_path.name)})
    b = ViewBridge(scn, port=0, queue_max=8)  # not started: no worker empties the queue
    key = "hil/auv1/plant/nav"
    slowest = 0.0
    for k in range(100):
        t0 = time.perf_counter()
        b._on_sample(_Sample(key, _nav(k)))
        slowest = max(slowest, time.perf_counter() - t0)
    assert b.counters["drop.queue"] == 92
    assert slowest < 0.05
    b._on_sample(_Sample("hil/auv1/nobody/nothing", b"x"))  # not a rig key: ignored
    b._on_sample(object())  # not even a sample: counted, not raised
    assert b.counters["callback_errors"] == 1


def _passed(hz: float, rate: float, seconds: float, jitter: float = 0.0) -> int:
    """Messages of a stream at ``rate`` Hz for ``seconds`` (each period off by up to
    +-``jitter`` of itself, alternating) that a throttle at ``hz`` lets through."""
    th = _Throttle(hz)
    n = int(rate * seconds)
    return sum(th.allow("k", (i + (jitter if i % 2 else -jitter)) / rate) for i in range(n))


def test_the_throttle_leaves_a_wall_run_whole_and_thins_a_faster_one():
    """Every rate of a wall-clock run (10 Hz topics; feedback 50 Hz, with jitter) passes
    whole under the default cap; a lockstep run's 143 Hz is cut to the cap (plus one burst);
    0 is no cap; a key has its own bucket."""
    assert MAX_RATE > 50.0
    assert _passed(MAX_RATE, 10.0, 60.0) == 600
    assert _passed(MAX_RATE, 50.0, 60.0, jitter=0.4) == 3000
    got = _passed(MAX_RATE, 143.0, 60.0)
    assert MAX_RATE * 60 <= got <= MAX_RATE * 60 + BURST + 1
    assert _passed(0.0, 1000.0, 10.0) == 10000
    th = _Throttle(1.0)
    assert [th.allow(k, 0.0) for k in ("a", "b") for _ in range(BURST + 1)] == \
        ([True] * BURST + [False]) * 2
    with pytest.raises(ViewError, match="max_rate"):
        ViewBridge(load_scenario("figure8"), max_rate=float("nan"))


def _applied(k: int) -> bytes:
    vals = {f.name: 0 if f.kind == "i" else 0.0 for f in MESSAGES["applied"].fields}
    vals.update(k=k, t=k * 0.1, accepted=True, state="ACTIVE")
    return encode("applied", vals)


def test_a_capped_channel_sends_at_its_rate_and_counts_what_it_left_out(tmp_path):
    """A bridge at max_rate 20 and bursts of 300 nav and 300 applied samples in well under a
    second: the subscribed client gets the burst allowance and the cap's share of each, the
    rest is counted as decimated; nav (THINNED) beyond the cap is not even decoded, applied
    (its limit flags make events) is decoded whole."""
    scn = load_scenario("figure8", {"rig": isolated_rig(tmp_path.name)})
    b = ViewBridge(scn, port=0, run_dir=tmp_path, max_rate=20.0).start()
    c = RawClient("127.0.0.1", b.port)
    nav, app = "hil/auv1/plant/nav", "hil/auv1/driver/applied"
    try:
        chans = c.channels()
        c.subscribe([chans[nav], chans[app]])
        wait_for(lambda: b._clients.get(next(iter(b._clients), None), 0) >= 2, 20.0,
                 "the client subscribed to both")
        t0 = time.monotonic()
        for k in range(300):
            b._on_sample(_Sample(nav, _nav(k)))
            b._on_sample(_Sample(app, _applied(k)))
        span = time.monotonic() - t0
        wait_for(lambda: b.decoder.ok.get("driver/applied", 0) == 300, 20.0,
                 "300 applied decoded")
        cnt = b.diag_message()["counters"]
        for key in (nav, app):
            sent, left = cnt.get(f"sent.{key}", 0), cnt.get(f"decimated.{key}", 0)
            assert sent + left == 300
            assert BURST <= sent <= BURST + 20.0 * span + 1
        assert cnt["rx.plant/nav"] == cnt[f"sent.{nav}"]  # the rest never decoded
        assert cnt["rx.driver/applied"] == 300
        want = cnt[f"sent.{nav}"] + cnt[f"sent.{app}"]
        got = 0
        while got < want:
            kind, _ = c.recv()
            got += kind == 2
        assert got == want
    finally:
        c.close()
        b.close()


def test_forgeries_spend_no_share_of_the_rigs_rate(tmp_path):
    """With the run key and a cap: 50 forged nav samples (a wrong MAC) first, then 50 of the
    rig's: every forgery is counted as foreign, and the rig's own still get the whole burst
    allowance (the cap is checked after the MAC)."""
    from hil.transport.auth import Signer

    key = bytes(range(32))
    scn = load_scenario("figure8", {"rig": isolated_rig(tmp_path.name)})
    b = ViewBridge(scn, port=0, auth_key=key, max_rate=1.0).start()
    c = RawClient("127.0.0.1", b.port)
    nav = "hil/auv1/plant/nav"
    try:
        c.subscribe([c.channels()[nav]])
        wait_for(lambda: b._clients, 20.0, "the client subscribed")
        good, bad = Signer(key), Signer(bytes(32))
        t0 = time.monotonic()
        for signer in (bad, good):
            for k in range(50):
                s = _Sample(nav, _nav(k))
                s.attachment = _Payload(signer.sign(nav, s.payload.b))
                b._on_sample(s)
        span = time.monotonic() - t0
        wait_for(lambda: b.counters.get(f"decimated.{nav}", 0) + b.counters.get(
            f"sent.{nav}", 0) == 50, 20.0, "the rig's 50 taken")
        cnt = b.diag_message()["counters"]
        assert cnt["foreign.plant/nav"] == 50
        assert BURST <= cnt[f"sent.{nav}"] <= BURST + span + 1 and cnt["rx.plant/nav"] == \
            cnt[f"sent.{nav}"]
    finally:
        c.close()
        b.close()


@pytest.mark.parametrize("argv, says", [
    (["view", "--max-rate", "-1"], "--max-rate must be >= 0"),
    (["view", "--max-rate", "nan"], "--max-rate must be >= 0"),
    (["launch", "--view-max-rate", "5"], "--view-max-rate needs --view"),
    (["launch", "--view", "9", "--view-max-rate", "-2"], "--view-max-rate must be >= 0"),
])
def test_a_bad_max_rate_is_refused_before_anything_starts(argv, says):
    r = subprocess.run([sys.executable, "-m", "hil", *argv], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    assert r.returncode == 2 and says in r.stderr, r.stderr


def test_hil_launch_gives_the_view_its_max_rate(tmp_path):
    """`hil launch --view PORT --view-max-rate 5`: the view it starts thins to 5 a second (its
    last diag says so, and what it left out for a subscribed client is counted)."""
    rig = isolated_rig(tmp_path.name)
    port = reserve_ports()
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil", "launch", "figure8", "--clock", "lockstep", "--duration",
         "200", "--quiet", "--no-plots", "--out", str(run), "--view", str(port),
         "--view-max-rate", "5", *sum((["--set", s] for s in as_sets(rig)), [])],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: (run / "view.log").exists() and "ws://" in (run / "view.log")
                 .read_text() or proc.poll() is not None, 120.0, "the view to serve")
        c = RawClient("127.0.0.1", port)
        key = "hil/auv1/plant/nav"
        c.subscribe([c.channels()[key]])
        assert proc.wait(timeout=300) == 0
        c.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    diag = json.loads((run / "view-diag.json").read_text())
    assert diag["stats"]["max_rate"] == 5.0
    assert diag["counters"][f"decimated.{key}"] > diag["counters"][f"sent.{key}"] > 0


def test_a_client_that_stops_reading_is_counted_and_slows_nothing(bridge):
    """A client that subscribes and never reads again: its outbox in the SDK fills and is
    counted (clients.outbox_full), the Zenoh side stays fast, a second client keeps
    receiving, and nothing the bridge queues is lost to it."""
    stalled = RawClient("127.0.0.1", bridge.port, rcvbuf=4096)
    healthy = RawClient("127.0.0.1", bridge.port)
    got = {"n": 0}
    try:
        nav = stalled.channels()["hil/auv1/plant/nav"]
        stalled.subscribe([nav])
        healthy.channels()
        healthy.subscribe([nav])
        stop = threading.Event()

        def read() -> None:
            while not stop.is_set():
                try:
                    kind, _ = healthy.recv()
                except Exception:
                    return
                if kind == 2:
                    got["n"] += 1

        th = threading.Thread(target=read, daemon=True)
        th.start()
        wait_for(lambda: bridge._clients and len(bridge._clients) == 2, 20.0,
                 "both clients subscribed")
        took: list[float] = []
        k = 0

        def flood(n: int) -> None:
            nonlocal k
            for _ in range(n):
                k += 1
                t0 = time.perf_counter()
                bridge._on_sample(_Sample("hil/auv1/plant/nav", _nav(k)))
                took.append(time.perf_counter() - t0)
                if k % 20 == 0:  # a pace the worker keeps up with (the rig's is far lower):
                    time.sleep(0.002)  # what is lost is the stalled client's, not the queue's

        wait_for(lambda: flood(200) or bridge.counters.get("clients.outbox_full"), 60.0,
                 "the stalled client's outbox to fill", poll=0.0)
        before = got["n"]
        flood(500)
        wait_for(lambda: got["n"] >= before + 400, 30.0, "the healthy client's messages")
        stop.set()
    finally:
        stalled.close()
        healthy.close()
    took.sort()
    print(f"callback p50 {took[len(took) // 2] * 1e6:.0f} us, p99 "
          f"{took[int(len(took) * 0.99)] * 1e6:.0f} us, max {took[-1] * 1e3:.1f} ms")
    # a hand-over, whatever the stalled client does: no wait beyond a thread switch (GIL)
    # (a bound far above a hand-over, far below a wait on the stalled client: the speed
    # itself is the benchmark's, docs/benchmarks.md)
    assert took[int(len(took) * 0.99)] < 0.05 and took[-1] < 0.5
    assert bridge.counters.get("drop.queue", 0) == 0
    wait_for(lambda: bridge.decoder.ok.get("plant/nav") == k, 20.0, "every sample decoded")
    diag = bridge.diag_message()
    assert diag["counters"]["clients.outbox_full"] >= 1
    assert diag["counters"]["rx.plant/nav"] == k


def _truth(k: int) -> dict:
    vals = {f.name: 0.0 for f in MESSAGES["truth"].fields}
    vals.update(k=k, t=k * 0.1, x=float(k))
    return vals


def test_the_topics_of_every_step_are_received_only_while_a_client_needs_them(tmp_path):
    """Against a real Zenoh publisher (the test plays the plant): with no client the bridge
    subscribes to the clock, not to nav or truth; a client on /scene makes it subscribe to
    truth (the pose) and receive it, not nav; /log adds nav (the hang rule's input); when the
    client leaves, both subscriptions go."""
    scn = load_scenario("figure8", {"rig": isolated_rig(tmp_path.name)})
    with Participant("plant", scn.rig) as plant:
        b = ViewBridge(scn, port=0, run_dir=tmp_path, max_rate=0).start()
        c = None
        try:
            def watched(name: str) -> bool:
                return plant.publisher("plant", name).matching_status.matching

            wait_for(lambda: watched("clock"), 20.0, "the view to subscribe to the clock")
            wait_for(lambda: plant.publish("clock", {"k": 1, "t": 0.1, "dt": 0.1, "stop": False}) or
                     b.decoder.ok.get("plant/clock"), 20.0, "a clock tick received", poll=0.1)
            assert not watched("truth") and not watched("nav")
            assert b.diag_message()["stats"]["subscriptions.on_demand"] == 0
            c = RawClient("127.0.0.1", b.port)
            chans = c.channels()
            c.subscribe([chans["/scene"]])
            wait_for(lambda: watched("truth"), 20.0, "truth subscribed for the scene")
            assert not watched("nav")
            wait_for(lambda: plant.publish("truth", _truth(2)) or
                     b.decoder.ok.get("plant/truth"), 20.0, "a truth received", poll=0.1)
            c.subscribe([chans["/log"]])
            wait_for(lambda: watched("nav"), 20.0, "nav subscribed for /log")
            c.close()
            c = None
            wait_for(lambda: not watched("nav") and not watched("truth"), 20.0,
                     "both left when the client did")
            assert watched("clock")
            assert b.diag_message()["stats"]["subscriptions.on_demand"] == 0
        finally:
            if c is not None:
                c.close()
            b.close()


def test_a_hang_is_judged_only_on_topics_subscribed(bridge):
    """The controller's command silent while nav flows is a hang only while the bridge is
    subscribed to both (a topic nobody watches is not silent, just not received)."""
    b = bridge
    b.stop.set()  # the worker ends: this test turns the hang check by hand
    for th in b._threads:
        th.join(timeout=5.0)
    now = time.monotonic()
    b.started, b._alive["controller"] = True, True
    b._last_seen.update({"controller/command": now - 30.0, "plant/nav": now - 0.01})
    b._check_hangs(now)
    assert b.counters.get("events.node_hung", 0) == 0  # neither is subscribed
    b._demand_subs.update(command=None, nav=None)  # as if subscribed (none to undeclare)
    b._check_hangs(now)
    assert b.counters["events.node_hung"] == 1 and "controller" in b._hung


def test_nodes_leaving_after_the_runs_end_are_not_gone(bridge):
    """A node whose liveliness goes before the plant's last tick is gone (an error, counted);
    after it, it left with the run (the launcher stops the nodes when the plant is done)."""
    b = bridge
    b.stop.set()
    for th in b._threads:
        th.join(timeout=5.0)
    for name in ("driver", "controller"):
        b._handle_alive(name, True)
    b._handle_alive("driver", False)
    assert b.counters["events.node_gone"] == 1
    b._on_clock("plant", {"t": 30.0, "k": 300, "stop": True}, time.monotonic())
    b._handle_alive("controller", False)
    assert b.counters["events.node_gone"] == 1


def test_the_trail_is_sent_when_it_grew_at_most_at_its_rate(bridge, monkeypatch):
    """Every scene update poses the vehicle; the trail (up to 1,200 points, the costly part)
    rides along only when it grew, at most TRAIL_HZ, and at once for a new subscriber."""
    import foxglove.messages as fm

    from hil.rig.view import TRAIL_HZ

    # the SDK's messages keep their fields to themselves: the scene's entities as plain
    # records, to look at what one update holds
    monkeypatch.setattr(fm, "SceneEntity", lambda **kw: types.SimpleNamespace(**kw))
    monkeypatch.setattr(fm, "LinePrimitive", lambda **kw: types.SimpleNamespace(**kw))
    monkeypatch.setattr(fm, "SceneUpdate", lambda **kw: types.SimpleNamespace(**kw))
    b = bridge
    b.stop.set()
    for th in b._threads:
        th.join(timeout=5.0)
    sent: list = []

    class _Ch:
        def has_sinks(self) -> bool:
            return True

        def log(self, update, log_time=None) -> None:
            sent.append({e.id: e for e in update.entities})

    b.scene_ch = _Ch()
    msg = {f.name: 0.0 for f in MESSAGES["truth"].fields}
    b._trail.extend([(0.0, 0.0, 0.0), (1.0, 0.0, 0.0)])
    b._trail_n = 2

    def scene(at: float) -> set:
        b._publish_scene(msg, at)
        return set(sent[-1])

    assert scene(100.0) >= {"vehicle", "trail"}
    assert "trail" not in scene(100.1)  # it did not grow
    b._trail.append((2.0, 0.0, 0.0))
    b._trail_n += 1
    assert "trail" not in scene(100.2)  # it grew, but too soon
    assert "trail" in scene(100.0 + 1.0 / TRAIL_HZ + 0.01)
    assert len(sent[-1]["trail"].lines[0].points) == 3
    b.client_seen(7, "/scene", True)  # someone new: the trail with the next scene
    assert "trail" in scene(100.0 + 1.0 / TRAIL_HZ + 0.02)
    assert all("vehicle" in s for s in sent)


def test_a_can_link_event_is_a_log_line(bridge):
    """driver/bus and devices/bus events (a CAN link down, back up) become /log lines."""
    seen: list = []
    bridge._event = lambda name, level, text, force=False: seen.append((name, level, text))
    for state, down_s in (("down", 0.0), ("up", 2.03)):
        msg = {"t": 5.0, "state": state, "reason": "ENETDOWN: Network is down",
               "down_s": down_s, "interface": "socketcan", "channel": "vcan0",
               "t_unix": time.time()}
        bridge._on_sample(_Sample("hil/auv1/driver/bus", encode("bus_event", msg)))
    wait_for(lambda: len(seen) >= 2, 20.0, "two /log lines")
    assert seen[0][:2] == ("driver", "error") and "vcan0 down (ENETDOWN" in seen[0][2]
    assert seen[1][:2] == ("driver", "info") and "back up after 2.03 s" in seen[1][2]


def test_malformed_client_messages_get_answers_never_a_crash(bridge):
    """Garbage, unknown ops, unknown channels, parameters of no node or of two nodes, a NaN:
    each is refused or ignored; the server keeps serving the next client."""
    c = RawClient("127.0.0.1", bridge.port)
    try:
        c.channels()
        for text in ("not json", "{}", '{"op": "launchMissiles"}', '{"op": "subscribe"}',
                     '{"op": "subscribe", "subscriptions": [{"id": 1, "channelId": 99999}]}',
                     '{"op": "getParameters", "parameterNames": [1, null]}',
                     '{"op": "setParameters", "parameters": "all"}'):
            c.send_text(text)
        c.send_binary(b"\x01\x02garbage")
    finally:
        c.close()
    c = RawClient("127.0.0.1", bridge.port)
    try:
        c.channels()
        c.send_json({"op": "setParameters", "id": "bad", "parameters": [
            {"name": "nonsense", "value": 1.0}, {"name": "controller.K_y", "value": 0.3}]})
        st = c.recv_json_until("status")
        assert "not a parameter of the rig: nonsense" in st["message"] and st["level"] == 2
        assert c.recv_json_until("parameterValues")["id"] == "bad"
        c.send_json({"op": "setParameters", "id": "two", "parameters": [
            {"name": "plant.current_speed", "value": 0.1}, {"name": "controller.K_y",
                                                             "value": 0.3}]})
        assert "one node's parameters at a time" in c.recv_json_until("status")["message"]
        c.send_text('{"op": "setParameters", "id": "nan", "parameters": '
                    '[{"name": "controller.K_y", "value": NaN}]}')
        c.send_json({"op": "getParameters", "id": "still", "parameterNames": ["x.y"]})
        reply = c.recv_json_until("parameterValues")
        while reply.get("id") != "still":
            reply = c.recv_json_until("parameterValues")
        assert reply["parameters"] == []
    finally:
        c.close()
    assert bridge.counters["param.sets_refused"] >= 2
    assert bridge.counters["param.unknown_names"] >= 1
    assert not bridge.counters.get("listener_errors")
    assert not bridge.counters.get("worker_errors")


def test_read_only_view_refuses_every_set_with_the_reason(tmp_path):
    import foxglove

    scn = load_scenario("figure8", {"rig": isolated_rig(tmp_path.name)})
    b = ViewBridge(scn, port=0, read_only=True, user="viewer", run_dir=tmp_path).start()
    try:
        b._values["controller"] = {"K_y": 0.216}  # as a parameter event would leave them
        out = b.set_parameters(7, [foxglove.Parameter("controller.K_y", value=0.3)])
        assert [(p.name, p.get_value()) for p in out] == [("controller.K_y", 0.216)]
        assert b.counters["param.sets_refused"] == 1
        got = b.get_parameters(["controller.K_y"])  # no query: the last values seen
        assert [(p.name, p.get_value()) for p in got] == [("controller.K_y", 0.216)]
    finally:
        b.close()
    diag = json.loads((tmp_path / "view-diag.json").read_text())
    assert diag["node"] == "view" and diag["counters"]["param.sets_refused"] == 1


def test_param_names_and_the_body_rotation():
    assert split_param_name("controller.K_y") == ("controller", "K_y")
    assert split_param_name("driver.jitter.low") == ("driver", "jitter.low")
    for bad in ("K_y", "nobody.K_y", "controller.", None, 3):
        assert split_param_name(bad) is None
    x, y, z, w = _quat_zyx(0.0, 0.0, math.pi / 2)  # heading east: body x along world y
    assert (x, y) == (0.0, 0.0) and z == pytest.approx(math.sqrt(0.5)) == w


def _layout_topics(layout: dict) -> set[str]:
    """Every topic a layout's panels name (topic fields and message paths)."""
    found: set[str] = set()

    def walk(o: object, key: str = "") -> None:
        if isinstance(o, dict):
            if key == "topics":  # the 3-D panel's settings per topic
                found.update(o)
            for k, v in o.items():
                walk(v, k)
        elif isinstance(o, list):
            for v in o:
                walk(v, key)
        elif isinstance(o, str):
            if key in ("topic", "topicName", "messagePath", "value", "path", "topicPath",
                       "topicToRender", "diffTopicPath"):
                m = re.match(r'^"([^"]+)"|^(/?[A-Za-z0-9_][A-Za-z0-9_/]*)(?=[.\[{]|$)', o)
                if m and ("/" in (m.group(1) or m.group(2) or "")):
                    found.add(m.group(1) or m.group(2))

    walk(layout)
    return found


def test_layout_names_only_channels_the_bridge_advertises():
    layout = json.loads(LAYOUT.read_text())
    assert {"configById", "layout"} <= set(layout)
    kinds = {k.split("!")[0] for k in layout["configById"]}
    assert {"3D", "Plot", "Parameters", "RawMessages", "StateTransitions", "RosOut"} <= kinds
    topics = _layout_topics(layout["configById"])
    advertised = set(channel_topics("auv1"))
    assert topics, "the layout names no topic"
    assert topics <= advertised, topics - advertised
    for t in ("hil/auv1/controller/command", "hil/auv1/driver/applied", "/scene", "/tf"):
        assert t in topics

    def panel_ids(node: object) -> set[str]:
        if isinstance(node, str):
            return {node}
        if isinstance(node, dict):
            return panel_ids(node["first"]) | panel_ids(node["second"])
        return set()

    assert panel_ids(layout["layout"]) == set(layout["configById"])


# ----------------------------------------------------------------------------- the reference client


def _skip(why: str) -> None:
    """A skip that says why — a failure in CI (.ci/run sets HIL_REQUIRE_NODE=1)."""
    if os.environ.get("HIL_REQUIRE_NODE") == "1":
        pytest.fail(why)
    pytest.skip(why)


def _node_client() -> Path:
    """tests/js with @foxglove/ws-protocol installed from its lock file (npm ci), or a skip
    that says why."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        _skip("node and npm are needed for the reference client @foxglove/ws-protocol "
              "(Debian: apt-get install nodejs npm)")
    if not (JS / "node_modules" / "@foxglove" / "ws-protocol" / "package.json").exists():
        r = subprocess.run([npm, "ci", "--no-audit", "--no-fund"], cwd=JS, capture_output=True,
                           text=True, timeout=600)
        if r.returncode != 0:
            _skip(f"npm ci in tests/js failed (no registry reachable?): {r.stderr[-400:]}")
    return JS / "client.js"


def _node_run(url: str, script: dict, timeout: float = 120.0) -> dict:
    r = subprocess.run(["node", str(_node_client()), url, json.dumps(script)],
                       capture_output=True, text=True, timeout=timeout)
    assert r.stdout, r.stderr
    out = json.loads(r.stdout.splitlines()[-1])
    assert r.returncode == 0 and not out["errors"], (out["errors"], r.stderr[-2000:])
    return out


def _log_texts(raw: list[str]) -> list[str]:
    """The message field (3) of protobuf foxglove.Log payloads (base64)."""
    import base64

    out = []
    for b64 in raw:
        data, i = base64.b64decode(b64), 0
        while i < len(data):
            tag, i = _varint(data, i)
            field, wire = tag >> 3, tag & 7
            if wire == 0:
                _, i = _varint(data, i)
            elif wire == 2:
                n, i = _varint(data, i)
                if field == 3:
                    out.append(data[i:i + n].decode())
                i += n
            elif wire == 5:
                i += 4
            elif wire == 1:
                i += 8
            else:
                break
    return out


def _varint(data: bytes, i: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        b = data[i]
        i += 1
        value |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return value, i


@pytest.mark.slow  # a wall-clock hil launch --view and node
def test_reference_client_watches_and_tunes_a_live_rig(tmp_path, procs):
    """@foxglove/ws-protocol 0.8.0 (offering the SDK's subprotocol foxglove.sdk.v1) against a
    wall-clock `hil launch --view`: every channel advertised with a JSON schema that parses,
    >= 9 nav messages a second in simulated time stamps, the scene and its transforms, every
    controller parameter, K_y set (accepted: in run.mcap's audit under the client's name,
    acting from the controller's next step) and K_r = -1 refused with the poles, values
    unchanged, the refusal on /log."""
    _node_client()
    from hil.params.declarations import DECLARATIONS
    from hil.rig.recorder import read_mcap

    rig = isolated_rig(tmp_path.name)
    port = reserve_ports()
    run = tmp_path / "run"
    proc = procs.hil("launch", "figure8", "--clock", "wall", "--duration", "300", "--quiet",
                     "--no-plots", "--out", str(run), "--view", str(port),
                     *sum((["--set", s] for s in as_sets(rig)), []), log=tmp_path / "launch.out")
    wait_for(lambda: "ws://" in ((run / "view.log").read_text() if (run / "view.log").exists()
                                 else "") or proc.poll() is not None, 90.0, "hil view to serve")
    assert proc.poll() is None, (tmp_path / "launch.out").read_text()
    url = f"ws://127.0.0.1:{port}"
    scn = load_scenario(run / "scenario.toml")
    from hil.params.client import ParamClient

    with ParamClient(scn.rig) as pc:  # the plant stepping (the controller's service answers)
        wait_for(lambda: _k(pc) >= 20, 90.0, "the controller at step 20", poll=0.2)
    nav, scene, tf = "hil/auv1/plant/nav", "/scene", "/tf"
    out = _node_run(url, {
        "subscribe": [nav, scene, tf, "/log"], "collect_s": 4.0,
        "get": [], "sets": [[{"name": "controller.K_y", "value": 0.3}],
                            [{"name": "controller.K_r", "value": -1}]],
        "after_set_get": ["controller.K_y", "controller.K_r"], "linger_s": 1.0,
        "raw_topics": ["/log"]})
    assert out["serverInfo"]["name"] == "hil view auv1"
    assert {"parameters", "time"} <= set(out["serverInfo"]["capabilities"])
    topics = {c["topic"]: c for c in out["channels"]}
    assert set(topics) >= set(channel_topics("auv1"))
    for t in TOPICS:
        c = topics[t.key("auv1")]
        assert c["schemaEncoding"] == "jsonschema" and c["schema"] == message_schema(
            t.message)[1]
        assert c["schema"]["type"] == "object" and "properties" in c["schema"]
    # the nav stream: >= 9 a second of wall time, stamped in simulated time (0.1 s apart)
    window = (out["collectEnd"] - out["collectStart"]) / 1000.0
    assert out["counts"][nav] / window >= 9.0, (out["counts"][nav], window)
    stamps = out["logTimes"][nav]
    steps = [(b - a) / 1e9 for a, b in zip(stamps, stamps[1:])]
    assert all(abs(s - 0.1) < 1e-6 for s in steps), steps[:10]
    assert stamps[-1] / 1e9 < 300.0  # simulated seconds since the run's start, not the epoch
    first = out["firstMessage"][nav]
    assert set(first) == set(MESSAGES["nav"].names)
    assert out["counts"][scene] >= 5 and out["counts"][tf] >= 5 and out["times"] > 0
    # every controller parameter, by name, with its value
    got = {p["name"]: p.get("value") for p in out["get"]["parameters"]}
    names = {f"controller.{s.name}" for s in DECLARATIONS["controller"]}
    assert names <= set(got)
    assert got["controller.K_y"] == 0.216 and got["controller.K_r"] == 1.8
    ok, bad = out["sets"]
    assert ok["parameters"] == [{"name": "controller.K_y", "type": "float64", "value": 0.3}]
    assert bad["parameters"] == [{"name": "controller.K_r", "type": "float64", "value": 1.8}]
    refusals = [s["message"] for s in out["status"]]
    assert any("K_r" in m and "poles" in m and "not Hurwitz" in m for m in refusals), refusals
    after = {p["name"]: p["value"] for p in out["after"]["parameters"]}
    assert after == {"controller.K_y": 0.3, "controller.K_r": 1.8}
    logs = _log_texts(out.get("raw", {}).get("/log", []))
    assert any("REFUSED" in m and "poles" in m for m in logs), logs
    assert any("K_y 0.216 -> 0.3" in m for m in logs), logs
    proc.terminate()
    assert proc.wait(timeout=90) == 130
    events, cmds = [], []
    for topic, _, m in read_mcap(run / "run.mcap"):
        if topic == "hil/auv1/controller/param":
            events.append((len(cmds), m))
        elif topic == "hil/auv1/controller/command":
            cmds.append(m["k"])
    assert [e["outcome"] for _, e in events] == ["accepted", "refused"]
    (n_before, acc), (_, ref) = events
    assert acc["who"].startswith("foxglove client") and "hil view" in acc["who"]
    assert acc["new"] == {"K_y": 0.3} and acc["old"] == {"K_y": 0.216}
    assert "poles" in ref["refused"]["K_r"] and ref["values"]["K_r"] == 1.8
    # it acts from the controller's next step: the one after the last command before the set
    assert cmds[n_before - 1] < acc["k"] <= cmds[n_before - 1] + 2
    assert any(k >= acc["k"] for k in cmds[n_before:])
    diag = json.loads((run / "view-diag.json").read_text())
    assert diag["counters"]["param.sets_accepted"] == 1
    assert diag["counters"].get("drop.queue", 0) == 0


def _k(pc) -> int:
    try:
        return int(pc.get("controller")["controller"]["k"])
    except Exception:
        return -1


@pytest.mark.slow  # a wall-clock hil launch in the secure profile, hil view, node
def test_secure_viewer_credentials_make_the_panel_read_only(tmp_path, procs):
    _node_client()
    from hil.transport.secure import init_profile

    sec = tmp_path / "secrets"
    init_profile(sec)
    rig = isolated_rig(tmp_path.name)
    sets = sum((["--set", s] for s in as_sets(rig)), []) + ["--set", f"rig.secure={sec}"]
    run = tmp_path / "run"
    procs.hil("launch", "figure8", "--clock", "wall", "--duration", "300", "--quiet",
              "--no-plots", "--out", str(run), *sets, log=tmp_path / "launch.out")
    wait_for(lambda: (run / "scenario.toml").exists(), 60.0, "the run to start")
    port = reserve_ports()
    view = procs.hil("view", str(run / "scenario.toml"), "--port", str(port), "--credentials",
                     str(sec / "viewer.credentials"), *sets, stdout=subprocess.PIPE,
                     stderr=subprocess.PIPE, text=True, env=dict(os.environ,
                                                                 PYTHONUNBUFFERED="1"))
    line = view.stderr.readline()
    assert "read-only" in line and f"ws://127.0.0.1:{port}" in line, line
    out = _node_run(f"ws://127.0.0.1:{port}", {
        "subscribe": ["hil/auv1/plant/truth"], "collect_s": 2.0,
        "sets": [[{"name": "controller.K_y", "value": 0.3}]], "raw_topics": []})
    assert out["counts"]["hil/auv1/plant/truth"] > 5  # telemetry reaches the read-only user
    assert any("read-only view (credentials of viewer)" in s["message"] for s in out["status"])
    assert all(p["name"] != "controller.K_y" or p.get("value") != 0.3
               for p in out["sets"][0]["parameters"])
    from dataclasses import replace

    from hil.params.client import ParamClient
    from hil.transport.secure import client_overrides

    scn = load_scenario(run / "scenario.toml")
    auth = client_overrides(sec / "tuner.credentials")
    with ParamClient(replace(scn.rig, zenoh={**auth, **dict(scn.rig.zenoh)})) as tuner:
        assert tuner.get("controller")["controller"]["values"]["K_y"] == 0.216  # unchanged


def test_the_views_own_channels_are_listed():
    assert set(CHANNELS) == {"/can", "/log", "/scene", "/tf", "/view/diag"}
