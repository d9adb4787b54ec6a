"""Actuator protocols (drivers/protocol.py, proto_dbc/proto_dronecan/proto_vesc).

- DroneCAN: every frame the driver and the emulated devices emit is decoded by the
  ``dronecan`` package's own parser (``dronecan.transport.TransferManager`` and
  ``Transfer.from_frames``: toggle bits, transfer ids, transfer CRC, DSDL), not by our codec;
- VESC: frames are compared byte for byte with layouts computed by hand from the firmware's
  ``comm_can.c`` (``buffer_append_int32/int16``, big-endian, the scale factors there);
- limits hold on the decoded wire values for every protocol (hypothesis, as for the DBC);
- foreign and garbage traffic is counted and ignored, never read as feedback.
"""

from __future__ import annotations

import math
import random
import struct

import pytest
from dronecan import uavcan
from dronecan.transport import Frame, Transfer, TransferError, TransferManager
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.codec import FrameEncoder
from drivers.devices import DeviceBank, DeviceConfig
from drivers.driver import ActuatorDriver, DriverConfig, DriverConfigError
from drivers.limits import FinLimits, ThrusterLimits
from drivers.proto_dronecan import DTID
from drivers.proto_vesc import (
    PACKET,
    pack_set_current,
    pack_set_current_brake,
    pack_set_rpm,
    pack_status,
    pack_status_4,
    pack_status_5,
)
from drivers.protocol import ProtocolConfig, ProtocolConfigError, make_profile

DRONECAN = {"esc": "dronecan", "fins": "dronecan"}
VESC = {"esc": "vesc"}
SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# --------------------------------------------------------------------------- helpers


def package_decode(frames):
    """Decode extended frames with the dronecan package only -> list of Transfer."""
    mgr = TransferManager()
    out = []
    for f in frames:
        assert f.is_extended_id
        done = mgr.receive_frame(Frame(f.arbitration_id, f.data))
        if done is not None:
            tr = Transfer()
            tr.from_frames(done)  # raises on a bad toggle, transfer id or CRC
            out.append(tr)
    return out


def run_loop(drv, bank, seconds, cmd=(1000.0, 0.1, -0.05), period=0.1, dt=0.01, t0=0.0):
    """Driver and devices in memory; returns (driver frames, device frames)."""
    out_d, out_b = [], []
    for k in range(int(round(seconds / dt))):
        t = t0 + k * dt
        if cmd is not None and k % int(round(period / dt)) == 0:
            drv.command(t, *cmd)
        for f in drv.poll(t):
            out_d.append(f)
            bank.on_frame(t, f.arbitration_id, f.data, f.is_extended_id)
        for f in bank.poll_frames(t):
            out_b.append(f)
            drv.receive(t, f.arbitration_id, f.data, f.is_extended_id)
    return out_d, out_b


# --------------------------------------------------------------------------- DroneCAN


def test_dronecan_driver_frames_decode_with_the_package():
    prof = make_profile({**DRONECAN, "dronecan": {"esc_index": 2, "actuator_ids": [7, 8, 9, 10],
                                                  "driver_node_id": 42}})
    drv = ActuatorDriver(protocol=prof)
    frames = drv.poll(0.0)  # the heartbeat, before any command
    res = drv.command(0.0, 800.0, 0.1, -0.04)
    frames += drv.poll(0.0)
    assert all(f.is_extended_id for f in frames)
    trs = package_decode(frames)
    by_type = {tr.payload._type.full_name: tr for tr in trs}
    assert set(by_type) == {"uavcan.protocol.NodeStatus", "uavcan.equipment.esc.RPMCommand",
                            "uavcan.equipment.actuator.ArrayCommand"}
    assert all(tr.source_node_id == 42 for tr in trs)
    rpm = by_type["uavcan.equipment.esc.RPMCommand"].payload.rpm
    assert list(rpm) == [0, 0, int(res.n)] and res.n == round(res.n)  # integer rev/min grid
    arr = by_type["uavcan.equipment.actuator.ArrayCommand"].payload.commands
    assert [c.actuator_id for c in arr] == [7, 8, 9, 10]
    assert all(c.command_type == c.COMMAND_TYPE_POSITION for c in arr)
    assert [c.command_value for c in arr] == list(res.fins)  # float16-exact on the wire
    # the array command is a 3-frame transfer: start/end/toggle as the protocol requires
    arr_frames = [f for f in frames if (f.arbitration_id >> 8) & 0xFFFF == DTID["ArrayCommand"]]
    tails = [f.data[-1] for f in arr_frames]
    assert len(arr_frames) == 3 and tails[0] & 0x80 and tails[-1] & 0x40
    assert [bool(x & 0x20) for x in tails] == [False, True, False]
    ns = by_type["uavcan.protocol.NodeStatus"].payload
    assert ns.health == ns.HEALTH_OK and ns.mode == ns.MODE_INITIALIZATION  # before a command
    # later heartbeats: active, vendor code = state | limit flags << 2 | channels << 8
    later = package_decode([f for f in drv.poll(0.1) if f.kind == "heartbeat"])
    ns = later[0].payload
    assert ns.mode == ns.MODE_OPERATIONAL and ns.vendor_specific_status_code & 0x3 == 1
    assert ns.vendor_specific_status_code >> 8 == drv.last_flags.channel_bits
    assert later[0].transfer_id == 1  # transfer ids advance per message type


