"""VESC CAN (the ``bldc`` firmware's ``comm_can.c``) behind the codec interface of
:mod:`drivers.protocol`, for the thruster ESC.

Extended 29-bit ids ``(packet << 8) | controller_id``; payloads big-endian; no counter and no
checksum at this layer (the CAN CRC is the only integrity check), so a repeated or stale
status frame cannot be detected — only a wrong length can.

=====================  ==========  =========================================================
packet                 id          payload (big-endian)
=====================  ==========  =========================================================
SET_DUTY               0           int32 duty × 100000 (not sent; counted as unsupported)
SET_CURRENT            1           int32 motor current × 1000 (mA)
SET_CURRENT_BRAKE      2           int32 brake current × 1000 (mA)
SET_RPM                3           int32 ERPM = mechanical rev/min × pole pairs
STATUS                 9           int32 ERPM, int16 motor current × 10, int16 duty × 1000
STATUS_2               14          int32 Ah × 1e4, int32 Ah charged × 1e4
STATUS_3               15          int32 Wh × 1e4, int32 Wh charged × 1e4
STATUS_4               16          int16 FET temp × 10, int16 motor temp × 10,
                                   int16 input current × 10, int16 PID position × 50
STATUS_5               27          int32 tachometer, int16 input voltage × 10, int16 reserved
STATUS_6               58          4 × int16 ADC1..3 / PPM × 1000
=====================  ==========  =========================================================

The driver sends SET_RPM with the ERPM of the *already limited* mechanical setpoint (sign and
limits hold on the mechanical rev/min before the conversion; the wire grid is 1/pole_pairs
rev/min, rounded toward zero). With ``zero_command = "brake"`` a zero setpoint goes out as
SET_CURRENT_BRAKE with ``brake_current`` instead (a VESC's speed loop at 0 ERPM hunts). VESC
has no heartbeat message: the VESC's own command timeout is the failsafe.

Feedback: n = STATUS ERPM / pole pairs; current = STATUS_4 input current; voltage = STATUS_5
input voltage; temperature = STATUS_4 FET temperature (None until first heard). A VESC sends
no fault bits on CAN; ``overtemp`` is read as FET temperature >= ``overtemp_c`` and
``undervoltage`` as input voltage < ``undervoltage_v``; overcurrent, stall and watchdog are
never reported. A status is delivered on STATUS; STATUS_4/5 values are those last heard (the
emulated VESC sends 4 and 5 before STATUS).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any, Mapping

from drivers.protocol import (
    DeviceCodec,
    DeviceRx,
    DriverCodec,
    ProtocolConfigError,
    RxEvent,
    Status,
    Wire,
    WireFrame,
    quantize_toward_zero,
)

__all__ = ["VescConfig", "VescDriverCodec", "VescDeviceCodec", "PACKET", "vesc_id",
           "pack_set_rpm", "pack_set_current", "pack_set_current_brake", "pack_status",
           "pack_status_4", "pack_status_5"]

PACKET = {"SET_DUTY": 0, "SET_CURRENT": 1, "SET_CURRENT_BRAKE": 2, "SET_RPM": 3,
          "STATUS": 9, "STATUS_2": 14, "STATUS_3": 15, "STATUS_4": 16, "STATUS_5": 27,
          "STATUS_6": 58}
BROADCAST = 255
_COMMANDS = frozenset(PACKET[k] for k in ("SET_DUTY", "SET_CURRENT", "SET_CURRENT_BRAKE",
                                          "SET_RPM"))
_I32 = struct.Struct(">i")
_STATUS = struct.Struct(">ihh")
_STATUS_4 = struct.Struct(">hhhh")
_STATUS_5 = struct.Struct(">ihh")
_TWO_I32 = struct.Struct(">ii")
_IGNORED = RxEvent("ignored")
_REJECTED = RxEvent("rejected")
_MIN_LEN = {PACKET["STATUS"]: 8, PACKET["STATUS_2"]: 8, PACKET["STATUS_3"]: 8,
            PACKET["STATUS_4"]: 8, PACKET["STATUS_5"]: 6, PACKET["STATUS_6"]: 8,
            PACKET["SET_DUTY"]: 4, PACKET["SET_CURRENT"]: 4, PACKET["SET_CURRENT_BRAKE"]: 4,
            PACKET["SET_RPM"]: 4}


def vesc_id(packet: int, controller_id: int) -> int:
    """The extended CAN id of ``packet`` for/from ``controller_id``."""
    return (int(packet) << 8) | int(controller_id)


def _sat(x: float, bits: int) -> int:
    lim = 2 ** (bits - 1)
    return int(max(-lim, min(lim - 1, round(x))))


def _trunc(x: float, bits: int) -> int:
    # the firmware casts (int32_t)(x * scale): truncation toward zero
    lim = 2 ** (bits - 1)
    return int(max(-lim, min(lim - 1, math.trunc(x))))


def pack_set_rpm(erpm: int) -> bytes:
    return _I32.pack(_sat(erpm, 32))


def pack_set_current(amps: float) -> bytes:
    return _I32.pack(_trunc(amps * 1000.0, 32))


def pack_set_current_brake(amps: float) -> bytes:
    return _I32.pack(_trunc(amps * 1000.0, 32))


def pack_status(erpm: float, current: float, duty: float) -> bytes:
    return _STATUS.pack(_trunc(erpm, 32), _trunc(current * 10.0, 16), _trunc(duty * 1000.0, 16))


def pack_status_4(temp_fet: float, temp_motor: float, current_in: float,
                  pid_pos: float) -> bytes:
    return _STATUS_4.pack(_trunc(temp_fet * 10.0, 16), _trunc(temp_motor * 10.0, 16),
                          _trunc(current_in * 10.0, 16), _trunc(pid_pos * 50.0, 16))


def pack_status_5(tacho: int, v_in: float) -> bytes:
    return _STATUS_5.pack(_sat(tacho, 32), _trunc(v_in * 10.0, 16), 0)


def _num(name: str, v: Any, minimum: float | None = None, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ProtocolConfigError(f"protocol.vesc.{name} must be a finite number, got {v!r}")
    if positive and not v > 0:
        raise ProtocolConfigError(f"protocol.vesc.{name} must be > 0, got {v!r}")
    if minimum is not None and v < minimum:
        raise ProtocolConfigError(f"protocol.vesc.{name} must be >= {minimum}, got {v!r}")
    return float(v)


@dataclass(frozen=True)
class VescConfig:
    """VESC settings: ``controller_id`` 0..254 (the VESC's CAN id; 255 is broadcast),
    ``pole_pairs`` of the motor (ERPM = rev/min × pole pairs), ``max_erpm`` (the VESC's ERPM
    limit: the wire ceiling), ``zero_command`` "rpm" or "brake", ``brake_current`` (A),
    ``overtemp_c`` / ``undervoltage_v`` (fault inference; 0 V disables the latter),
    ``duty_full_rpm`` (emulated VESC: mechanical rev/min at duty 1)."""

    controller_id: int = 1
    pole_pairs: int = 7
    max_erpm: float = 100000.0
    zero_command: str = "rpm"
    brake_current: float = 2.0
    overtemp_c: float = 85.0
    undervoltage_v: float = 20.0
    duty_full_rpm: float = 2000.0

    def __post_init__(self) -> None:
        cid = self.controller_id
        if isinstance(cid, bool) or not isinstance(cid, int) or not 0 <= cid <= 254:
            raise ProtocolConfigError(f"protocol.vesc.controller_id must be 0..254, got {cid!r}")
        pp = self.pole_pairs
        if isinstance(pp, bool) or not isinstance(pp, int) or not 1 <= pp <= 100:
            raise ProtocolConfigError(f"protocol.vesc.pole_pairs must be an int 1..100, got "
                                      f"{pp!r}")
        if self.zero_command not in ("rpm", "brake"):
            raise ProtocolConfigError(f"protocol.vesc.zero_command must be rpm or brake, got "
                                      f"{self.zero_command!r}")
        object.__setattr__(self, "max_erpm", _num("max_erpm", self.max_erpm, positive=True))
        object.__setattr__(self, "brake_current",
                           _num("brake_current", self.brake_current, minimum=0.0))
        object.__setattr__(self, "overtemp_c", _num("overtemp_c", self.overtemp_c))
        object.__setattr__(self, "undervoltage_v",
                           _num("undervoltage_v", self.undervoltage_v, minimum=0.0))
        object.__setattr__(self, "duty_full_rpm",
                           _num("duty_full_rpm", self.duty_full_rpm, positive=True))


def _split(arbitration_id: Any, is_extended_id: bool) -> tuple[int, int] | None:
    if not is_extended_id or isinstance(arbitration_id, bool) or not isinstance(
            arbitration_id, int) or not 0 <= arbitration_id < 0x4000:
        return None
    return arbitration_id >> 8, arbitration_id & 0xFF


_RX_COUNTERS = ("accepted", "bad_length", "foreign_id", "ignored", "unsupported")


class VescDriverCodec(DriverCodec):
    """Driver side: SET_RPM (or SET_CURRENT_BRAKE at zero) out, STATUS..STATUS_6 in."""

    name = "vesc"
    has_heartbeat = False

    def __init__(self, devices: frozenset[int], config: VescConfig | None = None) -> None:
        super().__init__(devices)
        if devices != frozenset({0}):
            raise ProtocolConfigError("vesc drives the thruster ESC only")
        self.cfg = cfg = config if config is not None else VescConfig()
        self.counters = dict.fromkeys(_RX_COUNTERS, 0)
        self._pp = cfg.pole_pairs
        from drivers.codec import hardware_ceilings

        ceil = hardware_ceilings()
        self._wire = Wire(min(ceil.n_max, cfg.max_erpm / cfg.pole_pairs), 1.0 / cfg.pole_pairs,
                          None, None)
        # the latest of each status packet's values (STATUS_2/3/6 for diagnostics only)
        self.last: dict[str, float | int] = {}

    def wire(self) -> Wire:
        return self._wire

    def quantize_n(self, n: float) -> float:
        return quantize_toward_zero(n, 1.0 / self._pp)

    def quantize_fin(self, angle: float) -> float:
        raise ProtocolConfigError("vesc drives the thruster ESC only")

    def erpm(self, n: float) -> int:
        """ERPM on the wire for a (quantized) mechanical rev/min."""
        return int(round(n * self._pp))

    def encode_esc(self, t: float, n: float) -> list[WireFrame]:
        cfg = self.cfg
        erpm = self.erpm(n)
        if erpm == 0 and cfg.zero_command == "brake":
            return [WireFrame(vesc_id(PACKET["SET_CURRENT_BRAKE"], cfg.controller_id),
                              pack_set_current_brake(cfg.brake_current), True)]
        return [WireFrame(vesc_id(PACKET["SET_RPM"], cfg.controller_id), pack_set_rpm(erpm),
                          True)]

    def encode_fins(self, t: float, angles: tuple[float, ...]) -> list[WireFrame]:
        raise ProtocolConfigError("vesc drives the thruster ESC only")

    def encode_heartbeat(self, t: float, state: int, limit_flags: int,
                         limited_channels: int) -> list[WireFrame]:
        return []

    def claims(self, arbitration_id: int, is_extended_id: bool) -> bool:
        return _split(arbitration_id, is_extended_id) is not None

    def is_own(self, arbitration_id: int, is_extended_id: bool) -> bool:
        """A command to the controller (SET_DUTY / CURRENT / CURRENT_BRAKE / RPM)."""
        sp = _split(arbitration_id, is_extended_id)
        return sp is not None and sp[1] == self.cfg.controller_id and sp[0] in _COMMANDS

    def decode(self, t: float, arbitration_id: int, data: bytes,
               is_extended_id: bool) -> RxEvent:
        c = self.counters
        sp = _split(arbitration_id, is_extended_id)
        if sp is None:
            c["ignored"] += 1
            return _IGNORED
        packet, cid = sp
        if cid != self.cfg.controller_id:
            c["foreign_id"] += 1
            return _IGNORED
        need = _MIN_LEN.get(packet)
        if need is None or packet in (0, 1, 2, 3):  # unknown, or another master's command
            c["ignored"] += 1
            return _IGNORED
        heard = 0 if packet == PACKET["STATUS"] else None
        try:
            data = bytes(data)
        except (TypeError, ValueError):
            data = b""
        if not need <= len(data) <= 8:
            c["bad_length"] += 1
            return RxEvent("rejected", None, heard)
        last = self.last
        if packet == PACKET["STATUS_4"]:
            a, b, ci, pos = _STATUS_4.unpack_from(data)
            last.update(temp_fet=a / 10.0, temp_motor=b / 10.0, current_in=ci / 10.0,
                        pid_pos=pos / 50.0)
        elif packet == PACKET["STATUS_5"]:
            tacho, v = struct.unpack_from(">ih", data)
            last.update(tacho=tacho, v_in=v / 10.0)
        elif packet == PACKET["STATUS_2"]:
            a, b = _TWO_I32.unpack_from(data)
            last.update(amp_hours=a / 1e4, amp_hours_charged=b / 1e4)
        elif packet == PACKET["STATUS_3"]:
            a, b = _TWO_I32.unpack_from(data)
            last.update(watt_hours=a / 1e4, watt_hours_charged=b / 1e4)
        elif packet == PACKET["STATUS_6"]:
            a1, a2, a3, ppm = _STATUS_4.unpack_from(data)
            last.update(adc_1=a1 / 1e3, adc_2=a2 / 1e3, adc_3=a3 / 1e3, ppm=ppm / 1e3)
        c["accepted"] += 1
        if packet != PACKET["STATUS"]:
            return RxEvent("node_status")  # applied to the next STATUS
        erpm, cur, duty = _STATUS.unpack_from(data)
        last.update(erpm=erpm, current_motor=cur / 10.0, duty=duty / 1000.0)
        temp = last.get("temp_fet")
        v_in = last.get("v_in")
        cfg = self.cfg
        overtemp = temp is not None and temp >= cfg.overtemp_c
        under = v_in is not None and cfg.undervoltage_v > 0 and v_in < cfg.undervoltage_v
        faults = (overtemp, False, under, False, False)
        values = (erpm / self._pp, last.get("current_in"), v_in, temp)
        return RxEvent("accepted", Status(0, values, faults, any(faults)), 0)


class VescDeviceCodec(DeviceCodec):
    """Device side: an emulated VESC (speed-controlled, the ESC dynamics of the bank)."""

    name = "vesc"

    def __init__(self, devices: frozenset[int], config: VescConfig | None = None) -> None:
        super().__init__(devices)
        if devices != frozenset({0}):
            raise ProtocolConfigError("vesc drives the thruster ESC only")
        self.cfg = config if config is not None else VescConfig()
        self.counters = dict.fromkeys(_RX_COUNTERS, 0)
        self._tacho = 0.0
        self._t_last: float | None = None
        self._erpm_last = 0

    def claims(self, arbitration_id: int, is_extended_id: bool) -> bool:
        return _split(arbitration_id, is_extended_id) is not None

    def decode(self, t: float, arbitration_id: int, data: bytes,
               is_extended_id: bool) -> DeviceRx | None:
        c = self.counters
        sp = _split(arbitration_id, is_extended_id)
        if sp is None:
            c["ignored"] += 1
            return DeviceRx()
        packet, cid = sp
        if cid not in (self.cfg.controller_id, BROADCAST):
            c["foreign_id"] += 1
            return DeviceRx()
        if packet not in (0, 1, 2, 3):
            c["ignored"] += 1  # status packets (ours echoed, other VESCs), other commands
            return DeviceRx()
        try:
            data = bytes(data)
        except (TypeError, ValueError):
            data = b""
        if not 4 <= len(data) <= 8:
            c["bad_length"] += 1
            return None
        (raw,) = _I32.unpack_from(data)
        if packet == PACKET["SET_RPM"]:
            c["accepted"] += 1
            return DeviceRx(((0, raw / self.cfg.pole_pairs, True),))
        if packet == PACKET["SET_CURRENT_BRAKE"] or (packet == PACKET["SET_CURRENT"]
                                                     and raw == 0):
            c["accepted"] += 1  # brake / release: the speed-controlled emulation goes to 0
            return DeviceRx(((0, 0.0, False),))
        c["unsupported"] += 1  # duty or non-zero current control: not emulated
        return None

    def esc_status(self, t: float, n: float, current: float, voltage: float,
                   temperature: float, faults: tuple[bool, ...], corrupt: str | None,
                   rng: Any) -> list[WireFrame]:
        cfg = self.cfg
        erpm = int(round(n * cfg.pole_pairs))
        if self._t_last is not None and t > self._t_last:
            # 6 tachometer steps per electrical revolution, trapezoidal in the sampled ERPM
            self._tacho += 0.5 * (erpm + self._erpm_last) / 60.0 * 6.0 * (t - self._t_last)
        self._t_last, self._erpm_last = t, erpm
        duty = max(-1.0, min(1.0, n / cfg.duty_full_rpm))
        cid = cfg.controller_id
        status = pack_status(erpm, current, duty)
        if corrupt is not None:  # no checksum or counter to break: a truncated frame
            status = status[:7]
        return [
            WireFrame(vesc_id(PACKET["STATUS_4"], cid),
                      pack_status_4(temperature, temperature, current, 0.0), True),
            WireFrame(vesc_id(PACKET["STATUS_5"], cid),
                      pack_status_5(int(self._tacho), voltage), True),
            WireFrame(vesc_id(PACKET["STATUS"], cid), status, True),
        ]

    def fin_status(self, t: float, index: int, angle: float, faults: tuple[bool, ...],
                   corrupt: str | None, rng: Any) -> list[WireFrame]:
        raise ProtocolConfigError("vesc drives the thruster ESC only")

    def housekeeping(self, t: float, faults: Mapping[int, tuple[bool, ...]],
                     silent: frozenset[int]) -> list[WireFrame]:
        return []
