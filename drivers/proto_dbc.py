"""The rig's own protocol (``drivers/auv.dbc``) behind the codec interface of
:mod:`drivers.protocol`: a thin wrapper of :class:`~drivers.codec.FrameEncoder` and
:class:`~drivers.codec.FrameDecoder`, byte-identical to using them directly.

Standard 11-bit ids, DLC 8, a 4-bit rolling counter and CRC-8 in every frame. Commands 0x100
(ESC_Command, rev/min, 0.1 per bit), 0x101..0x104 (FINk_Command, 0.01 deg per bit), status
0x200..0x204, Driver_Heartbeat 0x300. The DBC decoder's counters are the driver's ``rx.*``
counters unprefixed (``rx.unknown_id``, ``rx.bad_checksum``, ...), as before protocols existed.
"""

from __future__ import annotations

from typing import Any

from drivers.codec import (
    COUNTER_MODULO,
    FrameDecoder,
    FrameEncoder,
    fin_command_name,
    fin_status_name,
    load_database,
)
from drivers.protocol import (
    DeviceCodec,
    DeviceRx,
    DriverCodec,
    RxEvent,
    Status,
    Wire,
    WireFrame,
    quantize_toward_zero,
)

__all__ = ["DbcDriverCodec", "DbcDeviceCodec", "ESC_FAULT_SIGNALS", "FIN_FAULT_SIGNALS"]

ESC_FAULT_SIGNALS = ("Fault_Overtemp", "Fault_Overcurrent", "Fault_Undervoltage",
                     "Fault_Stall", "Fault_Watchdog")
FIN_FAULT_SIGNALS = ("Fault_Stuck", "Fault_Overload", "Fault_Watchdog")
_IGNORED = RxEvent("ignored")


def _status_ids() -> dict[int, int]:
    db = load_database()
    ids = {db.get_message_by_name("ESC_Status").frame_id: 0}
    ids.update({db.get_message_by_name(fin_status_name(i)).frame_id: i for i in (1, 2, 3, 4)})
    return ids


class DbcDriverCodec(DriverCodec):
    """Driver side: ESC_Command / FINk_Command / Driver_Heartbeat out, status frames in."""

    name = "dbc"

    def __init__(self, devices: frozenset[int]) -> None:
        super().__init__(devices)
        self.enc = FrameEncoder()
        self.dec = FrameDecoder(self.enc.database)
        self.counters = self.dec.counters
        self._heard = _status_ids()
        db = self.enc.database
        self._own = frozenset(db.get_message_by_name(m).frame_id for m in (
            "ESC_Command", *(fin_command_name(i) for i in (1, 2, 3, 4)), "Driver_Heartbeat"))
        self._names = {fin_status_name(i): i for i in (1, 2, 3, 4)}
        self._names["ESC_Status"] = 0
        from drivers.codec import hardware_ceilings, wire_field

        ceil = hardware_ceilings()
        self._n_res = ceil.n_resolution
        (self._f_res, self._f_si), = {wire_field(fin_command_name(i), "Angle")[1:]
                                      for i in (1, 2, 3, 4)}
        self._wire = Wire(ceil.n_max, ceil.n_resolution, ceil.delta_max, ceil.delta_resolution)

    def wire(self) -> Wire:
        return self._wire

    def quantize_n(self, n: float) -> float:
        return quantize_toward_zero(n, self._n_res)

    def quantize_fin(self, angle: float) -> float:
        si = self._f_si  # fins are quantized in DBC units (deg)
        return quantize_toward_zero(angle / si, self._f_res) * si

    def encode_esc(self, t: float, n: float) -> list[WireFrame]:
        return [WireFrame(*self.enc.encode_esc_command(n, True))]

    def encode_fins(self, t: float, angles: tuple[float, ...]) -> list[WireFrame]:
        enc = self.enc.encode_fin_command
        return [WireFrame(*enc(i + 1, a, True)) for i, a in enumerate(angles)]

    def encode_heartbeat(self, t: float, state: int, limit_flags: int,
                         limited_channels: int) -> list[WireFrame]:
        return [WireFrame(*self.enc.encode_heartbeat(state, limit_flags, limited_channels))]

    def claims(self, arbitration_id: int, is_extended_id: bool) -> bool:
        return not is_extended_id  # the catch-all: unknown standard ids are counted here

    def is_own(self, arbitration_id: int, is_extended_id: bool) -> bool:
        try:
            return not is_extended_id and arbitration_id in self._own
        except TypeError:
            return False

    def decode(self, t: float, arbitration_id: int, data: bytes,
               is_extended_id: bool) -> RxEvent:
        d = self.dec.decode(arbitration_id, data, t, is_extended_id)
        try:
            heard = self._heard.get(arbitration_id)
        except TypeError:
            heard = None
        if d is None:
            return RxEvent("rejected", None, heard, self.dec.clashed)
        idx = self._names.get(d.name)
        if idx is None:
            return _IGNORED
        sig = d.signals
        values: tuple[float | None, ...]
        if idx == 0:
            values = (sig["RPM"], sig["Current"], sig["Voltage"], sig["Temperature"])
            faults = tuple(sig[k] for k in ESC_FAULT_SIGNALS)
        else:
            values = (sig["Angle"],)
            faults = tuple(sig[k] for k in FIN_FAULT_SIGNALS)
        return RxEvent("accepted", Status(idx, values, faults, any(faults), sig["Counter"],
                                          COUNTER_MODULO), heard)

    def rx_counters(self) -> dict[str, int]:
        return dict(self.dec.counters)