def test_dronecan_raw_command_and_device_frames_decode_with_the_package():
    prof = make_profile({**DRONECAN, "dronecan": {"esc_command": "raw",
                                                  "raw_full_scale_rpm": 2000.0}})
    drv = ActuatorDriver(protocol=prof)
    bank = DeviceBank(protocol=prof, seed=1)
    out_d, out_b = run_loop(drv, bank, 3.0, cmd=(1000.0, 0.1, -0.05))
    raw = [tr.payload for tr in package_decode(out_d)
           if tr.payload._type.full_name == "uavcan.equipment.esc.RawCommand"]
    assert raw and raw[-1].cmd[0] == math.trunc(1000.0 / (2000.0 / 8191))
    trs = package_decode(out_b)
    esc = [tr for tr in trs if tr.payload._type.full_name == "uavcan.equipment.esc.Status"]
    act = [tr for tr in trs if tr.payload._type.full_name == "uavcan.equipment.actuator.Status"]
    nodes = [tr for tr in trs if tr.payload._type.full_name == "uavcan.protocol.NodeStatus"]
    assert esc and act and nodes
    assert {tr.source_node_id for tr in esc} == {20}
    assert {tr.source_node_id for tr in act} == {21}
    assert {tr.source_node_id for tr in nodes} == {20, 21}
    snap = bank.snapshot()
    last = esc[-1].payload
    assert abs(last.rpm - snap.esc.n) <= 1.0 and 250.0 < last.temperature < 350.0  # kelvin
    assert {tr.payload.actuator_id for tr in act} == {1, 2, 3, 4}
    fb = drv.feedback(3.0)
    assert not fb.any_stale and abs(fb.n - snap.esc.n) < 1.0
    assert abs(fb.delta_s - 0.1) < 2e-3 and abs(fb.delta_r + 0.05) < 2e-3


def test_dronecan_transfer_crc_is_the_packages():
    # our encoder's multi-frame output is exactly the package's Transfer.to_frames
    prof = make_profile(DRONECAN)
    drv = ActuatorDriver(protocol=prof)
    drv.poll(0.0)
    drv.command(0.0, 0.0, 0.05, 0.02)
    frames = [f for f in drv.poll(0.0)
              if (f.arbitration_id >> 8) & 0xFFFF == DTID["ArrayCommand"]]
    tr = package_decode(frames)[0]
    again = Transfer(payload=tr.payload, source_node_id=10, transfer_id=tr.transfer_id,
                     transfer_priority=tr.transfer_priority).to_frames()
    assert [bytes(f.bytes) for f in again] == [f.data for f in frames]
    bad = list(frames)
    bad[0] = bad[0]._replace(data=bytes([bad[0].data[0] ^ 1]) + bad[0].data[1:])
    with pytest.raises(TransferError):
        package_decode(bad)


def test_dronecan_device_faults_reach_the_driver_through_node_status():
    prof = make_profile(DRONECAN)
    bank = DeviceBank(DeviceConfig(faults={"fin3": "stuck"}), protocol=prof, seed=1)
    drv = ActuatorDriver(protocol=prof)
    run_loop(drv, bank, 1.0)
    fb = drv.feedback(1.0)
    assert fb.fin_faults[2].stuck and not fb.fin_faults[0].stuck and not any(fb.esc_faults)
    assert drv.state_name == "fault"
    # the driver goes silent: every device's watchdog bit arrives through its node's status
    run_loop(drv, bank, 1.0, cmd=None, t0=1.0)
    drv2 = ActuatorDriver(protocol=prof)  # a fresh listener: no commands from it
    for f in bank.poll_frames(2.5):
        drv2.receive(2.5, f.arbitration_id, f.data, f.is_extended_id)
    fb = drv2.feedback(2.5)
    assert fb.esc_faults.watchdog and all(ff.watchdog for ff in fb.fin_faults)


