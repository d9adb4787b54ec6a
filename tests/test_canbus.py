"""hil.transport.can and hil can: one behaviour suite per back-end, frame length, pacing, load,
config validation, capture files and the ``hil can`` commands.

udp_multicast tests use a fresh ff01:: group and a free port each (docs/environment.md);
socketcan tests (marked ``socketcan``) run on a real vcan0: natively where the kernel has one,
else in the hil vm QEMU guest (tests/conftest.py), else they skip with the reason.
"""

from __future__ import annotations

import dataclasses
import math
import random
import re
import select
import signal
import socket
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest
from can_suite import BackendSuite, every_frame_type, recv_n, traffic

from drivers.bustiming import LoadMeter, crc15, frame_bits
from drivers.codec import FrameEncoder
from hil.cli import can as can_cli
from hil.cli import main as hil_main
from hil.testing import free_udp_port
from hil.transport.can.bus import open_bus, open_buses
from hil.transport.can.capture import CaptureWriter, read_capture
from hil.transport.can.config import (
    DEFAULT_CHANNEL,
    BusConfig,
    BusConfigError,
    BusUnavailable,
    Frame,
    socketcan_available,
    unique_udp_channel,
)

# ----------------------------------------------------------------------------- leak check


def _open_ids() -> set[int]:
    return {id(b) for b in open_buses()}


def _leaked(before: set[int]) -> list:
    return [b for b in open_buses() if id(b) not in before]


# A test that leaves a bus open fails: tests/conftest.py's autouse check (this one tests the
# registry it reads).


def test_leak_check_sees_an_unclosed_bus():
    before = _open_ids()
    bus = open_bus(BusConfig(interface="virtual", channel=f"leak-{uuid.uuid4().hex}"))
    try:
        assert _leaked(before) == [bus]
    finally:
        bus.close()
    assert _leaked(before) == []


# ----------------------------------------------------------------------------- helpers


class FakeClock:
    """Bus clock stepped by hand: ``sleep`` advances it, each read ticks it a little."""

    def __init__(self, t: float = 100.0, tick: float = 1e-7) -> None:
        self.t, self.tick = t, tick

    def __call__(self) -> float:
        self.t += self.tick
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += max(dt, 0.0)


def _virtual_cfg(**kw) -> BusConfig:
    return BusConfig(interface="virtual", channel=f"t-{uuid.uuid4().hex}", **kw)


def _udp_cfg(request, **kw) -> BusConfig:
    return BusConfig(channel=unique_udp_channel(request.node.nodeid), port=free_udp_port(), **kw)


# ----------------------------------------------------------------------------- back-ends


@pytest.fixture(params=["virtual", "udp_multicast",
                        pytest.param("socketcan", marks=pytest.mark.socketcan)])
def bus_cfg(request) -> BusConfig:
    if request.param == "socketcan":
        ok, reason = socketcan_available("vcan0")
        if not ok:
            pytest.skip(f"socketcan vcan0 unavailable: {reason}")
        return BusConfig(interface="socketcan", channel="vcan0")
    if request.param == "virtual":
        return _virtual_cfg()
    return _udp_cfg(request)


@pytest.fixture
def make_bus(bus_cfg, request):
    """Opens buses on the test's channel; every one is closed at teardown."""
    buses = []

    def make(**overrides):
        bus = open_bus(dataclasses.replace(bus_cfg, **overrides) if overrides else bus_cfg)
        buses.append(bus)
        return bus

    def close_all():
        for b in buses:
            b.close()

    request.addfinalizer(close_all)
    return make


class TestBackend(BackendSuite):
    """The same behaviour on every back-end: the suite of tests/can_suite.py (test_vm.py runs
    it against broken socketcan shells too)."""


def test_send_error_is_counted_not_raised():
    with open_bus(_virtual_cfg()) as bus:
        def broken(*a):
            raise OSError("transport down")

        bus._backend.send = broken
        assert math.isnan(bus.send(0x100, b"\x00" * 8))
        st = bus.stats()
        assert st["errors"] == st["send_errors"] == 1 and st["frames_sent"] == 0


