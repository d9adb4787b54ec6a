"""CAN bus back-ends behind one small interface, paced at the configured bitrate.

``open_bus(BusConfig(...))`` gives a :class:`CanBus` over one of

- any interface of python-can's registry by name (``pcan``, ``kvaser``, ``slcan``,
  ``gs_usb``, ``socketcand``, ... and ``virtual``, python-can's in-process bus for unit
  tests), opened by python-can with ``[rig.can.options]`` as its keyword arguments;
- ``udp_multicast``: python-can's UDP multicast bus, the rig's cross-process bus on this host.
  Only an **interface-local IPv6 group** (``ff01::/16``) is accepted and the hop limit is
  always 0, so frames never leave the host (docs/environment.md). Two deviations from plain
  python-can, both for correctness: frames are sent from a second socket on an ephemeral
  port, so a bus can drop its own looped-back frames by their source port (python-can's
  udp_multicast delivers a bus its own frames even with ``receive_own_messages=False``), and
  the receive buffer is raised to up to 4 MiB so a stalled receiver does not lose a burst,
  and ``IPV6_MULTICAST_ALL`` is turned off so two groups on one port do not hear each other.
  The wire format stays python-can's (msgpack), so ``can.viewer`` etc. interoperate;
- ``socketcan``: Linux kernel CAN (``can0``, ``vcan0``), receive buffer raised as for
  udp_multicast; :class:`BusUnavailable` where the kernel has no CAN support (these build
  machines: the tests run it in a QEMU guest, hil/vm/guest.py).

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

import abc
import errno
import math
import os
import select
import socket
import struct
import sys
import threading
import time
from typing import Any, Callable, Mapping

from drivers.bustiming import LOAD_WINDOW, BusPacer, LoadMeter, frame_bits
from hil.runtime import sleep_until
from hil.transport.can.capture import CaptureWriter
from hil.transport.can.config import (
    WALL_STAMPED,
    BusClosedError,
    BusConfig,
    BusUnavailable,
    Frame,
    socketcan_available,
)

_IPV6_MULTICAST_ALL = getattr(socket, "IPV6_MULTICAST_ALL", 29)  # Linux value


RCVBUF = 4 * 1024 * 1024  # bytes asked for the udp receive buffer (kernel caps at rmem_max)


_OPEN: dict[int, CanBus] = {}  # every open CanBus of this process (leak checks in tests)


_OPEN_LOCK = threading.Lock()


def open_buses() -> list[CanBus]:
    """The buses of this process that are open now."""
    with _OPEN_LOCK:
        return list(_OPEN.values())


class Backend(abc.ABC):
    """Transport of one interface: raw send/recv, no pacing, no stats. Abstract: a back-end
    that leaves out a method fails when it is built."""

    skipped = 0  # received datagrams/frames that were not classic data frames (nor errors)
    errors: dict[str, int] | None = None  # error frames received, by kind (ERROR_KINDS)
    # the interface's timestamp of the frame the last recv returned, on the Unix clock
    # (None: none given); see Frame.stamp
    last_stamp: float | None = None

    def count_error_frame(self, arbitration_id: int, classified: bool) -> None:
        if self.errors is None:
            self.errors = dict.fromkeys(ERROR_KINDS, 0)
        for kind in (error_kinds(arbitration_id) if classified else ["unclassified"]):
            self.errors[kind] += 1

    @abc.abstractmethod
    def send(self, arbitration_id: int, data: bytes, is_extended_id: bool) -> None:
        """Put one frame on the bus (raises OSError/can.CanError on a transport failure)."""

    @abc.abstractmethod
    def recv(self, timeout: float | None) -> tuple[int, bytes, bool, float] | None:
        """The next classic data frame, or None after ``timeout`` s: id, data, extended, and
        its age (s since the kernel or the bus took it in, by its timestamp; 0.0 where the
        interface's timestamps are not on the wall clock)."""

    def fileno(self) -> int:
        return -1

    @abc.abstractmethod
    def close(self) -> None:
        """Release the transport (called once)."""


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


_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux: 35
_STAMP_SPACE = socket.CMSG_SPACE(16)  # one struct timespec
AGE_MAX = 60.0  # s: an age past this is a clock step, not a frame that old (taken as 0)


class DeviceClock:
    """An adapter's own timestamps (its clock, its epoch) on the Unix clock: anchored at the
    first frame to the time it was read, then advanced by the adapter's own differences (its
    spacing of frames, not the host's read times); anchored anew when a frame would map more
    than ``slack`` s into the future or more than AGE_MAX s into the past (the adapter
    restarted, a reopened bus; a reader that stalls keeps its frames' real times). None for
    no timestamp (0)."""

    def __init__(self, slack: float = 1.0) -> None:
        self.slack = slack
        self._anchor: tuple[float, float] | None = None  # (device stamp, Unix time)

    def to_unix(self, stamp: float, now: float | None = None) -> float | None:
        if not (stamp > 0.0 and math.isfinite(stamp)):
            return None
        now = time.time() if now is None else now
        a = self._anchor
        if a is not None:
            t = a[1] + (stamp - a[0])
            if now - AGE_MAX <= t <= now + self.slack:
                return t
        self._anchor = (stamp, now)
        return now


def _age(stamp: float) -> float:
    """Seconds since ``stamp`` (time.time() base), 0.0 if it is in the future or absurd."""
    age = time.time() - stamp
    return age if 0.0 <= age <= AGE_MAX else 0.0


def _wall_stamp(stamp: float) -> tuple[float, float | None]:
    """(age, stamp) of a receive timestamp on the Unix clock: the age as :func:`_age`, the
    stamp None when it is no time (0) or more than AGE_MAX from now (a clock step)."""
    age = _age(stamp)
    if age > 0.0 or stamp > 0.0 and abs(time.time() - stamp) <= AGE_MAX:
        return age, stamp
    return age, None


# errno of a socket whose interface is down (or was, and told the socket once) or gone: a
# CAN link that may come back, not a broken bus
LINK_ERRNOS = frozenset({errno.ENETDOWN, errno.ENODEV, errno.ENXIO})
QUEUE_FULL_ERRNOS = frozenset({errno.ENOBUFS})  # the send queue is full: this frame is lost
DOWN_AFTER = 3  # sends failing in a row (not for a full queue) mark the link down
REOPEN_PERIOD = 0.25  # s: while the link is down, the bus is reopened this often
EMPTY_AFTER = 20  # receives answered "nothing" at once (or spinning) in a row: link lost

# the classes of a kernel error frame (linux/can/error.h, CAN_ERR_* in the id): counted by kind
ERROR_CLASSES = (("tx_timeout", 0x001), ("lost_arbitration", 0x002), ("controller", 0x004),
                 ("protocol", 0x008), ("transceiver", 0x010), ("no_ack", 0x020),
                 ("bus_off", 0x040), ("bus_error", 0x080), ("restarted", 0x100),
                 ("counters", 0x200))
ERROR_KINDS = tuple(k for k, _ in ERROR_CLASSES) + ("unclassified",)
# interfaces whose error frames carry the kernel's CAN_ERR_* classes in their id
_KERNEL_ERRORS = ("socketcan", "socketcand")


def error_kinds(arbitration_id: int) -> list[str]:
    """The classes of an error frame's id (``unclassified`` when none is set)."""
    kinds = [k for k, bit in ERROR_CLASSES if arbitration_id & bit]
    return kinds or ["unclassified"]


def _close_quietly(backend: Backend) -> None:
    try:
        backend.close()
    except Exception:
        pass


def _reason(e: BaseException) -> str:
    code = _errno(e)
    name = errno.errorcode.get(code, "") if code is not None else ""
    return f"{name + ': ' if name else ''}{type(e).__name__}: {e}"


def _errno(e: BaseException) -> int | None:
    """The errno behind a transport error (python-can wraps OSError in CanOperationError,
    with the errno as ``error_code``)."""
    for err in (e, e.__cause__, e.__context__):
        code = getattr(err, "errno", None) or getattr(err, "error_code", None)
        if isinstance(code, int):
            return code
    return None


class _PythonCanBackend(Backend):
    """virtual and socketcan: python-can's own bus does everything."""

    def __init__(self, bus: Any, wall_stamps: bool = False,
                 kernel_errors: bool = False) -> None:
        import can

        self._can = can
        self._bus = bus
        self._wall = wall_stamps  # msg.timestamp is time.time() at arrival (socketcan, virtual)
        self._kernel_errors = kernel_errors  # error frames carry CAN_ERR_* classes in their id
        self._clock = DeviceClock()  # an adapter's own clock -> Unix time (not wall_stamps)

    def send(self, arbitration_id: int, data: bytes, is_extended_id: bool) -> None:
        self._bus.send(self._can.Message(arbitration_id=arbitration_id, data=data,
                                         is_extended_id=is_extended_id, is_fd=False))

    def recv(self, timeout: float | None) -> tuple[int, bytes, bool, float] | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            msg = self._bus.recv(timeout)
            if msg is None:
                return None
            if msg.is_error_frame:
                self.count_error_frame(msg.arbitration_id, self._kernel_errors)
            elif not (msg.is_remote_frame or msg.is_fd):
                stamp = float(msg.timestamp or 0.0)
                if self._wall:
                    age, self.last_stamp = _wall_stamp(stamp)
                else:
                    age = 0.0
                    self.last_stamp = self._clock.to_unix(stamp)
                return msg.arbitration_id, bytes(msg.data), msg.is_extended_id, age
            else:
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


class _UdpBackend(Backend):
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
            try:  # the kernel's arrival time of each datagram: a frame's real age
                self._rx.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self._stamped = True
            except OSError:
                self._stamped = False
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

    def recv(self, timeout: float | None) -> tuple[int, bytes, bool, float] | None:
        rx = self._rx
        assert rx is not None
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            ready, _, _ = select.select([rx], [], [], timeout)
            if not ready:
                return None
            age = 0.0
            stamp = None
            if self._stamped:
                payload, anc, _, sender = rx.recvmsg(4096, _STAMP_SPACE)
                for level, kind, data in anc:
                    if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS \
                            and len(data) >= 16:
                        sec, ns = struct.unpack_from("qq", data)
                        age, stamp = _wall_stamp(sec + ns * 1e-9)
            else:
                payload, sender = rx.recvfrom(4096)
            if not (self._own and sender[1] == self._own_port):
                try:
                    msg = self._unpack(payload, check=True)
                except Exception:  # garbage datagram on the group: counted, skipped
                    msg = None
                if msg is not None and not (msg.is_error_frame or msg.is_remote_frame
                                            or msg.is_fd):
                    self.last_stamp = stamp
                    return msg.arbitration_id, bytes(msg.data), bool(msg.is_extended_id), age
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
        backend: Backend,
        *,
        clock: Callable[[], float] | None = None,
        sleep: Callable[[float], None] | None = None,
        capture: CaptureWriter | None = None,
        load_window: float = LOAD_WINDOW,
        opener: Callable[[], Backend] | None = None,
    ) -> None:
        """``opener`` makes a fresh back-end of the same interface: with it, a bus whose link
        went down reopens itself (see :attr:`link_down`)."""
        self._cfg = config
        self._backend = backend
        self._opener = opener
        self.on_link: Callable[[dict[str, Any]], None] | None = None
        self._down_since: float | None = None  # bus clock: the link is down since then
        self._down_reason = ""
        self._fail_streak = 0
        self._empty_streak = 0  # receives that returned nothing long before their timeout
        self._spun: Backend | None = None  # a back-end whose reads spin on nothing
        self._up = threading.Event()  # set while the link is up (the reopener waits on it)
        self._up.set()
        self._reopener: threading.Thread | None = None
        self._down_total = 0.0
        self._skipped_before = 0  # counted by back-ends this bus replaced (reopens)
        self._errors_before: dict[str, int] = dict.fromkeys(ERROR_KINDS, 0)
        self._clock = clock or time.monotonic
        self._sleep = sleep or time.sleep
        self._capture = capture
        self._pacer = BusPacer(config.bitrate)
        self._meter = LoadMeter(config.bitrate, load_window)
        self._lock = threading.Lock()  # the meter and counters, shared by tx and rx threads
        self._closed = False
        self._n = dict.fromkeys(("frames_sent", "frames_received", "bits_sent",
                                 "bits_received", "send_errors", "recv_errors",
                                 "link_errors", "send_queue_full", "capture_errors",
                                 "link_downs", "reopens", "reopen_failures"), 0)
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
        except Exception as e:  # transport failure (CanError, OSError, closed socket): data
            self._send_failed(now, e)
            return math.nan
        if self._fail_streak or self._down_since is not None:
            self._link_ok(now)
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
        t_call = time.monotonic()
        be = self._backend
        if be is self._spun and self._down_since is not None:
            # down, and this back-end spins when read (below): wait for the reopener to
            # replace it rather than burn a core reading nothing
            pause = 0.05 if timeout is None else min(timeout, 0.05)
            self._sleep(pause)
            return None
        cpu0 = time.thread_time()
        try:
            got = be.recv(timeout)
        except Exception as e:
            if self._closed:  # closed by another thread while waiting
                return None
            # the interface went down (ENETDOWN: ip link set ... down, an adapter's bus-off
            # restart; the socket reports it once), an adapter's driver or serial port failed
            # (python-can's CanOperationError): counted, never raised into the node's loop,
            # which reads on; a receive that keeps failing waits out its timeout rather than
            # spin (the bus is quiet until it comes back)
            code = _errno(e)
            link = code in LINK_ERRNOS
            with self._lock:
                self._n["recv_errors"] += 1
                if link:
                    self._n["link_errors"] += 1
            if link:
                self._link_lost(self._clock(), _reason(e), self._needs_reopen(code))
            if timeout is not None:
                left = timeout - (time.monotonic() - t_call)
                if left > 0:
                    self._sleep(min(left, 0.05))
            return None
        if got is None:
            # a back-end that answers "nothing" at once, again and again, or that burns its
            # whole timeout on this thread's CPU to read nothing (python-can loops over a
            # socketcand connection the daemon closed: it reads empty at once), has lost its
            # link without saying so: down
            took = time.monotonic() - t_call
            early = timeout is not None and timeout > 0 and took < 0.5 * timeout
            spun = took > 0.01 and time.thread_time() - cpu0 > 0.8 * took
            if spun:
                self._spun = be
            early = early or spun
            self._empty_streak = self._empty_streak + 1 if early else 0
            if self._empty_streak >= EMPTY_AFTER and self._down_since is None:
                self._link_lost(self._clock(), "the interface returns nothing at once, "
                                               f"{EMPTY_AFTER} times in a row (connection lost)")
            if early and self._down_since is not None:
                # down, and the back-end answers at once with nothing (a closed connection
                # reads empty): wait out the timeout rather than spin (at most 50 ms)
                assert timeout is not None
                self._sleep(min(0.05, max(0.0, timeout - (time.monotonic() - t_call))))
            return None
        self._empty_streak = 0
        t = self._clock()
        arbitration_id, data, ext, age = got
        down = self._down_since
        if down is not None and t - age > down:
            # a frame that arrived after the link went down (by its receive timestamp, where
            # the interface gives one): the link is back. One queued before is not.
            self._link_ok(t)
        try:
            bits = frame_bits(arbitration_id, data, ext)
        except (ValueError, TypeError):
            bits = 0
        with self._lock:
            self._n["frames_received"] += 1
            self._n["bits_received"] += bits
            self._meter.add(t, bits)
        frame = Frame(t, arbitration_id, data, ext, True, age, be.last_stamp)
        if self._capture is not None:
            self._write_capture(frame)
        return frame

    # -- the link: down on a link errno (or DOWN_AFTER failed sends), up on a good send ------
    @property
    def link_down(self) -> bool:
        """The link is down: the interface reported it (ENETDOWN, ENODEV) or sends keep
        failing. Sends go on failing (counted, NaN); a thread of the bus reopens it every
        REOPEN_PERIOD (an adapter unplugged, a remote daemon gone: opening may take its
        time, never on the sending thread; not a kernel CAN socket whose interface is only
        down, see ``_needs_reopen``); the first send that goes out, or frame that comes in,
        brings it up."""
        return self._down_since is not None

    def _send_failed(self, now: float, e: BaseException) -> None:
        code = _errno(e)
        with self._lock:
            self._n["send_errors"] += 1
            if code in QUEUE_FULL_ERRNOS:  # the queue is full, the link is up: a lost frame
                self._n["send_queue_full"] += 1
                return
            if code in LINK_ERRNOS:
                self._n["link_errors"] += 1
            self._fail_streak += 1
            streak = self._fail_streak
        if code in LINK_ERRNOS or streak >= DOWN_AFTER:
            self._link_lost(now, _reason(e), self._needs_reopen(code))

    def _needs_reopen(self, code: int | None) -> bool:
        """A kernel CAN socket outlives its interface going down (ENETDOWN) and works again
        when it comes back: reopening it then would only open a second socket that hears the
        same frames (read twice across the swap). Every other loss — the interface gone
        (ENODEV), an adapter's handle, a closed connection — needs a fresh back-end."""
        return not (code == errno.ENETDOWN and self._cfg.interface == "socketcan")

    def _link_lost(self, now: float, reason: str, reopen: bool = True) -> None:
        with self._lock:
            if self._down_since is not None:
                return
            self._down_since = now
            self._down_reason = reason
            self._n["link_downs"] += 1
            self._up.clear()
            if reopen and self._opener is not None and not self._closed and (
                    self._reopener is None or not self._reopener.is_alive()):
                self._reopener = threading.Thread(target=self._reopen_until_up, daemon=True,
                                                  name="can-reopen")
                self._reopener.start()
        self._tell({"state": "down", "t": now, "reason": reason})

    def _link_ok(self, now: float) -> None:
        with self._lock:
            self._fail_streak = 0
            since = self._down_since
            if since is None:
                return
            self._down_since = None
            self._down_total += now - since
            self._up.set()
        self._tell({"state": "up", "t": now, "down_s": now - since,
                    "reason": self._down_reason})

    def _reopen_until_up(self) -> None:
        """While the link is down: a fresh back-end in place of the current one (the
        sending and receiving threads move to it with their next call), then REOPEN_PERIOD
        for a send to go out on it, and again."""
        assert self._opener is not None
        while not self._closed and not self._up.is_set():
            try:
                fresh = self._opener()
            except Exception:  # the adapter (daemon, driver) is still gone: tried again later
                with self._lock:
                    self._n["reopen_failures"] += 1
                self._up.wait(REOPEN_PERIOD)
                continue
            if self._closed:
                _close_quietly(fresh)
                return
            old, self._backend = self._backend, fresh
            with self._lock:
                self._n["reopens"] += 1
                self._skipped_before += old.skipped
                for k, v in (old.errors or {}).items():
                    self._errors_before[k] += v
            _close_quietly(old)
            self._up.wait(REOPEN_PERIOD)

    def _tell(self, event: dict[str, Any]) -> None:
        cb = self.on_link
        if cb is None:
            return
        c = self._cfg
        try:
            cb({**event, "interface": c.interface, "channel": str(c.channel)})
        except Exception:  # a listener's failure must not stop the bus
            pass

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
            down = self._down_since
            out["link_down"] = float(down is not None)
            out["down_s"] = self._down_total + (now - down if down is not None else 0.0)
        be = self._backend
        out["recv_skipped"] = self._skipped_before + be.skipped
        kinds = be.errors or {}
        for k in ERROR_KINDS:
            out[f"error_frames.{k}"] = self._errors_before[k] + kinds.get(k, 0)
        out["error_frames"] = sum(out[f"error_frames.{k}"] for k in ERROR_KINDS)
        out["errors"] = (out["send_errors"] + out["recv_errors"] + out["recv_skipped"]
                         + out["capture_errors"])
        return out

    def close(self) -> None:
        """Release the bus; safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        self._up.set()  # the reopener, if any, ends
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


def _open_udp_multicast(cfg: BusConfig, can: Any) -> Backend:
    return _UdpBackend(cfg)


def _open_socketcan(cfg: BusConfig, can: Any) -> Backend:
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
    # the kernel's receive timestamps; error frames with the kernel's CAN_ERR_* classes
    return _PythonCanBackend(bus, wall_stamps=True, kernel_errors=True)


def _open_python_can(cfg: BusConfig, can: Any) -> Backend:
    """Any other interface of python-can's registry, by its name: python-can opens it with
    the channel, bitrate and receive_own_messages of [rig.can] and [rig.can.options] as
    keyword arguments (a missing driver or adapter is BusUnavailable, with python-can's
    reason)."""
    kw: dict[str, Any] = {"interface": cfg.interface, "bitrate": cfg.bitrate,
                          "receive_own_messages": cfg.receive_own_messages, **cfg.options}
    if cfg.channel is not None:
        kw["channel"] = cfg.channel
    try:
        bus = can.Bus(**kw)
    except Exception as e:  # CanInitializationError, ImportError of a vendor library, ...
        where = f" {cfg.channel}" if cfg.channel is not None else ""
        raise BusUnavailable(f"cannot open {cfg.interface}{where}: {type(e).__name__}: "
                             f"{e}") from e
    return _PythonCanBackend(bus, wall_stamps=cfg.interface in WALL_STAMPED,
                             kernel_errors=cfg.interface in _KERNEL_ERRORS)


# the interfaces the rig sets up itself -> back-end factory; every other name (``virtual``
# included: its checks are BusConfig's, its bus python-can's own) goes to _open_python_can,
# the path of pcan, kvaser, slcan, ...
BACKENDS: dict[str, Callable[[BusConfig, Any], Backend]] = {
    "udp_multicast": _open_udp_multicast,
    "socketcan": _open_socketcan,
}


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
    factory = BACKENDS.get(cfg.interface, _open_python_can)
    backend = factory(cfg, can)
    return CanBus(cfg, backend, clock=clock, sleep=sleep, capture=capture,
                  load_window=load_window, opener=lambda: factory(cfg, can))
