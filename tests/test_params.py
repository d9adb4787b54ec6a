"""Live parameters: declarations, validation, atomic sets, the Zenoh service, the CLI, audit."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest

from hil.params.declarations import (
    DECLARATIONS,
    controller_table,
    devices_table,
    driver_table,
    flatten,
    markdown_table,
    plant_table,
    scenario_changes,
    to_scenario,
)
from hil.scenario.loader import ScenarioError, load_scenario
from hil.testing import as_sets, isolated_rig, wait_for

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scn():
    return load_scenario("figure8", {})


def _tables(scn):
    from hil.scenario.actuation import device_config, driver_config

    return {"controller": controller_table(scn.controller), "plant": plant_table(scn),
            "driver": driver_table(*driver_config(scn)),
            "devices": devices_table(device_config(scn))}


# ----------------------------------------------------------------------------- pure tables


def test_a_multi_set_is_all_or_nothing(scn):
    t = controller_table(scn.controller)
    before = dict(t.values)
    r = t.set({"K_y": 0.3, "window": 0})
    assert not r.accepted and set(r.refused) == {"window"}
    assert "outside [1, 100000]" in r.refused["window"]
    assert t.values == before and t.version == 0
    r = t.set({"K_y": 0.3, "K_psi": 1.2, "window": 64})
    assert r.accepted and r.version == 1 and r.old == {"K_y": 0.216, "K_psi": 1.08, "window": 128}
    assert t.obj.gains.K_y == 0.3 and t.obj.gains.K_psi == 1.2 and t.obj.window == 64


def test_unstable_gains_refused_naming_polynomial_and_poles(scn):
    t = controller_table(scn.controller)
    r = t.set({"K_y": 0.3, "K_r": -1.0})
    assert not r.accepted
    why = r.refused["K_r"]
    assert "p_cy" in why and "poles" in why and "not all Re < 0" in why
    assert t.obj.gains.K_r == 1.8 and t.version == 0


@pytest.mark.parametrize("name,value,match", [
    ("window", 1.5, "integer"), ("window", True, "integer"), ("window", "64", "integer"),
    ("beta_u", 1.2, "outside"), ("beta_q", -0.1, "outside"), ("m_u", 0.0, "outside"),
    ("m_q", math.nan, "finite"), ("K_y", math.inf, "finite"), ("anti_windup", 1, "true or false"),
    ("sign", "sometimes", "one of"), ("attitude", "paper", "read-only"),
    ("period", 0.05, "read-only"), ("nonsense", 1.0, "unknown parameter"),
])
def test_bad_values_refused_with_the_reason(scn, name, value, match):
    t = controller_table(scn.controller)
    r = t.set({name: value})
    assert not r.accepted and match in r.refused[name if name != "nonsense" else "nonsense"]
    assert t.version == 0


def test_integral_floats_are_integers(scn):
    t = controller_table(scn.controller)
    assert t.set({"window": 64.0}).accepted and t.obj.window == 64
    assert isinstance(t.values["window"], int)


def test_compare_and_set(scn):
    t = controller_table(scn.controller)
    assert t.set({"K_y": 0.25}, expect_version=0).accepted
    r = t.set({"K_y": 0.2}, expect_version=0)
    assert not r.accepted and "version is 1" in r.refused["*"]
    assert t.values["K_y"] == 0.25
    assert not t.set({"K_y": 0.2}, expect_version="1").accepted
    assert t.set({"K_y": 0.2}, expect_version=1).accepted and t.version == 2


def test_driver_refuses_limits_beyond_the_dbc_ceilings_and_bad_jitter(scn):
    t = _tables(scn)["driver"]
    r = t.set({"n_max": 2500.0})
    assert not r.accepted and "hardware ceiling 2000" in r.refused["n_max"]
    r = t.set({"fin_max_deg": 50.0})
    assert not r.accepted and "ceiling" in r.refused["fin_max_deg"]
    r = t.set({"jitter.distribution": "uniform", "jitter.low": 0.02, "jitter.high": 0.01})
    assert not r.accepted and "low" in r.refused["jitter.low"]
    r = t.set({"watchdog_timeout": 1.0})
    assert not r.accepted and "restart" in r.refused["watchdog_timeout"]
    r = t.set({"jitter.distribution": "uniform", "jitter.low": 0.002, "jitter.high": 0.02,
               "n_max": 1200.0})
    assert r.accepted
    cfg, jit = t.obj
    assert cfg.thruster.n_max == 1200.0 and (jit.distribution, jit.low, jit.high) == (
        "uniform", 0.002, 0.02)


def test_device_faults_validated_and_built(scn):
    t = _tables(scn)["devices"]
    r = t.set({"esc.fault": "late_reply"})
    assert not r.accepted and "delay > 0" in r.refused["esc.fault"]
    assert t.set({"esc.fault": "late_reply", "esc.delay": 0.05, "fin2.fault": "stuck"}).accepted
    assert t.obj["esc"].mode == "late_reply" and t.obj["esc"].delay == 0.05
    assert t.obj["fin2"].mode == "stuck" and t.obj["fin1"].mode == "none"
    assert not t.set({"fin1.fault": "overtemp"}).accepted  # servos do not overheat


def test_plant_current_and_noise(scn):
    t = plant_table(scn)
    assert t.obj[0] == pytest.approx(scn.current) and t.obj[1] == scn.sensors
    assert t.set({"current_speed": 0.2, "current_direction_deg": 90.0, "pos_std": 0.1}).accepted
    cur, sens = t.obj
    assert cur == pytest.approx((0.0, 0.2, 0.0), abs=1e-12) and sens.pos_std == 0.1
    assert not t.set({"current_speed": -0.1}).accepted
    assert not t.set({"seed": 3}).accepted


def test_dump_maps_back_to_the_same_values(scn):
    tables = _tables(scn)
    for t in tables.values():
        assert t.version == 0
    values = {n: t.values for n, t in tables.items()}
    frag = to_scenario(values)
    per_node, unknown = scenario_changes(flatten(frag))
    assert not unknown
    for node, changes in per_node.items():
        for k, v in changes.items():
            assert values[node][k] == v, (node, k)
    # and a scenario accepts the dump as it is
    again = load_scenario("figure8", frag)
    assert again.controller == scn.controller


def test_every_declared_scenario_key_is_a_real_scenario_key(scn):
    from dataclasses import fields

    from plant.sensors import SensorConfig

    flat = flatten(scn.raw)
    for node, specs in DECLARATIONS.items():
        for s in specs:
            key = s.scenario_key
            if key.startswith("sensors."):
                assert key[8:] in {f.name for f in fields(SensorConfig)}, key
                continue
            if key.startswith(("rig.jitter.", "rig.devices.", "rig.driver.", "controller.m_",
                               "controller.gains.")):
                continue  # free-form tables, validated downstream (tested above)
            assert key in flat, (node, s.name, key)


def test_readme_parameter_table_is_the_declarations():
    assert markdown_table() in (ROOT / "README.md").read_text()


def test_schedule_keys_go_through_the_tables():
    with pytest.raises(ScenarioError, match="cannot change during a run"):
        load_scenario("figure8", {"schedule": [{"t": 5.0, "set": {"vehicle.name": "x"}}]})
    with pytest.raises(ScenarioError, match="restart"):
        load_scenario("figure8", {"schedule": [{"t": 5.0, "set": {
            "rig.driver.watchdog_timeout": 1.0}}]})
    with pytest.raises(ScenarioError, match="not Hurwitz"):
        load_scenario("figure8", {"schedule": [{"t": 5.0, "set": {
            "controller.gains.K_r": -1.0}}]})
    s = load_scenario("figure8", {"schedule": [{"t": 5.0, "set": {
        "rig.jitter.distribution": "constant", "rig.jitter.delay": 0.01,
        "limits.n_max": 1300.0, "controller.gains.K_y": 0.3}}]})
    per_node, _ = scenario_changes(s.schedule_sets[0][1])
    assert per_node == {"driver": {"jitter.distribution": "constant", "jitter.delay": 0.01,
                                   "n_max": 1300.0},
                        "controller": {"n_max": 1300.0, "K_y": 0.3}}


# ----------------------------------------------------------------------------- Zenoh service


def _node_proc(tmp_path, node="controller", duration=60.0):
    rig = isolated_rig(tmp_path.name)
    p = subprocess.Popen([sys.executable, "-m", "hil", "node", node, "figure8",
                          "--duration", str(duration), *sum((["--set", s] for s in
                                                             as_sets(rig)), [])],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    return rig, p


def _client(rig, **kw):
    from hil.params.client import ParamClient

    scn = load_scenario("figure8", {"rig": rig})
    return ParamClient(scn.rig, **kw)


def _service(c, node):
    """``node``'s parameter service's answer to a get, or None while it does not answer."""
    try:
        return c.get(node)[node]
    except Exception:
        return None


def _wait_service(c, node, timeout=60.0):
    return wait_for(lambda: _service(c, node), timeout, f"{node}'s parameter service to answer")


@pytest.fixture(scope="module")
def controller_node(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pnode")
    rig, p = _node_proc(tmp, "controller", 90.0)
    try:
        with _client(rig) as c:
            _wait_service(c, "controller")
        yield rig
    finally:
        p.terminate()
        p.wait(timeout=10)


@pytest.mark.slow  # a `hil node` process (controller_node)
def test_two_concurrent_clients_never_mix(controller_node):
    """100 multi-sets each: every reply is an outcome, accepted versions strictly increase,
    the final state is one client's last accepted set, and no event shows mixed values."""
    rig = controller_node
    events: list[dict] = []
    families = {"A": lambda i: {"K_y": 0.10 + 0.001 * i, "K_psi": 1.0, "K_r": 1.8},
                "B": lambda i: {"K_y": 0.20 + 0.001 * i, "K_psi": 1.3, "K_r": 2.0}}
    replies: dict[str, list[dict]] = {"A": [], "B": []}
    with _client(rig) as watcher:
        sub = watcher.watch(events.append, "controller")
        with _client(rig, who="probe") as probe:  # the event: the watch sees a set's event
            k_y = probe.get("controller")["controller"]["values"]["K_y"]

            def watched():
                probe.set("controller", {"K_y": k_y})  # a set to the value it has
                return any(e["who"] == "probe" for e in events)

            wait_for(watched, 60.0, "the watcher to receive parameter events", poll=0.2)

        def work(name):
            with _client(rig, who=f"client-{name}") as c:
                for i in range(100):
                    replies[name].append(c.set("controller", families[name](i)))

        ths = [threading.Thread(target=work, args=(n,)) for n in "AB"]
        for th in ths:
            th.start()
        for th in ths:
            th.join(timeout=120)
        wait_for(lambda: sum(e["who"].startswith("client-") for e in events) >= 200, 60.0,
                 "the events of the 200 sets at the watcher")
        final = watcher.get("controller")["controller"]
        sub.undeclare()
    assert all(len(v) == 100 for v in replies.values())
    assert all(r["outcome"] in ("accepted", "refused") for v in replies.values() for r in v)
    accepted = sorted((r["version"], n, r["new"]) for n, v in replies.items() for r in v
                      if r["outcome"] == "accepted")
    versions = [a[0] for a in accepted]
    assert len(versions) == len(set(versions)) == 200  # no CAS: every set lands, one at a time
    for v in replies.values():
        vs = [r["version"] for r in v]
        assert vs == sorted(vs)
    last_version, _, last_new = accepted[-1]
    assert final["version"] == last_version
    assert {k: final["values"][k] for k in last_new} == last_new

    def family(values):
        return [n for n, f in families.items()
                if values["K_psi"] == f(0)["K_psi"] and values["K_r"] == f(0)["K_r"]]

    mine = [e for e in events if e["who"].startswith("client-")]
    assert len(mine) == 200
    for e in mine:
        assert family(e["values"]) == [e["who"][-1]]  # never K_psi of one, K_r of the other