def test_bad_frames_are_programming_errors():
    with open_bus(_virtual_cfg()) as bus:
        with pytest.raises(ValueError):
            bus.send(0x800, b"")
        with pytest.raises(ValueError):
            bus.send(0x100, bytes(9))
        with pytest.raises(ValueError):
            bus.send(0x20000000, b"", True)


class TestUdp:
    def test_hop_limit_zero_on_both_sockets(self, request):
        with open_bus(_udp_cfg(request)) as bus:
            be = bus._backend
            for s in (be._tx, be._rx):
                assert s.getsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS) == 0

    def test_groups_on_one_port_are_isolated(self, request):
        port = free_udp_port()
        a = open_bus(BusConfig(channel=unique_udp_channel("a"), port=port))
        b = open_bus(BusConfig(channel=unique_udp_channel("b"), port=port))
        try:
            a.send(0x100, b"\x01")
            assert b.recv(0.2) is None
        finally:
            a.close()
            b.close()

    def test_garbage_datagram_is_skipped_and_counted(self, request):
        cfg = _udp_cfg(request)
        with open_bus(cfg) as rx, open_bus(cfg) as tx:
            with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
                s.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, 0)
                s.sendto(b"\xc1 not msgpack", (cfg.channel, cfg.port, 0, 0))
            tx.send(0x200, b"\x07")
            f = rx.recv(2.0)
            assert f is not None and f.arbitration_id == 0x200
            assert rx.stats()["recv_skipped"] == 1 == rx.stats()["errors"]

    def test_fileno_becomes_readable(self, request):
        cfg = _udp_cfg(request)
        with open_bus(cfg) as rx, open_bus(cfg) as tx:
            tx.send(0x100, b"")
            ready, _, _ = select.select([rx.fileno()], [], [], 2.0)
            assert ready and rx.recv(0) is not None


def test_socketcan_unavailable_here_says_why():
    ok, reason = socketcan_available("vcan0")
    if ok:
        pytest.skip("vcan0 is up on this host: the socketcan suite runs instead")
    assert "vcan" in reason
    with pytest.raises(BusUnavailable, match="vcan"):
        open_bus(BusConfig(interface="socketcan", channel="vcan0"))


# ----------------------------------------------------------------------------- frame length


def _reference_bits(ident: int, data: bytes, ext: bool) -> str:
    """The transmitted bits SOF..CRC, stuffed, built the slow way (ISO 11898-1 CRC register)."""
    n = len(data)
    if ext:
        head = "0" + f"{ident >> 18:011b}" + "11" + f"{ident & 0x3FFFF:018b}" + "000"
    else:
        head = "0" + f"{ident:011b}" + "000"
    bits = head + f"{n:04b}" + "".join(f"{b:08b}" for b in data)
    crc = 0
    for b in bits:
        nxt = int(b) ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    out, last, run = [], "", 0
    for b in bits + f"{crc:015b}":
        out.append(b)
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            last = "1" if b == "0" else "0"
            out.append(last)
            run = 1
    return "".join(out)


def test_crc15_check_value():
    assert crc15(b"123456789") == 0x059E  # CRC catalogue, CRC-15/CAN


def test_frame_bits_hand_computed():
    # id 0x000, DLC 0: SOF, 11 id bits, RTR, IDE, r0, 4 DLC bits are 19 zeros; the CRC of an
    # all-zero message is 0, so SOF..CRC is 34 zeros. A 1 is stuffed after every 5 zeros:
    stuffed = "000001" * 6 + "0000"  # 34 + 6 bits
    assert _reference_bits(0, b"", False) == stuffed
    # + CRC delimiter, ACK slot, ACK delimiter, 7 EOF, 3 intermission = 13 bits.
    assert frame_bits(0, b"") == len(stuffed) + 13 == 53
    # id 0x7FF, DLC 0: SOF 0, eleven 1s (stuff 0 after the 5th and 10th, then 1 more 1 before
    # RTR) and then CRC; 47 fixed bits + 2 stuff in the id + those of the CRC part.
    assert _reference_bits(0x7FF, b"", False).startswith("0" + "11111" + "0" + "11111" + "0" + "1")


