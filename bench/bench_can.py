"""CAN bus over udp_multicast: sustained paced frame rate from a driver to a receiving process.

The driver (this process) sends N realistic 8-byte DBC frames (every message of auv.dbc in
turn, counters and checksums as the codec makes them) paced at the bitrate; a spawned process
receives and checks them. Reported: delivered/sent (must be all, in order), the achieved frame
rate as a fraction of the theoretical back-to-back rate of those frames at the bitrate (target
>= 90 %), one-way latency, and as a floor the same latency for bare UDP datagrams between the
same two processes over the same group (docs/environment.md: compare tails with a floor, not in
absolute terms). Usage: ``python bench/bench_can.py [--frames 20000] [--no-write]``.
"""

from __future__ import annotations

import argparse
import multiprocessing
import resource
import socket
import struct
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import write_section  # noqa: E402

from drivers.bustiming import frame_bits
from drivers.codec import FrameEncoder  # noqa: E402
from hil.runtime import sleep_until
from hil.stats import percentile
from hil.testing import free_udp_port
from hil.transport.can.bus import open_bus
from hil.transport.can.config import BusConfig, unique_udp_channel

TARGET_RATE = 0.90  # fraction of the theoretical frame rate
FLOOR_N = 5000  # bare datagrams for the latency floor
FLOOR_PERIOD = 200e-6  # s between floor datagrams
_STAMP = struct.Struct("!d")


def traffic(n: int) -> list[tuple[int, bytes]]:
    """N 8-byte frames cycling through every DBC message, values changing slowly."""
    enc = FrameEncoder()
    out: list[tuple[int, bytes]] = []
    i = 0
    while len(out) < n:
        x = (i % 100) / 100.0
        out.append(enc.encode_esc_command(1500.0 * x, True))
        out += [enc.encode_fin_command(k, 0.2 * x - 0.1, True) for k in (1, 2, 3, 4)]
        out.append(enc.encode_esc_status(1400.0 * x, 3.0, 24.0, 30.0))
        out += [enc.encode_fin_status(k, 0.2 * x - 0.1) for k in (1, 2, 3, 4)]
        out.append(enc.encode_heartbeat("active"))
        i += 1
    return out[:n]


def receiver(cfg: dict, n: int, floor_port: int, ready, rx_done, results) -> None:
    """Spawned: receive the rig frames, then the bare floor datagrams; report by queue."""
    expected = traffic(n)
    times = np.full(n, np.nan)
    got = in_order = 0
    with open_bus(BusConfig.from_dict(cfg)) as bus:
        floor = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
        floor.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        floor.bind(("::", floor_port))
        group = socket.inet_pton(socket.AF_INET6, cfg["channel"])
        floor.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_JOIN_GROUP, group + struct.pack("@I", 0))
        ready.set()
        deadline = time.monotonic() + 120.0
        idle_limit = 5.0  # s without a frame after the first one: the rest was lost
        last = None
        while got < n and time.monotonic() < deadline:
            f = bus.recv(0.5)
            if f is None:
                if last is not None and time.monotonic() - last > idle_limit:
                    break
                continue
            last = f.t
            if (f.arbitration_id, f.data) == expected[got]:
                in_order += 1
            times[got] = f.t
            got += 1
        stats = bus.stats()
        rx_done.set()
        floor.settimeout(10.0)
        lat = []
        try:
            for _ in range(FLOOR_N):
                data = floor.recv(64)
                lat.append(time.monotonic() - _STAMP.unpack(data)[0])
        except TimeoutError:
            pass
        floor.close()
    ru = resource.getrusage(resource.RUSAGE_SELF)
    results.put({"received": got, "in_order": in_order, "times": times, "stats": stats,
                 "floor_latency": np.array(lat), "cpu_s": ru.ru_utime + ru.ru_stime})


