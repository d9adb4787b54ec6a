"""Bring-up of a CAN bus before a run (``hil can check``): what the bus carries, and — with
``probe`` — whether every device the rig is configured for answers.

:func:`listen` reads the bus for a while and tallies every id it hears (frames, rate, the
DBC's message name, or the protocol and node of a DroneCAN / VESC frame). :func:`probe` plays
the driver for a moment: it sends **neutral only** — thrust 0 and every fin at 0, through the
configured protocol's own encoders, with the driver's heartbeat in state INIT — at the driver's
10 Hz, and reads the devices' statuses: per device whether it answered, the time from a
command to the device's next status (median and most), and the fault flags of its last status.
DroneCAN nodes are also asked for their ``uavcan.protocol.GetNodeInfo`` (name, software and
hardware versions). The caller makes sure no driver is running (``hil can check`` asks the
rig's liveliness and listens for a driver's heartbeat first): two drivers on one bus is the
bus conflict the driver itself guards against.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, field
from typing import Any

from drivers.codec import DriverState, load_database
from drivers.protocol import Profile
from hil.transport.can.bus import CanBus

__all__ = ["Heard", "DeviceAnswer", "listen", "probe", "DEVICE_NAMES", "FAULT_NAMES"]

DEVICE_NAMES = ("ESC", "FIN1", "FIN2", "FIN3", "FIN4")
FAULT_NAMES = {0: ("overtemp", "overcurrent", "undervoltage", "stall", "watchdog")}
FAULT_NAMES.update({k: ("stuck", "overload", "watchdog") for k in (1, 2, 3, 4)})
PROBE_PERIOD = 0.1  # s: the driver's command rate


@dataclass
class Heard:
    """One id heard on the bus."""

    arbitration_id: int
    extended: bool
    frames: int = 0
    first: float = 0.0
    last: float = 0.0
    name: str = "-"

    @property
    def ident(self) -> str:
        return (f"{self.arbitration_id:08X}" if self.extended
                else f"{self.arbitration_id:03X}")

    def rate(self, seconds: float) -> float:
        return self.frames / seconds if seconds > 0 else 0.0


@dataclass
class DeviceAnswer:
    """What probing one device found."""

    device: int
    protocol: str
    answered: bool = False
    statuses: int = 0
    round_trips: list[float] = field(default_factory=list)
    faults: tuple[str, ...] = ()
    node_info: dict[str, Any] | None = None

    @property
    def name(self) -> str:
        return DEVICE_NAMES[self.device]

    def round_trip(self) -> tuple[float, float] | None:
        """(median, most) of the command -> next status times, s."""
        if not self.round_trips:
            return None
        return statistics.median(self.round_trips), max(self.round_trips)


def frame_name(arbitration_id: int, extended: bool, profile: Profile | None = None) -> str:
    """The DBC's message name of a standard id, or the protocol's description of a frame."""
    if not extended:
        try:
            return str(load_database().get_message_by_frame_id(arbitration_id).name)
        except KeyError:
            pass
    if extended and profile is not None and "dronecan" in profile.protocols:
        from drivers.proto_dronecan import describe_id

        return describe_id(arbitration_id)
    if profile is not None and "vesc" in profile.protocols and extended:
        return f"VESC command {(arbitration_id >> 8) & 0xFF} of controller {arbitration_id & 0xFF}"
    return "-"


def listen(bus: CanBus, seconds: float, profile: Profile | None = None) -> dict[
        tuple[int, bool], Heard]:
    """Every id heard in ``seconds`` of the bus, with counts and names."""
    heard: dict[tuple[int, bool], Heard] = {}
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        f = bus.recv(min(left, 0.1))
        if f is None:
            continue
        key = (f.arbitration_id, f.is_extended_id)
        h = heard.get(key)
        if h is None:
            h = heard[key] = Heard(f.arbitration_id, f.is_extended_id, first=f.t,
                                   name=frame_name(f.arbitration_id, f.is_extended_id, profile))
        h.frames += 1
        h.last = f.t
    return heard


def driver_ids(profile: Profile) -> list[tuple[int, bool]]:
    """Ids that only a driver sends (its heartbeat), to tell whether one is on the bus."""
    out = []
    for codec in profile.driver_codecs():
        for wf in codec.encode_heartbeat(0.0, int(DriverState.INIT), 0, 0):
            out.append((wf.arbitration_id, wf.is_extended_id))
    return out


def probe(bus: CanBus, profile: Profile, seconds: float = 1.0,
          node_info: bool = True) -> list[DeviceAnswer]:
    """Neutral commands for ``seconds`` and the devices' answers (see the module docstring);
    one :class:`DeviceAnswer` per device of the profile, ESC first."""
    codecs = profile.driver_codecs()
    answers: dict[int, DeviceAnswer] = {}
    for codec in codecs:
        for d in sorted(codec.devices):
            answers[d] = DeviceAnswer(d, codec.name)
    last_cmd: dict[int, float] = {}
    waiting: set[int] = set()
    info_wanted = node_info and any(c.name == "dronecan" for c in codecs)
    info = None
    if info_wanted:
        from drivers.proto_dronecan import NodeInfoClient

        dc = next(c for c in codecs if c.name == "dronecan")
        info = NodeInfoClient(dc.cfg)  # type: ignore[attr-defined]
    t0 = time.monotonic()
    next_send = t0
    end = t0 + seconds
    info_sent = False
    while (now := time.monotonic()) < end or (info is not None and info.pending(now)):
        if now >= next_send and now < end:
            t = now - t0
            for codec in codecs:
                frames = []
                if 0 in codec.devices:
                    frames += codec.encode_esc(t, 0.0)
                fins = [d for d in codec.devices if d > 0]
                if fins:
                    frames += codec.encode_fins(t, (0.0, 0.0, 0.0, 0.0))
                if codec.has_heartbeat:
                    frames += codec.encode_heartbeat(t, int(DriverState.INIT), 0, 0)
                for wf in frames:
                    bus.send(wf.arbitration_id, wf.data, wf.is_extended_id)
                sent = time.monotonic()
                for d in codec.devices:
                    last_cmd[d] = sent
                    waiting.add(d)
            if info is not None and not info_sent:
                for wf in info.requests(now):
                    bus.send(wf.arbitration_id, wf.data, wf.is_extended_id)
                info_sent = True
            next_send += PROBE_PERIOD
        f = bus.recv(max(0.0, min(next_send, end) - time.monotonic()) or 0.005)
        if f is None:
            continue
        t = f.t - t0
        if info is not None:
            info.feed(t, f.arbitration_id, f.data, f.is_extended_id)
        for codec in codecs:
            if not codec.claims(f.arbitration_id, f.is_extended_id):
                continue
            ev = codec.decode(t, f.arbitration_id, f.data, f.is_extended_id)
            st = ev.status
            if ev.outcome != "accepted" or st is None or st.device not in answers:
                continue
            a = answers[st.device]
            a.answered = True
            a.statuses += 1
            a.faults = tuple(n for n, on in zip(FAULT_NAMES[st.device], st.faults) if on)
            if st.device in waiting:
                waiting.discard(st.device)
                a.round_trips.append(f.t - last_cmd[st.device])
            break
    if info is not None:
        for d, ans in answers.items():
            if ans.protocol == "dronecan":
                ans.node_info = info.result(d)
    return [answers[d] for d in sorted(answers)]