def test_frame_bits_matches_reference_and_bounds():
    rng = random.Random(3)
    for _ in range(3000):
        ext = rng.random() < 0.3
        ident = rng.randrange(0x20000000 if ext else 0x800)
        # long runs of equal bits too (0x00/0xFF bytes): they are where stuffing happens
        data = bytes(rng.choice((0, 0xFF, rng.randrange(256))) for _ in range(rng.randrange(9)))
        n = len(data)
        bits = frame_bits(ident, data, ext)
        assert bits == len(_reference_bits(ident, data, ext)) + 13
        base, stuffable = (67, 54) if ext else (47, 34)
        # Worst case (Tindell): floor((stuffable + 8n - 1) / 4) stuff bits.
        assert base + 8 * n <= bits <= base + 8 * n + (stuffable + 8 * n - 1) // 4
    for ident, data in every_frame_type(FrameEncoder()):
        assert frame_bits(ident, data) == len(_reference_bits(ident, data, False)) + 13


def test_frame_bits_rejects_bad_frames():
    for args in ((0x800, b""), (-1, b""), (0x100, bytes(9)), (0x20000000, b"", True)):
        with pytest.raises(ValueError):
            frame_bits(*args)


# ----------------------------------------------------------------------------- pacing, load


def test_pacing_takes_at_least_the_bus_time():
    rate = 125_000
    frames = traffic(200)
    with open_bus(_virtual_cfg(bitrate=rate)) as bus:
        t = [bus.send(i, d) for i, d in frames]
        load = bus.stats()["load"]
    bits = [frame_bits(i, d) for i, d in frames]
    theory = sum(bits[:-1]) / rate  # s from the first frame's start to the last one's
    elapsed = t[-1] - t[0]
    assert elapsed >= theory * (1 - 1e-9)
    assert elapsed < 5 * theory + 2.0  # generous: these machines stall
    if t[-1] - t[0] < 0.9:  # every frame still in the 1 s load window
        np.testing.assert_allclose(load, sum(bits) / rate, rtol=0.05)


def test_pacing_slots_exact_with_a_stepped_clock():
    clock = FakeClock()
    rate = 125_000
    frames = traffic(50)
    with open_bus(_virtual_cfg(bitrate=rate), clock=clock, sleep=clock.sleep) as bus:
        t = np.array([bus.send(i, d) for i, d in frames])
    slots = np.array([frame_bits(i, d) for i, d in frames[:-1]]) / rate
    np.testing.assert_allclose(np.diff(t), slots, atol=1e-6)


def test_load_of_periodic_traffic_stepped_clock():
    clock = FakeClock(tick=0.0)
    frames = traffic(3000)
    period = 0.5e-3  # s
    with open_bus(_virtual_cfg(pace=False), clock=clock) as bus:
        for k, (i, d) in enumerate(frames):
            clock.t = 100.0 + k * period
            bus.send(i, d)
        load = bus.stats()["load"]
    last_second = sum(frame_bits(i, d) for i, d in frames[-2000:])
    np.testing.assert_allclose(load, last_second / 1e6, rtol=0.01)
    assert 0.2 < load < 0.3


def test_load_saturates_when_paced_back_to_back():
    clock = FakeClock()
    with open_bus(_virtual_cfg(bitrate=125_000), clock=clock, sleep=clock.sleep) as bus:
        for i, d in traffic(1200):  # ~1.1 s of bus time
            bus.send(i, d)
        np.testing.assert_allclose(bus.stats()["load"], 1.0, atol=0.01)


def test_load_meter_window():
    m = LoadMeter(1000, window=1.0)
    m.add(0.0, 500)
    m.add(0.5, 250)
    assert m.load(0.9) == 0.75
    assert m.load(1.2) == 0.25
    assert m.load(2.0) == 0.0


# ----------------------------------------------------------------------------- config


