"""CAN frame codec of the actuator bus: layouts from ``auv.dbc`` (via cantools), SI at the API.

Pure: no bus, no clock (the receive time ``t`` is an argument). Every frame is classic CAN,
standard id, DLC 8, with a 4-bit rolling ``Counter`` (byte 6, high nibble) and a ``Checksum``
in byte 7: CRC-8 SAE J1850 over the id (2 bytes big-endian) and data bytes 0..6.

Units at this API: fin angles in **radians** (the DBC holds degrees; the conversion lives
only in ``_SI_PER_DBC``), thruster speed in rev/min, current A, voltage V, temperature degC
(as in the DBC and ``drivers.limits``); 1-bit signals are ``bool``.

Default fin mixing (``mix_fins``), matching the DBC node comments:

====  ==========================  =====
FIN1  upper rudder                δ_r
FIN2  lower rudder                δ_r
FIN3  port stern plane            δ_s
FIN4  starboard stern plane       δ_s
====  ==========================  =====

Sign convention (docs/remus100.md), the same for both fins of a pair: positive angle = trailing
edge down for a stern plane, trailing edge to port for a rudder fin. A servo mounted mirrored
must be configured (in the servo or its emulator) to honour this convention on the wire.

Speed: at load, every message is compiled from its cantools ``Message`` (the DBC stays the
only source of layouts) into per-signal start bit, mask, scale, offset and range, and frames
are encoded and decoded by integer arithmetic, byte-identical to cantools (same conversion
formulas, same rounding). A message the fast path does not cover (a big-endian or float
signal, multiplexing, Counter/Checksum elsewhere, a DBC range that does not fit its field)
is encoded and decoded by cantools, with the same checks at this API.
"""

from __future__ import annotations

import math
from enum import IntEnum
from functools import lru_cache
from pathlib import Path
from typing import Any, NamedTuple, cast

import cantools
from cantools.database.can import Database, Message
from cantools.database.conversion import (
    IdentityConversion,
    LinearConversion,
    LinearIntegerConversion,
    NamedSignalConversion,
)

__all__ = [
    "DBC_PATH",
    "CodecError",
    "DriverState",
    "Decoded",
    "FrameEncoder",
    "FrameDecoder",
    "load_database",
    "Ceilings",
    "hardware_ceilings",
    "wire_field",
    "crc8_j1850",
    "frame_checksum",
    "mix_fins",
    "unmix_fins",
    "fin_command_name",
    "fin_status_name",
    "FIN_ROLES",
    "CHANNEL_BITS",
    "DECODER_COUNTERS",
]

DBC_PATH = Path(__file__).with_name("auv.dbc")
FRAME_DLC = 8
COUNTER_MODULO = 16

FIN_ROLES = ("upper_rudder", "lower_rudder", "port_stern_plane", "starboard_stern_plane")
# Bits of Driver_Heartbeat.Limited_Channels.
CHANNEL_BITS = {"ESC": 1, "FIN1": 2, "FIN2": 4, "FIN3": 8, "FIN4": 16}
# s without a frame of an id after which its rolling counter starts afresh (FrameDecoder)
COUNTER_HORIZON = 0.5

DECODER_COUNTERS = (
    "unknown_id",
    "bad_dlc",
    "bad_checksum",
    "bad_counter",
    "counter_gap",
    "counter_clash",
    "counter_resync",
    "accepted",
)

# The one place where API units differ from DBC units: SI value = DBC value * factor.
_SI_PER_DBC = {"Angle": math.pi / 180.0}  # rad per degree

_AUTO_SIGNALS = ("Counter", "Checksum")


class CodecError(ValueError):
    """A frame cannot be encoded as asked (unknown message, bad signal set or value, bad DBC).

    Encoding errors are programming errors: limited commands always fit their fields.
    """


class DriverState(IntEnum):
    """Driver_Heartbeat.State (VAL_ table of the DBC)."""

    INIT = 0
    ACTIVE = 1
    NEUTRAL_WATCHDOG = 2
    FAULT = 3


