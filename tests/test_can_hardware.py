"""Real CAN hardware (issue 16): any python-can interface by name, through python-can's own
interface code, with the rig's limits, capture and counters unchanged."""

from __future__ import annotations

import json
import math
import threading
import time

import pytest
from can_adapters import SlcanAdapter, SocketcandServer

from drivers.codec import FrameDecoder, FrameEncoder, load_database
from hil.cli import main
from hil.results.rundir import write_scenario
from hil.rig.supervisor import launch
from hil.scenario.actuation import driver_config
from hil.scenario.loader import load_scenario
from hil.testing import isolated_rig, wait_for
from hil.transport.can.bus import open_bus
from hil.transport.can.config import BusConfig, BusConfigError, BusUnavailable, paces_itself
from hil.transport.participant import Participant

COMMAND = dict(k=0, t=0.0, t_ref=0.0, n=1200.0, delta_s=-0.1, delta_r=0.05, ex=0.0, ey=0.0,
               ez=0.0, h_u=0.0, h_q=0.0, h_r=0.0, hf_u=0.0, hf_q=0.0, hf_r=0.0, tau_u=0.0,
               tau_q=0.0, tau_r=0.0, status=0, t_nav_pub=0.0)


# --------------------------------------------------------------------------- configuration


def test_any_interface_of_python_cans_registry_is_accepted_by_name():
    cfg = BusConfig.from_dict({"interface": "pcan", "channel": "PCAN_USBBUS1",
                               "bitrate": "500k", "options": {"auto_reset": True}})
    assert (cfg.interface, cfg.channel, cfg.bitrate, cfg.options) == (
        "pcan", "PCAN_USBBUS1", 500_000, {"auto_reset": True})
    assert BusConfig(interface="kvaser", channel=0).channel == 0
    assert BusConfig(interface="gs_usb").channel is None  # python-can's own config decides
    assert paces_itself("pcan") and not paces_itself("udp_multicast")
    with pytest.raises(BusConfigError, match="one of python-can's .*pcan.*got 'pcann'"):
        BusConfig(interface="pcann")
    with pytest.raises(BusConfigError, match="options may not set bitrate"):
        BusConfig(interface="slcan", channel="/dev/ttyACM0", options={"bitrate": 1})
    with pytest.raises(BusConfigError, match="udp_multicast takes no options"):
        BusConfig(options={"hop_limit": 5})  # the built-ins keep their checks
    with pytest.raises(BusConfigError, match="ff01::/16"):
        BusConfig(interface="udp_multicast", channel="fe80::1")
    with pytest.raises(BusConfigError, match="channel must be a name or a number"):
        BusConfig(interface="pcan", channel=[1])


def test_an_interface_that_cannot_open_is_unavailable_with_python_cans_reason():
    with pytest.raises(BusUnavailable, match=r"cannot open slcan /dev/no-such-adapter: "
                                             r"CanInitializationError"):
        open_bus(BusConfig(interface="slcan", channel="/dev/no-such-adapter",
                           options={"sleep_after_open": 0}))