@pytest.mark.parametrize("channel", [
    # IPv4 (the IPv4 branch), IPv6 outside ff01::/16 (unicast, link-local, documentation),
    # host names, the reserved interface-local groups, a zone index, nothing
    "127.0.0.1", "10.1.2.3", "2001:db8::1", "fd00::7079", "fec0::1",
    "localhost", "can.example.org", "::1", "fe80::1", "ff01::1", "ff01::7079:1%lo", "",
])
def test_udp_channel_must_be_interface_local_ipv6(channel):
    with pytest.raises(BusConfigError, match="ff01::"):
        BusConfig(interface="udp_multicast", channel=channel)
    with pytest.raises(ValueError):
        BusConfig.from_dict({"channel": channel})


@pytest.mark.parametrize("bitrate", [0, -1, 2_000_000, 1.5, True, "fast", "nan", "1e9", None])
def test_bad_bitrate(bitrate):
    with pytest.raises(BusConfigError, match="bitrate"):
        BusConfig.from_dict({"bitrate": bitrate})


def test_config_keys_values_and_defaults():
    with pytest.raises(BusConfigError, match="'chanel'"):
        BusConfig.from_dict({"interface": "virtual", "chanel": "x"})
    for bad in ({"interface": "pcann"}, {"port": 0}, {"port": "70000"}, {"port": True},
                {"pace": "maybe"}, {"pace": 1}, {"interface": "socketcan", "channel": "a b"}):
        with pytest.raises(BusConfigError):
            BusConfig.from_dict(bad)
    c = BusConfig.from_dict({"channel": "FF01::7079:0:1", "port": "5000", "bitrate": "500k",
                             "pace": "false"})
    assert (c.interface, c.channel, c.port, c.bitrate, c.pace) == (
        "udp_multicast", "ff01::7079:0:1", 5000, 500_000, False)
    assert BusConfig().channel == DEFAULT_CHANNEL and BusConfig().port == 43113
    assert BusConfig().bitrate == 1_000_000 and BusConfig().pace is True
    assert BusConfig(interface="socketcan").channel == "vcan0"
    assert BusConfig.from_dict(c.as_dict()) == c
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.port = 1  # type: ignore[misc]


def test_unique_channels_and_free_ports():
    chans = {unique_udp_channel("x") for _ in range(50)}
    assert len(chans) == 50
    for ch in chans:
        assert BusConfig(channel=ch).channel == ch
    assert 0 < free_udp_port() < 65536


# ----------------------------------------------------------------------------- capture


def _some_frames() -> list[Frame]:
    sent = traffic(22)
    return [Frame(10.0 + 0.01 * k, i, d, False, k % 3 != 0) for k, (i, d) in enumerate(sent)] + [
        Frame(10.5, 0x1ABCDE0, b"\x01\x02", True, True), Frame(10.6, 0x7FF, b"", False, False)]


def _same(a: list[Frame], b: list[Frame], atol: float = 1e-6) -> None:
    assert [(f.arbitration_id, f.data, f.is_extended_id, f.is_rx) for f in a] == [
        (f.arbitration_id, f.data, f.is_extended_id, f.is_rx) for f in b]
    np.testing.assert_allclose([f.t for f in a], [f.t for f in b], atol=atol)


def test_capture_readable_before_close(tmp_path):
    path = tmp_path / "cap.log"
    frames = _some_frames()
    w = CaptureWriter(path, time_offset=0.0)
    for f in frames:
        w.write(f)
    _same(read_capture(path), frames)  # flushed as it goes, not closed yet
    w.close()
    w.close()
    _same(read_capture(path), frames)