@pytest.mark.slow  # a `hil node` process (controller_node)
def test_compare_and_set_over_zenoh(controller_node):
    with _client(controller_node) as c:
        v = c.get("controller")["controller"]["version"]
        assert c.set("controller", {"beta_u": 0.6}, expect_version=v)["outcome"] == "accepted"
        r = c.set("controller", {"beta_u": 0.5}, expect_version=v)
        assert r["outcome"] == "refused" and f"version is {v + 1}" in r["refused"]["*"]
        assert c.get("controller", ["beta_u"])["controller"]["values"] == {"beta_u": 0.6}


@pytest.mark.parametrize("payload,match", [
    (b"\xc1\xc1garbage", "not msgpack"),
    (msgpack.packb([1, 2, 3]), "'values' map"),
    (msgpack.packb({"values": {"K_y": "0.3"}}), "expected a number"),
    (msgpack.packb({"values": {"no_such": 1.0}}), "unknown parameter"),
    (msgpack.packb({"values": {}}), "non-empty"),
    (msgpack.packb({"values": {"K_y": 0.3}, "admin": True}), "unknown request field"),
    (msgpack.packb({"values": {"window": 2 ** 64 - 1}}), "outside"),
    (b"\x00" * 20000, "exceeds"),
    (None, "needs a msgpack payload"),
])
@pytest.mark.slow  # a `hil node` process (controller_node)
def test_malformed_sets_are_refused_and_the_node_keeps_serving(controller_node, payload, match):
    import zenoh

    from hil.transport.topics import param_key

    with _client(controller_node) as c:
        before = c.get("controller")["controller"]
        kw = {"timeout": 3.0, "consolidation": zenoh.ConsolidationMode.NONE}
        if payload is not None:
            kw["payload"] = payload
        replies = [msgpack.unpackb(r.ok.payload.to_bytes()) for r in c.node.session.get(
            f"{param_key(c.vehicle, 'controller')}?op=set", **kw)]
        assert len(replies) == 1
        r = replies[0]
        assert r["outcome"] == "refused" and any(match in v for v in r["refused"].values()), r
        after = c.get("controller")["controller"]
        assert after["version"] == before["version"] and after["values"] == before["values"]
        bad_op = c.query(param_key(c.vehicle, "controller"), "explode")
        assert bad_op[0]["outcome"] == "refused" and "unknown op" in bad_op[0]["refused"]["*"]