def test_an_slcan_adapter_carries_frames_both_ways_through_python_cans_slcan():
    """The pty adapter speaks Lawicel; python-can's slcan sets the bitrate and opens the
    channel, frames go out as t/T lines and come back from the bus intact."""
    with SlcanAdapter() as ad:
        with open_bus(BusConfig(interface="slcan", channel=ad.path, bitrate=500_000,
                                pace=False, options={"sleep_after_open": 0})) as bus:
            # python-can writes C, S6, O without waiting for the answers
            wait_for(lambda: ad.bitrate == 500_000 and ad.is_open, 10.0, "S6 and O")
            for i in range(20):
                assert not math.isnan(bus.send(0x100 + i, bytes([i] * (i % 9))))
            bus.send(0x1ABCDE01, b"\xde\xad", True)
            wait_for(lambda: len(ad.frames()) == 21, 10.0, "21 frames at the adapter")
            assert [(f[1], f[2]) for f in ad.frames()[:20]] == [
                (0x100 + i, bytes([i] * (i % 9))) for i in range(20)]
            assert ad.frames()[20][1:] == (0x1ABCDE01, b"\xde\xad", True)
            ad.inject(0x7FF, b"\x01\x02\x03\x04\x05\x06\x07\x08")
            ad.inject(0x00000001, b"", True)
            got = [bus.recv(5.0), bus.recv(5.0)]
            assert [(f.arbitration_id, f.data, f.is_extended_id) for f in got] == [
                (0x7FF, b"\x01\x02\x03\x04\x05\x06\x07\x08", False), (1, b"", True)]
            s = bus.stats()
            assert (s["frames_sent"], s["frames_received"], s["errors"]) == (21, 2, 0)
        wait_for(lambda: not ad.is_open, 5.0, "the channel closed when the bus closed")


# --------------------------------------------------------------------------- the driver


@pytest.mark.slow  # a driver process
def test_the_driver_process_commands_an_slcan_adapter_within_its_limits(tmp_path, procs):
    """The driver node on a CANable-style adapter (python-can's slcan on a pty): the test plays
    the controller (commands beyond the limits) and the devices behind the adapter (an ESC
    status for every ESC command). The frames at the adapter decode (checksums, counters in
    sequence) and carry the limits: thrust ramps at ndot_max up to n_max, fins stop at their
    maximum; the driver hears the ESC through the adapter (its feedback)."""
    with SlcanAdapter() as ad:
        enc = FrameEncoder()
        db = load_database()
        esc_cmd = db.get_message_by_name("ESC_Command").frame_id
        rpm = [0.0]

        def answer(ident, data, ext):  # the ESC behind the adapter: it reports what it runs
            if ident == esc_cmd and not ext:
                d = FrameDecoder().decode(ident, data, 0.0)
                if d is not None:
                    rpm[0] = float(d.signals["RPM_Setpoint"])
                    ad.inject(*enc.encode_esc_status(rpm[0], 3.0, 24.0, 30.0))

        ad.on_frame = answer
        can = {"interface": "slcan", "channel": ad.path, "options": {"sleep_after_open": 0}}
        scn = load_scenario("figure8", {"rig": {**isolated_rig(tmp_path.name), "clock": "wall",
                                                "can": can}})
        f = write_scenario(tmp_path, scn.raw)
        driver = procs.hil("node", "driver", str(f), "--run-dir", str(tmp_path),
                           log=tmp_path / "driver.log")
        feedback: list[dict] = []
        wait_for(lambda: ad.is_open, 60.0, "the driver opening the adapter")
        with Participant("controller", scn.rig) as node:
            node.subscribe("driver", "feedback", feedback.append)
            assert node.wait_matching("controller", "command", 60.0)
            t0 = time.monotonic()
            for k in range(40):  # 4 s at 10 Hz: 1.5 s of 1,900 rpm and 0.5 rad on the fins
                # (within the DBC's ranges, beyond the limits: refused outright otherwise),
                # then 2.5 s of 0 rpm
                node.publish("command", {**COMMAND, "k": k, "t": 0.1 * k,
                                         "n": 1900.0 if k < 15 else 0.0,
                                         "delta_s": 0.5, "delta_r": -0.5,
                                         "t_nav_pub": time.monotonic()})
                time.sleep(0.1)
            wait_for(lambda: any(m["n"] > 1000.0 for m in feedback), 30.0,
                     "the ESC's reported speed in the driver's feedback")
        assert driver.poll() is None, "the driver crashed"
    frames = [fr for fr in ad.frames() if fr[0] >= t0]
    dec = FrameDecoder()
    decoded = [dec.decode(i, d, t) for t, i, d, e in frames]
    assert all(x is not None for x in decoded), dec.counters
    assert dec.counters["counter_gap"] == 0 and dec.counters["bad_checksum"] == 0
    cfg, _ = driver_config(scn)
    esc = [(x.t, x.signals["RPM_Setpoint"]) for x in decoded if x.name == "ESC_Command"]
    assert max(v for _, v in esc) == pytest.approx(cfg.thruster.n_max, abs=0.1)  # magnitude
    # the rate limit: from n_max to 0 asked at once, the setpoint comes down no faster than
    # ndot_max (by the driver's clock; the adapter's receive times jitter: over the whole
    # descent), step by step, never up again
    top = max(i for i, (_, v) in enumerate(esc) if v == cfg.thruster.n_max)
    down = esc[top:]
    assert len(down) >= 20 and down[-1][1] < cfg.thruster.n_max - 800.0
    (ta, a), (tb, b) = down[0], down[-1]
    assert (a - b) / (tb - ta) <= cfg.thruster.ndot_max * 1.15
    assert all(v2 <= v1 for (_, v1), (_, v2) in zip(down, down[1:]))
    assert min(v for _, v in esc) >= 0.0  # sign: forbid (no reverse)
    fins = [abs(x.signals["Angle"]) for x in decoded if x.name.startswith("FIN")]
    assert fins and max(fins) == pytest.approx(cfg.fins.delta_max, abs=math.radians(0.01))


