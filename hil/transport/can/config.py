"""The CAN bus configuration (``[rig.can]``), its errors and the frame type."""

from __future__ import annotations

import ipaddress
import itertools
import math
import os
import socket
import time
from dataclasses import dataclass, field, fields
from hashlib import blake2b
from typing import Any, Mapping, NamedTuple

# the interfaces the rig sets up itself (interface-local multicast group and hop limit 0 on
# udp_multicast, receive buffer and availability check on socketcan); every other name of
# python-can's interface registry (pcan, kvaser, slcan, gs_usb, socketcand, vector, ...) is
# opened by python-can itself, with [rig.can.options] as its keyword arguments
INTERFACES = ("virtual", "udp_multicast", "socketcan")
# what the rig passes to python-can itself: not options
RIG_KEYS = ("interface", "channel", "bitrate", "receive_own_messages", "fd")
# interfaces whose frames python-can stamps with the host's clock at arrival (time.time()):
# a received frame's age can be told from its stamp; a hardware clock (pcan, kvaser, ...)
# has its own epoch, so there the age is unknown (0)
WALL_STAMPED = ("virtual", "socketcan", "slcan")


def registered_interfaces() -> frozenset[str]:
    """python-can's interface names (its own and the plug-ins installed here)."""
    import can

    return frozenset(can.interfaces.VALID_INTERFACES)


def paces_itself(interface: str) -> bool:
    """A real controller arbitrates and paces its frames on the wire: the rig's software
    pacing is for the buses that have no wire (virtual, udp_multicast, vcan on socketcan)."""
    return interface not in INTERFACES


DEFAULT_CHANNEL = "ff01::7079:6863:616e"  # the rig's interface-local group ("pych" "an")


DEFAULT_PORT = 43113


DEFAULT_BITRATE = 1_000_000  # bit/s, classic CAN maximum


MIN_BITRATE = 10_000  # bit/s, the slowest standard CAN bitrate


_DEFAULT_CHANNELS = {"virtual": "hil", "udp_multicast": DEFAULT_CHANNEL, "socketcan": "vcan0"}


_RESERVED_GROUPS = {"ff01::1", "ff01::2"}  # all-nodes / all-routers, interface-local


class CanBusError(Exception):
    """Root of this module's errors."""


class BusConfigError(CanBusError, ValueError):
    """A bus configuration is invalid (raised at set-up only)."""


class BusUnavailable(BusConfigError):
    """The configured back-end cannot be opened on this host (e.g. no kernel CAN)."""


class BusClosedError(CanBusError, RuntimeError):
    """A closed bus was used (a programming error)."""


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

    ``interface``: one of :data:`INTERFACES` (set up by the rig) or any other name of
    python-can's registry (:func:`registered_interfaces`: ``pcan``, ``kvaser``, ``slcan``,
    ``gs_usb``, ``socketcand``, ...), opened by python-can with ``options`` as keyword
    arguments. ``channel`` defaults per built-in interface (virtual ``hil``, udp_multicast the
    rig's group ``ff01::7079:6863:616e``, socketcan ``vcan0``); for the others it is what
    python-can's interface takes (``PCAN_USBBUS1``, ``/dev/ttyACM0``, ``0``), or None to let
    python-can's own configuration say. ``bitrate`` in bit/s (10 k..1 M, classic CAN; passed
    to python-can, which sets it on adapters that take one); ``pace`` shapes sending to that
    bitrate; ``port`` is used by udp_multicast only.
    """

    interface: str = "udp_multicast"
    channel: str | int | None = None
    port: int = DEFAULT_PORT
    bitrate: int = DEFAULT_BITRATE
    pace: bool = True
    receive_own_messages: bool = False
    options: Mapping[str, Any] = field(default_factory=dict, hash=False)

    def __post_init__(self) -> None:
        if not isinstance(self.interface, str) or not self.interface:
            raise BusConfigError(f"interface must be a name, got {self.interface!r}")
        builtin = self.interface in INTERFACES
        if not builtin and self.interface not in registered_interfaces():
            raise BusConfigError(
                f"interface must be one of the rig's {', '.join(INTERFACES)} or one of "
                f"python-can's {', '.join(sorted(registered_interfaces() - set(INTERFACES)))}"
                f", got {self.interface!r}")
        ch = self.channel
        if builtin:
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
        elif ch is not None and (isinstance(ch, bool) or not isinstance(ch, (str, int))
                                 or ch == ""):
            raise BusConfigError(f"{self.interface} channel must be a name or a number "
                                 f"(e.g. PCAN_USBBUS1, /dev/ttyACM0, 0), got {ch!r}")
        object.__setattr__(self, "channel", ch)
        opts = self.options
        if not isinstance(opts, Mapping) or not all(isinstance(k, str) for k in opts):
            raise BusConfigError(f"options must be a table of keyword arguments for "
                                 f"python-can, got {opts!r}")
        taken = sorted(set(opts) & set(RIG_KEYS))
        if taken:
            raise BusConfigError(f"options may not set {', '.join(taken)}: the rig passes "
                                 f"{', '.join(RIG_KEYS)} itself (set them in [rig.can])")
        if opts and self.interface == "udp_multicast":
            raise BusConfigError("udp_multicast takes no options: the rig sets up its sockets "
                                 "itself (interface-local group, hop limit 0)")
        object.__setattr__(self, "options", dict(opts))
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
            if key == "options" and isinstance(value, str):
                raise BusConfigError("options is a table: set it in [rig.can.options] of a "
                                     "scenario (or --set rig.can.options.KEY=VALUE)")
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


def node_bus_config(can: Mapping[str, Any], lockstep: bool) -> BusConfig:
    """The bus a rig node opens from ``[rig.can]``: paced as the bitrate allows unless the
    table says ``pace``, or the rig runs in lockstep (bus time is simulated: a step's frames
    go out at once), or the interface is a real controller (it paces on the wire)."""
    interface = can.get("interface", BusConfig.interface)
    default = not lockstep and not (isinstance(interface, str) and paces_itself(interface))
    return BusConfig.from_dict({**can, "pace": can.get("pace", default)})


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


class Frame(NamedTuple):
    """One classic CAN frame: ``t`` (s, the bus clock: reception or send time),
    ``arbitration_id``, ``data`` (0..8 bytes), ``is_extended_id``; ``is_rx`` False for
    frames this node sent (captures); ``age``: how long a received frame had waited before it
    was read (s, by the kernel's or the bus's arrival timestamp; 0.0 where unknown) — a
    stalled reader finds its queue that old. (Linux switches its receive timestamps on a
    moment after the first socket asks for them; a frame that arrives before then is stamped
    as it is read: its age is 0, as without timestamps.) ``stamp``: the interface's own
    timestamp of a received frame on the Unix clock (the kernel's receive time on socketcan
    and udp_multicast; an adapter's hardware clock, anchored to the Unix clock at its first
    frame), None where the interface gives none: captures write it."""

    t: float
    arbitration_id: int
    data: bytes
    is_extended_id: bool = False
    is_rx: bool = True
    age: float = 0.0
    stamp: float | None = None
