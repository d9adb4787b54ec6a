"""Benchmark of the four-process rig (issue 4): `python bench/bench_rig.py [--wall-seconds 60]`.

1. Lockstep real-time factor of `hil launch figure8` (one full lap).
2. Wall clock, 60 s: end-to-end latency (plant state published -> first CAN frame of its
   command on the bus), control-tick lateness (the plant's 10 Hz timer) and the controller's
   reaction time, p50/p99/max; beside them, measured in the same run, the machine's floor:
   a busy-wait 100 Hz loop's wake-up lateness and a raw UDP chain over the same three hops
   (plant -> controller -> driver -> bus) at 10 Hz.
3. Zenoh message rate per topic in both runs (from the MCAP recording).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import socket
import sys
import statistics
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import pct as _pct, write_section  # noqa: E402

from hil.launch import launch  # noqa: E402
from hil.record import read_mcap  # noqa: E402
from hil.scenario import load_scenario  # noqa: E402
from hil.testing import isolated_rig  # noqa: E402


def _busy_wait_floor(seconds: float, q: mp.Queue) -> None:
    late = []
    period = 0.01
    t = time.monotonic() + period
    end = time.monotonic() + seconds
    while t < end:
        while time.monotonic() < t:
            pass
        late.append(time.monotonic() - t)
        t += period
    q.put(late)


def _hop(rx_port: int, tx_port: int | None, n: int) -> None:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", rx_port))
    rx.settimeout(5.0)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for _ in range(n):
        try:
            data, _ = rx.recvfrom(64)
        except socket.timeout:
            break
        tx.sendto(data if tx_port else data + b"!", ("127.0.0.1", tx_port or rx_port + 100))


def _raw_chain_floor(seconds: float, q: mp.Queue) -> None:
    """10 Hz datagrams through three forwarding processes; one-way latency of the chain."""
    base = 47000 + int(time.time()) % 1000
    n = int(seconds * 10)
    hops = [mp.Process(target=_hop, args=(base + 1, base + 2, n)),
            mp.Process(target=_hop, args=(base + 2, base + 3, n)),
            mp.Process(target=_hop, args=(base + 3, None, n))]
    for p in hops:
        p.start()
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", base + 103))
    sink.settimeout(2.0)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    time.sleep(0.5)
    lat = []
    for i in range(n):
        t0 = time.monotonic()
        tx.sendto(str(t0).encode(), ("127.0.0.1", base + 1))
        try:
            sink.recvfrom(64)
            lat.append(time.monotonic() - t0)
        except socket.timeout:
            pass
        time.sleep(max(0.0, 0.1 - (time.monotonic() - t0)))
    for p in hops:
        p.join(timeout=5)
    q.put(lat)


def _rates(run_dir: Path, seconds: float) -> dict[str, float]:
    counts: dict[str, int] = {}
    for topic, _, _ in read_mcap(run_dir / "run.mcap"):
        counts[topic] = counts.get(topic, 0) + 1
    return {k: v / seconds for k, v in sorted(counts.items())}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--wall-seconds", type=float, default=60.0)
    ap.add_argument("--lockstep-runs", type=int, default=5)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-rig-"))

    scn = load_scenario("figure8", {"rig": isolated_rig("bench-lockstep")})
    loops, wholes = [], []
    for i in range(args.lockstep_runs):  # the rate varies from run to run on a shared VM
        res = launch(scn, tmp / f"lockstep{i}", progress=False)
        s = res.summary
        loops.append(s["node_stats"]["plant"]["real_time_factor"])
        wholes.append(s["timing"]["real_time_factor"])
    sim_t = s["duration_s"]
    lock_rtf = statistics.median(wholes)
    plant_rtf = statistics.median(loops)
    lock_rates = _rates(tmp / f"lockstep{args.lockstep_runs - 1}", s["timing"]["wall_time_s"])

    W = args.wall_seconds
    scn_w = load_scenario("figure8", {"run": {"duration": W},
                                      "rig": {**isolated_rig("bench-wall"), "clock": "wall"}})
    q1: mp.Queue = mp.Queue()
    q2: mp.Queue = mp.Queue()
    floors = [mp.Process(target=_busy_wait_floor, args=(W, q1)),
              mp.Process(target=_raw_chain_floor, args=(W, q2))]
    for p in floors:
        p.start()
    rw = launch(scn_w, tmp / "wall", progress=False)
    busy, chain = q1.get(timeout=W + 60), q2.get(timeout=W + 60)
    for p in floors:
        p.join(timeout=10)
    sw = rw.summary
    drv, ctl, pl = sw["node_stats"]["driver"], sw["node_stats"]["controller"], sw["node_stats"]["plant"]
    key = "latency_nav_to_can_s"
    wall_rates = _rates(tmp / "wall", sw["timing"]["wall_time_s"])
    bp99, cp99 = _pct(busy, 0.99), _pct(chain, 0.99)
    ms = 1e3

    rows_rates = "\n".join(
        f"| `{k}` | {lock_rates.get(k, 0):,.0f} | {wall_rates.get(k, 0):,.1f} |"
        for k in sorted(set(lock_rates) | set(wall_rates)))
    body = f"""