@pytest.mark.parametrize("key", ["hil/{v}/**", "hil/{v}/*/controller", "hil/*/param/controller",
                                 "hil/{v}/param/*", "hil/{v}/param/controller/K_y"])
@pytest.mark.slow  # a `hil node` process (controller_node)
def test_a_set_by_any_key_but_the_nodes_own_is_refused(controller_node, key):
    """A wildcard query reaches the service, but only the node's exact key may set (a viewer
    changed gains with ``hil/auv1/**?op=set`` this way)."""
    import zenoh

    with _client(controller_node) as c:
        before = c.get("controller")["controller"]
        replies = [msgpack.unpackb(r.ok.payload.to_bytes()) for r in c.node.session.get(
            key.format(v=c.vehicle) + "?op=set", payload=msgpack.packb(
                {"values": {"K_y": 0.38}, "who": "wildcard"}), timeout=3.0,
            consolidation=zenoh.ConsolidationMode.NONE) if r.ok is not None]
        assert replies and all(r["outcome"] == "refused" and "exactly" in r["refused"]["*"]
                               for r in replies), replies
        after = c.get("controller")["controller"]
        assert after["version"] == before["version"] and after["values"] == before["values"]


def _hil(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.slow  # a `hil node` process (controller_node) and `hil param` processes
def test_cli_set_get_dump_load(controller_node, tmp_path):
    sets = sum((["--set", s] for s in as_sets(controller_node)), [])
    r = _hil("param", "set", "controller", "K_y=0.3", "K_psi=1.2", "K_r=1.8", *sets)
    assert r.returncode == 0 and "accepted" in r.stdout, r
    assert "K_psi" in r.stdout and "from step" in r.stdout
    r = _hil("param", "set", "controller", "K_r=-2", *sets)
    assert r.returncode == 1 and "REFUSED" in r.stdout and "poles" in r.stdout
    r = _hil("param", "get", "controller", "K_y", "K_r", *sets)
    assert r.returncode == 0 and "controller.K_y = 0.3" in r.stdout and "K_r = 1.8" in r.stdout
    r = _hil("param", "set", "n_max=1000", *sets)  # declared by two nodes: say which
    assert r.returncode == 2 and "controller and driver" in r.stderr
    out = tmp_path / "tuned.toml"
    r = _hil("param", "dump", "controller", "-o", str(out), *sets)
    assert r.returncode == 0 and "K_y = 0.3" in out.read_text()
    # the dump is a scenario fragment: hil sim takes it
    scn = load_scenario("figure8", __import__("tomllib").loads(out.read_text()))
    assert scn.controller.gains.K_y == 0.3
    out.write_text(out.read_text().replace("K_y = 0.3", "K_y = 0.28"))
    r = _hil("param", "load", str(out), "controller", *sets)
    assert r.returncode == 0 and "K_y 0.3 -> 0.28" in r.stdout, r
    r = _hil("param", "load", str(out), *sets)  # limits.* also go to the driver: absent here
    assert r.returncode == 1 and "driver: no answer, skipped" in r.stdout, r
    assert "controller: accepted" in r.stdout
    r = _hil("param", "list", "controller", *sets)
    assert r.returncode == 0 and "window" in r.stdout and "next_step" in r.stdout
    r = _hil("param", "get", *as_sets_unused_port())
    assert r.returncode == 2 and "no rig node reachable" in r.stderr


def as_sets_unused_port():
    return ["--set", f"rig.zenoh_port={isolated_rig('x')['zenoh_port']}", "--timeout", "0.5"]


# `hil param watch` as `python -m hil` runs it, announcing on stderr when its subscriber is in
# place: declared, and a get answered after it over the same link (the node handles a link's
# messages in order, so it has the subscriber by then); the watch prints nothing until an event.
_ANNOUNCED_WATCH = """
import sys
from hil.cli import main
from hil.params.client import ParamClient

watch = ParamClient.watch


def announced(self, callback, node="*"):
    sub = watch(self, callback, node)
    self.get(None if node == "*" else node)
    print("watching", file=sys.stderr, flush=True)
    return sub


ParamClient.watch = announced
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.slow  # a `hil node` process (controller_node) and `hil param watch`
def test_cli_watch_streams_events(controller_node, procs):
    import select

    sets = sum((["--set", s] for s in as_sets(controller_node)), [])
    w = procs.start([sys.executable, "-c", _ANNOUNCED_WATCH, "param", "watch", "controller",
                     "--count", "2", "--json", "--duration", "60", *sets],
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ready, _, _ = select.select([w.stderr], [], [], 60.0)
    assert ready and w.stderr.readline().strip() == "watching", "the watch never subscribed"
    with _client(controller_node, who="watch-test") as c:
        c.set("controller", {"hold_steps": 7})
        c.set("controller", {"hold_steps": 0})
    out, err = w.communicate(timeout=60)
    assert w.returncode == 0, err
    evs = [json.loads(line) for line in out.splitlines()]
    assert [e["outcome"] for e in evs] == ["accepted", "refused"]
    assert evs[0]["new"] == {"hold_steps": 7} and evs[0]["who"] == "watch-test"
    assert "hold_steps" in evs[1]["refused"]


# ----------------------------------------------------------------------------- in a launch


def _commands(run_dir):
    from hil.rig.recorder import read_mcap

    cmds, events = {}, []
    for topic, _, m in read_mcap(run_dir / "run.mcap"):
        if topic.endswith("controller/command"):
            cmds[m["k"]] = (m["n"], m["delta_s"], m["delta_r"])
        elif topic.endswith("/param"):
            events.append(m)
    return cmds, events


@pytest.mark.slow
def test_live_set_in_lockstep_equals_the_same_change_scheduled(tmp_path):
    """A live `hil param set` acts from the step it reports, and the command stream from that
    step on equals a run with the change scheduled at that step. An unstable set before it is
    refused, leaves the gains, and is in the MCAP and the summary."""
    from hil.params.client import ParamClient
    from hil.rig.supervisor import launch

    DURATION = 100.0

    rig = isolated_rig(tmp_path.name)
    # 1001 steps; the sets land mid-run because the plant is held while they go in (below)
    scn = load_scenario("figure8", {"run": {"duration": DURATION}, "rig": rig})
    steps = int(DURATION / scn.controller.period) + 1
    out: dict = {}
    th = threading.Thread(target=lambda: out.setdefault(
        "res", launch(scn, tmp_path / "live", progress=False)), daemon=True)
    th.start()
    with ParamClient(scn.rig) as c:
        wait_for(lambda: (_service(c, "plant") or {"k": -1})["k"] >= 60, 60.0,
                 "the plant at step 60", poll=0.02)
        # hold the plant (it owns lockstep time) while the two sets go in, so they land
        # mid-run however fast the lap runs; the other nodes only wait for its next step
        plant = json.loads((tmp_path / "live" / "pids.json").read_text())["plant"]
        os.kill(plant, signal.SIGSTOP)
        try:
            bad = c.set("controller", {"K_y": 0.3, "K_r": -1.0})
            good = c.set("controller", {"K_y": 0.3, "K_psi": 1.2})
        finally:
            os.kill(plant, signal.SIGCONT)
    th.join(timeout=120)
    res = out["res"]
    assert res.ok, res.summary["nodes"]
    assert bad["outcome"] == "refused" and "poles" in bad["refused"]["K_r"]
    assert good["outcome"] == "accepted" and good["version"] == 1
    assert good["old"] == {"K_y": 0.216, "K_psi": 1.08}  # the refused set changed nothing
    k = good["k"]
    assert 60 <= k < steps - 1
    live, events = _commands(tmp_path / "live")
    assert [e["outcome"] for e in events if e["node"] == "controller"] == ["refused", "accepted"]
    assert [c["outcome"] for c in res.summary["param_changes"]] == ["refused", "accepted"]
    from hil.results.report import _changes, write_report

    assert _changes(tmp_path / "live") == [(good["t"], "controller: K_y=0.3, K_psi=1.2")]
    assert len(write_report(tmp_path / "live")) == 5  # the change is marked on the time plots

    replay = load_scenario("figure8", {"run": {"duration": DURATION}, "rig": isolated_rig("r"),
                                       "schedule": [{"t": k * scn.controller.period, "set": {
                                           "controller.gains.K_y": 0.3,
                                           "controller.gains.K_psi": 1.2}}]})
    res2 = launch(replay, tmp_path / "replay", progress=False)
    assert res2.ok
    sched, ev2 = _commands(tmp_path / "replay")
    assert [(e["source"], e["k"]) for e in ev2] == [("schedule", k)]
    assert sorted(live) == sorted(sched) and len(live) == steps
    assert all(live[j] == sched[j] for j in live)  # identical, step for step
    launch(load_scenario("figure8", {"run": {"duration": DURATION}, "rig": isolated_rig("p")}),
           tmp_path / "plain", progress=False)
    base, _ = _commands(tmp_path / "plain")
    assert all(base[j] == live[j] for j in range(k))  # nothing changed before step k
    assert any(base[j] != live[j] for j in range(k, k + 5))  # and it did from step k on


# ----------------------------------------------------------------------------- secure profile


@pytest.mark.slow
def test_secure_profile_only_the_tuner_sets(tmp_path, procs):
    """No credentials: refused connection; read-only user: connected, telemetry flows, every
    parameter query denied; the tuning user sets. The CLI says which of these happened."""
    from hil.params.client import ParamClient
    from hil.params.service import ParamServiceError
    from hil.transport.secure import client_overrides, init_profile, node_overrides

    sec = tmp_path / "secrets"
    init_profile(sec)
    over = node_overrides(sec, "auv1")
    assert over["scouting/gossip/enabled"] is False
    assert over["access_control"]["default_permission"] == "deny"  # tests/test_secure.py
    rig = {**isolated_rig(tmp_path.name), "secure": str(sec)}
    scn = load_scenario("figure8", {"rig": rig})
    sets = sum((["--set", s] for s in as_sets(rig)), []) + ["--set", f"rig.secure={sec}"]
    # a wall-clock run, ended by SIGTERM once the checks are done (no race with its end)
    proc = procs.hil("launch", "figure8", "--clock", "wall", "--duration", "150", "--quiet",
                     "--no-plots", "--out", str(tmp_path / "run"), *sets,
                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    status = sets + ["--json", "--duration", "1"]
    sets += ["--timeout", "1"]
    from dataclasses import replace

    def client(cred):
        auth = client_overrides(cred) if cred else {}
        return ParamClient(replace(scn.rig, zenoh={**auth, **dict(scn.rig.zenoh)}), timeout=1.0)

    with client(sec / "tuner.credentials") as tuner:
        start = _wait_service(tuner, "controller")
        assert start["values"]["K_y"] == 0.216
        r = _hil("status", *status, "--credentials", str(sec / "viewer.credentials"))
        assert r.returncode == 0, r.stderr  # hil status as a read-only user sees the rig
        snap = json.loads(r.stdout)
        assert all(snap["nodes"][n]["alive"] for n in ("plant", "controller", "driver"))
        assert snap["topics"]["plant/nav"]["rate_hz"] > 0
        with client(None) as anon:
            assert not anon.connected(1.0)
            with pytest.raises(ParamServiceError, match="refused this session"):
                anon.set("controller", {"K_y": 0.3})
        truth = []
        with client(sec / "viewer.credentials") as viewer:
            sub = viewer.node.session.declare_subscriber(
                f"hil/{scn.rig.vehicle}/plant/truth", lambda s: truth.append(1))
            with pytest.raises(ParamServiceError, match="NOT ALLOWED"):
                viewer.set("controller", {"K_y": 0.3})
            with pytest.raises(ParamServiceError, match="NOT ALLOWED"):
                viewer.get("controller")
            r = _hil("param", "set", "controller", "K_y=0.31", "--credentials",
                     str(sec / "viewer.credentials"), *sets)
            assert r.returncode == 2 and "NOT ALLOWED" in r.stderr
            wait_for(lambda: len(truth) > 3, 60.0, "telemetry at the read-only user")
            sub.undeclare()
            # a viewer's forged command: dropped by the driver's access control, never seen
            from hil.transport.messages import MESSAGES, encode
            for k in range(5):
                forged = {f.name: 0.0 for f in MESSAGES["command"].fields}
                forged.update(k=10**6 + k, status=0, n=300.0, delta_r=0.2,
                              t_nav_pub=time.monotonic())
                viewer.node.session.put(f"hil/{scn.rig.vehicle}/controller/command",
                                        encode("command", **forged))
        assert len(truth) > 3  # telemetry keeps flowing to the read-only user
        r = _hil("param", "set", "controller", "K_y=0.31", *sets)
        assert r.returncode == 2 and "refused this session" in r.stderr
        assert tuner.get("controller")["controller"]["values"]["K_y"] == 0.216  # unchanged
        ok = tuner.set("controller", {"K_y": 0.3})
        assert ok["outcome"] == "accepted" and ok["who"]
        assert tuner.get("controller")["controller"]["values"]["K_y"] == 0.3
    proc.terminate()
    assert proc.wait(timeout=60) == 130, proc.stdout.read()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["failed_nodes"] == [] and summary["interrupted"]
    assert summary["rejected_inputs"] == {}  # the viewer's puts never reached a node
    assert not any(k.startswith("auth.rejected") for c in summary["node_counters"].values()
                   for k in c)
    assert [(c["node"], c["new"]) for c in summary["param_changes"]] == [
        ("controller", {"K_y": 0.3})]


# ----------------------------------------------------------------------------- hil sim


def test_sim_applies_scheduled_sensor_and_device_changes_from_their_step():
    from hil.sim.runner import run

    base = {"run": {"duration": 20.0, "command_path": "driver"}}
    plain = run(load_scenario("figure8", base)).columns
    sched = run(load_scenario("figure8", {**base, "schedule": [{"t": 10.0, "set": {
        "sensors.pos_std": 0.5, "rig.devices.faults.fin2.mode": "stuck"}}]})).columns
    k = 100  # t = 10 s
    assert (plain["meas_x"][:k] == sched["meas_x"][:k]).all()
    assert abs(sched["meas_x"][k:] - sched["x"][k:]).mean() > \
        3 * abs(plain["meas_x"][k:] - plain["x"][k:]).mean()
    assert (plain["act_delta_r"][:k + 1] == sched["act_delta_r"][:k + 1]).all()
    assert not (plain["act_delta_r"][k + 5:] == sched["act_delta_r"][k + 5:]).all()


def test_sim_summary_lists_scheduled_changes_and_the_report_marks_them(tmp_path):
    from hil.results.report import _changes, write_report
    from hil.results.rundir import write_run
    from hil.sim.runner import run

    scn = load_scenario("figure8", {"run": {"duration": 30.0}, "schedule": [
        {"t": 10.05, "set": {"controller.gains.K_y": 0.3}},
        {"t": 50.0, "set": {"current.speed": 0.2}}]})  # after the end: not listed
    res = run(scn)
    ch = res.summary["param_changes"]
    assert ch == [{"t": pytest.approx(10.1), "k": 101, "node": "controller", "who": "schedule",
                   "source": "schedule", "outcome": "accepted", "version": 1,
                   "old": {"K_y": 0.216}, "new": {"K_y": 0.3}, "refused": {}}]
    write_run(tmp_path, scn.raw, res.summary, res.columns)
    assert _changes(tmp_path) == [(pytest.approx(10.1), "controller: K_y=0.3")]
    assert len(write_report(tmp_path)) == 5
