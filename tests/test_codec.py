"""drivers.codec and drivers/auv.dbc: layouts, round trips, rejection, cantools interop."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import codec
from drivers.codec import (
    CHANNEL_BITS,
    DECODER_COUNTERS,
    CodecError,
    Decoded,
    DriverState,
    FrameDecoder,
    FrameEncoder,
    crc8_j1850,
    frame_checksum,
    load_database,
    mix_fins,
    unmix_fins,
)
from drivers.limits import Limit

DB = load_database()
MESSAGES = [m.name for m in DB.messages]
AUTO = ("Counter", "Checksum")
DEG = math.pi / 180.0

COMMANDS = ["ESC_Command"] + [f"FIN{i}_Command" for i in range(1, 5)]
STATUSES = ["ESC_Status"] + [f"FIN{i}_Status" for i in range(1, 5)]


def _si_factor(signal_name: str) -> float:
    return DEG if signal_name == "Angle" else 1.0


def _payload_signals(name: str) -> list:
    return [s for s in DB.get_message_by_name(name).signals if s.name not in AUTO]


def _is_bit(sig) -> bool:
    return sig.length == 1 and sig.scale == 1 and sig.offset == 0


def _raw_range(sig) -> tuple[float, float]:
    if sig.is_signed:
        lo, hi = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    else:
        lo, hi = 0, (1 << sig.length) - 1
    return lo * sig.scale + sig.offset, hi * sig.scale + sig.offset


# ----------------------------------------------------------------------------- CRC-8


# AUTOSAR SWS CRC Library, CRC8 (SAE J1850) check values, plus the catalogue check value.
CRC_VECTORS = [
    ("313233343536373839", 0x4B),  # b"123456789"
    ("00000000", 0x59),
    ("F20183", 0x37),
    ("0FAA0055", 0x79),
    ("00FF5511", 0xB8),
    ("332255AABBCCDDEEFF", 0xCB),
    ("926B55", 0x8C),
    ("FFFFFFFF", 0x74),
    ("", 0x00),
]


@pytest.mark.parametrize(("hexdata", "expected"), CRC_VECTORS)
def test_crc8_j1850_vectors(hexdata: str, expected: int) -> None:
    assert crc8_j1850(bytes.fromhex(hexdata)) == expected


def _crc8_bitwise(data: bytes) -> int:
    crc = 0xFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


@given(st.binary(max_size=16))
@settings(max_examples=200, deadline=None)
def test_crc8_table_matches_bitwise(data: bytes) -> None:
    assert crc8_j1850(data) == _crc8_bitwise(data)


@given(st.integers(0, 0x7FF), st.binary(min_size=8, max_size=8))
@settings(max_examples=200, deadline=None)
def test_frame_checksum_covers_id_and_seven_bytes(arb_id: int, data: bytes) -> None:
    assert frame_checksum(arb_id, data) == crc8_j1850(arb_id.to_bytes(2, "big") + data[:7])


# ----------------------------------------------------------------------------- the DBC


def test_database_is_cached() -> None:
    assert load_database() is load_database()


def test_frames_are_classic_standard_dlc8_and_prioritised() -> None:
    ids = {m.name: m.frame_id for m in DB.messages}
    assert sorted(ids) == sorted(COMMANDS + STATUSES + ["Driver_Heartbeat"])
    for m in DB.messages:
        assert m.length == 8 and not m.is_extended_frame and not m.is_fd
        assert 0 <= m.frame_id <= 0x7FF
        assert m.comment, f"{m.name} has no CM_ comment"
        sig = {s.name: s for s in m.signals}
        assert (sig["Counter"].start, sig["Counter"].length) == (52, 4)
        assert (sig["Checksum"].start, sig["Checksum"].length) == (56, 8)
        for s in m.signals:
            assert s.comment, f"{m.name}.{s.name} has no CM_ comment"
    assert max(ids[n] for n in COMMANDS) < min(ids[n] for n in STATUSES)
    assert max(ids[n] for n in STATUSES) < ids["Driver_Heartbeat"]


def test_every_signal_range_fits_its_field() -> None:
    """DBC [min, max] lies inside what the raw bits can hold: no overflow at a ceiling."""
    for m in DB.messages:
        for s in m.signals:
            lo, hi = _raw_range(s)
            assert s.minimum is not None and s.maximum is not None, f"{m.name}.{s.name}"
            assert lo - 1e-9 <= s.minimum <= s.maximum <= hi + 1e-9, f"{m.name}.{s.name}"
            # cantools itself encodes both ends (strict range check, no bitstruct overflow).
            values = {x.name: (x.minimum if x is s else max(x.minimum, 0)) for x in m.signals}
            m.encode(values, strict=True)
            values[s.name] = s.maximum
            m.encode(values, strict=True)


@pytest.mark.parametrize(
    ("message", "signal", "ceiling", "resolution", "unit"),
    [
        ("ESC_Command", "RPM_Setpoint", 2000.0, 0.1, "rev/min"),
        ("ESC_Status", "RPM", 2000.0, 0.1, "rev/min"),
        *[(f"FIN{i}_Command", "Angle", 45.0, 0.01, "deg") for i in range(1, 5)],
        *[(f"FIN{i}_Status", "Angle", 45.0, 0.01, "deg") for i in range(1, 5)],
    ],
)
def test_setpoint_fields_cover_hardware_ceiling(message, signal, ceiling, resolution, unit):
    s = DB.get_message_by_name(message).get_signal_by_name(signal)
    assert s.is_signed and s.unit == unit
    assert s.scale <= resolution + 1e-12
    assert s.minimum <= -ceiling and s.maximum >= ceiling


def test_status_field_scalings() -> None:
    m = DB.get_message_by_name("ESC_Status")
    cur, volt, temp = (m.get_signal_by_name(n) for n in ("Current", "Voltage", "Temperature"))
    assert (cur.scale, cur.unit) == (0.01, "A")
    assert (volt.scale, volt.unit) == (0.01, "V")
    assert (temp.scale, temp.offset, temp.unit) == (0.5, -40, "degC")
    assert temp.minimum <= -40
    assert m.senders == ["ESC"]


def test_value_tables() -> None:
    state = DB.get_message_by_name("Driver_Heartbeat").get_signal_by_name("State")
    assert {int(k): str(v) for k, v in state.choices.items()} == {
        0: "init",
        1: "active",
        2: "neutral_watchdog",
        3: "fault",
    }
    assert {int(k): str(v) for k, v in state.choices.items()} == {
        s.value: s.name.lower() for s in DriverState
    }
    flags = DB.get_message_by_name("Driver_Heartbeat").get_signal_by_name("Limit_Flags")
    assert flags.maximum == int(Limit.NONFINITE | Limit.SIGN | Limit.MAGNITUDE | Limit.RATE
                                | Limit.DWELL)


def test_fin_roles_documented_in_dbc() -> None:
    comments = {n.name: n.comment for n in DB.nodes}
    for i, role in enumerate(codec.FIN_ROLES, 1):
        words = role.replace("_", " ")
        assert words in comments[f"FIN{i}"].lower(), (i, role)
        assert words.split()[0] in DB.get_message_by_name(f"FIN{i}_Command").comment.lower()


# ----------------------------------------------------------------------------- round trips


def _edge_values(sig) -> list[float]:
    """DBC-unit values at the limits and edges of one field."""
    if _is_bit(sig):
        return [0, 1]
    lo, hi, q, off = float(sig.minimum), float(sig.maximum), float(sig.scale), sig.offset
    mid = round(((lo + hi) / 2 - off) / q) * q + off  # on the resolution grid
    vals = {lo, hi, lo + q, hi - q, mid}
    if lo <= 0 <= hi:
        vals |= {0.0}
        if hi >= q:
            vals |= {q}
        if lo <= -q:
            vals |= {-q}
    return sorted(vals)


def _default_values(name: str) -> dict[str, float]:
    out = {}
    for s in _payload_signals(name):
        v = 0.0 if s.minimum <= 0 <= s.maximum else float(s.minimum)
        out[s.name] = int(v) if _is_bit(s) else v
    return out


def _api(sig_name: str, dbc_value: float):
    return dbc_value * _si_factor(sig_name)


def _cases():
    for name in MESSAGES:
        sigs = _payload_signals(name)
        # all at min, all at max
        yield name, {s.name: (int(s.minimum) if _is_bit(s) else float(s.minimum)) for s in sigs}
        yield name, {s.name: (int(s.maximum) if _is_bit(s) else float(s.maximum)) for s in sigs}
        for s in sigs:
            for v in _edge_values(s):
                vals = _default_values(name)
                vals[s.name] = v
                yield name, vals


CASES = list(_cases())


@pytest.mark.parametrize(("name", "dbc_values"), CASES, ids=[f"{n}-{i}" for i, (n, _) in
                                                            enumerate(CASES)])
def test_round_trip_every_frame_at_edges(name: str, dbc_values: dict[str, float]) -> None:
    enc, dec = FrameEncoder(), FrameDecoder()
    api_values = {k: (bool(v) if isinstance(v, int) else _api(k, v)) for k, v in
                  dbc_values.items()}
    arb_id, data = enc.encode(name, **api_values)
    assert arb_id == DB.get_message_by_name(name).frame_id
    assert isinstance(data, bytes) and len(data) == 8
    got = dec.decode(arb_id, data, 12.5)
    assert isinstance(got, Decoded)
    assert got.name == name and got.t == 12.5
    assert got.signals["Counter"] == 0
    assert set(got.signals) == set(api_values) | {"Counter"}
    msg = DB.get_message_by_name(name)
    for k, v in api_values.items():
        if isinstance(v, bool):
            assert got.signals[k] is v
        else:
            # Values on the resolution grid come back to within float rounding.
            half_step = msg.get_signal_by_name(k).scale * _si_factor(k) * 1e-6
            assert got.signals[k] == pytest.approx(v, abs=half_step), k
    assert dec.counters["accepted"] == 1


@given(data=st.data())
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_round_trip_quantises_to_nearest_step(data) -> None:
    name = data.draw(st.sampled_from(MESSAGES))
    enc, dec = FrameEncoder(), FrameDecoder()
    values = {}
    for s in _payload_signals(name):
        if _is_bit(s):
            values[s.name] = data.draw(st.booleans())
        else:
            v = data.draw(st.floats(float(s.minimum), float(s.maximum)))
            values[s.name] = v * _si_factor(s.name)
    got = dec.decode(*enc.encode(name, **values), 0.0)
    assert got is not None
    msg = DB.get_message_by_name(name)
    for k, v in values.items():
        if isinstance(v, bool):
            assert got.signals[k] is v
        else:
            half = msg.get_signal_by_name(k).scale * _si_factor(k) / 2
            assert abs(got.signals[k] - v) <= half * (1 + 1e-9), k


def test_angles_cross_the_api_in_radians() -> None:
    enc, dec = FrameEncoder(), FrameDecoder()
    arb_id, data = enc.encode_fin_command(2, math.radians(13.6), True)
    assert DB.decode_message(arb_id, data)["Angle"] == pytest.approx(13.6, abs=1e-9)
    assert dec.decode(arb_id, data, 0.0).signals["Angle"] == pytest.approx(
        math.radians(13.6), abs=1e-12
    )
    # +-45 deg hardware ceiling given in radians encodes despite float noise
    for sign in (1, -1):
        a = sign * math.radians(45.0)
        got = dec.decode(*enc.encode_fin_command(2, a, True), 0.0)
        assert got.signals["Angle"] == pytest.approx(a, abs=1e-12)


def test_convenience_encoders_match_generic_encode() -> None:
    a, b = FrameEncoder(), FrameEncoder()
    assert a.encode_esc_command(1525.0, True) == b.encode(
        "ESC_Command", RPM_Setpoint=1525.0, Enable=True
    )
    for i in range(1, 5):
        assert a.encode_fin_command(i, -0.2, False) == b.encode(
            f"FIN{i}_Command", Angle=-0.2, Enable=False
        )
        assert a.encode_fin_status(i, 0.1, stuck=True) == b.encode(
            f"FIN{i}_Status", Angle=0.1, Fault_Stuck=True, Fault_Overload=False,
            Fault_Watchdog=False,
        )
    assert a.encode_esc_status(-12.3, 1.5, 29.6, 25.0, stall=True, watchdog=True) == b.encode(
        "ESC_Status", RPM=-12.3, Current=1.5, Voltage=29.6, Temperature=25.0,
        Fault_Overtemp=False, Fault_Overcurrent=False, Fault_Undervoltage=False,
        Fault_Stall=True, Fault_Watchdog=True,
    )
    flags = Limit.RATE | Limit.MAGNITUDE
    chans = CHANNEL_BITS["ESC"] | CHANNEL_BITS["FIN3"]
    assert a.encode_heartbeat("neutral_watchdog", flags, chans) == b.encode(
        "Driver_Heartbeat", State=2, Limit_Flags=int(flags), Limited_Channels=chans
    )
    assert a.encode_heartbeat(DriverState.FAULT)[1][0] == 3


def test_heartbeat_decodes_state_and_flags() -> None:
    enc, dec = FrameEncoder(), FrameDecoder()
    flags = Limit.SIGN | Limit.DWELL
    got = dec.decode(*enc.encode_heartbeat(DriverState.ACTIVE, flags, CHANNEL_BITS["ESC"]), 1.0)
    assert got.signals["State"] == DriverState.ACTIVE
    assert Limit(got.signals["Limit_Flags"]) == flags
    assert got.signals["Limited_Channels"] == 1


def test_status_encoders_saturate_measurements_but_commands_do_not() -> None:
    enc, dec = FrameEncoder(), FrameDecoder()
    got = dec.decode(*enc.encode_esc_status(2500.0, -50.0, 48.0, 120.0), 0.0)
    assert got.signals["RPM"] == pytest.approx(2000.0)
    assert got.signals["Current"] == pytest.approx(-10.24)
    assert got.signals["Voltage"] == pytest.approx(40.95)
    assert got.signals["Temperature"] == pytest.approx(87.5)
    got = dec.decode(*enc.encode_fin_status(1, math.radians(60.0)), 0.0)
    assert got.signals["Angle"] == pytest.approx(math.radians(45.0))
    with pytest.raises(CodecError, match="above the field maximum"):
        enc.encode_esc_status(2500.0, 0.0, 30.0, 20.0, saturate=False)
    with pytest.raises(CodecError, match="RPM_Setpoint.*above"):
        enc.encode_esc_command(2000.1, True)
    with pytest.raises(CodecError, match="Angle.*below"):
        enc.encode_fin_command(1, math.radians(-45.02), True)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda e: e.encode("NoSuch", X=1), "unknown message"),
        (lambda e: e.encode("ESC_Command", RPM_Setpoint=1.0), r"missing signals \['Enable'\]"),
        (lambda e: e.encode("ESC_Command", RPM_Setpoint=1.0, Enable=1, Counter=3),
         r"unexpected signals \['Counter'\]"),
        (lambda e: e.encode_esc_command(float("nan"), True), "finite"),
        (lambda e: e.encode_esc_command(float("inf"), True), "finite"),
        (lambda e: e.encode_esc_command("100", True), "number"),
        (lambda e: e.encode_esc_command(100.0, 2), "bit"),
        (lambda e: e.encode_fin_command(0, 0.0, True), "fin index"),
        (lambda e: e.encode_fin_command(5, 0.0, True), "fin index"),
        (lambda e: e.encode_fin_command(True, 0.0, True), "fin index"),
        (lambda e: e.encode_heartbeat("sleeping"), "unknown driver state"),
        (lambda e: e.encode_heartbeat(4), "State.*above"),
        (lambda e: e.encode_heartbeat(1, 1.5), "Limit_Flags must be an int"),
        (lambda e: e.encode_heartbeat(1, 32), "Limit_Flags.*above"),
    ],
)
def test_encoder_rejects_programming_errors(call, match) -> None:
    enc = FrameEncoder()
    with pytest.raises(CodecError, match=match):
        call(enc)
    assert issubclass(CodecError, ValueError)


def test_encoder_counters_roll_mod_16_per_message() -> None:
    enc = FrameEncoder()
    seen = [enc.encode_esc_command(0.0, False)[1][6] >> 4 for _ in range(35)]
    assert seen == [i % 16 for i in range(35)]
    # another message has its own counter
    assert enc.encode_fin_command(1, 0.0, False)[1][6] >> 4 == 0
    assert enc.encode_fin_command(2, 0.0, False)[1][6] >> 4 == 0


def test_decoder_accepts_a_wrapping_stream_without_gaps() -> None:
    enc, dec = FrameEncoder(), FrameDecoder()
    for k in range(40):
        assert dec.decode(*enc.encode_esc_command(float(k), True), k * 0.01) is not None
    assert dec.counters["accepted"] == 40
    assert dec.counters["counter_gap"] == 0


# ----------------------------------------------------------------------------- rejection


def _only(counters: dict[str, int], **expected: int) -> None:
    assert counters == {k: expected.get(k, 0) for k in DECODER_COUNTERS}


def test_repeated_frame_is_rejected_as_bad_counter() -> None:
    enc, dec = FrameEncoder(), FrameDecoder()
    frame = enc.encode_esc_command(100.0, True)
    assert dec.decode(*frame, 0.0) is not None
    assert dec.decode(*frame, 0.01) is None
    _only(dec.counters, accepted=1, bad_counter=1)
    # the next frame is fine again
    assert dec.decode(*enc.encode_esc_command(101.0, True), 0.02) is not None
    _only(dec.counters, accepted=2, bad_counter=1)


def test_a_repeated_counter_with_other_bytes_is_counted_and_flagged_as_a_clash() -> None:
    """Two senders on one id whose counters run together: the second frame with the first's
    counter but other bytes is a repeat (rejected) and a ``counter_clash``, flagged in
    ``clashed`` for the consumer (a forger one frame ahead of a device silences it here);
    the same frame again is only a repeat."""
    dev, forger, dec = FrameEncoder(), FrameEncoder(), FrameDecoder()
    lie = forger.encode_esc_status(387.3, 1.0, 24.0, 25.0)
    own = dev.encode_esc_status(1360.0, 1.0, 24.0, 25.0)
    assert lie[1][6] >> 4 == own[1][6] >> 4  # the same counter value
    assert dec.decode(*lie, 0.0).signals["RPM"] == pytest.approx(387.3)
    assert not dec.clashed
    assert dec.decode(*own, 0.0) is None and dec.clashed
    _only(dec.counters, accepted=1, bad_counter=1, counter_clash=1)
    assert dec.decode(*lie, 0.01) is None and not dec.clashed  # the same frame again
    _only(dec.counters, accepted=1, bad_counter=2, counter_clash=1)


def test_counter_is_tracked_per_id() -> None:
    enc, dec = FrameEncoder(), FrameDecoder()
    # FIN1 and FIN2 both start at counter 0: not a repeat of each other
    assert dec.decode(*enc.encode_fin_command(1, 0.0, True), 0.0) is not None
    assert dec.decode(*enc.encode_fin_command(2, 0.0, True), 0.0) is not None
    _only(dec.counters, accepted=2)


def test_forward_jump_is_accepted_and_counted_as_gap() -> None:
    enc, dec = FrameEncoder(), FrameDecoder()
    frames = [enc.encode_fin_command(3, 0.01 * k, True) for k in range(6)]
    assert dec.decode(*frames[0], 0.0) is not None
    assert dec.decode(*frames[4], 0.1) is not None  # 1..3 lost
    assert dec.decode(*frames[5], 0.2) is not None
    _only(dec.counters, accepted=3, counter_gap=1)


def test_reset_forgets_last_counter() -> None:
    enc, dec = FrameEncoder(), FrameDecoder()
    frame = enc.encode_esc_command(0.0, True)
    dec.decode(*frame, 0.0)
    dec.reset(frame[0])
    assert dec.decode(*frame, 1.0) is not None
    dec.reset()
    assert dec.decode(*frame, 2.0) is not None
    _only(dec.counters, accepted=3)


def test_every_single_bit_error_is_rejected_as_bad_checksum() -> None:
    enc = FrameEncoder()
    arb_id, data = enc.encode_esc_status(1234.5, 2.5, 29.0, 30.0)
    n = 0
    for byte in range(8):
        for bit in range(8):
            dec = FrameDecoder()
            bad = bytearray(data)
            bad[byte] ^= 1 << bit
            assert dec.decode(arb_id, bytes(bad), 0.0) is None
            _only(dec.counters, bad_checksum=1)
            n += 1
    assert n == 64


def test_checksum_binds_the_id() -> None:
    """A valid ESC_Command payload presented under another id fails the checksum."""
    enc, dec = FrameEncoder(), FrameDecoder()
    _, data = enc.encode_esc_command(500.0, True)
    fin1 = DB.get_message_by_name("FIN1_Command").frame_id
    assert dec.decode(fin1, data, 0.0) is None
    _only(dec.counters, bad_checksum=1)


@pytest.mark.parametrize("length", [0, 1, 7, 9, 64])
def test_wrong_dlc_is_rejected(length: int) -> None:
    enc, dec = FrameEncoder(), FrameDecoder()
    arb_id, data = enc.encode_esc_command(0.0, True)
    payload = (data * 8)[:length]
    assert dec.decode(arb_id, payload, 0.0) is None
    _only(dec.counters, bad_dlc=1)


@pytest.mark.parametrize("arb_id", [0x000, 0x0FF, 0x105, 0x1FF, 0x205, 0x301, 0x7FF, 0x1ABCDEF])
def test_unknown_id_is_rejected(arb_id: int) -> None:
    dec = FrameDecoder()
    assert dec.decode(arb_id, bytes(8), 0.0) is None
    _only(dec.counters, unknown_id=1)


def test_extended_id_is_not_a_standard_frame() -> None:
    enc, dec = FrameEncoder(), FrameDecoder()
    arb_id, data = enc.encode_esc_command(0.0, True)
    assert dec.decode(arb_id, data, 0.0, is_extended_id=True) is None
    _only(dec.counters, unknown_id=1)


def test_rejection_order_is_id_dlc_checksum_counter() -> None:
    enc, dec = FrameEncoder(), FrameDecoder()
    arb_id, data = enc.encode_esc_command(0.0, True)
    dec.decode(arb_id, data, 0.0)
    dec.decode(arb_id, data[:7], 0.0)  # also a repeat and a bad checksum: DLC wins
    bad = bytes(data[:7]) + bytes([data[7] ^ 1])
    dec.decode(arb_id, bad, 0.0)  # also a repeat: checksum wins
    _only(dec.counters, accepted=1, bad_dlc=1, bad_checksum=1)


KNOWN_IDS = [m.frame_id for m in DB.messages]


@given(
    frames=st.lists(
        st.tuples(
            st.one_of(st.sampled_from(KNOWN_IDS), st.integers(-(2**31), 2**31)),
            st.binary(max_size=12),
            st.booleans(),  # fix up the checksum so decoding goes deeper
            st.booleans(),  # extended id flag
        ),
        max_size=30,
    )
)
@settings(max_examples=200, deadline=None)
def test_arbitrary_frames_never_raise(frames) -> None:
    dec = FrameDecoder()
    for arb_id, data, fix_crc, ext in frames:
        if fix_crc and len(data) == 8:
            data = data[:7] + bytes([frame_checksum(arb_id & 0xFFFF, data)])
        got = dec.decode(arb_id, data, 0.0, is_extended_id=ext)
        assert got is None or isinstance(got, Decoded)
    c = dec.counters
    rejected = c["unknown_id"] + c["bad_dlc"] + c["bad_checksum"] + c["bad_counter"]
    assert rejected + c["accepted"] == len(frames)
    assert c["counter_gap"] <= c["accepted"]


@given(st.sampled_from(KNOWN_IDS), st.binary(min_size=7, max_size=7))
@settings(max_examples=200, deadline=None)
def test_any_payload_with_valid_checksum_decodes(arb_id: int, body: bytes) -> None:
    """Out-of-range field values (e.g. State 200) decode to numbers; they never raise."""
    dec = FrameDecoder()
    got = dec.decode(arb_id, body + bytes([frame_checksum(arb_id, body)]), 3.0)
    assert isinstance(got, Decoded)
    assert all(isinstance(v, (int, float, bool)) for v in got.signals.values())


@pytest.mark.parametrize("data", [None, 12345, "abcdefgh", [1, 2, 300, 4, 5, 6, 7, 8], object()])
def test_non_bytes_payload_counts_as_bad_dlc(data) -> None:
    dec = FrameDecoder()
    assert dec.decode(0x100, data, 0.0) is None
    _only(dec.counters, bad_dlc=1)


def test_unhashable_id_counts_as_unknown() -> None:
    dec = FrameDecoder()
    assert dec.decode([0x100], bytes(8), 0.0) is None
    _only(dec.counters, unknown_id=1)


# ----------------------------------------------------------------------------- cantools interop


@pytest.mark.parametrize(("name", "dbc_values"), CASES[::3])
def test_cantools_reads_our_frames(name: str, dbc_values: dict[str, float]) -> None:
    """A DBC tool reading a capture sees the same values (DBC units: degrees)."""
    enc = FrameEncoder()
    api_values = {k: (bool(v) if isinstance(v, int) else _api(k, v)) for k, v in
                  dbc_values.items()}
    for _ in range(3):  # a few counter values
        arb_id, data = enc.encode(name, **api_values)
        got = DB.decode_message(arb_id, data, decode_choices=False)
        msg = DB.get_message_by_name(name)
        for k, v in dbc_values.items():
            assert got[k] == pytest.approx(v, abs=msg.get_signal_by_name(k).scale * 1e-6), k
        assert got["Checksum"] == frame_checksum(arb_id, data)
        # and cantools, given the same values, produces the very same bytes
        again = DB.encode_message(arb_id, dict(got), strict=True)
        assert again == data


def test_cantools_decodes_choices_of_our_heartbeat() -> None:
    enc = FrameEncoder()
    arb_id, data = enc.encode_heartbeat("neutral_watchdog")
    assert str(DB.decode_message(arb_id, data)["State"]) == "neutral_watchdog"


# ----------------------------------------------------------------------------- fin mixing


def test_mix_fins_default_assignment_and_signs() -> None:
    # +delta_s: both stern planes trailing edge down; +delta_r: both rudder fins to port
    assert mix_fins(0.1, 0.0) == (0.0, 0.0, 0.1, 0.1)
    assert mix_fins(0.0, -0.2) == (-0.2, -0.2, 0.0, 0.0)


@given(st.floats(-1, 1), st.floats(-1, 1))
@settings(max_examples=200, deadline=None)
def test_unmix_inverts_mix(ds: float, dr: float) -> None:
    s, r = unmix_fins(*mix_fins(ds, dr))
    assert s == pytest.approx(ds, abs=1e-15) and r == pytest.approx(dr, abs=1e-15)


def test_unmix_averages_each_pair() -> None:
    assert unmix_fins(0.1, 0.3, -0.2, 0.0) == pytest.approx((-0.1, 0.2))


# ----------------------------------------------------------------------------- fast path
#
# The codec encodes and decodes by integer arithmetic from a plan compiled out of each cantools
# Message. These tests hold it to cantools itself (Message.encode / decode, the reference) and
# to the codec's own cantools path (the same object built with the fast path switched off:
# what the codec did before), byte for byte, value for value, error for error.

INF = float("inf")


def _cantools_only(cls, db=None):
    """An encoder/decoder of ``cls`` with the fast path off: every message through cantools."""
    saved = codec._compile
    codec._compile = lambda msg, fields: (None, None)
    try:
        return cls(db)
    finally:
        codec._compile = saved


def test_every_message_of_the_dbc_takes_the_fast_path() -> None:
    for layout in codec._layouts(DB).values():
        assert layout.enc is not None and layout.dec is not None, layout.name


def test_fast_path_does_not_call_cantools(monkeypatch) -> None:
    enc, dec = FrameEncoder(), FrameDecoder()

    def boom(*a, **k):
        raise AssertionError("cantools called on the fast path")

    from cantools.database.can import Message
    monkeypatch.setattr(Message, "encode", boom)
    monkeypatch.setattr(Message, "decode", boom)
    frames = [enc.encode_esc_command(-1234.5, True), enc.encode_esc_status(1.0, 2.0, 3.0, 4.0),
              enc.encode_heartbeat("fault", 3, 5)]
    frames += [enc.encode_fin_command(i, -0.1, True) for i in (1, 2, 3, 4)]
    frames += [enc.encode_fin_status(i, 0.2, overload=True) for i in (1, 2, 3, 4)]
    for f in frames:
        assert dec.decode(*f, 0.0) is not None


def _grid(sig) -> tuple[int, int]:
    """Raw values whose DBC value lies in [minimum, maximum]."""
    lo, hi, q, off = float(sig.minimum), float(sig.maximum), sig.scale, sig.offset
    return math.ceil((lo - off) / q - 1e-9), math.floor((hi - off) / q + 1e-9)


def _dbc_values(sig):
    """DBC-unit values of one numeric field: on the grid (negatives, both limits, zero), exact
    ties between two steps (round half to even) and their float neighbours, anything in the
    range, and beyond a limit by less than half a step (clipped by the codec)."""
    lo, hi, q, off = float(sig.minimum), float(sig.maximum), sig.scale, sig.offset
    rlo, rhi = _grid(sig)
    on_grid = st.integers(rlo, rhi).map(lambda r: r * q + off)
    ties = st.integers(rlo, rhi - 1).map(lambda r: (r + 0.5) * q + off)
    near_ties = st.tuples(ties, st.sampled_from([-INF, 0.0, INF])).map(
        lambda x: math.nextafter(x[0], x[1]) if x[1] else x[0])
    edges = st.sampled_from(sorted({lo, hi, lo + q, hi - q} | ({0.0} if lo <= 0 <= hi else set())))
    tol = abs(q) / 2
    beyond = st.tuples(st.floats(0.0, 0.999), st.booleans()).map(
        lambda x: lo - tol * x[0] if x[1] else hi + tol * x[0])
    strategies = [on_grid, ties, near_ties, edges, st.floats(lo, hi), beyond]
    if isinstance(q, int) and isinstance(off, int):
        strategies.append(st.integers(rlo, rhi).map(lambda r: r * q + off))  # ints, not floats
    return st.one_of(*strategies)


def _draw_api_values(data, msg) -> dict:
    out = {}
    for s in msg.signals:
        if s.name in AUTO:
            continue
        if _is_bit(s):
            out[s.name] = data.draw(st.sampled_from([True, False, 0, 1]), label=s.name)
        else:
            v = data.draw(_dbc_values(s), label=s.name)
            out[s.name] = v * _si_factor(s.name) if _si_factor(s.name) != 1.0 else v
    return out


def _reference(msg, api_values: dict, counter: int, saturate: bool = False) -> bytes | None:
    """cantools' own Message.encode of the values the codec's contract defines: DBC value =
    API value / SI factor, clipped within half a step of [min, max] (status: saturated);
    None where the contract says CodecError."""
    raw = {}
    for s in msg.signals:
        if s.name in AUTO:
            continue
        v = api_values[s.name]
        if _is_bit(s):
            raw[s.name] = int(v)
            continue
        v = float(v)
        if _si_factor(s.name) != 1.0:
            v /= _si_factor(s.name)
        lo, hi, tol = float(s.minimum), float(s.maximum), abs(s.scale) / 2
        if not math.isfinite(v):
            return None
        if v < lo:
            if not saturate and v < lo - tol:
                return None
            v = lo
        elif v > hi:
            if not saturate and v > hi + tol:
                return None
            v = hi
        raw[s.name] = v
    data = bytearray(msg.encode({**raw, "Counter": counter, "Checksum": 0}, strict=False))
    data[7] = frame_checksum(msg.frame_id, data)
    return bytes(data)


@given(data=st.data())
@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_fast_encode_is_byte_identical_to_cantools(data) -> None:
    name = data.draw(st.sampled_from(MESSAGES))
    msg = DB.get_message_by_name(name)
    fast, slow = FrameEncoder(), _cantools_only(FrameEncoder)
    counter = data.draw(st.integers(0, 15))
    fast.counters[name] = slow.counters[name] = counter
    values = _draw_api_values(data, msg)
    expected = _reference(msg, values, counter)
    if expected is None:  # a tie nudged past half a step: both paths must refuse it alike
        with pytest.raises(CodecError) as e_fast:
            fast.encode(name, **values)
        with pytest.raises(CodecError) as e_slow:
            slow.encode(name, **values)
        assert str(e_fast.value) == str(e_slow.value)
        return
    got = fast.encode(name, **values)
    assert got == (msg.frame_id, expected)
    assert got == slow.encode(name, **values)
    assert fast.counters == slow.counters


_STATUS_NUMBERS = st.one_of(st.floats(-1e4, 1e4), st.sampled_from([-1e300, 1e300, -0.0]))


@given(data=st.data())
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_fast_convenience_encoders_match_cantools(data) -> None:
    """The positional encoders (commands, saturating status, heartbeat) against cantools."""
    fast, slow = FrameEncoder(), _cantools_only(FrameEncoder)
    kind = data.draw(st.sampled_from(["esc_cmd", "fin_cmd", "esc_st", "fin_st", "hb"]))
    i = data.draw(st.integers(1, 4))
    b = st.booleans()
    if kind == "esc_cmd":
        name = "ESC_Command"
        args = (data.draw(st.floats(-2000.0, 2000.0)), data.draw(b))
        values = dict(RPM_Setpoint=args[0], Enable=args[1])
        call, sat = (lambda e: e.encode_esc_command(*args)), False
    elif kind == "fin_cmd":
        name = f"FIN{i}_Command"
        args = (data.draw(st.floats(-math.radians(45.0), math.radians(45.0))), data.draw(b))
        values = dict(Angle=args[0], Enable=args[1])
        call, sat = (lambda e: e.encode_fin_command(i, *args)), False
    elif kind == "esc_st":
        name = "ESC_Status"
        nums = [data.draw(_STATUS_NUMBERS) for _ in range(4)]
        bits = [data.draw(b) for _ in range(5)]
        keys = ("overtemp", "overcurrent", "undervoltage", "stall", "watchdog")
        values = dict(zip(("RPM", "Current", "Voltage", "Temperature"), nums))
        values.update(zip(("Fault_Overtemp", "Fault_Overcurrent", "Fault_Undervoltage",
                           "Fault_Stall", "Fault_Watchdog"), bits))
        call = lambda e: e.encode_esc_status(*nums, **dict(zip(keys, bits)))  # noqa: E731
        sat = True
    elif kind == "fin_st":
        name = f"FIN{i}_Status"
        angle = data.draw(_STATUS_NUMBERS)
        bits = [data.draw(b) for _ in range(3)]
        values = dict(Angle=angle, Fault_Stuck=bits[0], Fault_Overload=bits[1],
                      Fault_Watchdog=bits[2])
        call = lambda e: e.encode_fin_status(  # noqa: E731
            i, angle, stuck=bits[0], overload=bits[1], watchdog=bits[2])
        sat = True
    else:
        name = "Driver_Heartbeat"
        args = (data.draw(st.integers(0, 3)), data.draw(st.integers(0, 31)),
                data.draw(st.integers(0, 31)))
        values = dict(State=args[0], Limit_Flags=args[1], Limited_Channels=args[2])
        call, sat = (lambda e: e.encode_heartbeat(*args)), False
    msg = DB.get_message_by_name(name)
    for counter in (0, 1):
        expected = _reference(msg, values, counter, saturate=sat)
        assert expected is not None
        got = call(fast)
        assert got == (msg.frame_id, expected) == call(slow)


_ODD_VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(2**70), 2**70),
    st.booleans(),
    st.sampled_from([0, 1, 2, -1, 0.5, 1.0, "1", b"\x01", None, 1e308, -0.0]),
    st.floats(-3000, 3000).map(np.float64),
)


def _outcome(call):
    try:
        return ("ok", call())
    except CodecError as e:
        return ("CodecError", str(e))


@given(data=st.data())
@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_fast_encode_fails_exactly_like_the_cantools_path(data) -> None:
    """Any value, good or bad (NaN, inf, huge ints, bools, strings, numpy floats): the same
    frame or the same CodecError message, and the counter advances only on success."""
    name = data.draw(st.sampled_from(MESSAGES))
    fast, slow = FrameEncoder(), _cantools_only(FrameEncoder)
    values = {s.name: data.draw(_ODD_VALUES, label=s.name) for s in _payload_signals(name)}
    sat = data.draw(st.booleans())
    assert _outcome(lambda: fast._encode(name, dict(values), sat)) == _outcome(
        lambda: slow._encode(name, dict(values), sat))
    assert fast.counters == slow.counters


def _same(a: dict, b: dict) -> bool:
    """Same keys, and per key the same type and value (NaN equal to NaN: float raw fields)."""
    return a.keys() == b.keys() and all(
        type(a[k]) is type(b[k]) and (a[k] == b[k] or (a[k] != a[k] and b[k] != b[k]))
        for k in a)


@given(st.sampled_from(KNOWN_IDS), st.binary(min_size=7, max_size=7))
@settings(max_examples=400, deadline=None)
def test_fast_decode_matches_cantools_values_and_types(arb_id: int, body: bytes) -> None:
    data = body + bytes([frame_checksum(arb_id, body)])
    fast, slow = FrameDecoder(), _cantools_only(FrameDecoder)
    got, ref = fast.decode(arb_id, data, 1.0), slow.decode(arb_id, data, 1.0)
    assert got is not None and ref is not None
    assert got.name == ref.name and _same(got.signals, ref.signals)
    # and against cantools' own decode, in API units
    raw = DB.decode_message(arb_id, data, decode_choices=False)
    msg = DB.get_message_by_name(got.name)
    for s in _payload_signals(msg.name):
        want = bool(raw[s.name]) if _is_bit(s) else raw[s.name] * _si_factor(s.name) if (
            _si_factor(s.name) != 1.0) else raw[s.name]
        assert type(got.signals[s.name]) is type(want) and got.signals[s.name] == want, s.name
    assert got.signals["Counter"] == raw["Counter"]


# A DBC with layouts auv.dbc does not have: fields crossing bytes, odd signed widths, offsets,
# an integer scale (cantools' LinearIntegerConversion), value tables; and messages the fast
# path must leave to cantools (big-endian, float, a range wider than its field).
ODD_DBC = '''VERSION ""
NS_ :
BS_:
BU_: X
BO_ 1 Odd: 8 X
 SG_ M : 0|3@1+ (1,0) [0|7] "" X
 SG_ Angle : 3|11@1- (0.25,-3) [-259|252.75] "deg" X
 SG_ B : 14|7@1+ (2,10) [10|264] "" X
 SG_ C : 21|1@1+ (1,0) [0|1] "" X
 SG_ D : 22|13@1- (0.001,0.5) [-3.5|4.5] "" X
 SG_ E : 35|17@1+ (1,0) [0|131071] "" X
 SG_ Counter : 52|4@1+ (1,0) [0|15] "" X
 SG_ Checksum : 56|8@1+ (1,0) [0|255] "" X
BO_ 2 Big: 8 X
 SG_ A : 7|16@0- (0.1,0) [-100|100] "" X
 SG_ Counter : 52|4@1+ (1,0) [0|15] "" X
 SG_ Checksum : 56|8@1+ (1,0) [0|255] "" X
BO_ 3 Flt: 8 X
 SG_ F : 0|32@1- (1,0) [-1000|1000] "" X
 SG_ Counter : 52|4@1+ (1,0) [0|15] "" X
 SG_ Checksum : 56|8@1+ (1,0) [0|255] "" X
BO_ 4 Wide: 8 X
 SG_ W : 0|8@1+ (1,0) [0|200] "" X
 SG_ V : 8|8@1- (1,0) [-100|300] "" X
 SG_ Counter : 52|4@1+ (1,0) [0|15] "" X
 SG_ Checksum : 56|8@1+ (1,0) [0|255] "" X
VAL_ 1 M 0 "zero" 7 "seven" ;
VAL_ 1 C 0 "off" 1 "on" ;
SIG_VALTYPE_ 3 F : 1;
'''


@pytest.fixture(scope="module")
def odd_db():
    import cantools
    return cantools.database.load_string(ODD_DBC, strict=True)


def test_fast_path_only_where_it_is_exact(odd_db) -> None:
    fast = {name: lay.enc is not None for name, lay in codec._layouts(odd_db).items()}
    assert fast == {"Odd": True, "Big": False, "Flt": False, "Wide": False}


@given(data=st.data())
@settings(max_examples=300, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
def test_odd_layouts_encode_and_decode_like_cantools(odd_db, data) -> None:
    name = data.draw(st.sampled_from(["Odd", "Big", "Flt"]))
    msg = odd_db.get_message_by_name(name)
    fast, slow = FrameEncoder(odd_db), _cantools_only(FrameEncoder, odd_db)
    values = _draw_api_values(data, msg)
    expected = _reference(msg, values, 0)
    got = _outcome(lambda: fast.encode(name, **values))
    assert got == _outcome(lambda: slow.encode(name, **values))
    if expected is not None:
        assert got == ("ok", (msg.frame_id, expected))
    body = data.draw(st.binary(min_size=7, max_size=7))
    frame = body + bytes([frame_checksum(msg.frame_id, body)])
    a = FrameDecoder(odd_db).decode(msg.frame_id, frame, 0.0)
    b = _cantools_only(FrameDecoder, odd_db).decode(msg.frame_id, frame, 0.0)
    assert a.name == b.name and _same(a.signals, b.signals)
    if name == "Odd":  # the fast path in use: check it against cantools' decode directly
        raw = msg.decode(frame, decode_choices=False)
        assert a.signals["M"] == raw["M"] and a.signals["E"] == raw["E"]
        assert a.signals["C"] is bool(raw["C"]) and a.signals["B"] == raw["B"]
        assert a.signals["Angle"] == raw["Angle"] * DEG and a.signals["D"] == raw["D"]


@settings(max_examples=400, deadline=None)
@given(index=st.integers(0, 10), data=st.binary(min_size=8, max_size=8))
def test_dbc_signals_equal_cantools_and_count_nothing(index: int, data: bytes) -> None:
    """The recorder's view of a frame (DBC units, Counter and Checksum included) is
    cantools' decode of it, for any payload, and checks nothing (no counter moves)."""
    dec = FrameDecoder()
    msg = dec.database.messages[index % len(dec.database.messages)]
    before = dict(dec.counters)
    name, got = dec.dbc_signals(msg.frame_id, data)
    want = msg.decode(data, decode_choices=False)
    assert name == msg.name and set(got) == set(want)
    assert all(float(got[k]) == float(want[k]) for k in want)
    assert dec.counters == before