@pytest.mark.parametrize("kind,counter", [("checksum", "bad_transfer"),
                                          ("counter", "repeated_transfer")])
def test_dronecan_corrupt_status_is_rejected_and_counted(kind, counter):
    prof = make_profile(DRONECAN)
    faults = {"esc": {"mode": "corrupt", "corrupt": kind, "prob": 0.5}}
    bank = DeviceBank(DeviceConfig(faults=faults), protocol=prof, seed=3)
    drv = ActuatorDriver(protocol=prof)
    seen = []
    orig = drv.receive

    def receive(t, *a):
        ev = orig(t, *a)
        if ev.status is not None and ev.status.device == 0:
            seen.append(ev.status.values[0])
        return ev

    drv.receive = receive
    run_loop(drv, bank, 2.0)
    c = drv.counters
    assert c[f"rx.dronecan.{counter}"] > 10
    # (a counter corruption before any good transfer falls back to the CRC, as for the DBC)
    assert bank.counters["status.esc.corrupted"] == (c["rx.dronecan.bad_transfer"]
                                                     + c["rx.dronecan.repeated_transfer"])
    assert len(seen) == bank.counters["status.esc.sent"] - bank.counters["status.esc.corrupted"]


def test_dronecan_foreign_nodes_and_garbage_are_counted_never_feedback():
    prof = make_profile(DRONECAN)
    drv = ActuatorDriver(protocol=prof)
    bank = DeviceBank(protocol=prof, seed=1)
    run_loop(drv, bank, 0.5)
    before = drv.feedback(0.5)
    c0 = dict(drv.counters)
    # another ESC node (id 99) and our ESC node reporting another esc_index
    for src, idx in ((99, 0), (20, 5)):
        st = uavcan.equipment.esc.Status(error_count=9, voltage=1.0, current=99.0,
                                         temperature=500.0, rpm=-9999, power_rating_pct=1,
                                         esc_index=idx)
        for f in Transfer(payload=st, source_node_id=src, transfer_id=4,
                          transfer_priority=16).to_frames():
            drv.receive(0.5, f.message_id, bytes(f.bytes), True)
    rng = random.Random(7)
    for _ in range(3000):  # garbage: random extended ids of other nodes, random payloads
        src = rng.choice([n for n in range(0, 128) if n not in (10, 20, 21)])  # 10: ours
        aid = (rng.randrange(32) << 24) | (rng.randrange(1 << 16) << 8) | src
        drv.receive(0.5, aid, bytes(rng.randrange(256) for _ in range(rng.randrange(9))), True)
    for _ in range(3000):  # garbage from our own nodes' ids: CRC, toggle, DSDL catch it
        src = rng.choice((20, 21))
        dt = rng.choice((DTID["EscStatus"], DTID["ActuatorStatus"], DTID["NodeStatus"]))
        aid = (16 << 24) | (dt << 8) | src
        drv.receive(0.5, aid, bytes(rng.randrange(256) for _ in range(rng.randrange(1, 9))),
                    True)
    for bad in (None, "x", -1, 1 << 40):
        drv.receive(0.5, bad, b"\x00\xc0", True)  # never raises
    after = drv.feedback(0.5)
    c = drv.counters
    assert c["rx.dronecan.foreign_node"] - c0["rx.dronecan.foreign_node"] >= 3001
    assert c["rx.dronecan.foreign_index"] == c0["rx.dronecan.foreign_index"] + 1
    rejected = sum(c[f"rx.dronecan.{k}"] - c0[f"rx.dronecan.{k}"]
                   for k in ("orphan_frame", "bad_transfer", "bad_payload", "bad_length",
                             "repeated_transfer"))
    assert rejected > 1000
    # single-frame garbage from our ids that happens to be a valid NodeStatus may change the
    # health; the measured values never come from garbage
    assert after.n == before.n and after.fin_angles == before.fin_angles
    assert after.voltage == before.voltage
    assert c["bus.conflict_frames"] == 0 and drv.bus_conflict is None
    # a frame from the driver's own node id (10) is another node on it: a node-id conflict
    drv.receive(0.6, (16 << 24) | (DTID["NodeStatus"] << 8) | 10, bytes(8), True)
    assert drv.counters["bus.conflict_frames"] == 1 and drv.bus_conflict == 0.6