# --------------------------------------------------------------------------- the rig


@pytest.mark.slow  # two lockstep rigs
def test_a_lockstep_lap_through_python_cans_generic_path_equals_the_built_in_bus(tmp_path):
    """The whole rig on a bus python-can opens by name — socketcand, a remote bus that the
    driver, the devices and the launcher share (an emulated daemon on 127.0.0.1) — flies the
    lap the built-in udp_multicast bus flies: the same Table-1 numbers (lockstep is
    deterministic), the same steps, every frame through the daemon."""
    over = {"run": {"duration": 30.0}}
    built_in = launch(load_scenario("figure8", {"rig": isolated_rig(tmp_path.name), **over}),
                      tmp_path / "udp", progress=False)
    assert built_in.ok, built_in.summary["nodes"]
    with SocketcandServer("can0") as daemon:
        can = {"interface": "socketcand", "channel": "can0",
               "options": {"host": "127.0.0.1", "port": daemon.port}}
        scn = load_scenario("figure8", {"rig": {**isolated_rig(tmp_path.name + "g"),
                                                "can": can}, **over})
        generic = launch(scn, tmp_path / "socketcand", progress=False)
        relayed, errors, opened = daemon.frames, daemon.errors, daemon.opened
    assert generic.ok, generic.summary["nodes"]
    assert generic.summary["table1_rms_m"] == built_in.summary["table1_rms_m"]
    assert generic.summary["steps"] == built_in.summary["steps"]
    assert generic.summary["steps"]["missing_command"] == 0
    assert opened >= 2 and errors == 0  # the driver and the devices (and whoever records)
    drv = generic.summary["node_counters"]["driver"]
    assert relayed >= drv["frames.sent"] > 300 * 6  # every driver frame went through it
    assert drv["feedback.implausible"] == 0 and drv["bus.conflict_frames"] == 0


# --------------------------------------------------------------------------- bring-up


def _devices_node(tmp_path, procs, **rig):
    scn = load_scenario("figure8", {"rig": {**isolated_rig(tmp_path.name), "clock": "wall",
                                            **rig}})
    f = write_scenario(tmp_path, scn.raw)
    node = procs.hil("node", "devices", str(f), "--run-dir", str(tmp_path),
                     log=tmp_path / "devices.log")
    with open_bus(BusConfig.from_dict({**scn.rig.can, "pace": False})) as bus:
        wait_for(lambda: bus.recv(0.2) is not None, 60.0, "the devices' first status")
    return scn, f, node