@pytest.mark.slow  # a subprocess
def test_capture_survives_a_killed_process(tmp_path):
    path = tmp_path / "killed.log"
    script = (
        "import os, signal, sys\n"
        "from hil.transport.can.capture import CaptureWriter\n"
        "from hil.transport.can.config import Frame\n"
        "w = CaptureWriter(sys.argv[1], time_offset=0.0)\n"
        "for k in range(50):\n"
        "    w.write(Frame(k * 0.01, 0x100 + k % 5, bytes([k]) * 8, False, k % 2 == 0))\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n")
    r = subprocess.run([sys.executable, "-c", script, str(path)], timeout=30)
    assert r.returncode == -signal.SIGKILL
    want = [Frame(k * 0.01, 0x100 + k % 5, bytes([k]) * 8, False, k % 2 == 0)
            for k in range(50)]
    _same(read_capture(path), want)


def test_capture_partial_last_line_and_asc(tmp_path):
    path = tmp_path / "cut.log"
    frames = _some_frames()
    with CaptureWriter(path, time_offset=0.0) as w:
        for f in frames:
            w.write(f)
    with open(path, "a") as fh:
        fh.write("(11.000000) can0 1")  # the crash came mid-line
    _same(read_capture(path), frames)
    asc = tmp_path / "cap.asc"
    with CaptureWriter(asc) as w:
        for f in frames:
            w.write(f)
    back = read_capture(asc)
    assert [(f.arbitration_id, f.data, f.is_rx) for f in back] == [
        (f.arbitration_id, f.data, f.is_rx) for f in frames]
    with pytest.raises(BusConfigError):
        CaptureWriter(tmp_path / "cap.txt")


def test_capture_direction_helpers(tmp_path):
    path = tmp_path / "dir.log"
    with CaptureWriter(path, time_offset=0.0) as w:
        w.write(Frame(1.0, 0x200, b"\x01"), rx=True)
        w.write(Frame(2.0, 0x201, b"\x02"), rx=False)
        w.write_sent(0x100, b"\x03", t=3.0)
    _same(read_capture(path), [Frame(1.0, 0x200, b"\x01", False, True),
                               Frame(2.0, 0x201, b"\x02", False, False),
                               Frame(3.0, 0x100, b"\x03", False, False)])


def test_bus_captures_both_directions(tmp_path):
    cfg = _virtual_cfg()
    path = tmp_path / "bus.log"
    with CaptureWriter(path) as cap, open_bus(cfg, capture=cap) as a, open_bus(cfg) as b:
        a.send(0x100, b"\x01" * 8)
        b.send(0x200, b"\x02" * 8)
        assert a.recv(1.0) is not None
        a.send(0x101, b"\x03")
    back = read_capture(path)
    assert [(f.arbitration_id, f.is_rx) for f in back] == [(0x100, False), (0x200, True),
                                                             (0x101, False)]
    assert abs(back[0].t - time.time()) < 60  # candump-style Unix time by default


# ----------------------------------------------------------------------------- hil can


def _lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


def test_cli_decode_capture(tmp_path, capsys):
    path = tmp_path / "run.log"
    enc = FrameEncoder()
    good = every_frame_type(enc)
    bad_id, bad_data = good[0][0], bytes([good[0][1][0] ^ 1]) + good[0][1][1:]
    with CaptureWriter(path) as w:
        for k, (i, d) in enumerate(good):
            w.write(Frame(k * 0.01, i, d))
        w.write(Frame(0.2, bad_id, bad_data))
        w.write(Frame(0.3, 0x7AB, b"\x00"))
    assert hil_main(["can", "decode", str(path)]) == 0
    out = capsys.readouterr().out
    assert "ESC_Command RPM_Setpoint=-200 rev/min Enable=1" in out
    assert re.search(r"FIN1_Command Angle=-0\.049\d* rad Enable=1", out)
    assert "Driver_Heartbeat State=1 (active) Limit_Flags=3 Limited_Channels=5" in out
    assert "ESC_Command REJECT bad_checksum" in out and "REJECT unknown_id" in out
    assert "13 frames: unknown_id 1, bad_dlc 0, bad_checksum 1, bad_counter 0, " \
           "counter_gap 0, counter_clash 0, counter_resync 0, accepted 11" in out
    assert re.search(r"100\s+ESC_Command\s+2\s+1\s+bad_checksum 1", out)
    assert hil_main(["can", "decode", "--summary", str(path)]) == 0
    assert "ESC_Command RPM_Setpoint" not in capsys.readouterr().out