def test_dbc_signals_of_other_frames_is_none() -> None:
    dec = FrameDecoder()
    esc = dec.database.get_message_by_name("ESC_Command").frame_id
    assert dec.dbc_signals(0x7FF, bytes(8)) is None  # not in the DBC
    assert dec.dbc_signals(esc, bytes(8), is_extended_id=True) is None  # DroneCAN / VESC
    assert dec.dbc_signals(esc, bytes(7)) is None  # wrong length


def test_a_counter_starts_afresh_after_a_silence_but_a_frozen_one_stays_a_repeat():
    """A 4-bit counter cannot tell 16 lost frames from a repeat: after COUNTER_HORIZON
    without any frame of the id, the next one starts a fresh sequence; a sender whose
    counter froze keeps sending, so it is never silent and stays rejected."""
    from drivers.codec import COUNTER_HORIZON

    enc, dec = FrameEncoder(), FrameDecoder()
    frames = [enc.encode_esc_status(100.0, 1.0, 24.0, 20.0) for _ in range(17)]
    assert frames[0][1][6] >> 4 == frames[16][1][6] >> 4  # 16 frames on: the same counter
    assert dec.decode(*frames[0], 0.0) is not None
    assert dec.decode(*frames[16], COUNTER_HORIZON + 0.3) is not None  # after an outage
    assert dec.counters["counter_resync"] == 1 and dec.counters["bad_counter"] == 0
    frozen = frames[16]
    for i in range(1, 51):  # the same frame at 50 Hz for a second: a frozen counter
        assert dec.decode(*frozen, COUNTER_HORIZON + 0.3 + 0.02 * i) is None
    assert dec.counters["bad_counter"] == 50 and dec.counters["counter_resync"] == 1
