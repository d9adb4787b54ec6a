"""Pure CAN bus timing: the stuffed length of a frame (CRC-15 included), the pacer that
shapes traffic like a real bus at its bitrate, and the bus-load meter. Time is passed in."""

from __future__ import annotations

import math
from collections import deque
from functools import lru_cache

LOAD_WINDOW = 1.0  # s, sliding window of stats()["load"]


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


_Step = tuple[int, int]  # (stuff bits, next state)


def _stuff_tables() -> tuple[tuple[tuple[_Step, _Step], ...], tuple[tuple[int, ...], ...]]:
    """The transmitter's stuffing as a state machine over (last bit, run length 0..4):
    per bit (a ``_Step`` per state and bit), and per byte (MSB first): ``stuff bits << 4 | next
    state``;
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