@pytest.mark.slow  # a devices process
@pytest.mark.parametrize("protocol", ["dbc", "dronecan"])
def test_check_probe_lists_every_device_with_its_round_trip(tmp_path, procs, capsys,
                                                            protocol):
    proto = {} if protocol == "dbc" else {"driver": {"protocol": {"esc": "dronecan",
                                                                  "fins": "dronecan"}}}
    scn, f, node = _devices_node(tmp_path, procs, **proto)
    assert main(["can", "check", str(f), "--probe", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["protocol"] == {"esc": protocol, "fins": protocol}
    assert [d["device"] for d in out["devices"]] == ["ESC", "FIN1", "FIN2", "FIN3", "FIN4"]
    for d in out["devices"]:
        assert d["answered"] and d["statuses"] >= 5, d
        rt = d["round_trip_ms"]
        assert rt is not None and 0.0 < rt["median"] <= rt["max"] < 1000.0, d
    heard = {h["name"] for h in out["heard"]}
    if protocol == "dbc":
        assert {"ESC_Status", "FIN1_Status", "FIN4_Status"} <= heard
        assert all(d["node_info"] is None for d in out["devices"])
    else:
        assert any(n.startswith("DroneCAN EscStatus from node 20") for n in heard), heard
        esc, fin = out["devices"][0]["node_info"], out["devices"][1]["node_info"]
        assert esc["name"] == "hil.emulated.esc" and esc["node_id"] == 20
        assert fin["name"] == "hil.emulated.servos" and fin["node_id"] == 21
        assert esc["software_version"] == "0.1" and esc["hardware_version"] == "1.0"
    assert node.poll() is None


@pytest.mark.parametrize("protocol", ["dbc", "dronecan"])
def test_the_probe_sends_nothing_but_neutral(protocol):
    """Every frame the probe sends, read back by the devices' own decoders: thrust 0, fins 0,
    the heartbeat (DBC) in INIT — and the devices' answers are what it reports."""
    import uuid

    from drivers.devices import DeviceBank, DeviceConfig
    from drivers.protocol import make_profile
    from hil.rig.bringup import probe

    profile = make_profile(None if protocol == "dbc" else {"esc": protocol, "fins": protocol})
    ch = f"probe-{uuid.uuid4().hex}"
    bank = DeviceBank(DeviceConfig(), t0=0.0, protocol=profile)
    setpoints: list[tuple[str, float]] = []
    stop = threading.Event()

    def devices():  # the emulated devices on the other end of a virtual bus
        with open_bus(BusConfig(interface="virtual", channel=ch, pace=False)) as bus:
            t0 = time.monotonic()
            while not stop.is_set():
                f = bus.recv(0.005)
                now = time.monotonic() - t0
                if f is not None:
                    dev = bank.on_frame(now, f.arbitration_id, f.data, f.is_extended_id)
                    if dev is not None:
                        snap = bank.snapshot()
                        setpoints.extend([("esc", snap.esc.setpoint)] + [
                            (f"fin{k + 1}", fin.setpoint) for k, fin in enumerate(snap.fins)])
                for wf in bank.poll_frames(now):
                    bus.send(wf.arbitration_id, wf.data, wf.is_extended_id)

    th = threading.Thread(target=devices, daemon=True)
    th.start()
    try:
        with open_bus(BusConfig(interface="virtual", channel=ch, pace=False)) as bus:
            answers = probe(bus, profile, 0.5)
    finally:
        stop.set()
        th.join(timeout=5)
    assert [a.answered for a in answers] == [True] * 5
    assert len(setpoints) >= 5 * 4
    assert all(v == 0.0 for _, v in setpoints), setpoints
    assert bank.counters["rx.heartbeat"] >= 4


@pytest.mark.slow  # a devices process
def test_check_probe_exits_1_naming_the_device_that_does_not_answer(tmp_path, procs, capsys):
    scn, f, _ = _devices_node(tmp_path, procs, devices={"faults": {"fin3": "no_reply"}})
    assert main(["can", "check", str(f), "--probe"]) == 1
    cap = capsys.readouterr()
    assert "FIN3  dbc       NO ANSWER" in cap.out
    assert cap.err.strip() == "error: no answer from FIN3"
    assert cap.out.count(" answered, ") == 4


@pytest.mark.slow  # a devices process and a heartbeat
def test_check_probe_is_refused_while_a_driver_is_on_the_bus(tmp_path, procs, capsys):
    scn, f, _ = _devices_node(tmp_path, procs)
    enc = FrameEncoder()
    stop = threading.Event()

    def heartbeat():  # a driver elsewhere on the bus
        with open_bus(BusConfig.from_dict({**scn.rig.can, "pace": False})) as bus:
            while not stop.is_set():
                bus.send(*enc.encode_heartbeat(1))
                stop.wait(0.05)

    th = threading.Thread(target=heartbeat, daemon=True)
    th.start()
    try:
        assert main(["can", "check", str(f), "--probe"]) == 2
    finally:
        stop.set()
        th.join(timeout=5)
    err = capsys.readouterr().err
    assert "--probe refused: a driver is on the bus (its heartbeat 300 was heard)" in err


# --------------------------------------------------------------------------- bus faults


class _Link:
    """A back-end whose link can be taken down (sends raise ENETDOWN) or whose queue fills
    (ENOBUFS); ``opened`` counts the back-ends made for the bus (its reopens)."""

    def __init__(self):
        self.down = False
        self.full = False
        self.opened = 0
        self.sent = []

    def backend(self):
        from hil.transport.can.bus import Backend

        link = self
        link.opened += 1

        class Fake(Backend):
            def send(self, arbitration_id, data, is_extended_id):
                import errno as _e
                if link.down:
                    raise OSError(_e.ENETDOWN, "Network is down")
                if link.full:
                    raise OSError(_e.ENOBUFS, "No buffer space available")
                link.sent.append(arbitration_id)

            def recv(self, timeout):
                return None

            def close(self):
                pass

        return Fake()


def test_a_link_that_goes_down_is_reported_reopened_and_brought_up_again():
    """ENETDOWN on a send: down at once (one event); a thread of the bus reopens it every
    REOPEN_PERIOD while the sends keep failing; the first send that goes out brings it up."""
    from hil.transport.can.bus import REOPEN_PERIOD, CanBus

    link = _Link()
    events = []
    bus = CanBus(BusConfig(interface="virtual", channel="link", pace=False), link.backend(),
                 opener=link.backend)
    bus.on_link = events.append
    assert not math.isnan(bus.send(0x100, b"\x01")) and not bus.link_down
    link.down = True
    t_down = time.monotonic()
    assert math.isnan(bus.send(0x100, b"\x01"))
    assert bus.link_down and [e["state"] for e in events] == ["down"]
    assert "ENETDOWN" in events[0]["reason"] and events[0]["interface"] == "virtual"
    wait_for(lambda: link.opened >= 4, 10.0, "three reopens while the link is down")
    assert math.isnan(bus.send(0x100, b"\x01")) and bus.link_down
    link.down = False
    assert not math.isnan(bus.send(0x100, b"\x02"))
    down_for = time.monotonic() - t_down
    assert not bus.link_down and [e["state"] for e in events] == ["down", "up"]
    # the first reopen at once, then one every REOPEN_PERIOD
    assert 2 * REOPEN_PERIOD * 0.9 <= events[-1]["down_s"] <= down_for
    opened = link.opened
    st = bus.stats()
    assert st["link_downs"] == 1 and st["reopens"] == opened - 1 >= 3
    assert st["send_errors"] == st["link_errors"] == 2 and st["link_down"] == 0.0
    assert st["down_s"] == pytest.approx(events[-1]["down_s"])
    bus._reopener.join(timeout=10)  # up: the reopener ends by itself
    assert not bus._reopener.is_alive() and link.opened == opened
    bus.close()


def test_a_full_send_queue_loses_the_frame_and_is_counted_but_is_not_a_link_down():
    from hil.transport.can.bus import CanBus

    link = _Link()
    bus = CanBus(BusConfig(interface="virtual", channel="full", pace=False), link.backend(),
                 opener=link.backend)
    link.full = True
    for _ in range(10):
        assert math.isnan(bus.send(0x100, b"\x01"))
    assert not bus.link_down and link.opened == 1
    link.full = False
    assert not math.isnan(bus.send(0x100, b"\x01"))
    st = bus.stats()
    assert st["send_queue_full"] == st["send_errors"] == 10 and st["link_downs"] == 0
    bus.close()


def test_sends_that_keep_failing_mark_the_link_down():
    from hil.transport.can.bus import DOWN_AFTER, Backend, CanBus

    class Broken(Backend):
        def send(self, arbitration_id, data, is_extended_id):
            raise RuntimeError("adapter unplugged")

        def recv(self, timeout):
            return None

        def close(self):
            pass

    bus = CanBus(BusConfig(interface="virtual", channel="broken", pace=False), Broken())
    for i in range(DOWN_AFTER):
        assert not bus.link_down
        bus.send(0x100, b"")
    assert bus.link_down
    bus.close()


def test_error_frames_are_counted_by_kind():
    import can as pycan

    from hil.transport.can.bus import CanBus, _PythonCanBackend

    class Wire:
        def __init__(self, msgs):
            self.msgs = list(msgs)

        def recv(self, timeout):
            return self.msgs.pop(0) if self.msgs else None

        def shutdown(self):
            pass

    msgs = [pycan.Message(is_error_frame=True, arbitration_id=0x040),  # bus-off
            pycan.Message(is_error_frame=True, arbitration_id=0x004 | 0x080),  # ctrl + bus error
            pycan.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False),
            pycan.Message(is_error_frame=True, arbitration_id=0x020)]  # no ack
    bus = CanBus(BusConfig(interface="virtual", channel="errs", pace=False),
                 _PythonCanBackend(Wire(msgs), kernel_errors=True))
    f = bus.recv(0.1)
    assert f is not None and f.arbitration_id == 0x123  # error frames are not data
    assert bus.recv(0.1) is None
    st = bus.stats()
    assert st["error_frames"] == 4 and st["error_frames.bus_off"] == 1
    assert st["error_frames.controller"] == st["error_frames.bus_error"] == 1
    assert st["error_frames.no_ack"] == 1 and st["recv_skipped"] == 0
    assert st["frames_received"] == 1 and st["errors"] == 0
    bus.close()


@pytest.mark.slow  # a wall-clock rig with its remote bus down for 2 s
def test_a_wall_run_flies_through_its_remote_bus_going_down_for_two_seconds(tmp_path):
    """The socketcand daemon takes the bus down for 2 s mid-run (every connection closed,
    new ones refused): the driver reports bus_down within 0.5 s, the devices go to their
    watchdog output, every node reconnects by itself within 1 s of the bus coming back, and
    the run flies on to its end."""
    with SocketcandServer("can0") as daemon:
        can = {"interface": "socketcand", "channel": "can0",
               "options": {"host": "127.0.0.1", "port": daemon.port}}
        scn = load_scenario("figure8", {"rig": {**isolated_rig(tmp_path.name), "clock": "wall",
                                                "can": can}, "run": {"duration": 14.0}})
        box: dict = {}
        th = threading.Thread(target=lambda: box.update(res=launch(scn, tmp_path / "run",
                                                                   progress=False)))
        th.start()
        wait_for(lambda: daemon.frames > 400 or not th.is_alive(), 120.0,
                 "the rig's frames through the daemon (the run going)")
        t_down = time.time()
        daemon.set_down(True)
        time.sleep(2.0)  # the fault: two seconds without a bus
        t_up = time.time()
        daemon.set_down(False)
        th.join(timeout=120)
    res = box["res"]
    assert res.ok, res.summary["nodes"]
    link = res.summary["can_link"]
    for node in ("driver", "devices"):
        ev = link[node]["events"]
        assert [e["state"] for e in ev] == ["down", "up"], (node, ev)
        assert 0.0 <= ev[0]["t_unix"] - t_down <= 0.5, (node, ev[0]["t_unix"] - t_down)
        assert 0.0 <= ev[1]["t_unix"] - t_up <= 1.0, (node, ev[1]["t_unix"] - t_up)
        assert link[node]["downs"] == 1 and not link[node]["down_at_end"]
    devs = res.summary["node_counters"]["devices"]
    assert devs["watchdog.esc.trips"] >= 1  # no command for 2 s: the ESC's safe output
    steps = res.summary["steps"]
    assert steps["truth"] >= 0.95 * 14.0 * 10  # the run went on to its end
    assert res.summary["failed_nodes"] == []
    drv = res.summary["node_stats"]["driver"]
    assert drv["bus.reopens"] >= 1 and drv["bus.link_down"] == 0.0
    # the launcher's own reader of the bus (it only receives: the daemon's closed connection
    # reads empty, python-can spins on it) is taken for down too, reopens, and records on
    from hil.rig.recorder import read_mcap

    after = [t for topic, t, _ in read_mcap(tmp_path / "run" / "run.mcap")
             if topic == "/can" and t / 1e9 > t_up + 1.0]
    assert len(after) > 200, len(after)


# --------------------------------------------------------------------------- timestamps


def test_an_adapters_own_clock_times_the_capture():
    """Frames stamped by an adapter's clock (its own epoch): the capture keeps the adapter's
    spacing (1 ms), not the host's read times, anchored to the Unix clock at the first frame;
    a clock that jumps back (the adapter restarted) is anchored anew."""
    import can as pycan

    from hil.transport.can.bus import CanBus, DeviceClock, _PythonCanBackend
    from hil.transport.can.capture import CaptureWriter, read_capture

    clock = DeviceClock()
    assert clock.to_unix(0.0) is None  # no timestamp
    t0 = clock.to_unix(5000.0, now=1e9)
    assert t0 == 1e9 and clock.to_unix(5000.25, now=1e9 + 0.3) == 1e9 + 0.25
    assert clock.to_unix(5003.0, now=1e9 + 4.0) == 1e9 + 3.0  # read 1 s late: its real time
    assert clock.to_unix(12.0, now=1e9 + 5.0) == 1e9 + 5.0  # the adapter restarted

    class Wire:
        def __init__(self):
            self.msgs = [pycan.Message(timestamp=777.0 + 0.001 * i, arbitration_id=0x200 + i,
                                       data=b"\x01") for i in range(5)]

        def recv(self, timeout):
            time.sleep(0.01)  # the host reads 10 ms apart
            return self.msgs.pop(0) if self.msgs else None

        def shutdown(self):
            pass

    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "hw.log"
        with CaptureWriter(path) as cap, CanBus(
                BusConfig(interface="virtual", channel="hw", pace=False),
                _PythonCanBackend(Wire()), capture=cap) as bus:
            got = [bus.recv(1.0) for _ in range(5)]
        frames = read_capture(path)
    assert all(f is not None and f.stamp is not None for f in got)
    gaps = [b.t - a.t for a, b in zip(frames, frames[1:])]
    assert gaps == pytest.approx([0.001] * 4, abs=1e-5)  # the adapter's spacing
    reads = [b.t - a.t for a, b in zip(got, got[1:])]
    assert min(reads) >= 0.009  # the host's were 10 ms
    assert abs(frames[0].t - time.time()) < 5.0  # on the Unix clock
