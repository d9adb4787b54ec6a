"""Driver core (pure): cost per call of the driver's and the device emulator's hot paths.

Measured with ``timeit`` (garbage collector off during each timing, as timeit does), fresh
state per repeat, reported as the median (and min) over repeats of the mean per call. Inputs
are a 100 Hz controller stream (sinusoids within the hardware ceilings, so the limiters work).
Each line is also measured with the codec's cantools path (the fast path switched off: what
the codec did before it compiled the DBC), for comparison.

- encode, per frame: ``FrameEncoder`` convenience encoders (target <= 3 µs per frame);
- ``ActuatorDriver.command`` with jitter ``none``: limit_thruster + limit_fin x4 + encode of
  ESC_Command and FIN1..4_Command + submit, the pure limit + encode path (target <= 20 µs);
- the same with a uniform 2-12 ms jitter and 5 % drops;
- ``ActuatorDriver.poll`` at 100 Hz: releases the 5 command frames, heartbeat at 10 Hz;
- ``DeviceBank.advance`` + ``poll`` with all five status frames due (every 20 ms);
- ``FrameDecoder.decode`` of accepted frames of every message in turn.

Usage: ``python bench/bench_driver.py [--repeats 15] [--no-write]``.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
import timeit
from pathlib import Path
from typing import Callable

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import write_section  # noqa: E402

from drivers import codec  # noqa: E402
from drivers.codec import FrameDecoder, FrameEncoder  # noqa: E402
from drivers.devices import DeviceBank, DeviceConfig  # noqa: E402
from drivers.driver import ActuatorDriver  # noqa: E402

TARGET_FRAME_US = 3.0  # encode, per frame
TARGET_COMMAND_US = 20.0  # pure limit + encode path, per command
RATE = 100.0  # Hz, controller commands
JITTER = {"distribution": "uniform", "low": 0.002, "high": 0.012, "drop_prob": 0.05, "seed": 1}


def cantools_codec(cls: type) -> object:
    """A FrameEncoder / FrameDecoder with the fast path off (every message through cantools)."""
    saved = codec._compile
    codec._compile = lambda msg, fields: (None, None)  # type: ignore[assignment]
    try:
        return cls()
    finally:
        codec._compile = saved  # type: ignore[assignment]


def commands(n: int) -> list[tuple[float, float, float, float]]:
    """(t, n rev/min, delta_s rad, delta_r rad) at RATE: sinusoids within the ceilings."""
    out = []
    for k in range(n):
        t = (k + 1) / RATE
        out.append((t, 1400.0 * math.sin(0.9 * t), 0.3 * math.sin(1.3 * t),
                    0.3 * math.cos(0.7 * t)))
    return out


def measure(make: Callable[[], Callable[[], object]], number: int, repeats: int) -> list[float]:
    """µs per call for each repeat; ``make()`` builds fresh state (not timed) and returns the
    call to time."""
    warm = make()
    for _ in range(min(number, 500)):  # warm-up on a throwaway state (caches, clock ramp)
        warm()
    out = []
    for _ in range(repeats):
        fn = make()
        out.append(timeit.Timer(fn).timeit(number) / number * 1e6)
    return out


# --------------------------------------------------------------------------- cases


def encode_cases(slow: bool) -> dict[str, Callable[[], Callable[[], object]]]:
    def enc() -> FrameEncoder:
        return cantools_codec(FrameEncoder) if slow else FrameEncoder()  # type: ignore

    def esc_cmd():
        e = enc()
        return lambda: e.encode_esc_command(1234.5, True)

    def fin_cmd():
        e = enc()
        return lambda: e.encode_fin_command(3, -0.1234, True)

    def esc_st():
        e = enc()
        return lambda: e.encode_esc_status(1234.5, 3.21, 23.7, 31.5)

    def fin_st():
        e = enc()
        return lambda: e.encode_fin_status(2, 0.0567)

    def hb():
        e = enc()
        return lambda: e.encode_heartbeat("active", 8, 2)

    return {"encode ESC_Command": esc_cmd, "encode FINk_Command": fin_cmd,
            "encode ESC_Status": esc_st, "encode FINk_Status": fin_st,
            "encode Driver_Heartbeat": hb}


def driver(slow: bool, jitter: dict | None = None) -> ActuatorDriver:
    d = ActuatorDriver(jitter=jitter)
    if slow:
        # the DBC profile's one codec (drivers/proto_dbc.py) encodes for every device
        d._esc_codec.enc = cantools_codec(FrameEncoder)  # type: ignore[attr-defined]
    return d


def command_case(slow: bool, number: int, jitter: dict | None = None):
    stream = commands(number)

    def make():
        d = driver(slow, jitter)
        it = iter(stream)
        cmd = d.command
        return lambda: cmd(*next(it))

    return make


def poll_case(slow: bool, number: int):
    stream = commands(number)

    def make():
        d = driver(slow)
        d.poll(0.0)
        for c in stream:  # queued, not timed
            d.command(*c)
        it = iter([c[0] for c in stream])
        poll = d.poll
        return lambda: poll(next(it))

    return make


def bank_case(slow: bool, number: int):
    period = DeviceConfig().esc_status_period

    def make():
        bank = DeviceBank(DeviceConfig(watchdog_timeout=1e6), t0=0.0)
        if slow:
            bank._by_dev[0].enc = cantools_codec(FrameEncoder)  # type: ignore[attr-defined]
        e = FrameEncoder()
        bank.on_frame(0.0, *e.encode_esc_command(1200.0, True))
        for i in (1, 2, 3, 4):
            bank.on_frame(0.0, *e.encode_fin_command(i, 0.1, True))
        it = iter([(k + 1) * period for k in range(number)])

        def step():
            t = next(it)
            bank.advance(t)
            frames = bank.poll(t)
            assert len(frames) == 5
            return frames

        return step

    return make


def decode_case(slow: bool, number: int):
    e = FrameEncoder()
    cycle = []
    for k in range(16):  # 16 consecutive counters of every message: all accepted
        x = k / 16.0
        cycle.append(e.encode_esc_command(1500.0 * x, True))
        cycle += [e.encode_fin_command(i, 0.2 * x - 0.1, True) for i in (1, 2, 3, 4)]
        cycle.append(e.encode_esc_status(1400.0 * x, 3.0, 24.0, 30.0))
        cycle += [e.encode_fin_status(i, 0.2 * x - 0.1) for i in (1, 2, 3, 4)]
        cycle.append(e.encode_heartbeat("active"))
    frames = (cycle * (number // len(cycle) + 1))[:number]

    def make():
        dec = cantools_codec(FrameDecoder) if slow else FrameDecoder()
        it = iter(frames)
        decode = dec.decode  # type: ignore[attr-defined]

        def step():
            got = decode(*next(it), 0.0)
            assert got is not None
            return got

        return step

    return make


# --------------------------------------------------------------------------- report


def run(repeats: int) -> list[dict]:
    n_enc, n_cmd = 5000, 2000
    rows = []

    def add(label: str, fast, slow, number: int, target: float | None, per: str) -> None:
        f = measure(fast, number, repeats)
        s = measure(slow, number, max(3, repeats // 3))
        rows.append({"label": label, "median": statistics.median(f), "min": min(f),
                     "before": statistics.median(s), "target": target, "per": per})
        print(f"{label:48s} {statistics.median(f):7.2f} µs (min {min(f):.2f}; "
              f"cantools path {statistics.median(s):.2f})", flush=True)

    fast_enc, slow_enc = encode_cases(False), encode_cases(True)
    end = time.perf_counter() + 0.5  # warm-up of the whole process (the first timings ran slow)
    while time.perf_counter() < end:
        measure(command_case(False, 200), 200, 1)
    for label in fast_enc:
        add(label, fast_enc[label], slow_enc[label], n_enc, TARGET_FRAME_US, "frame")
    add("ActuatorDriver.command, jitter none (limit + encode x5)",
        command_case(False, n_cmd), command_case(True, n_cmd), n_cmd, TARGET_COMMAND_US,
        "command")
    add("ActuatorDriver.command, uniform 2-12 ms + 5 % drops",
        command_case(False, n_cmd, JITTER), command_case(True, n_cmd, JITTER), n_cmd, None,
        "command")
    add("ActuatorDriver.poll (5 frames released; heartbeat 10 Hz)",
        poll_case(False, n_cmd), poll_case(True, n_cmd), n_cmd, None, "poll")
    add("DeviceBank.advance + poll (5 status frames due)",
        bank_case(False, n_cmd), bank_case(True, n_cmd), n_cmd, None, "call")
    add("FrameDecoder.decode (accepted, every message)",
        decode_case(False, n_enc), decode_case(True, n_enc), n_enc, None, "frame")
    return rows


def body(rows: list[dict], repeats: int, load: tuple[float, float]) -> str:
    lines = []
    for r in rows:
        tgt = r["target"]
        verdict = "—" if tgt is None else (
            f"≤ {tgt:g} µs — {'PASS' if r['median'] <= tgt else 'FAIL'}")
        lines.append(f"| {r['label']} | per {r['per']} | **{r['median']:.2f}** | {r['min']:.2f} | "
                     f"{r['before']:.2f} | {r['before'] / r['median']:.1f}x | {verdict} |")
    table = "\n".join(lines)
    return f"""