class Decoded(NamedTuple):
    """An accepted frame: message name, receive time ``t`` (s) and ``signals`` at the API
    units (angles rad, bits bool), every DBC signal but Checksum (``Counter`` included)."""

    name: str
    signals: dict[str, Any]
    t: float


# --------------------------------------------------------------------------- CRC-8 J1850


def _make_crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE = _make_crc8_table(0x1D)
_BYTES = tuple(bytes((b,)) for b in range(256))
_EXACT_INT = 1 << 53  # ints up to this convert to float exactly (value / si == float(value) / si)


def crc8_j1850(data: bytes, init: int = 0xFF) -> int:
    """CRC-8 SAE J1850: poly 0x1D, init 0xFF, no reflection, xorout 0xFF."""
    crc = init
    table = _CRC8_TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ 0xFF


def frame_checksum(arbitration_id: int, data: bytes | bytearray) -> int:
    """Checksum byte of a frame: CRC-8 J1850 over id (2 bytes BE) + data bytes 0..6."""
    table = _CRC8_TABLE
    crc = table[0xFF ^ ((arbitration_id >> 8) & 0xFF)]
    crc = table[crc ^ (arbitration_id & 0xFF)]
    for b in data[:7]:
        crc = table[crc ^ b]
    return crc ^ 0xFF


# --------------------------------------------------------------------------- DBC

_DB: Database | None = None


def load_database() -> Database:
    """The parsed ``auv.dbc`` (loaded once, then cached; treat it as read-only)."""
    global _DB
    if _DB is None:
        db = cantools.database.load_file(str(DBC_PATH), strict=True)
        if not isinstance(db, Database):  # load_file also reads diagnostics (CDD) files
            raise CodecError(f"{DBC_PATH}: not a CAN database")
        _check_database(db)
        _DB = db
    return _DB


def _check_database(db: Database) -> None:
    # The codec's fixed assumptions about every frame; a DBC edit that breaks one fails loudly.
    for msg in db.messages:
        if msg.is_extended_frame or msg.is_fd or msg.length != FRAME_DLC:
            raise CodecError(f"{msg.name}: frames must be classic CAN, standard id, DLC 8")
        if msg.is_multiplexed():
            raise CodecError(f"{msg.name}: multiplexed frames are not supported")
        sig = {s.name: s for s in msg.signals}
        cs, ctr = sig.get("Checksum"), sig.get("Counter")
        if cs is None or (cs.start, cs.length, cs.byte_order) != (56, 8, "little_endian"):
            raise CodecError(f"{msg.name}: Checksum must be the 8 bits of byte 7")
        if ctr is None or (ctr.start, ctr.length, ctr.byte_order) != (52, 4, "little_endian"):
            raise CodecError(f"{msg.name}: Counter must be the high nibble of byte 6")


class _Field(NamedTuple):
    name: str
    si_per_dbc: float  # API value = DBC value * si_per_dbc
    minimum: float  # DBC units
    maximum: float
    tolerance: float  # half a resolution step, DBC units
    is_bit: bool


# Compiled signal of the fast path (a plain tuple: unpacked in the hot loops).
#   encode: (name, field, is_bit, si_per_dbc, minimum, maximum, offset, scale, mask, shift)
#   decode: (name, kind, shift, mask, sign, scale, offset, si_per_dbc)
#           kind: _BIT -> bool, _RAW -> the raw int, _LIN -> raw * scale + offset
_BIT, _RAW, _LIN = 0, 1, 2


class _Layout(NamedTuple):
    name: str
    frame_id: int
    message: Message
    fields: tuple[_Field, ...]  # every signal except Counter/Checksum
    names: frozenset[str]
    enc: tuple[tuple[Any, ...], ...] | None  # fast encode plan; None: cantools
    dec: tuple[tuple[Any, ...], ...] | None  # fast decode plan; None: cantools
    crc_init: int  # CRC-8 register after the 2 id bytes


