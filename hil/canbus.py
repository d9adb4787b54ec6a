"""CAN bus back-ends behind one small interface, paced at the configured bitrate.

``open_bus(BusConfig(...))`` gives a :class:`CanBus` over one of

- ``virtual``: python-can's in-process bus (unit tests);
- ``udp_multicast``: python-can's UDP multicast bus, the rig's cross-process bus on this host.
  Only an **interface-local IPv6 group** (``ff01::/16``) is accepted and the hop limit is
  always 0, so frames never leave the host (docs: environment.md). Two deviations from plain
  python-can, both for correctness: frames are sent from a second socket on an ephemeral
  port, so a bus can drop its own looped-back frames by their source port (python-can's
  udp_multicast delivers a bus its own frames even with ``receive_own_messages=False``), and
  the receive buffer is raised to up to 4 MiB so a stalled receiver does not lose a burst,
  and ``IPV6_MULTICAST_ALL`` is turned off so two groups on one port do not hear each other.
  The wire format stays python-can's (msgpack), so ``can.viewer`` etc. interoperate;
- ``socketcan``: Linux kernel CAN (``can0``, ``vcan0``), receive buffer raised as for
  udp_multicast; :class:`BusUnavailable` where the kernel has no CAN support (these build
  machines: the tests run it in a QEMU guest, hil/vm.py).

Pacing: a frame occupies the bus for :func:`frame_bits` bit times (the real stuffed length of
that frame, CRC-15 included). ``send`` waits (sleep to ~200 µs before the slot, then
busy-wait) until the previous frame's slot has ended, so traffic is shaped like a real bus at
the bitrate; a sender that is late does not catch up (the bus was idle meanwhile).

Faults are data: a send that fails at the transport is counted in ``stats()["errors"]`` and
returns NaN; undecodable datagrams are counted and skipped. Exceptions are raised only at
set-up (:class:`BusConfigError`, :class:`BusUnavailable`) and for programming errors (bad id
or data length, using a closed bus).

Clocks: ``clock`` (default ``time.monotonic``) stamps frames and drives pacing and the load
window; ``sleep`` waits. Both are injectable for tests. Receive timeouts are OS timeouts (real
time). The pure pieces (:func:`frame_bits`, :class:`BusPacer`, :class:`LoadMeter`) read no clock.
"""

from __future__ import annotations

import io
import ipaddress
import itertools
import math
import os
import select
import socket
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, fields
from functools import lru_cache
from hashlib import blake2b
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple

__all__ = [
    "INTERFACES",
    "DEFAULT_CHANNEL",
    "DEFAULT_PORT",
    "DEFAULT_BITRATE",
    "CanBusError",
    "BusConfigError",
    "BusUnavailable",
    "BusClosedError",
    "BusConfig",
    "Frame",
    "CanBus",
    "open_bus",
    "open_buses",
    "frame_bits",
    "crc15",
    "BusPacer",
    "LoadMeter",
    "sleep_until",
    "unique_udp_channel",
    "free_port",
    "socketcan_available",
    "CaptureWriter",
    "read_capture",
]

INTERFACES = ("virtual", "udp_multicast", "socketcan")
DEFAULT_CHANNEL = "ff01::7079:6863:616e"  # the rig's interface-local group ("pych" "an")
DEFAULT_PORT = 43113
DEFAULT_BITRATE = 1_000_000  # bit/s, classic CAN maximum
MIN_BITRATE = 10_000  # bit/s, the slowest standard CAN bitrate
LOAD_WINDOW = 1.0  # s, sliding window of stats()["load"]
SPIN_BEFORE = 200e-6  # s: sleep until this long before a deadline, then busy-wait
_IPV6_MULTICAST_ALL = getattr(socket, "IPV6_MULTICAST_ALL", 29)  # Linux value
RCVBUF = 4 * 1024 * 1024  # bytes asked for the udp receive buffer (kernel caps at rmem_max)
_DEFAULT_CHANNELS = {"virtual": "hil", "udp_multicast": DEFAULT_CHANNEL, "socketcan": "vcan0"}
_RESERVED_GROUPS = {"ff01::1", "ff01::2"}  # all-nodes / all-routers, interface-local


# --------------------------------------------------------------------------- errors


class CanBusError(Exception):
    """Root of this module's errors."""


class BusConfigError(CanBusError, ValueError):
    """A bus configuration is invalid (raised at set-up only)."""


class BusUnavailable(BusConfigError):
    """The configured back-end cannot be opened on this host (e.g. no kernel CAN)."""


class BusClosedError(CanBusError, RuntimeError):
    """A closed bus was used (a programming error)."""


# --------------------------------------------------------------------------- config