def test_dronecan_devices_ignore_other_nodes_commands():
    prof = make_profile(DRONECAN)
    bank = DeviceBank(protocol=prof, seed=1, t0=0.0)
    cmd = uavcan.equipment.esc.RPMCommand(rpm=[1500])
    for src in (11, 99):  # not the driver's node id (10)
        for f in Transfer(payload=cmd, source_node_id=src, transfer_id=0).to_frames():
            assert bank.on_frame(0.1, f.message_id, bytes(f.bytes), True) is None
    assert bank.snapshot().esc.setpoint == 0.0
    assert bank.counters["rx.dronecan.foreign_node"] == 2
    for f in Transfer(payload=cmd, source_node_id=10, transfer_id=0).to_frames():
        assert bank.on_frame(0.2, f.message_id, bytes(f.bytes), True) == "esc"
    assert bank.snapshot().esc.setpoint == 1500.0


# --------------------------------------------------------------------------- VESC


def test_vesc_command_bytes_match_hand_computed_layouts():
    # comm_can.c: id = controller_id | (packet << 8), extended; buffer_append_int32 big-endian
    assert pack_set_rpm(7000) == bytes.fromhex("00001b58")
    assert pack_set_rpm(-7000) == bytes.fromhex("ffffe4a8")
    assert pack_set_rpm(2 ** 31 - 1) == bytes.fromhex("7fffffff")
    assert pack_set_rpm(2 ** 40) == bytes.fromhex("7fffffff")  # saturated, not wrapped
    assert pack_set_rpm(-(2 ** 31)) == bytes.fromhex("80000000")
    assert pack_set_current_brake(2.0) == bytes.fromhex("000007d0")  # mA
    assert pack_set_current(-1.5) == bytes.fromhex("fffffa24")
    assert pack_set_current(0.0) == bytes.fromhex("00000000")
    # status packets as the firmware sends them (int16 x10, duty x1000, v_in x10)
    assert pack_status(-7000, 12.3, -0.5) == bytes.fromhex("ffffe4a8007bfe0c")
    assert pack_status_4(45.6, 50.0, 3.2, 0.0) == bytes.fromhex("01c801f400200000")
    assert pack_status_5(123456, 24.3) == bytes.fromhex("0001e24000f30000")


@pytest.mark.parametrize("pp,cid", [(7, 1), (1, 254), (14, 0)])
def test_vesc_driver_frames_at_limits_and_edges(pp, cid):
    n_max = 1525.0
    cfg = DriverConfig(thruster=ThrusterLimits(n_max=n_max, ndot_max=1e6))
    drv = ActuatorDriver(cfg, protocol={"esc": "vesc",
                                        "vesc": {"pole_pairs": pp, "controller_id": cid}})
    drv.poll(0.0)

    def esc_frames(t, n):
        drv.command(t, n, 0.0, 0.0)
        return [f for f in drv.poll(t) if f.is_extended_id]

    (f,) = esc_frames(0.0, 1000.0)
    assert f.arbitration_id == (3 << 8) | cid and f.data == struct.pack(">i", 1000 * pp)
    (f,) = esc_frames(0.1, 1800.0)  # above the limit: the limited mechanical rpm x pp
    assert f.data == struct.pack(">i", int(n_max * pp))
    (f,) = esc_frames(0.2, 1000.0 + 0.99 / pp)  # between two ERPM steps: toward zero
    assert f.data == struct.pack(">i", 1000 * pp)
    (f,) = esc_frames(0.3, -800.0)  # sign "forbid": held at 0 before the conversion
    assert f.data == bytes(4)