def _signal_range(sig: Any) -> tuple[float, float]:
    # Representable range of the raw field, in DBC units (used when the DBC gives no min/max).
    if sig.is_signed:
        lo_raw, hi_raw = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    else:
        lo_raw, hi_raw = 0, (1 << sig.length) - 1
    a, b = lo_raw * sig.scale + sig.offset, hi_raw * sig.scale + sig.offset
    return min(a, b), max(a, b)


def _conversion(sig: Any) -> tuple[int, Any, Any] | None:
    """(kind, scale, offset) reproducing cantools' own conversion of ``sig`` exactly, or None
    when the fast path must leave the signal to cantools (float raw, unknown conversion)."""
    conv = sig.conversion
    if isinstance(conv, NamedSignalConversion):  # choices only matter with decode_choices
        conv = getattr(conv, "_conversion", None)
    if conv is None or conv.is_float:
        return None
    if type(conv) is IdentityConversion:
        return _RAW, 1, 0
    if type(conv) in (LinearIntegerConversion, LinearConversion):
        # cantools: raw = round((value - offset) / scale); value = raw * scale + offset
        return _LIN, conv.scale, conv.offset
    return None


def _raw_of(value: float, scale: Any, offset: Any) -> int:
    return round((value - offset) / scale)


def _compile(msg: Message, fields: list[_Field]) -> tuple[tuple | None, tuple | None]:
    """Fast encode and decode plans of ``msg``, or (None, None) to use cantools for it."""
    if msg.length != FRAME_DLC or msg.is_multiplexed() or msg.is_extended_frame or msg.is_fd:
        return None, None
    sig = {s.name: s for s in msg.signals}
    cs, ctr = sig.get("Checksum"), sig.get("Counter")
    if cs is None or ctr is None:
        return None, None
    if (cs.start, cs.length, cs.byte_order) != (56, 8, "little_endian") or (
        ctr.start, ctr.length, ctr.byte_order
    ) != (52, 4, "little_endian"):
        return None, None
    enc, dec = [], []
    used = (0xF << 52) | (0xFF << 56)
    for f in fields:
        s = sig[f.name]
        conv = _conversion(s)
        if s.byte_order != "little_endian" or conv is None or (f.is_bit and s.is_signed):
            return None, None
        kind, scale, offset = conv
        mask = (1 << s.length) - 1
        if (mask << s.start) & used or s.start + s.length > 8 * FRAME_DLC:
            return None, None  # overlapping or outside the frame: leave it to cantools
        used |= mask << s.start
        sign = 1 << (s.length - 1) if s.is_signed else 0  # the sign bit of the raw field
        lo_raw, hi_raw = (-sign, sign - 1) if s.is_signed else (0, mask)
        if not f.is_bit:
            # Every clipped value lies in [minimum, maximum] and the conversion is monotonic:
            # if both ends fit the field, every value does (else cantools decides).
            try:
                ends = (_raw_of(f.minimum, scale, offset), _raw_of(f.maximum, scale, offset))
            except (ArithmeticError, ValueError):
                return None, None
            if not all(lo_raw <= r <= hi_raw for r in ends):
                return None, None
        enc.append((f.name, f, f.is_bit, f.si_per_dbc, f.minimum, f.maximum, offset, scale,
                    mask, s.start))
        dkind = _BIT if f.is_bit else kind
        dec.append((f.name, dkind, s.start, mask, sign, scale, offset, f.si_per_dbc))
    return tuple(enc), tuple(dec)


def _layouts(db: Database) -> dict[str, _Layout]:
    out = {}
    for msg in db.messages:
        fields = []
        for s in msg.signals:
            if s.name in _AUTO_SIGNALS:
                continue
            lo, hi = _signal_range(s)
            fields.append(
                _Field(
                    name=s.name,
                    si_per_dbc=_SI_PER_DBC.get(s.name, 1.0),
                    minimum=lo if s.minimum is None else float(s.minimum),
                    maximum=hi if s.maximum is None else float(s.maximum),
                    tolerance=abs(s.scale) / 2.0,
                    is_bit=s.length == 1 and s.scale == 1 and s.offset == 0,
                )
            )
        enc, dec = _compile(msg, fields)
        fid = msg.frame_id
        crc = _CRC8_TABLE[_CRC8_TABLE[0xFF ^ ((fid >> 8) & 0xFF)] ^ (fid & 0xFF)]
        out[msg.name] = _Layout(
            msg.name, fid, msg, tuple(fields), frozenset(f.name for f in fields), enc, dec, crc
        )
    return out