def test_cli_decode_names_a_counter_clash(tmp_path, capsys):
    """Two senders on the ESC's status id whose counters run together: the second frame with
    the same counter is a repeat with other bytes, shown and tallied as a clash."""
    path = tmp_path / "run.log"
    dev, forger = FrameEncoder(), FrameEncoder()
    with CaptureWriter(path) as w:
        w.write(Frame(0.00, *forger.encode_esc_status(387.3, 1.0, 24.0, 25.0)))
        w.write(Frame(0.01, *dev.encode_esc_status(1360.0, 1.0, 24.0, 25.0)))
        w.write(Frame(0.02, *dev.encode_esc_status(1360.0, 1.0, 24.0, 25.0)))
    assert hil_main(["can", "decode", str(path)]) == 0
    out = capsys.readouterr().out
    assert "ESC_Status REJECT bad_counter (counter clash: other bytes, a second sender)" in out
    assert "bad_counter 1, counter_gap 0, counter_clash 1, counter_resync 0, accepted 2" in out
    assert re.search(r"200\s+ESC_Status\s+3\s+2\s+bad_counter 1 \(of them clashes 1\)", out)


@pytest.mark.slow  # a `hil can dump` process
def test_cli_send_and_dump_between_processes(request, capsys, procs):
    cfg = _udp_cfg(request)
    bus = ["--bus", f"channel={cfg.channel}", "--bus", f"port={cfg.port}"]
    proc = procs.hil("can", "dump", *bus, "--count", "3", "--duration", "60",
                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ready, _, _ = select.select([proc.stderr], [], [], 60.0)
    assert ready and "listening on udp_multicast" in proc.stderr.readline()
    assert hil_main(["can", "send", "ESC_Command", "RPM_Setpoint=1000", "Enable=1",
                         *bus]) == 0
    assert hil_main(["can", "send", "FIN1_Command", "Angle=0.1", "Enable=true",
                         "--counter", "3", *bus]) == 0
    assert hil_main(["can", "send", "300#0100000000000000", *bus]) == 0
    assert "300  [8]  01 00 00 00 00 00 00 00  sent" in capsys.readouterr().out
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    lines = _lines(out)
    assert len(lines) == 3
    assert "100  [8]" in lines[0] and "ESC_Command RPM_Setpoint=1000 rev/min Enable=1" in lines[0]
    assert re.search(r"FIN1_Command Angle=0\.100\d* rad Enable=1 Counter=3", lines[1])
    assert "Driver_Heartbeat REJECT bad_checksum" in lines[2]
    assert "3 frames" in err and "accepted 2" in err


def test_cli_replay_keeps_timing(tmp_path, capsys):
    path = tmp_path / "replay.log"
    frames = [Frame(50.0 + 0.05 * k, i, d) for k, (i, d) in enumerate(traffic(5))]
    with CaptureWriter(path, time_offset=0.0) as w:
        for f in frames:
            w.write(f)
    cfg = _virtual_cfg()
    with open_bus(cfg) as rx:
        t0 = time.monotonic()
        assert hil_main(["can", "replay", str(path), "--speed", "2", "--bus",
                             "interface=virtual", "--bus", f"channel={cfg.channel}"]) == 0
        elapsed = time.monotonic() - t0
        got = recv_n(rx, 5, timeout=2.0)  # the virtual bus queues them meanwhile
    assert [(f.arbitration_id, f.data) for f in got] == [(f.arbitration_id, f.data)
                                                         for f in frames]
    assert elapsed >= 0.2 / 2  # 0.2 s of capture at speed 2
    assert "replayed 5 of 5 frames" in capsys.readouterr().out


@pytest.mark.parametrize("argv, msg", [
    (["send", "100#XYZ"], "hex"),
    (["send", "800#00"], "out of range"),
    (["send", "ESC_Command", "RPM_Setpoint=1000"], "missing signals"),
    (["send", "NoSuchMessage"], "unknown message"),
    (["send", "100#00", "--bus", "channel=fe80::1"], "ff01::"),
    (["dump", "--bus", "chanel=x", "--count", "1"], "unknown bus option 'chanel'"),
    (["dump", "--bus", "bitrate"], "KEY=VALUE"),
    (["decode", "/nonexistent/cap.log"], "no capture file"),
    (["replay", "/nonexistent/cap.log", "--speed", "-1"], "--speed"),
])
def test_cli_user_errors_are_one_line(argv, msg, capsys):
    assert hil_main(["can", *argv]) == 2
    err = capsys.readouterr().err
    assert len(_lines(err)) == 1 and err.startswith("error: ") and msg in err


def test_add_parser_registers_can():
    import argparse

    ap = argparse.ArgumentParser(prog="hil")
    sub = ap.add_subparsers(dest="cmd", required=True)
    can_cli.add_parser(sub)
    args = ap.parse_args(["can", "dump", "--bus", "interface=virtual", "--count", "2"])
    assert args.func is not None and args.count == 2
    assert can_cli.bus_config_from_args(args).interface == "virtual"
    assert can_cli.bus_config_from_args(ap.parse_args(["can", "decode", "x.log"])) == BusConfig()



@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="socket filters are Linux's")
def test_udp_own_frames_are_dropped_in_the_kernel():
    """The bus's own looped-back datagrams never wake its receiver (a BPF filter on the source
    port); the other receivers on the group still get every frame."""
    cfg = BusConfig.from_dict({"interface": "udp_multicast", "channel": unique_udp_channel("own"),
                               "port": free_udp_port(), "pace": False})
    with open_bus(cfg) as a, open_bus(cfg) as b:
        for i in range(20):
            a.send(0x100, bytes([i] * 8))
        got = [b.recv(1.0) for _ in range(20)]
        assert [f.data[0] for f in got] == list(range(20))
        # the event: a frame of b's, sent after b heard all of a's, reaches a's socket; had
        # a's own datagrams passed the kernel (each one is queued on every member socket of
        # the group before b can receive it), they would be queued ahead of it
        b.send(0x200, b"\x07")
        rx = a._backend._rx
        assert select.select([rx], [], [], 30.0)[0] == [rx], "b's frame never reached a"
        _, sender = rx.recvfrom(4096)  # the raw socket: no user-space filter on the way
        assert sender[1] == b._backend._own_port  # the first datagram queued is b's
        assert select.select([rx], [], [], 0)[0] == []  # nothing else queued at all


