"""The driver and the emulated devices as processes: garbage on the driver's Zenoh input."""

from __future__ import annotations

import math
import threading
import time

import msgpack
import pytest

from drivers.codec import load_database
from hil.results.rundir import write_scenario
from hil.scenario.loader import load_scenario
from hil.testing import isolated_rig, wait_for
from hil.transport.can.bus import open_bus
from hil.transport.can.config import BusConfig
from hil.transport.messages import MESSAGES, encode
from hil.transport.participant import Participant

pytestmark = pytest.mark.slow

GOOD = dict(k=0, t=0.0, t_ref=0.0, n=1200.0, delta_s=-0.1, delta_r=0.05, ex=0.0, ey=0.0,
            ez=0.0, h_u=0.0, h_q=0.0, h_r=0.0, hf_u=0.0, hf_q=0.0, hf_r=0.0, tau_u=0.0,
            tau_q=0.0, tau_r=0.0, status=0, t_nav_pub=0.0)


def _garbage():
    row = ["command", MESSAGES["command"].version] + [GOOD[f] for f in GOOD]
    return [
        b"\xc1\xc1garbage",  # not msgpack
        msgpack.packb({"n": 1e9}),  # wrong schema
        msgpack.packb(["command", 99] + row[2:]),  # wrong version
        msgpack.packb(row[:5]),  # too few fields
        msgpack.packb(["command", row[1], "k"] + row[3:]),  # wrong type
        b"\x00" * 70_000,  # oversize
        b"",
        encode("command", {**GOOD, "n": math.nan}),  # NaN: a valid message, rejected by the driver
        encode("command", {**GOOD, "delta_r": math.inf}),
        encode("command", {**GOOD, "n": 1e12}),  # huge: beyond the DBC ceiling
        encode("command", {**GOOD, "delta_s": -50.0}),
    ]


def test_driver_process_survives_garbage_and_sends_nothing_from_it(tmp_path, procs):
    scn = load_scenario("figure8", {"rig": {**isolated_rig(tmp_path.name), "clock": "wall"}})
    f = write_scenario(tmp_path, scn.raw)
    nodes = [procs.hil("node", name, str(f), "--run-dir", str(tmp_path),
                       log=tmp_path / f"{name}.log") for name in ("devices", "driver")]
    db = load_database()
    esc_id = db.get_message_by_name("ESC_Command").frame_id
    hb_id = db.get_message_by_name("Driver_Heartbeat").frame_id
    frames = []
    stop = threading.Event()
    bus = open_bus(BusConfig.from_dict({**scn.rig.can, "pace": False}))

    def listen():
        while not stop.is_set():
            fr = bus.recv(0.05)
            if fr is not None:
                frames.append((time.monotonic(), fr.arbitration_id, fr.data))

    th = threading.Thread(target=listen, daemon=True)
    th.start()
    diags = []

    def garbage_counted():
        """A diag that counts every garbage message (it comes once a second)."""
        c = diags[-1]["counters"] if diags else {}
        return (c.get("rx_errors.controller/command", 0) >= 3 * 7
                and c.get("rejected.nonfinite", 0) >= 3 * 2
                and c.get("rejected.out_of_range", 0) >= 3 * 2)

    def neutral_heard():
        """A heartbeat in neutral_watchdog (State 2) on the bus since the garbage began."""
        for t, arb, data in list(frames):
            if t >= t_garbage and arb == hb_id and \
                    db.decode_message(arb, data, decode_choices=False)["State"] == 2:
                return True
        return False

    try:
        with Participant("controller", scn.rig) as node:  # the test plays the controller
            node.subscribe("driver", "diag", diags.append)
            refused: list = []
            node.subscribe("driver", "rejected", refused.append)
            assert node.wait_matching("controller", "command", 60.0)
            for k in range(10):  # 1 s of valid commands
                # stamped like the plant's nav: the driver refuses commands older than 0.25 s
                node.publish("command", {**GOOD, "k": k, "t": 0.1 * k,
                                         "t_nav_pub": time.monotonic()})
                time.sleep(0.1)  # a controller's 10 Hz: the driver's watchdog is in real time
            t_garbage = time.monotonic()
            pub = node.publisher("controller", "command")
            for _ in range(3):
                for p in _garbage():
                    pub.put(p)
                    # ~0.7 s of garbage, longer than the 0.3 s watchdog: it must not feed it
                    time.sleep(0.02)
            wait_for(lambda: garbage_counted() and neutral_heard(), 60.0,
                     "a diag counting the garbage, and neutral_watchdog on the bus")
            t_end = time.monotonic()
            assert all(p.poll() is None for p in nodes), "a node crashed"
    finally:
        stop.set()
        th.join(timeout=2)
        bus.close()
        for p in nodes:
            p.terminate()
        for p in nodes:
            p.wait(timeout=10)
    dec = {}
    for t, arb, data in frames:
        if arb in (esc_id, hb_id):
            msg = db.decode_message(arb, data, decode_choices=False)
            dec.setdefault(arb, []).append((t, msg))
    esc = dec[esc_id]
    before = [m["RPM_Setpoint"] for t, m in esc if t < t_garbage]
    after = [m["RPM_Setpoint"] for t, m in esc if t_garbage <= t <= t_end]
    assert before and max(before) <= 1200.0 + 1e-6
    # nothing from the garbage: the setpoint only ramps down (watchdog neutral), never up
    assert after and all(b <= a + 1e-6 for a, b in zip(after, after[1:]))
    assert max(after) <= before[-1] + 1e-6
    states = [m["State"] for t, m in dec[hb_id] if t_garbage <= t <= t_end]
    assert 2 in states  # neutral_watchdog: garbage does not feed the watchdog
    c = diags[-1]["counters"]
    # each command the core refused is on driver/rejected with its reason (the recording's)
    reasons = {m["reason"] for m in refused if m["topic"] == "controller/command"}
    assert {"nonfinite", "out_of_range"} <= reasons, refused
    assert c["rx_errors.controller/command"] >= 3 * 7
    assert c["rejected.nonfinite"] >= 3 * 2 and c["rejected.out_of_range"] >= 3 * 2