def test_vesc_brake_at_zero_and_status_decoding():
    prof = {"esc": "vesc", "vesc": {"zero_command": "brake", "brake_current": 3.5,
                                    "controller_id": 5, "pole_pairs": 7}}
    drv = ActuatorDriver(protocol=prof)
    drv.poll(0.0)
    drv.command(0.0, 0.0, 0.0, 0.0)
    (f,) = [f for f in drv.poll(0.0) if f.is_extended_id]
    assert f.arbitration_id == 0x205 and f.data == bytes.fromhex("00000dac")  # 3500 mA
    # feedback from hand-made status frames of controller 5
    drv.receive(0.0, (16 << 8) | 5, bytes.fromhex("01c801f400200000"), True)  # STATUS_4
    drv.receive(0.0, (27 << 8) | 5, bytes.fromhex("0001e24000f30000"), True)  # STATUS_5
    ev = drv.receive(0.01, (9 << 8) | 5, bytes.fromhex("00001b58007b01f4"), True)  # STATUS
    assert ev.outcome == "accepted" and ev.heard == 0
    fb = drv.feedback(0.01)
    assert fb.n == 1000.0 and fb.current == pytest.approx(3.2) and fb.voltage == pytest.approx(24.3)
    assert fb.temperature == pytest.approx(45.6) and not any(fb.esc_faults)
    # over temperature is inferred from the FET temperature (VESC sends no fault bits)
    drv.receive(0.02, (16 << 8) | 5, struct.pack(">hhhh", 900, 900, 10, 0), True)
    drv.receive(0.03, (9 << 8) | 5, bytes.fromhex("00001b58007b01f4"), True)
    assert drv.feedback(0.03).esc_faults.overtemp


def test_vesc_foreign_ids_and_garbage_never_feedback():
    drv = ActuatorDriver(protocol={"esc": "vesc", "vesc": {"controller_id": 1}})
    bank = DeviceBank(protocol={"esc": "vesc"}, seed=1)
    run_loop(drv, bank, 0.5)
    before = drv.feedback(0.5)
    c0 = dict(drv.counters)
    rng = random.Random(3)
    n = 0
    for _ in range(2000):
        cid = rng.choice([i for i in range(256) if i != 1])
        pkt = rng.choice(list(PACKET.values()))
        drv.receive(0.5, (pkt << 8) | cid, bytes(rng.randrange(256) for _ in range(8)), True)
        n += 1
    for length in range(8):  # our id, STATUS too short: rejected, counted
        drv.receive(0.5, (9 << 8) | 1, bytes(length), True)
    assert drv.bus_conflict is None
    drv.receive(0.5, (3 << 8) | 1, bytes(4), True)  # another master's SET_RPM: a conflict
    after = drv.feedback(0.5)
    c = drv.counters
    assert c["rx.vesc.foreign_id"] - c0["rx.vesc.foreign_id"] == n
    assert c["rx.vesc.bad_length"] - c0["rx.vesc.bad_length"] == 8
    assert c["bus.conflict_frames"] == 1 and drv.bus_conflict == 0.5
    assert after.n == before.n and after.voltage == before.voltage


def test_vesc_device_emulation_and_corruption():
    prof = {"esc": "vesc", "vesc": {"pole_pairs": 5}}
    bank = DeviceBank(DeviceConfig(faults={"esc": {"mode": "corrupt", "prob": 0.3}}),
                      protocol=prof, seed=2)
    drv = ActuatorDriver(protocol=prof)
    _, out_b = run_loop(drv, bank, 3.0, cmd=(1200.0, 0.0, 0.0))
    st = [f for f in out_b if f.arbitration_id == (9 << 8) | 1]
    short = [f for f in st if len(f.data) != 8]
    assert short and len(short) == bank.counters["status.esc.corrupted"]
    assert drv.counters["rx.vesc.bad_length"] == len(short)
    erpm = struct.unpack(">i", st[-1].data[:4])[0] if len(st[-1].data) == 8 else None
    if erpm is not None:
        assert abs(erpm / 5 - bank.snapshot().esc.n) < 5.0
    assert abs(drv.feedback(3.0).n - 1200.0) < 5.0


def test_vesc_emulated_device_ignores_foreign_ids_and_bad_commands():
    bank = DeviceBank(protocol={"esc": "vesc", "vesc": {"controller_id": 9, "pole_pairs": 4}},
                      seed=1, t0=0.0)
    assert bank.on_frame(0.1, (3 << 8) | 8, pack_set_rpm(4000), True) is None  # another VESC
    assert bank.on_frame(0.1, (3 << 8) | 9, b"\x00\x10", True) is None  # too short
    assert bank.on_frame(0.1, (0 << 8) | 9, bytes(4), True) is None  # duty: not emulated
    assert bank.on_frame(0.1, (3 << 8) | 9, pack_set_rpm(4000), False) is None  # standard id
    assert bank.snapshot().esc.setpoint == 0.0
    c = bank.counters
    assert (c["rx.vesc.foreign_id"], c["rx.vesc.bad_length"], c["rx.vesc.unsupported"]) == (1, 1, 1)
    assert bank.on_frame(0.2, (3 << 8) | 9, pack_set_rpm(4000), True) == "esc"
    assert bank.snapshot().esc.setpoint == 1000.0  # 4000 ERPM / 4 pole pairs
    assert bank.on_frame(0.3, (3 << 8) | 255, pack_set_rpm(-2000), True) == "esc"  # broadcast
    assert bank.snapshot().esc.setpoint == -500.0
    assert bank.on_frame(0.4, (2 << 8) | 9, pack_set_current_brake(5.0), True) == "esc"
    assert bank.snapshot().esc.setpoint == 0.0