def test_capture_log_is_python_cans_format_byte_for_byte(tmp_path):
    """The .log lines are formatted by the rig: they must be what python-can's
    CanutilsLogWriter writes (so its reader and candump's tools read them), frame for frame,
    including a timestamp earlier than the first (clamped to it)."""
    import can

    rng = random.Random(5)
    frames = []
    for i in range(500):
        ext = rng.random() < 0.3
        frames.append(Frame(50.0 + i * 1e-3 - (0.2 if i == 9 else 0.0),
                            rng.randrange(0x20000000 if ext else 0x800),
                            rng.randbytes(rng.randrange(9)), ext, rng.random() < 0.5))
    with CaptureWriter(tmp_path / "rig.log", time_offset=1.7e9) as cw:
        for f in frames:
            cw.write(f)
    ref = can.CanutilsLogWriter(tmp_path / "ref.log")
    for f in frames:
        ref.on_message_received(can.Message(
            timestamp=f.t + 1.7e9, arbitration_id=f.arbitration_id, data=f.data,
            is_extended_id=f.is_extended_id, is_rx=f.is_rx, channel="can0", is_fd=False))
    ref.stop()
    assert (tmp_path / "rig.log").read_text() == (tmp_path / "ref.log").read_text()
    back = read_capture(tmp_path / "rig.log")
    assert [(f.arbitration_id, f.data, f.is_extended_id, f.is_rx) for f in back] == \
        [(f.arbitration_id, f.data, f.is_extended_id, f.is_rx) for f in frames]