def _check_udp_group(channel: str) -> str:
    hint = (
        f"udp_multicast channel must be an interface-local IPv6 multicast group in ff01::/16 "
        f"(e.g. {DEFAULT_CHANNEL}); other groups put traffic on the network"
    )
    if "%" in channel:
        raise BusConfigError(f"{hint}; got {channel!r} (no zone index)")
    try:
        addr = ipaddress.ip_address(channel)
    except ValueError:
        raise BusConfigError(
            f"{hint}; got {channel!r}, which is not an IP address (host names are not accepted)"
        ) from None
    if addr.version == 4:
        raise BusConfigError(f"{hint}; got the IPv4 address {channel!r}")
    if int(addr) >> 112 != 0xFF01:
        raise BusConfigError(f"{hint}; got {channel!r}, which is not in ff01::/16")
    if addr.compressed in _RESERVED_GROUPS:
        raise BusConfigError(f"{hint}; got the reserved group {channel!r}")
    return addr.compressed


def _check_ifname(channel: str) -> str:
    if not channel or len(channel) > 15 or any(c.isspace() or c == "/" for c in channel):
        raise BusConfigError(f"socketcan channel must be an interface name such as vcan0, got "
                             f"{channel!r}")
    return channel


@dataclass(frozen=True)
class BusConfig:
    """Where and how to open a bus; validated at construction.

    ``channel`` defaults per interface (virtual ``hil``, udp_multicast the rig's group
    ``ff01::7079:6863:616e``, socketcan ``vcan0``). ``bitrate`` in bit/s (10 k..1 M, classic
    CAN); ``pace`` shapes sending to that bitrate; ``port`` is used by udp_multicast only.
    """

    interface: str = "udp_multicast"
    channel: str | None = None
    port: int = DEFAULT_PORT
    bitrate: int = DEFAULT_BITRATE
    pace: bool = True
    receive_own_messages: bool = False

    def __post_init__(self) -> None:
        if self.interface not in INTERFACES:
            raise BusConfigError(f"interface must be one of {', '.join(INTERFACES)}, got "
                                 f"{self.interface!r}")
        ch = self.channel
        if ch is None:
            ch = _DEFAULT_CHANNELS[self.interface]
        if not isinstance(ch, str):
            raise BusConfigError(f"channel must be a string, got {ch!r}")
        if self.interface == "udp_multicast":
            ch = _check_udp_group(ch)
        elif self.interface == "socketcan":
            ch = _check_ifname(ch)
        elif not ch:
            raise BusConfigError("virtual channel must be a non-empty name")
        object.__setattr__(self, "channel", ch)
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not (
            1 <= self.port <= 65535
        ):
            raise BusConfigError(f"port must be an integer in 1..65535, got {self.port!r}")
        b = self.bitrate
        if isinstance(b, float) and b.is_integer():
            b = int(b)
            object.__setattr__(self, "bitrate", b)
        if isinstance(b, bool) or not isinstance(b, int) or not (
            MIN_BITRATE <= b <= DEFAULT_BITRATE
        ):
            raise BusConfigError(f"bitrate must be an integer in {MIN_BITRATE}..{DEFAULT_BITRATE} "
                                 f"bit/s (classic CAN), got {self.bitrate!r}")
        for name in ("pace", "receive_own_messages"):
            if not isinstance(getattr(self, name), bool):
                raise BusConfigError(f"{name} must be true or false, got "
                                     f"{getattr(self, name)!r}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> BusConfig:
        """Build from a mapping (config file or ``--bus KEY=VALUE``); strings are parsed
        (``bitrate=500k``, ``pace=false``). An unknown key is an error naming it."""
        if not isinstance(d, Mapping):
            raise BusConfigError(f"bus config must be a mapping, got {type(d).__name__}")
        known = [f.name for f in fields(cls)]
        kw: dict[str, Any] = {}
        for key, value in d.items():
            if key not in known:
                raise BusConfigError(f"unknown bus option {key!r} (known: {', '.join(known)})")
            if isinstance(value, str):
                if key == "port":
                    value = _parse_int(key, value)
                elif key == "bitrate":
                    value = _parse_bitrate(value)
                elif key in ("pace", "receive_own_messages"):
                    value = _parse_bool(key, value)
            kw[key] = value
        return cls(**kw)

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _parse_int(key: str, s: str) -> int:
    try:
        return int(s.strip().replace("_", ""), 10)
    except ValueError:
        raise BusConfigError(f"{key} must be an integer, got {s!r}") from None


def _parse_bitrate(s: str) -> int:
    t = s.strip().lower().replace("_", "")
    mult = 1
    if t.endswith(("k", "m")):
        mult = 1000 if t[-1] == "k" else 1_000_000
        t = t[:-1]
    try:
        v = float(t) * mult
    except ValueError:
        raise BusConfigError(f"bitrate must be a number of bit/s such as 500000 or 500k, "
                             f"got {s!r}") from None
    if not math.isfinite(v) or not v.is_integer():
        raise BusConfigError(f"bitrate must be a whole number of bit/s, got {s!r}")
    return int(v)


def _parse_bool(key: str, s: str) -> bool:
    t = s.strip().lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise BusConfigError(f"{key} must be true or false, got {s!r}")


_channel_counter = itertools.count()


def unique_udp_channel(seed: object = None) -> str:
    """A fresh ``ff01::7079:xxxx:xxxx:xxxx`` group, distinct per call, process and time
    (``seed``, e.g. a test name, only adds to the mix): for tests and parallel runs."""
    key = f"{seed!r}|{os.getpid()}|{time.time_ns()}|{next(_channel_counter)}".encode()
    low = int.from_bytes(blake2b(key, digest_size=6).digest(), "big")
    return ipaddress.IPv6Address((0xFF01 << 112) | (0x7079 << 48) | low).compressed


def free_port() -> int:
    """A UDP port free on this host right now (bound to ``::``, port 0, then released)."""
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        s.bind(("::", 0))
        return int(s.getsockname()[1])


def socketcan_available(channel: str = "vcan0") -> tuple[bool, str]:
    """Whether a socketcan bus on ``channel`` can be opened here, and why not."""
    if not hasattr(socket, "AF_CAN"):
        return False, "this Python has no socket.AF_CAN (not Linux)"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as e:
        return False, (f"no kernel CAN support on this host (socket(AF_CAN) failed: errno "
                       f"{e.errno} {e.strerror}); on a Linux host run: modprobe vcan; ip link "
                       f"add dev vcan0 type vcan; ip link set up vcan0")
    try:
        s.bind((channel,))
    except OSError as e:
        return False, (f"CAN interface {channel!r} unavailable ({e.strerror or e}); for vcan: "
                       f"ip link add dev {channel} type vcan; ip link set up {channel}")
    finally:
        s.close()
    return True, f"socketcan {channel} is up"


# --------------------------------------------------------------------------- frame length


def _crc15_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        crc = i << 7
        for _ in range(8):
            crc = ((crc << 1) ^ 0x4599) & 0x7FFF if crc & 0x4000 else (crc << 1) & 0x7FFF
        table.append(crc)
    return tuple(table)


_CRC15_TABLE = _crc15_table()


def crc15(data: bytes, crc: int = 0) -> int:
    """CAN CRC-15 (poly 0x4599, init 0, no reflection, no xorout) over whole bytes.

    With init 0 leading zero bits do not change the CRC, which is how :func:`frame_bits`
    feeds a bit sequence that is not byte aligned. Check value: ``crc15(b"123456789")``
    is 0x059E (CRC catalogue, CRC-15/CAN).
    """
    table = _CRC15_TABLE
    for b in data:
        crc = ((crc << 8) & 0x7FFF) ^ table[((crc >> 7) ^ b) & 0xFF]
    return crc


def _stuff_tables() -> tuple[tuple[tuple[int, int], ...], tuple[tuple[int, ...], ...]]:
    """The transmitter's stuffing as a state machine over (last bit, run length 0..4):
    per bit, and per byte (MSB first). An entry is ``stuff bits << 4 | next state``;
    state 0 is the start (no bit yet). A run reaching 5 adds a complementary stuff bit,
    which starts the next run (length 1)."""
    def after_bit(state: int, x: int) -> tuple[int, int]:
        b, c = divmod(state, 5)
        b, c = (b, c + 1) if (c and x == b) else (x, 1)
        if c == 5:
            return 1, (1 - b) * 5 + 1
        return 0, b * 5 + c

    per_bit = tuple((after_bit(s, 0), after_bit(s, 1)) for s in range(10))
    per_byte = []
    for s in range(10):
        row = []
        for v in range(256):
            n, cur = 0, s
            for i in range(7, -1, -1):
                d, cur = per_bit[cur][(v >> i) & 1]
                n += d
            row.append(n << 4 | cur)
        per_byte.append(tuple(row))
    return per_bit, tuple(per_byte)


_STUFF_BIT, _STUFF_BYTE = _stuff_tables()
# CRC delimiter 1 + ACK slot 1 + ACK delimiter 1 + end of frame 7 + intermission 3.
_TAIL_BITS = 13


def frame_bits(arbitration_id: int, data: bytes, is_extended_id: bool = False) -> int:
    """Bus time of one classic CAN data frame in bit times, stuff bits and intermission included.

    Builds the real bit sequence SOF..CRC (standard: SOF, 11-bit id, RTR, IDE, r0, DLC, data,
    CRC-15 = 34 + 8·DLC bits; extended: SOF, 11-bit base id, SRR, IDE, 18-bit id extension,
    RTR, r1, r0, DLC, data, CRC = 54 + 8·DLC bits), counts the stuff bits a transmitter
    inserts (a complementary bit after every 5 equal bits, stuff bits counting toward the
    next run, including one after the last CRC bit when that completes a run), and adds the
    13 unstuffed bits after the CRC (delimiter, ACK slot + delimiter, EOF, 3-bit intermission).
    So a standard frame is 47 + 8·DLC + stuff bits: id 0x000 with no data is 34 zeros
    -> 6 stuff bits -> 53 bits; the worst case for 8 bytes is 135.
    """
    if isinstance(data, (bytearray, memoryview)):
        data = bytes(data)
    return _frame_bits(arbitration_id, data, bool(is_extended_id))


@lru_cache(maxsize=8192)  # periodic frames repeat (a 4-bit counter cycles): most calls hit
def _frame_bits(arbitration_id: int, data: bytes, is_extended_id: bool) -> int:
    if not isinstance(data, bytes):
        raise TypeError(f"data must be bytes, got {type(data).__name__}")
    n = len(data)
    if n > 8:
        raise ValueError(f"classic CAN carries at most 8 data bytes, got {n}")
    if isinstance(arbitration_id, bool) or not isinstance(arbitration_id, int):
        raise TypeError(f"arbitration_id must be an int, got {arbitration_id!r}")
    if is_extended_id:
        if not 0 <= arbitration_id <= 0x1FFFFFFF:
            raise ValueError(f"extended id must be in 0..0x1FFFFFFF, got {arbitration_id:#x}")
        # SOF=0 | base id | SRR=1 | IDE=1 | id extension | RTR=0 | r1=0 | r0=0 | DLC: 39 bits.
        header = ((arbitration_id >> 18) << 27) | (1 << 26) | (1 << 25)
        header |= (arbitration_id & 0x3FFFF) << 7 | n
        header_bits, pad_bytes = 39, 5  # 1 leading zero makes 40 bits = 5 bytes for the CRC
    else:
        if not 0 <= arbitration_id <= 0x7FF:
            raise ValueError(f"standard id must be in 0..0x7FF, got {arbitration_id:#x}")
        # SOF=0 | id | RTR=0 | IDE=0 | r0=0 | DLC: 19 bits.
        header = (arbitration_id << 7) | n
        header_bits, pad_bytes = 19, 3  # 5 leading zeros make 24 bits = 3 bytes
    msg = (header << (8 * n)) | int.from_bytes(data, "big")
    crc = crc15(msg.to_bytes(pad_bytes + n, "big"))
    length = header_bits + 8 * n + 15
    seq = (msg << 15) | crc  # SOF..CRC, ``length`` bits
    head = length % 8  # the bits before the first whole byte, one by one
    stuff, state = 0, 0
    for i in range(length - 1, length - 1 - head, -1):
        d, state = _STUFF_BIT[state][(seq >> i) & 1]
        stuff += d
    table = _STUFF_BYTE
    for v in (seq & ((1 << (length - head)) - 1)).to_bytes((length - head) // 8, "big"):
        e = table[state][v]
        stuff += e >> 4
        state = e & 15
    return length + stuff + _TAIL_BITS


# --------------------------------------------------------------------------- pure timing


class BusPacer:
    """When the next frame may start: after the previous frame's slot (pure, time passed in)."""

    def __init__(self, bitrate: int) -> None:
        self.bit_time = 1.0 / bitrate  # s
        self.free_at = -math.inf  # s, end of the last reserved slot

    def start_time(self, now: float) -> float:
        return self.free_at if self.free_at > now else now

    def occupy(self, start: float, bits: int) -> float:
        """Reserve ``bits`` bit times from ``start`` (or from the end of the previous slot,
        if later); returns the end of the slot."""
        if self.free_at > start:
            start = self.free_at
        self.free_at = start + bits * self.bit_time
        return self.free_at


class LoadMeter:
    """Bus load = bits seen in the last ``window`` seconds / (bitrate · window) (pure)."""

    def __init__(self, bitrate: int, window: float = LOAD_WINDOW) -> None:
        if not window > 0:
            raise ValueError(f"window must be > 0 s, got {window!r}")
        self._capacity = bitrate * window  # bits
        self._window = window
        self._q: deque[tuple[float, int]] = deque()
        self._bits = 0

    def add(self, t: float, bits: int) -> None:
        self._q.append((t, bits))
        self._bits += bits
        self._prune(t)

    def load(self, now: float) -> float:
        self._prune(now)
        return self._bits / self._capacity

    def _prune(self, now: float) -> None:
        q, horizon = self._q, now - self._window
        while q and q[0][0] <= horizon:
            self._bits -= q.popleft()[1]


def sleep_until(
    deadline: float,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    spin: float = SPIN_BEFORE,
) -> float:
    """Wait until ``clock() >= deadline``: sleep to ``spin`` s before it, busy-wait the rest
    (a plain sleep wakes ~155 µs late here, this ~3 µs). Returns the clock at wake-up."""
    while True:
        now = clock()
        rem = deadline - now
        if rem <= 0.0:
            return now
        if rem > spin:
            sleep(rem - spin)


# --------------------------------------------------------------------------- frames, bus


class Frame(NamedTuple):
    """One classic CAN frame: ``t`` (s, the bus clock: reception or send time),
    ``arbitration_id``, ``data`` (0..8 bytes), ``is_extended_id``; ``is_rx`` False for
    frames this node sent (captures)."""

    t: float
    arbitration_id: int
    data: bytes
    is_extended_id: bool = False
    is_rx: bool = True


_OPEN: dict[int, CanBus] = {}  # every open CanBus of this process (leak checks in tests)
_OPEN_LOCK = threading.Lock()


def open_buses() -> list[CanBus]:
    """The buses of this process that are open now."""
    with _OPEN_LOCK:
        return list(_OPEN.values())


class _Backend:
    """Transport of one interface: raw send/recv, no pacing, no stats."""

    def send(self, arbitration_id: int, data: bytes, is_extended_id: bool) -> None: ...

    def recv(self, timeout: float | None) -> tuple[int, bytes, bool] | None: ...

    def fileno(self) -> int:
        return -1

    def close(self) -> None: ...

    skipped = 0  # received datagrams/frames that were not classic data frames


def _raise_rcvbuf(sock: socket.socket) -> None:
    """Ask for a ``RCVBUF`` receive buffer, so a receiver that stalls does not lose a burst."""
    for opt in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, RCVBUF)
            break
        except OSError:  # SO_RCVBUFFORCE needs CAP_NET_ADMIN; SO_RCVBUF is capped
            continue


_SO_ATTACH_FILTER = 26  # Linux


def _drop_own_port(sock: socket.socket, port: int) -> Any:
    """Linux: a classic BPF socket filter dropping datagrams whose UDP source port is
    ``port`` (this bus's own looped-back frames) in the kernel, so the receiver is not woken
    for them. Returns the filter's buffer (keep it alive), or None where not supported —
    the receive loop filters by source port anyway."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes
    import struct

    insns = [(0x28, 0, 0, 0),  # ldh [0]: UDP source port (the filter sees the UDP header)
             (0x15, 0, 1, port),  # jeq #port: drop, else accept
             (0x06, 0, 0, 0),  # ret #0
             (0x06, 0, 0, 0xFFFFFFFF)]  # ret #-1: the whole datagram
    code = ctypes.create_string_buffer(b"".join(struct.pack("HBBI", *i) for i in insns))
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_FILTER,
                        struct.pack("HP", len(insns), ctypes.addressof(code)))
    except OSError:
        return None
    return code


class _PythonCanBackend(_Backend):
    """virtual and socketcan: python-can's own bus does everything."""

    def __init__(self, bus: Any) -> None:
        import can

        self._can = can
        self._bus = bus

    def send(self, arbitration_id: int, data: bytes, is_extended_id: bool) -> None:
        self._bus.send(self._can.Message(arbitration_id=arbitration_id, data=data,
                                         is_extended_id=is_extended_id, is_fd=False))

    def recv(self, timeout: float | None) -> tuple[int, bytes, bool] | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            msg = self._bus.recv(timeout)
            if msg is None:
                return None
            if not (msg.is_error_frame or msg.is_remote_frame or msg.is_fd):
                return msg.arbitration_id, bytes(msg.data), msg.is_extended_id
            self.skipped += 1
            if deadline is not None:
                timeout = max(0.0, deadline - time.monotonic())

    def fileno(self) -> int:
        try:
            return int(self._bus.fileno())
        except (NotImplementedError, AttributeError, OSError):
            return -1

    def close(self) -> None:
        self._bus.shutdown()


class _UdpBackend(_Backend):
    """python-can udp_multicast (socket set-up, group join, wire format) plus a send socket
    of our own, so our own looped-back frames can be recognised by source port."""

    def __init__(self, cfg: BusConfig) -> None:
        import can
        from can.interfaces.udp_multicast.utils import pack_message, unpack_message

        self._can, self._pack, self._unpack = can, pack_message, unpack_message
        self._own = not cfg.receive_own_messages
        try:
            self._bus = can.Bus(interface="udp_multicast", channel=cfg.channel, port=cfg.port,
                                hop_limit=0, fd=False)
        except (can.CanError, OSError) as e:
            raise BusUnavailable(f"cannot open udp_multicast {cfg.channel} port {cfg.port}: "
                                 f"{e}") from e
        self._rx: socket.socket | None = None
        self._tx: socket.socket | None = None
        try:
            self._rx = socket.socket(fileno=os.dup(self._bus.fileno()))
            _raise_rcvbuf(self._rx)
            if sys.platform.startswith("linux"):
                # Linux delivers to a socket every group joined by anyone on its port unless
                # IPV6_MULTICAST_ALL is off: without this, two groups on one port hear each other.
                try:
                    self._rx.setsockopt(socket.IPPROTO_IPV6, _IPV6_MULTICAST_ALL, 0)
                except OSError:  # kernel < 4.20: groups on one port are not isolated
                    pass
            tx = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
            self._tx = tx
            tx.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, 0)
            tx.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_LOOP, 1)
            tx.bind(("::", 0))
            self._own_port = tx.getsockname()[1]
            self._filter = _drop_own_port(self._rx, self._own_port) if self._own else None
        except OSError as e:
            self.close()
            raise BusUnavailable(f"cannot set up udp_multicast sockets: {e}") from e
        self._dest = (cfg.channel, cfg.port, 0, 0)

    def send(self, arbitration_id: int, data: bytes, is_extended_id: bool) -> None:
        msg = self._can.Message(timestamp=0.0, arbitration_id=arbitration_id, data=data,
                                is_extended_id=is_extended_id, is_fd=False)
        assert self._tx is not None
        self._tx.sendto(self._pack(msg), self._dest)

    def recv(self, timeout: float | None) -> tuple[int, bytes, bool] | None:
        rx = self._rx
        assert rx is not None
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            ready, _, _ = select.select([rx], [], [], timeout)
            if not ready:
                return None
            payload, sender = rx.recvfrom(4096)
            if not (self._own and sender[1] == self._own_port):
                try:
                    msg = self._unpack(payload, check=True)
                except Exception:  # garbage datagram on the group: counted, skipped
                    msg = None
                if msg is not None and not (msg.is_error_frame or msg.is_remote_frame
                                            or msg.is_fd):
                    return msg.arbitration_id, bytes(msg.data), bool(msg.is_extended_id)
                self.skipped += 1
            if deadline is not None:
                timeout = max(0.0, deadline - time.monotonic())

    def fileno(self) -> int:
        return self._rx.fileno() if self._rx is not None else -1

    def close(self) -> None:
        for s in (self._tx, self._rx):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        self._tx = self._rx = None
        self._bus.shutdown()