class DbcDeviceCodec(DeviceCodec):
    """Device side: commands and the heartbeat in, ESC_Status / FINk_Status out."""

    name = "dbc"

    def __init__(self, devices: frozenset[int]) -> None:
        super().__init__(devices)
        self.enc = FrameEncoder()
        self.dec = FrameDecoder(self.enc.database)
        self.counters = self.dec.counters
        db = load_database()
        self._cmd_ids = {db.get_message_by_name("ESC_Command").frame_id: 0}
        self._cmd_ids.update({db.get_message_by_name(fin_command_name(i)).frame_id: i
                              for i in (1, 2, 3, 4)})
        self._cmd_names = {"ESC_Command": 0}
        self._cmd_names.update({fin_command_name(i): i for i in (1, 2, 3, 4)})
        self._hb_id = db.get_message_by_name("Driver_Heartbeat").frame_id
        self._status_names = ("ESC_Status",) + tuple(fin_status_name(i) for i in (1, 2, 3, 4))
        self._last_good: list[int | None] = [None] * 5

    def claims(self, arbitration_id: int, is_extended_id: bool) -> bool:
        return not is_extended_id

    def peek_device(self, arbitration_id: int, is_extended_id: bool) -> int | None:
        if is_extended_id:
            return None
        try:
            return self._cmd_ids.get(arbitration_id)
        except TypeError:  # unhashable id: the decoder counts it as unknown
            return None

    def decode(self, t: float, arbitration_id: int, data: bytes,
               is_extended_id: bool) -> DeviceRx | None:
        d = self.dec.decode(arbitration_id, data, t, is_extended_id)
        if d is None:
            return None
        dev = self._cmd_names.get(d.name)
        if dev is None:
            return DeviceRx(heartbeat=d.name == "Driver_Heartbeat")
        sig = d.signals
        enable = bool(sig["Enable"])
        value = (sig["RPM_Setpoint"] if dev == 0 else sig["Angle"]) if enable else 0.0
        return DeviceRx(((dev, value, enable),))

    def is_step_mark(self, arbitration_id: int, data: bytes, is_extended_id: bool) -> bool:
        return arbitration_id == self._hb_id

    def can_repeat(self, device: int) -> bool:
        return self._last_good[device] is not None

    def _finish(self, device: int, frame: tuple[int, bytes], saved: int | None,
                corrupt: str | None, rng: Any) -> list[WireFrame]:
        fid, data = frame
        if saved is not None:
            self.enc.counters[self._status_names[device]] = saved
        if corrupt == "checksum":
            b = bytearray(data)
            b[7] ^= rng.randrange(1, 256)
            data = bytes(b)
        elif corrupt is None:
            self._last_good[device] = data[6] >> 4
        return [WireFrame(fid, data)]

    def _repeat(self, device: int, corrupt: str | None) -> int | None:
        if corrupt != "counter":
            return None
        name = self._status_names[device]
        saved = self.enc.counters[name]
        self.enc.counters[name] = self._last_good[device]  # type: ignore[assignment]
        return saved

    def esc_status(self, t: float, n: float, current: float, voltage: float,
                   temperature: float, faults: tuple[bool, ...], corrupt: str | None,
                   rng: Any) -> list[WireFrame]:
        saved = self._repeat(0, corrupt)
        ot, oc, uv, stall, wd = faults
        frame = self.enc.encode_esc_status(n, current, voltage, temperature, overtemp=ot,
                                           overcurrent=oc, undervoltage=uv, stall=stall,
                                           watchdog=wd)
        return self._finish(0, frame, saved, corrupt, rng)

    def fin_status(self, t: float, index: int, angle: float, faults: tuple[bool, ...],
                   corrupt: str | None, rng: Any) -> list[WireFrame]:
        saved = self._repeat(index, corrupt)
        stuck, overload, wd = faults
        frame = self.enc.encode_fin_status(index, angle, stuck=stuck, overload=overload,
                                           watchdog=wd)
        return self._finish(index, frame, saved, corrupt, rng)

    def rx_counters(self) -> dict[str, int]:
        return dict(self.dec.counters)