Pure cores, no bus, no clock: µs per call, median (and min) over {repeats} repeats of the
mean of a few thousand calls, fresh state per repeat, timeit (gc off while timing). "cantools
path" is the same call with the codec's fast path switched off (every frame through
`cantools` `Message.encode` / `decode`: the codec before it compiled the DBC).
Inputs: a {RATE:g} Hz controller stream of sinusoids within the hardware ceilings.
Run: `python bench/bench_driver.py`. Load average (1 min) at start / end: {load[0]:.2f} /
{load[1]:.2f} (the machine is shared: medians are the figure to compare, the min is the
quietest repeat).

| path | unit | median µs | min µs | cantools path µs | speed-up | target |
|---|---|---|---|---|---|---|
{table}

The command path is `drivers.limits.limit_thruster` + `limit_fin` (x4; a fin pair fed alike
is limited once) + quantisation + encode of ESC_Command and FIN1..4_Command + submit to the
jitter schedule (`none`: no random draws); with jitter on, each submit draws 2 uniforms.
The codec compiles every `auv.dbc` message at load (start bit, mask, scale, offset, range
from the cantools `Message`) and packs frames by integer arithmetic, byte-identical to
cantools (tests/test_codec.py checks it against `Message.encode` / `decode`).
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--no-write", action="store_true", help="do not update docs/benchmarks.md")
    args = ap.parse_args(argv)
    load0 = os.getloadavg()[0]
    rows = run(args.repeats)
    text = body(rows, args.repeats, (load0, os.getloadavg()[0]))
    print(text)
    if not args.no_write:
        write_section("driver", "Driver core (pure)", text)
    ok = all(r["target"] is None or r["median"] <= r["target"] for r in rows)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