class CanBus:
    """A paced, counted CAN bus; make one with :func:`open_bus`. Usable from one sending and
    one receiving thread at a time."""

    def __init__(
        self,
        config: BusConfig,
        backend: _Backend,
        *,
        clock: Callable[[], float] | None = None,
        sleep: Callable[[float], None] | None = None,
        capture: CaptureWriter | None = None,
        load_window: float = LOAD_WINDOW,
    ) -> None:
        self._cfg = config
        self._backend = backend
        self._clock = clock or time.monotonic
        self._sleep = sleep or time.sleep
        self._capture = capture
        self._pacer = BusPacer(config.bitrate)
        self._meter = LoadMeter(config.bitrate, load_window)
        self._lock = threading.Lock()  # the meter and counters, shared by tx and rx threads
        self._closed = False
        self._n = dict.fromkeys(("frames_sent", "frames_received", "bits_sent",
                                 "bits_received", "send_errors", "capture_errors"), 0)
        with _OPEN_LOCK:
            _OPEN[id(self)] = self

    @property
    def config(self) -> BusConfig:
        return self._cfg

    @property
    def closed(self) -> bool:
        return self._closed

    def send(self, arbitration_id: int, data: bytes, is_extended_id: bool = False) -> float:
        """Send one frame, paced: returns the send time (bus clock), or NaN if the
        transport failed (counted in ``stats()``). Bad id/data raise ValueError/TypeError."""
        if self._closed:
            raise BusClosedError(f"send on a closed bus ({self._cfg.interface} "
                                 f"{self._cfg.channel})")
        data = bytes(data)
        bits = frame_bits(arbitration_id, data, is_extended_id)
        clock = self._clock
        now = clock()
        if self._cfg.pace:
            start = self._pacer.start_time(now)
            if start > now:
                now = sleep_until(start, clock, self._sleep)
        try:
            self._backend.send(arbitration_id, data, is_extended_id)
        except Exception:  # transport failure (CanError, OSError, closed socket): data
            with self._lock:
                self._n["send_errors"] += 1
            return math.nan
        self._pacer.occupy(now, bits)
        with self._lock:
            self._n["frames_sent"] += 1
            self._n["bits_sent"] += bits
            self._meter.add(now, bits)
        if self._capture is not None:
            self._write_capture(Frame(now, arbitration_id, data, bool(is_extended_id), False))
        return now

    def recv(self, timeout: float | None = None) -> Frame | None:
        """Next frame from the bus, or None after ``timeout`` s (None: block). A frame's
        ``t`` is the bus clock at reception. Returns None if the bus is closed meanwhile."""
        if self._closed:
            raise BusClosedError(f"recv on a closed bus ({self._cfg.interface} "
                                 f"{self._cfg.channel})")
        try:
            got = self._backend.recv(timeout)
        except Exception:
            if self._closed:  # closed by another thread while waiting
                return None
            raise
        if got is None:
            return None
        t = self._clock()
        arbitration_id, data, ext = got
        try:
            bits = frame_bits(arbitration_id, data, ext)
        except (ValueError, TypeError):
            bits = 0
        with self._lock:
            self._n["frames_received"] += 1
            self._n["bits_received"] += bits
            self._meter.add(t, bits)
        frame = Frame(t, arbitration_id, data, ext, True)
        if self._capture is not None:
            self._write_capture(frame)
        return frame

    def _write_capture(self, frame: Frame) -> None:
        assert self._capture is not None
        try:
            self._capture.write(frame)
        except Exception:  # a full disk must not stop the loop
            with self._lock:
                self._n["capture_errors"] += 1

    def fileno(self) -> int:
        """File descriptor that becomes readable when a frame may be waiting (-1: none)."""
        return -1 if self._closed else self._backend.fileno()

    def stats(self) -> dict[str, float]:
        """frames/bits sent and received, ``load`` (fraction of the bitrate over the last
        ``load_window`` s, both directions), ``errors`` (send failures + skipped inputs +
        capture failures) and each of them."""
        now = self._clock()
        with self._lock:
            out: dict[str, float] = dict(self._n)
            out["load"] = self._meter.load(now)
        out["recv_skipped"] = self._backend.skipped
        out["errors"] = out["send_errors"] + out["recv_skipped"] + out["capture_errors"]
        return out

    def close(self) -> None:
        """Release the bus; safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        with _OPEN_LOCK:
            _OPEN.pop(id(self), None)
        try:
            self._backend.close()
        except Exception:
            pass

    def __enter__(self) -> CanBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        c = self._cfg
        where = f"{c.channel} port {c.port}" if c.interface == "udp_multicast" else c.channel
        return (f"<CanBus {c.interface} {where} {c.bitrate} bit/s"
                f"{' closed' if self._closed else ''}>")


def open_bus(
    cfg: BusConfig | Mapping[str, Any],
    *,
    clock: Callable[[], float] | None = None,
    sleep: Callable[[float], None] | None = None,
    capture: CaptureWriter | None = None,
    load_window: float = LOAD_WINDOW,
) -> CanBus:
    """Open the bus ``cfg`` describes (a :class:`BusConfig` or a mapping for
    :meth:`BusConfig.from_dict`). python-can is imported here, not at module import."""
    if not isinstance(cfg, BusConfig):
        cfg = BusConfig.from_dict(cfg)
    try:
        import can
    except ImportError as e:  # pragma: no cover - a dependency of the project
        raise BusUnavailable(f"python-can is not installed: {e}") from e
    backend: _Backend
    if cfg.interface == "udp_multicast":
        backend = _UdpBackend(cfg)
    elif cfg.interface == "virtual":
        backend = _PythonCanBackend(can.Bus(interface="virtual", channel=cfg.channel,
                                            receive_own_messages=cfg.receive_own_messages))
    else:
        ok, reason = socketcan_available(cfg.channel)
        if not ok:
            raise BusUnavailable(f"socketcan {cfg.channel}: {reason}")
        try:
            bus = can.Bus(interface="socketcan", channel=cfg.channel, fd=False,
                          receive_own_messages=cfg.receive_own_messages)
        except (can.CanError, OSError) as e:
            raise BusUnavailable(f"cannot open socketcan {cfg.channel}: {e}") from e
        # a CAN_RAW socket's default buffer holds ~280 frames (212992 B): a burst of 300
        # was lost on a real vcan0 (tests/test_canbus.py, in the hil vm guest)
        _raise_rcvbuf(bus.socket)
        backend = _PythonCanBackend(bus)
    return CanBus(cfg, backend, clock=clock, sleep=sleep, capture=capture,
                  load_window=load_window)


# --------------------------------------------------------------------------- capture

_TEXT_FORMATS = (".log", ".asc")
_FORMATS = (*_TEXT_FORMATS, ".blf")


class CaptureWriter:
    """Writes frames (both directions, with timestamps) to a python-can log file.

    The format follows the suffix: ``.log`` (candump -L, the default choice), ``.asc``,
    ``.blf``. Text formats are flushed to the OS after every frame, so a capture survives a
    killed process (not a power cut: no fsync); BLF compresses in blocks and is complete only
    after :meth:`close`. Timestamps are ``frame.t + time_offset``; the default offset turns
    the monotonic bus clock into Unix time, as candump writes.
    """

    def __init__(self, path: str | os.PathLike[str], *, channel: str = "can0",
                 time_offset: float | None = None) -> None:
        import can

        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if suffix not in _FORMATS:
            raise BusConfigError(f"capture file must end in {', '.join(_FORMATS)}, got "
                                 f"{self.path.name!r}")
        self._can = can
        self._offset = time.time() - time.monotonic() if time_offset is None else time_offset
        # .log lines are formatted here (python-can's CanutilsLogWriter format, which its
        # reader and candump's tools read): a frame costs a string and one write, not a
        # can.Message and the writer's generic path (the driver writes 11 frames a step)
        self._log = None
        self._writer: Any = None
        if suffix == ".log":
            self._log = open(self.path, "w", encoding="ascii")
            self._log_ch = f"can{channel}" if str(channel).isdigit() else str(channel)
            self._first_t: float | None = None
        else:
            self._channel = 1
            self._writer = {".asc": can.ASCWriter, ".blf": can.BLFWriter}[suffix](self.path)
        self._flush = suffix in _TEXT_FORMATS
        self._lock = threading.Lock()
        self._closed = False
        self.frames_written = 0

    def write(self, frame: Frame, rx: bool | None = None) -> None:
        """Write one frame; ``rx`` overrides ``frame.is_rx`` (direction seen by this node)."""
        if self._log is not None:
            self._write_log(frame, frame.is_rx if rx is None else bool(rx))
            return
        if rx is not None:
            frame = frame._replace(is_rx=bool(rx))
        msg = self._can.Message(timestamp=frame.t + self._offset,
                                arbitration_id=frame.arbitration_id,
                                is_extended_id=frame.is_extended_id, data=frame.data,
                                is_rx=frame.is_rx, channel=self._channel, is_fd=False)
        with self._lock:
            if self._closed:
                raise BusClosedError(f"capture {self.path} is closed")
            self._writer.on_message_received(msg)
            if self._flush:
                self._writer.file.flush()
            self.frames_written += 1

    def _write_log(self, frame: Frame, is_rx: bool) -> None:
        t = frame.t + self._offset
        ident = (f"{frame.arbitration_id:08X}" if frame.is_extended_id
                 else f"{frame.arbitration_id:03X}")
        with self._lock:
            if self._closed:
                raise BusClosedError(f"capture {self.path} is closed")
            if self._first_t is None:
                self._first_t = t
            elif t < self._first_t:  # as python-can's writer: never before the first frame
                t = self._first_t
            self._log.write(f"({t:f}) {self._log_ch} {ident}#{bytes(frame.data).hex().upper()}"
                            f" {'R' if is_rx else 'T'}\n")
            self._log.flush()
            self.frames_written += 1

    def write_sent(self, arbitration_id: int, data: bytes, is_extended_id: bool = False,
                   t: float | None = None) -> None:
        """Write a frame this node sent, stamped ``t`` (default: ``time.monotonic()`` now).
        A bus opened with ``capture=`` does this (and the received side) by itself."""
        self.write(Frame(time.monotonic() if t is None else t, arbitration_id, bytes(data),
                         bool(is_extended_id), False))

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed = True
                if self._log is not None:
                    self._log.close()
                else:
                    self._writer.stop()

    def __enter__(self) -> CaptureWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_capture(path: str | os.PathLike[str]) -> list[Frame]:
    """Data frames of a capture (.log, .asc, .blf), in file order, ``t`` as written.

    A ``.log`` cut short by a crash is read up to its last complete line."""
    import can

    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in _FORMATS:
        raise BusConfigError(f"capture file must end in {', '.join(_FORMATS)}, got {p.name!r}")
    if not p.is_file():
        raise FileNotFoundError(f"no capture file {str(p)!r}")
    if suffix == ".log":
        text = p.read_text(errors="replace")
        if text and not text.endswith("\n"):
            text = text[: text.rfind("\n") + 1]
        reader: Any = can.CanutilsLogReader(io.StringIO(text))
    else:
        reader = can.LogReader(p)
    out = []
    try:
        for msg in reader:
            if msg.is_error_frame or msg.is_remote_frame or msg.is_fd:
                continue
            out.append(Frame(float(msg.timestamp), msg.arbitration_id, bytes(msg.data),
                             bool(msg.is_extended_id), bool(msg.is_rx)))
    except (ValueError, IndexError) as e:
        raise BusConfigError(f"{p}: not a readable {suffix} capture ({e})") from e
    finally:
        reader.stop()
    return out