def fin_command_name(index: int) -> str:
    """``FINn_Command`` for a fin index 1..4."""
    return f"FIN{_fin_index(index)}_Command"


def fin_status_name(index: int) -> str:
    """``FINn_Status`` for a fin index 1..4."""
    return f"FIN{_fin_index(index)}_Status"


def _fin_index(index: int) -> int:
    if isinstance(index, bool) or index not in (1, 2, 3, 4):
        raise CodecError(f"fin index must be 1..4, got {index!r}")
    return index


# --------------------------------------------------------------------------- encoder


class FrameEncoder:
    """Encodes frames at the API units; fills Counter (per message, mod 16) and Checksum."""

    def __init__(self, db: Database | None = None) -> None:
        self._db = db if db is not None else load_database()
        self._layouts = _layouts(self._db)
        self.counters: dict[str, int] = {name: 0 for name in self._layouts}  # next Counter
        # Positional fast paths of the convenience encoders: (layout, order) or None.
        self._esc_cmd = self._in_order("ESC_Command", ("RPM_Setpoint", "Enable"))
        self._fin_cmd = (None, *(self._in_order(fin_command_name(i), ("Angle", "Enable"))
                                 for i in (1, 2, 3, 4)))
        self._esc_st = self._positional("ESC_Status", _ESC_STATUS_ARGS)
        self._fin_st = (None, *(self._positional(fin_status_name(i), _FIN_STATUS_ARGS)
                                for i in (1, 2, 3, 4)))
        self._hb = self._positional("Driver_Heartbeat", _HEARTBEAT_ARGS)

    def _positional(
        self, name: str, args: tuple[str, ...]
    ) -> tuple[_Layout, tuple[int, ...] | None] | None:
        """Fast path for a convenience encoder that passes ``args`` positionally: the layout
        and the order (indices into ``args``) of its signals in the DBC (None: the same)."""
        layout = self._layouts.get(name)
        if layout is None or layout.enc is None or layout.names != frozenset(args) or len(
            args
        ) != len(layout.names):
            return None  # the generic path says what is wrong, as before
        order = tuple(args.index(p[0]) for p in layout.enc)
        return layout, (None if order == tuple(range(len(args))) else order)

    def _in_order(self, name: str, args: tuple[str, ...]) -> _Layout | None:
        """The layout, if ``args`` is already the DBC order of its signals (else None)."""
        fast = self._positional(name, args)
        return fast[0] if fast is not None and fast[1] is None else None

    @property
    def database(self) -> Database:
        return self._db

    def encode(self, name: str, /, **signals: Any) -> tuple[int, bytes]:
        """Encode message ``name`` from every signal but Counter/Checksum -> (id, 8 data bytes).

        A numeric value more than half a resolution step outside the DBC [min, max] raises
        :class:`CodecError` (as does NaN/inf); within half a step it is clipped to the range.
        """
        return self._encode(name, signals, saturate=False)

    def _encode(self, name: str, signals: dict[str, Any], saturate: bool) -> tuple[int, bytes]:
        layout = self._layouts.get(name)
        if layout is None:
            raise CodecError(f"unknown message {name!r}")
        if signals.keys() != layout.names:
            missing = sorted(layout.names - signals.keys())
            extra = sorted(signals.keys() - layout.names)
            raise CodecError(f"{name}: missing signals {missing}, unexpected signals {extra}")
        if layout.enc is not None:
            return self._pack(layout, [signals[p[0]] for p in layout.enc], saturate)
        raw: dict[str, int | float] = {}
        for f in layout.fields:
            raw[f.name] = _to_dbc(name, f, signals[f.name], saturate)
        counter = self.counters[name]
        self.counters[name] = (counter + 1) % COUNTER_MODULO
        raw["Counter"] = counter
        raw["Checksum"] = 0
        data = bytearray(layout.message.encode(raw, strict=False))
        data[7] = frame_checksum(layout.frame_id, data)
        return layout.frame_id, bytes(data)

    def _pack(self, layout: _Layout, values: Any, saturate: bool) -> tuple[int, bytes]:
        """The fast path: ``values`` in the DBC order of ``layout.enc``; the raw fields are
        OR-ed into one int with cantools' own formulas (see ``_compile``), then Counter and
        Checksum. Checks and errors are those of :func:`_to_dbc`, field by field in order."""
        name = layout.name
        assert layout.enc is not None  # only layouts with a fast plan are packed
        bits = 0
        for (_, f, is_bit, si, lo, hi, offset, scale, mask, shift), value in zip(
            layout.enc, values
        ):
            if is_bit:
                if value is True:
                    bits |= 1 << shift
                elif value is not False:
                    bits |= _to_dbc(name, f, value, saturate) << shift
                continue
            tv = type(value)
            if (tv is float or (tv is int and -_EXACT_INT <= value <= _EXACT_INT)) and (
                lo <= (v := value / si) <= hi
            ):
                pass  # the common case: a number in range (no clipping, no error)
            else:
                v = _to_dbc(name, f, value, saturate)
            bits |= (round((v - offset) / scale) & mask) << shift
        counters = self.counters
        counter = counters[name]
        counters[name] = (counter + 1) % COUNTER_MODULO
        head = (bits | (counter << 52)).to_bytes(7, "little")
        table = _CRC8_TABLE
        crc = layout.crc_init
        for b in head:
            crc = table[crc ^ b]
        return layout.frame_id, head + _BYTES[crc ^ 0xFF]

    # Convenience encoders. Commands: the driver side. Status/heartbeat: also the emulators.

    def encode_esc_command(self, rpm: float, enable: bool) -> tuple[int, bytes]:
        """ESC_Command: propeller speed setpoint (rev/min, already limited) and enable."""
        layout = self._esc_cmd
        if layout is not None:
            return self._pack(layout, (rpm, enable), False)
        return self._encode("ESC_Command", {"RPM_Setpoint": rpm, "Enable": enable}, False)

    def encode_fin_command(self, index: int, angle_rad: float, enable: bool) -> tuple[int, bytes]:
        """FINn_Command for fin ``index`` (1..4): angle setpoint in rad, enable."""
        if type(index) is int and 0 < index < 5 and (layout := self._fin_cmd[index]) is not None:
            return self._pack(layout, (angle_rad, enable), False)
        return self._encode(fin_command_name(index), {"Angle": angle_rad, "Enable": enable}, False)

    def encode_esc_status(
        self,
        rpm: float,
        current: float,
        voltage: float,
        temperature: float,
        *,
        overtemp: bool = False,
        overcurrent: bool = False,
        undervoltage: bool = False,
        stall: bool = False,
        watchdog: bool = False,
        saturate: bool = True,
    ) -> tuple[int, bytes]:
        """ESC_Status (rev/min, A, V, degC, fault bits).

        With ``saturate`` (default) measurements outside a field's range read full scale,
        as a real sensor field would; NaN/inf still raise.
        """
        values = (rpm, current, voltage, temperature, overtemp, overcurrent, undervoltage,
                  stall, watchdog)
        fast = self._esc_st
        if fast is not None:
            layout, order = fast
            return self._pack(layout, values if order is None else [values[i] for i in order],
                              saturate)
        return self._encode("ESC_Status", dict(zip(_ESC_STATUS_ARGS, values)), saturate)

    def encode_fin_status(
        self,
        index: int,
        angle_rad: float,
        *,
        stuck: bool = False,
        overload: bool = False,
        watchdog: bool = False,
        saturate: bool = True,
    ) -> tuple[int, bytes]:
        """FINn_Status for fin ``index`` (1..4): measured angle (rad) and fault bits."""
        values = (angle_rad, stuck, overload, watchdog)
        if type(index) is int and 0 < index < 5:
            fast = self._fin_st[index]
            if fast is not None:
                layout, order = fast
                return self._pack(
                    layout, values if order is None else [values[i] for i in order], saturate)
        return self._encode(fin_status_name(index), dict(zip(_FIN_STATUS_ARGS, values)),
                            saturate)

    def encode_heartbeat(
        self, state: DriverState | int | str, limit_flags: int = 0, limited_channels: int = 0
    ) -> tuple[int, bytes]:
        """Driver_Heartbeat: ``state`` (DriverState, its value or name such as "active"),
        ``limit_flags`` (OR of ``drivers.limits.Limit`` bits), ``limited_channels``
        (OR of ``CHANNEL_BITS``)."""
        if isinstance(state, str):
            try:
                state = DriverState[state.upper()]
            except KeyError:
                raise CodecError(f"unknown driver state {state!r}") from None
        values = (
            _int_field("State", state),
            _int_field("Limit_Flags", limit_flags),
            _int_field("Limited_Channels", limited_channels),
        )
        fast = self._hb
        if fast is not None:
            layout, order = fast
            return self._pack(layout, values if order is None else [values[i] for i in order],
                              False)
        return self._encode("Driver_Heartbeat", dict(zip(_HEARTBEAT_ARGS, values)), False)