**Lockstep**, `hil launch figure8` ({sim_t:.1f} s simulated, four processes), {len(loops)} runs:
median **{lock_rtf:.1f}x real time** including start-up and shut-down; the plant's own loop
(start-up excluded) median **{plant_rtf:.1f}x**, range {min(loops):.1f}-{max(loops):.1f}x
(target >= 30x).
Total RMS {s['table1_rms_m']['total']:.4f} m (`hil sim` of the same scenario: see the sim section).

**Wall clock**, {W:.0f} s of `hil launch figure8 --clock wall`, floors measured at the same time:

| quantity | p50 | p99 | max | target |
|---|---|---|---|---|
| end-to-end: nav published -> first CAN frame of its command | {drv[key + '.p50'] * ms:.3f} ms | {drv[key + '.p99'] * ms:.2f} ms | {drv[key + '.max'] * ms:.2f} ms | p50 <= 1 ms |
| floor: raw UDP chain over the same 3 hops | {_pct(chain, .5) * ms:.3f} ms | {cp99 * ms:.2f} ms | {max(chain) * ms:.2f} ms | |
| rig / floor at p99 | | **{drv[key + '.p99'] / cp99:.2f}x** | | <= 1.5x |
| control-tick lateness (plant's 10 Hz timer) | {pl['tick_lateness_s.p50'] * ms:.3f} ms | {pl['tick_lateness_s.p99'] * ms:.2f} ms | {pl['tick_lateness_s.max'] * ms:.2f} ms | p50 <= 0.2 ms |
| floor: busy-wait 100 Hz loop lateness | {_pct(busy, .5) * ms:.3f} ms | {bp99 * ms:.2f} ms | {max(busy) * ms:.2f} ms | |
| rig / floor at p99 | | **{pl['tick_lateness_s.p99'] / bp99:.2f}x** | | <= 1.5x |
| controller reaction, nav received -> command published | {ctl['reaction_nav_to_command_s.p50'] * ms:.3f} ms | {ctl['reaction_nav_to_command_s.p99'] * ms:.2f} ms | {ctl['reaction_nav_to_command_s.max'] * ms:.2f} ms | |

Wall-mode total RMS {sw['table1_rms_m']['total']:.4f} m over {W:.0f} s.

Zenoh messages per second and topic (lockstep / wall; `/can` = CAN frames):

| topic | lockstep | wall |
|---|---|---|
{rows_rates}

Reproduce: `python bench/bench_rig.py`.
"""
    print(body)
    write_section("rig", "Four-process rig (`hil launch`)", body)


if __name__ == "__main__":
    main()
