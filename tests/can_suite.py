"""The CAN bus behaviour suite every back-end must pass, and the traffic it is built from.

Not a test module: ``tests/test_canbus.py`` runs the suite on each back-end (``TestBackend``,
with its ``bus_cfg`` / ``make_bus`` fixtures), and ``tests/test_vm.py`` runs single tests of it
against broken socketcan shells, which they must fail. ``make_bus()`` opens one more bus on the
test's channel (closed by whoever provides it).
"""

from __future__ import annotations

import math
import multiprocessing
import random
import time

import pytest

from drivers.codec import FrameDecoder, FrameEncoder, load_database
from hil.transport.can.bus import open_bus
from hil.transport.can.config import BusClosedError, BusConfig, Frame

ALL_MESSAGES = {m.name for m in load_database().messages}


def every_frame_type(enc: FrameEncoder, i: int = 0) -> list[tuple[int, bytes]]:
    """One frame of each DBC message (11), values varying with ``i``."""
    x = (i % 50) / 50.0
    out = [enc.encode_esc_command(1000.0 * x - 200.0, i % 2 == 0)]
    out += [enc.encode_fin_command(k, 0.2 * x - 0.05 * k, True) for k in (1, 2, 3, 4)]
    out.append(enc.encode_esc_status(900.0 * x, 2.5, 24.0 + x, 31.0, stall=i % 3 == 0))
    out += [enc.encode_fin_status(k, -0.1 * x, overload=k == 2) for k in (1, 2, 3, 4)]
    out.append(enc.encode_heartbeat("active", 3, 5))
    return out


def traffic(n: int) -> list[tuple[int, bytes]]:
    """``n`` realistic 8-byte frames, deterministic (the sender process rebuilds the same)."""
    enc = FrameEncoder()
    out: list[tuple[int, bytes]] = []
    i = 0
    while len(out) < n:
        out += every_frame_type(enc, i)
        i += 1
    return out[:n]


def recv_n(bus, n: int, timeout: float) -> list[Frame]:
    """Up to ``n`` frames, waiting at most ``timeout`` s for them all."""
    got: list[Frame] = []
    deadline = time.monotonic() + timeout
    while len(got) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        f = bus.recv(min(left, 0.5))
        if f is not None:
            got.append(f)
    return got


def recv_until_sender_done(bus, n: int, proc, quiet: float = 2.0, limit: float = 180.0
                           ) -> list[Frame]:
    """Up to ``n`` frames from a sender process: until all came, or the sender has exited and
    the bus stayed quiet for ``quiet`` s (what is in flight then is lost). Bounded by ``limit``
    s, but not paced by it: an emulated or loaded host may take long to start the sender."""
    got: list[Frame] = []
    end = time.monotonic() + limit
    quiet_since: float | None = None
    while len(got) < n and time.monotonic() < end:
        f = bus.recv(0.5)
        if f is not None:
            got.append(f)
            quiet_since = None
        elif not proc.is_alive():
            now = time.monotonic()
            quiet_since = now if quiet_since is None else quiet_since
            if now - quiet_since >= quiet:
                break
    return got


def sender_process(cfg: dict, n: int) -> None:
    # Runs in a spawned process: the driver side, paced at the configured bitrate.
    with open_bus(BusConfig.from_dict(cfg)) as bus:
        for ident, data in traffic(n):
            bus.send(ident, data)