# --------------------------------------------------------------------------- limits


def _decode_esc(profile, frames):
    """Mechanical rev/min per ESC frame, decoded without our codec."""
    out = []
    if profile["esc"] == "vesc":
        pp = profile.get("vesc", {}).get("pole_pairs", 7)
        for f in frames:
            if f.is_extended_id and f.arbitration_id >> 8 == 3:
                out.append((f.t_submit, struct.unpack(">i", f.data)[0] / pp))
            elif f.is_extended_id and f.arbitration_id >> 8 == 2:
                out.append((f.t_submit, 0.0))
        return out
    mgr = TransferManager()
    for f in frames:
        done = mgr.receive_frame(Frame(f.arbitration_id, f.data))
        if done:
            tr = Transfer()
            tr.from_frames(done)
            if tr.payload._type.full_name == "uavcan.equipment.esc.RPMCommand":
                out.append((f.t_submit, float(tr.payload.rpm[0])))
    return out


def _decode_fins(frames):
    mgr = TransferManager()
    out = []
    for f in frames:
        if not f.is_extended_id or f.arbitration_id < 0x4000:  # standard, or VESC
            continue
        done = mgr.receive_frame(Frame(f.arbitration_id, f.data))
        if done:
            tr = Transfer()
            tr.from_frames(done)
            if tr.payload._type.full_name == "uavcan.equipment.actuator.ArrayCommand":
                out.append((f.t_submit, [c.command_value for c in tr.payload.commands]))
    return out


commands = st.lists(
    st.tuples(st.floats(0.02, 0.4), st.floats(-2000.0, 2000.0),
              st.floats(-0.78, 0.78), st.floats(-0.78, 0.78)),
    min_size=5, max_size=40)


@pytest.mark.parametrize("profile", [DRONECAN, VESC, {"esc": "vesc", "vesc": {"pole_pairs": 3},
                                                      "fins": "dronecan"}],
                         ids=["dronecan", "vesc", "vesc+dronecan"])
@SETTINGS
@given(cmds=commands, n_max=st.floats(200.0, 2000.0), ndot=st.floats(50.0, 2000.0),
       fin_max=st.floats(0.05, 0.7), fin_rate=st.floats(0.1, 2.0))
def test_limits_hold_on_the_decoded_wire_values(profile, cmds, n_max, ndot, fin_max, fin_rate):
    cfg = DriverConfig(thruster=ThrusterLimits(n_max=n_max, ndot_max=ndot, sign="forbid"),
                       fins=FinLimits(delta_max=fin_max, rate_max=fin_rate))
    drv = ActuatorDriver(cfg, protocol=profile)
    res = drv.ceilings
    frames = []
    t = 0.0
    frames += drv.poll(t)
    for dt, n, ds, dr in cmds:
        t += dt
        drv.command(t, n, ds, dr)
        frames += drv.poll(t)
    esc = _decode_esc(profile, frames)
    assert len(esc) == len(cmds)
    # the first frame is credited max_dt from rest, as the limiter does
    prev_t, prev = esc[0][0] - cfg.thruster.max_dt, 0.0
    for ts, v in esc:
        assert 0.0 <= v <= n_max + 1e-9  # sign policy forbid, magnitude
        assert abs(v - prev) <= ndot * (ts - prev_t) + res.n_resolution + 1e-6
        prev_t, prev = ts, v
    if profile.get("fins") == "dronecan":
        fins = _decode_fins(frames)
        assert len(fins) == len(cmds)
        prev_t, prev_f = fins[0][0] - cfg.fins.max_dt, [0.0] * 4
        for ts, vals in fins:
            for a, b in zip(vals, prev_f):
                assert abs(a) <= fin_max
                assert abs(a - b) <= fin_rate * (ts - prev_t) + res.delta_resolution + 1e-9
            prev_t, prev_f = ts, vals