def run(n: int, bitrate: int) -> dict:
    cfg = BusConfig(channel=unique_udp_channel("bench_can"), port=free_udp_port(), bitrate=bitrate)
    floor_port = free_udp_port()
    frames = traffic(n)
    bits = np.array([frame_bits(i, d) for i, d in frames])
    ctx = multiprocessing.get_context("spawn")
    ready, rx_done, results = ctx.Event(), ctx.Event(), ctx.Queue()
    proc = ctx.Process(target=receiver,
                       args=(cfg.as_dict(), n, floor_port, ready, rx_done, results),
                       daemon=True)
    proc.start()
    try:
        if not ready.wait(60.0):
            raise RuntimeError("receiver did not start")
        tx = np.empty(n)
        cpu0 = time.process_time()
        with open_bus(cfg) as bus:
            for k, (ident, data) in enumerate(frames):
                tx[k] = bus.send(ident, data)
            tx_stats = bus.stats()
        cpu_tx = time.process_time() - cpu0
        rx_done.wait(130.0)
        # Floor: bare datagrams carrying their send time, same group, same two processes.
        with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
            s.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, 0)
            dest = (cfg.channel, floor_port, 0, 0)
            t = time.monotonic()
            for _ in range(FLOOR_N):
                t = sleep_until(t + FLOOR_PERIOD)
                s.sendto(_STAMP.pack(time.monotonic()), dest)
        res = results.get(timeout=60.0)
        proc.join(10.0)
    finally:
        if proc.is_alive():
            proc.kill()
            proc.join(5.0)
    bus_time = bits.sum() / bitrate  # s, the frames back to back
    span = tx[-1] - tx[0] + bits[-1] / bitrate  # s, first slot start to last slot end
    rx = res["times"]
    lat = rx - tx if res["received"] == n == res["in_order"] else np.array([np.nan])
    return {"n": n, "bitrate": bitrate, "bits": bits, "bus_time": bus_time, "span": span,
            "rate_fraction": bus_time / span, "tx_errors": tx_stats["errors"],
            "cpu_tx": cpu_tx, "latency": lat, **res}


def pct(a: np.ndarray, q: float) -> float:
    """The ``q``-th percentile (0..100) of the finite samples: :func:`hil.stats.percentile`."""
    return percentile(a[np.isfinite(a)].tolist(), q / 100.0)


def body(r: dict) -> str:
    n, b = r["n"], r["bits"]
    lat, floor = r["latency"] * 1e6, r["floor_latency"] * 1e6
    ok_loss = r["received"] == n == r["in_order"]
    ok_rate = r["rate_fraction"] >= TARGET_RATE
    p99, fp99 = pct(lat, 99), pct(floor, 99)
    rows = [
        ("delivered / sent (in order)",
         f"{r['received']:,} / {n:,} ({r['in_order']:,} in order), send errors "
         f"{r['tx_errors']} — {'PASS' if ok_loss else 'FAIL'} (0 loss required)"),
        ("theoretical bus time of those frames",
         f"{r['bus_time'] * 1e3:.1f} ms = {n / r['bus_time']:,.0f} frames/s"),
        ("achieved (first slot start to last slot end)",
         f"{r['span'] * 1e3:.1f} ms = {n / r['span']:,.0f} frames/s"),
        ("achieved / theoretical frame rate",
         f"**{r['rate_fraction']:.1%}** — {'PASS' if ok_rate else 'FAIL'} "
         f"(target ≥ {TARGET_RATE:.0%})"),
        ("bus load seen by the receiver (last 1 s)", f"{r['stats']['load']:.1%}"),
        ("one-way latency send -> receive, p50 / p99 / max",
         f"{pct(lat, 50):.0f} / {p99:.0f} / {np.nanmax(lat):.0f} µs"),
        ("floor: bare UDP datagram, same hops, p50 / p99",
         f"{pct(floor, 50):.0f} / {fp99:.0f} µs ({floor.size:,} datagrams)"),
        ("p99 latency / floor p99", f"{p99 / fp99:.2f}"),
        ("CPU: driver / receiver", f"{r['cpu_tx']:.2f} s / {r['cpu_s']:.2f} s"),
    ]
    table = "\n".join(f"| {k} | {v} |" for k, v in rows)
    return f"""
Driver process -> `udp_multicast` (interface-local `ff01::` group, hop limit 0) -> a receiving
process, paced at {r['bitrate'] / 1e6:g} Mbit/s by `hil.transport.can` (sleep to 200 µs before each
slot, then busy-wait); {n:,} 8-byte DBC frames cycling through all 11 messages of `auv.dbc`,
stuffed length {b.min()}-{b.max()} bits (mean {b.mean():.1f}) incl. 3-bit intermission.
Run: `python bench/bench_can.py --frames {n}`.

| quantity | value |
|---|---|
{table}

The driver busy-waits the last 200 µs of every slot, so at full load it spins nearly all the
time (one core). Latency tails on these VMs are set by host stalls (docs/environment.md): compare
the ratio to the floor, not the absolute p99. A sender that is late does not catch up (the bus
was idle meanwhile), so stalls show up as a lower achieved rate, not as bursts.
"""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20_000)
    ap.add_argument("--bitrate", type=int, default=1_000_000)
    ap.add_argument("--no-write", action="store_true", help="do not update docs/benchmarks.md")
    args = ap.parse_args(argv)
    r = run(args.frames, args.bitrate)
    text = body(r)
    print(text)
    if not args.no_write:
        write_section("can", "CAN bus (udp_multicast)", text)
    ok = r["received"] == r["n"] == r["in_order"] and r["rate_fraction"] >= TARGET_RATE
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