class BackendSuite:
    """The same behaviour on every back-end (collected through ``test_canbus.TestBackend``)."""

    def test_round_trip_every_dbc_frame(self, make_bus):
        tx, rx = make_bus(), make_bus()
        sent = every_frame_type(FrameEncoder())
        for ident, data in sent:
            assert math.isfinite(tx.send(ident, data))
        got = recv_n(rx, len(sent), timeout=5.0)
        assert [(f.arbitration_id, f.data, f.is_extended_id) for f in got] == [
            (i, d, False) for i, d in sent]
        via_bus, local = FrameDecoder(), FrameDecoder()
        decoded = [via_bus.decode(f.arbitration_id, f.data, 1.0) for f in got]
        assert decoded == [local.decode(i, d, 1.0) for i, d in sent]
        assert {d.name for d in decoded} == ALL_MESSAGES
        assert via_bus.counters["accepted"] == len(ALL_MESSAGES)
        assert rx.stats()["frames_received"] == len(sent) == tx.stats()["frames_sent"]

    def test_own_frames_are_not_received(self, make_bus):
        tx, rx = make_bus(), make_bus()
        tx.send(0x100, b"\x01\x02")
        assert rx.recv(2.0) is not None
        assert tx.recv(0.05) is None

    def test_a_frame_read_late_knows_its_age(self, make_bus):
        """A reader that was away (a stalled process) finds frames that arrived while it
        was: their ``age`` (the bus's receive timestamp against the read) says how long they
        waited, so a driver does not take them for the device's present state."""
        tx, rx = make_bus(), make_bus()
        tx.send(0x101, b"\x01")
        first = rx.recv(5.0)
        assert first is not None and 0.0 <= first.age < 0.45
        # Linux turns its receive timestamps on a moment after the first socket asks (a
        # deferred work item): a datagram that arrives before then is stamped when it is
        # read. So up to three tries; each must be consistent, one must show the wait.
        ages = []
        for i in range(3):
            tx.send(0x102 + i, b"\x02")
            t_sent = time.monotonic()
            time.sleep(0.5)  # the subject: half a second in which nobody reads
            late = rx.recv(5.0)
            waited = time.monotonic() - t_sent
            assert late is not None and late.arbitration_id == 0x102 + i
            assert 0.0 <= late.age <= waited + 0.05, (late.age, waited)
            if late.stamp is not None:  # the interface's stamp: when it arrived (captures)
                assert abs((time.time() - late.stamp) - late.age) < 0.05, (late.stamp,
                                                                           late.age)
            ages.append(late.age)
            if late.age >= 0.45:
                break
        assert max(ages) >= 0.45, ages

    def test_order_preserved(self, make_bus):
        tx, rx = make_bus(), make_bus()
        sent = traffic(300)
        for ident, data in sent:
            tx.send(ident, data)
        got = recv_n(rx, len(sent), timeout=5.0)
        assert [(f.arbitration_id, f.data) for f in got] == sent
        assert all(a.t <= b.t for a, b in zip(got, got[1:]))

    def test_garbage_frames_are_counted_not_raised(self, make_bus):
        tx, rx = make_bus(), make_bus()
        rng = random.Random(7)
        n = 200
        for _ in range(n):
            ext = rng.random() < 0.2
            ident = rng.randrange(0x20000000 if ext else 0x800)
            tx.send(ident, rng.randbytes(rng.randrange(9)), ext)
        got = recv_n(rx, n, timeout=5.0)
        assert len(got) == n
        dec = FrameDecoder()
        for f in got:
            dec.decode(f.arbitration_id, f.data, f.t, f.is_extended_id)
        c = dec.counters
        assert c["unknown_id"] + c["bad_dlc"] + c["bad_checksum"] + c["bad_counter"] \
            + c["accepted"] == n
        assert c["unknown_id"] > 0

    def test_close_twice_and_closed_use(self, make_bus):
        bus = make_bus()
        with bus as b:
            assert b is bus and not bus.closed
        assert bus.closed
        bus.close()
        with pytest.raises(BusClosedError):
            bus.send(0x100, b"")
        with pytest.raises(BusClosedError):
            bus.recv(0)
        assert bus.fileno() == -1

    @pytest.mark.slow  # a spawned sender process
    def test_2000_paced_frames_from_another_process_no_loss(self, bus_cfg, make_bus):
        if bus_cfg.interface == "virtual":
            pytest.skip("the virtual bus is in-process only")
        n = 2000
        rx = make_bus()
        ctx = multiprocessing.get_context("spawn")
        proc = ctx.Process(target=sender_process, args=(bus_cfg.as_dict(), n), daemon=True)
        proc.start()
        try:
            got = recv_until_sender_done(rx, n, proc)
            proc.join(10.0)
        finally:
            if proc.is_alive():
                proc.kill()
                proc.join(5.0)
        assert proc.exitcode == 0
        assert len(got) == n, f"lost {n - len(got)} of {n} frames"
        assert [(f.arbitration_id, f.data) for f in got] == traffic(n)
        dec = FrameDecoder()
        for f in got:
            dec.decode(f.arbitration_id, f.data, f.t)
        assert dec.counters["accepted"] == n and dec.counters["counter_gap"] == 0