# --------------------------------------------------------------------------- profile / config


def test_default_profile_is_the_dbc_byte_for_byte():
    a, b = ActuatorDriver(), ActuatorDriver(protocol={"esc": "dbc", "fins": "dbc"})
    enc = FrameEncoder()
    for k in range(30):
        t = 0.1 * k
        ra = a.command(t, 50.0 * k, 0.01 * k, -0.005 * k)
        b.command(t, 50.0 * k, 0.01 * k, -0.005 * k)
        fa, fb = a.poll(t), b.poll(t)
        assert fa == fb
        cmds = [f for f in fa if f.kind == "command"]
        assert cmds[0][1:3] == enc.encode_esc_command(ra.n, True)
        assert [f[1:3] for f in cmds[1:]] == [enc.encode_fin_command(i + 1, v, True)
                                               for i, v in enumerate(ra.fins)]
        enc.encode_heartbeat(0, 0, 0)  # keep the heartbeat counter in step
        assert not any(f.is_extended_id for f in fa)


def test_protocol_config_errors_are_clear():
    with pytest.raises(ProtocolConfigError, match="protocol.fins"):
        ProtocolConfig(fins="vesc")
    with pytest.raises(ProtocolConfigError, match="node ids must differ"):
        ProtocolConfig.from_dict({"esc": "dronecan", "dronecan": {"esc_node_id": 10}})
    with pytest.raises(ProtocolConfigError, match="pole_pairs"):
        ProtocolConfig.from_dict({"esc": "vesc", "vesc": {"pole_pairs": 0}})
    with pytest.raises(ProtocolConfigError, match="unknown|unexpected|node_idd"):
        ProtocolConfig.from_dict({"esc": "dronecan", "dronecan": {"node_idd": 3}})
    with pytest.raises(DriverConfigError):
        ActuatorDriver(protocol={"esc": "can2"})
    # the wire ceiling of a DroneCAN RawCommand full scale is enforced on the limits
    with pytest.raises(DriverConfigError, match="exceeds"):
        ActuatorDriver(DriverConfig(thruster=ThrusterLimits(n_max=1500.0)),
                       protocol={"esc": "dronecan", "dronecan": {"esc_command": "raw",
                                                                 "raw_full_scale_rpm": 1000.0}})
    assert make_profile("dronecan").config == ProtocolConfig(esc="dronecan", fins="dronecan")
    assert make_profile("vesc").config.fins == "dbc"


# --------------------------------------------------------------------------- the rig


@pytest.mark.slow
def test_rig_lockstep_with_dronecan_devices_and_a_vesc_thruster_matches_dbc(tmp_path):
    """hil launch figure8 (30 s, lockstep) with DroneCAN devices and with a VESC thruster:
    total RMS within 0.02 m of the DBC profile run the same way; every step's status came
    back (no lockstep status timeout) and feedback was decoded by the profile's codec."""
    import json

    from hil.rig.supervisor import launch
    from hil.scenario.loader import load_scenario
    from hil.testing import isolated_rig

    totals = {}
    for name, prot in (("dbc", None), ("dronecan", DRONECAN), ("vesc", VESC)):
        rig = isolated_rig(f"{tmp_path.name}-{name}")
        if prot is not None:
            rig["driver"] = {**rig.get("driver", {}), "protocol": prot}
        scn = load_scenario("figure8", {"rig": rig, "run": {"duration": 30.0}})
        res = launch(scn, tmp_path / name, progress=False)
        assert res.ok, (name, res.summary["nodes"])
        totals[name] = res.summary["table1_rms_m"]["total"]
        counters = json.loads((tmp_path / name / "driver-counters.json").read_text())["counters"]
        assert counters.get("lockstep.status_timeouts", 0) == 0, name
        assert counters["feedback.accepted"] >= 5 * 300, name
        if name == "dronecan":
            assert counters["rx.dronecan.accepted"] >= 5 * 300
            assert counters["rx.dronecan.bad_transfer"] == 0
        if name == "vesc":
            assert counters["rx.vesc.accepted"] >= 3 * 300
    assert abs(totals["dronecan"] - totals["dbc"]) <= 0.02, totals
    assert abs(totals["vesc"] - totals["dbc"]) <= 0.02, totals