# Signal names of the convenience encoders, in their argument order.
_ESC_STATUS_ARGS = ("RPM", "Current", "Voltage", "Temperature", "Fault_Overtemp",
                    "Fault_Overcurrent", "Fault_Undervoltage", "Fault_Stall", "Fault_Watchdog")
_FIN_STATUS_ARGS = ("Angle", "Fault_Stuck", "Fault_Overload", "Fault_Watchdog")
_HEARTBEAT_ARGS = ("State", "Limit_Flags", "Limited_Channels")


def _int_field(name: str, value: Any) -> int:
    if type(value) is int:
        return value
    if isinstance(value, bool) or not isinstance(value, int):
        raise CodecError(f"{name} must be an int, got {value!r}")
    return int(value)


def _to_dbc(msg: str, f: _Field, value: Any, saturate: bool) -> int | float:
    if f.is_bit:
        if value is True or value is False or value in (0, 1):
            return int(value)
        raise CodecError(f"{msg}.{f.name} is a bit: give a bool or 0/1, got {value!r}")
    if isinstance(value, (bool, str, bytes)):
        raise CodecError(f"{msg}.{f.name} must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):
        raise CodecError(f"{msg}.{f.name} must be a number, got {value!r}") from None
    if f.si_per_dbc != 1.0:
        v /= f.si_per_dbc
    if not math.isfinite(v):
        raise CodecError(f"{msg}.{f.name} must be finite, got {value!r}")
    if v < f.minimum:
        if not saturate and v < f.minimum - f.tolerance:
            raise CodecError(f"{msg}.{f.name} = {v!r} below the field minimum {f.minimum}")
        v = f.minimum
    elif v > f.maximum:
        if not saturate and v > f.maximum + f.tolerance:
            raise CodecError(f"{msg}.{f.name} = {v!r} above the field maximum {f.maximum}")
        v = f.maximum
    return v


# --------------------------------------------------------------------------- decoder


class FrameDecoder:
    """Checks and decodes received frames; rejected frames return ``None`` and are counted.

    Checks, in order (one reason counted per rejected frame): unknown id (or an extended id),
    DLC != 8, checksum, counter equal to the last accepted one of that id (a repeat or stale
    frame). A forward jump of the counter is accepted and counted as ``counter_gap``. Of the
    repeats, those with other bytes than the frame accepted are also counted as
    ``counter_clash`` and flagged in :attr:`clashed` until the next call: two senders on one
    id whose counters run together (a forger one frame ahead of a device silences it here;
    the consumer has to know).
    Never raises on any id / payload. Field values are not range-checked here: a frame
    with a valid checksum carrying, say, State = 200 decodes to 200 (plausibility is the
    consumer's job).
    """

    def __init__(self, db: Database | None = None,
                 counter_horizon: float = COUNTER_HORIZON) -> None:
        """``counter_horizon`` (s): after this long without any frame of an id (a valid
        checksum, accepted or not), its counter starts afresh (counted as
        ``counter_resync``): a 4-bit counter tells a repeat from a gap only within 15 frames,
        and an outage of 16 k frames ends on the value it began with (at 50 Hz: 1 in 16
        outages longer than 0.3 s). A sender whose counter froze is not silent: still a
        repeat."""
        self._db = db if db is not None else load_database()
        layouts = _layouts(self._db)
        self._by_id: dict[int, _Layout] = {lay.frame_id: lay for lay in layouts.values()}
        self._last_counter: dict[int, int] = {}
        self._last_data: dict[int, bytes] = {}
        self._last_t: dict[int, float] = {}
        self.counter_horizon = float(counter_horizon)
        self.clashed = False  # the last frame decoded was a repeat with other bytes
        self.counters: dict[str, int] = dict.fromkeys(DECODER_COUNTERS, 0)

    @property
    def database(self) -> Database:
        return self._db

    def reset(self, arbitration_id: int | None = None) -> None:
        """Forget the last counter of one id (or of all), e.g. after a device restart."""
        if arbitration_id is None:
            self._last_counter.clear()
            self._last_data.clear()
            self._last_t.clear()
        else:
            self._last_counter.pop(arbitration_id, None)
            self._last_data.pop(arbitration_id, None)
            self._last_t.pop(arbitration_id, None)

    def decode(
        self, arbitration_id: int, data: bytes, t: float, is_extended_id: bool = False
    ) -> Decoded | None:
        """Decode one received frame at time ``t`` (s); ``None`` if rejected."""
        self.clashed = False
        c = self.counters
        try:
            layout = None if is_extended_id else self._by_id.get(arbitration_id)
        except TypeError:  # unhashable id
            layout = None
        if layout is None:
            c["unknown_id"] += 1
            return None
        try:
            data = bytes(data)
        except (TypeError, ValueError):
            data = b""
        if len(data) != FRAME_DLC:
            c["bad_dlc"] += 1
            return None
        if data[7] != frame_checksum(layout.frame_id, data):
            c["bad_checksum"] += 1
            return None
        counter = data[6] >> 4
        fid = layout.frame_id
        last = self._last_counter.get(fid)
        seen = self._last_t.get(fid)
        self._last_t[fid] = t  # every frame of the id that passed its checksum: a frozen
        # counter keeps its sender from going silent, so it stays rejected
        if last is not None and seen is not None and t - seen > self.counter_horizon:
            c["counter_resync"] += 1  # silent for longer than the counter can tell
            last = None
        if last is not None:
            if counter == last:
                c["bad_counter"] += 1
                if data != self._last_data.get(layout.frame_id):
                    c["counter_clash"] += 1
                    self.clashed = True
                return None
            if counter != (last + 1) % COUNTER_MODULO:
                c["counter_gap"] += 1
        self._last_counter[layout.frame_id] = counter
        self._last_data[layout.frame_id] = data
        c["accepted"] += 1
        plan = layout.dec
        if plan is not None:
            signals = _unpack(plan, data, True)
            signals["Counter"] = counter
            return Decoded(layout.name, signals, t)
        # cantools' annotation also admits container lists and choice strings; without
        # decode_containers / decode_choices it returns a plain dict of numbers
        values = cast("dict[str, int | float]",
                      layout.message.decode(data, decode_choices=False))
        signals = {}
        for f in layout.fields:
            v = values[f.name]
            if f.is_bit:
                signals[f.name] = bool(v)
            elif f.si_per_dbc != 1.0:
                signals[f.name] = v * f.si_per_dbc
            else:
                signals[f.name] = v
        signals["Counter"] = counter
        return Decoded(layout.name, signals, t)

    def dbc_signals(self, arbitration_id: int, data: bytes,
                    is_extended_id: bool = False) -> tuple[str, dict[str, Any]] | None:
        """(message name, every signal in DBC units, Counter and Checksum included) of a
        frame of the DBC, as a bus monitor shows it; None for any other id or length.
        Stateless and checks nothing (a recording keeps bad frames too): no counter moves."""
        layout = None if is_extended_id else self._by_id.get(arbitration_id)
        if layout is None or len(data) != FRAME_DLC:
            return None
        if layout.dec is None:
            # a plain dict of numbers (see decode)
            values = cast("dict[str, int | float]",
                          layout.message.decode(bytes(data), decode_choices=False))
            return layout.name, dict(values)
        signals = _unpack(layout.dec, data, False)
        signals["Counter"] = data[6] >> 4
        signals["Checksum"] = data[7]
        return layout.name, signals


def _unpack(plan: tuple[tuple[Any, ...], ...], data: bytes, si: bool) -> dict[str, Any]:
    """The fields of a compiled decode plan cut out of one int (cantools' formulas, see
    _compile): in API units (``si``) or in the DBC's own."""
    out: dict[str, Any] = {}
    x = int.from_bytes(data, "little")
    for sname, kind, shift, mask, sign, scale, offset, k in plan:
        raw = (x >> shift) & mask
        if kind == _BIT:
            out[sname] = raw == 1
            continue
        if raw & sign:
            raw -= sign << 1
        if kind == _LIN:
            raw = raw * scale + offset
        out[sname] = raw * k if (si and k != 1.0) else raw
    return out


# --------------------------------------------------------------------------- fin mixing


def mix_fins(delta_s: float, delta_r: float) -> tuple[float, float, float, float]:
    """(δ_s, δ_r) -> (FIN1, FIN2, FIN3, FIN4) angles, rad: both rudder fins = δ_r,
    both stern planes = δ_s (same sign convention for both fins of a pair)."""
    return (delta_r, delta_r, delta_s, delta_s)


def unmix_fins(f1: float, f2: float, f3: float, f4: float) -> tuple[float, float]:
    """(FIN1..FIN4) angles -> (δ_s, δ_r): the average of each pair, rad."""
    return (0.5 * (f3 + f4), 0.5 * (f1 + f2))


# --------------------------------------------------------------------------- ceilings


class Ceilings(NamedTuple):
    """Hardware ceilings and wire resolutions, read from the command fields of ``auv.dbc``."""

    n_max: float  # rev/min: |ESC_Command.RPM_Setpoint| range
    delta_max: float  # rad: |FINk_Command.Angle| range (smallest of the four)
    n_resolution: float  # rev/min per bit
    delta_resolution: float  # rad per bit (largest of the four)


def wire_field(msg_name: str, sig_name: str) -> tuple[float, float, float]:
    """(ceiling, resolution, SI per DBC unit) of a command field."""
    sig = load_database().get_message_by_name(msg_name).get_signal_by_name(sig_name)
    if sig.minimum is None or sig.maximum is None:  # the ceiling is the field's DBC range
        raise CodecError(f"{msg_name}.{sig_name}: the DBC gives no minimum / maximum")
    lo, hi = float(sig.minimum), float(sig.maximum)
    # _SI_PER_DBC is the one place where API units differ from DBC units.
    si = _SI_PER_DBC.get(sig_name, 1.0)
    return min(abs(lo), abs(hi)), abs(float(sig.scale)), si


@lru_cache(maxsize=1)
def hardware_ceilings() -> Ceilings:
    """The ceilings no configured limit may exceed (what the command fields can carry)."""
    n_ceil, n_res, n_si = wire_field("ESC_Command", "RPM_Setpoint")
    fins = [wire_field(fin_command_name(i), "Angle") for i in (1, 2, 3, 4)]
    return Ceilings(
        n_ceil * n_si,
        min(c * si for c, _, si in fins),
        n_res * n_si,
        max(r * si for _, r, si in fins),
    )
