"""Benchmark of the four-process rig (issue 4): `python bench/bench_rig.py [--wall-seconds 60]`.

1. Lockstep real-time factor of `hil launch figure8` (one full lap).
2. Wall clock, 60 s: end-to-end latency (plant state published -> first CAN frame of its
   command on the bus), control-tick lateness (the plant's 10 Hz timer) and the controller's
   reaction time, p50/p99/max; beside them, measured in the same benchmark run, the
   machine's floor: a busy-wait 100 Hz loop's wake-up lateness (alone, just before: it holds
   a core) and a raw UDP chain over the same three hops (plant -> controller -> driver ->
   bus) at 10 Hz (during the rig's run).
3. Zenoh message rate per topic in both runs (from the MCAP recording).
4. A second floor, after the wall run: the same two Zenoh hops with no work at all (a
   nav-sized payload published at 10 Hz -> republished from the subscriber's callback ->
   received), on the rig's own session config: what Zenoh itself costs on this machine.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import pct as _pct  # noqa: E402
from _report import write_section

from hil.rig.recorder import read_mcap  # noqa: E402
from hil.rig.supervisor import launch  # noqa: E402
from hil.scenario.loader import load_scenario  # noqa: E402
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


def _zenoh_hop(me: str, eps: dict, last: bool, n: int, q: mp.Queue, stop: Any) -> None:
    """One Zenoh hop of the floor chain: republish (or, ``last``, time) each sample."""
    import struct

    import zenoh

    from hil.transport.session import open_session

    s = open_session([eps[me]], [e for k, e in eps.items() if k != me])
    lat: list[float] = []
    if last:
        def cb(sample):
            lat.append(time.monotonic() - struct.unpack_from("d", sample.payload.to_bytes())[0])
        sub = s.declare_subscriber("floor/cmd", cb)
    else:
        pub = s.declare_publisher("floor/cmd", congestion_control=zenoh.CongestionControl.BLOCK)
        sub = s.declare_subscriber("floor/nav", lambda sample: pub.put(sample.payload.to_bytes()))
    end = time.monotonic() + n / 10 + 30
    while time.monotonic() < end and not stop.is_set() and not (last and len(lat) >= n):
        time.sleep(0.05)
    q.put(lat)
    sub.undeclare()
    s.close()


def _zenoh_chain_floor(seconds: float) -> list[float]:
    """nav -> (callback republish) -> command -> received: two Zenoh hops, 10 Hz, no work."""
    import struct

    import zenoh

    from hil.testing import free_tcp_base
    from hil.transport.session import open_session

    base = free_tcp_base(3)
    eps = {k: f"tcp/127.0.0.1:{base + i}" for i, k in enumerate(("a", "b", "c"))}
    n = int(seconds * 10)
    ctx = mp.get_context("spawn")  # a fork after this process ran Zenoh inherits a dead runtime
    qb, qc, stop = ctx.Queue(), ctx.Queue(), ctx.Event()
    hops = [ctx.Process(target=_zenoh_hop, args=("b", eps, False, n, qb, stop)),
            ctx.Process(target=_zenoh_hop, args=("c", eps, True, n, qc, stop))]
    for p in hops:
        p.start()
    s = open_session([eps["a"]], [eps["b"], eps["c"]])
    pub = s.declare_publisher("floor/nav", congestion_control=zenoh.CongestionControl.BLOCK)
    pad = bytes(180)  # a nav message is ~190 bytes of msgpack
    end = time.monotonic() + 10
    while not pub.matching_status.matching and time.monotonic() < end:
        time.sleep(0.01)
    time.sleep(1.0)  # the republisher's own subscriber match
    t = time.monotonic()
    for _ in range(n):
        t += 0.1
        while time.monotonic() < t - 0.0003:
            time.sleep(max(0.0, t - 0.0003 - time.monotonic()))
        while time.monotonic() < t:
            pass
        pub.put(struct.pack("d", time.monotonic()) + pad)
    lat = qc.get(timeout=60)
    stop.set()
    qb.get(timeout=60)
    for p in hops:
        p.join(timeout=10)
    s.close()
    return lat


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
    # The floors twice: alone (the machine: host stalls only), then beside the rig (the
    # machine plus the rig's own load; the busy-wait loop then also holds one of the cores).
    def floors(run=None):
        q1: mp.Queue = mp.Queue()
        q2: mp.Queue = mp.Queue()
        ps = [mp.Process(target=_busy_wait_floor, args=(W, q1)),
              mp.Process(target=_raw_chain_floor, args=(W, q2))]
        for p in ps:
            p.start()
        out = run() if run is not None else None
        busy, chain = q1.get(timeout=W + 60), q2.get(timeout=W + 60)
        for p in ps:
            p.join(timeout=10)
        return busy, chain, out

    busy0, chain0, _ = floors()
    busy, chain, rw = floors(lambda: launch(scn_w, tmp / "wall", progress=False))
    sw = rw.summary
    drv, ctl, pl = sw["node_stats"]["driver"], sw["node_stats"]["controller"], sw["node_stats"]["plant"]
    key = "latency_nav_to_can_s"
    zf = _zenoh_chain_floor(min(W, 30.0))
    wall_rates = _rates(tmp / "wall", sw["timing"]["wall_time_s"])
    bp99, cp99 = _pct(busy, 0.99), _pct(chain, 0.99)
    bp99_0, cp99_0 = _pct(busy0, 0.99), _pct(chain0, 0.99)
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

**Wall clock**, {W:.0f} s of `hil launch figure8 --clock wall`. The floors ran twice in this
benchmark run: alone for {W:.0f} s just before (the machine: host stalls only), and beside the rig
(the machine plus the rig's own load; the busy-wait loop then also holds one of the two cores).
The bare Zenoh chain ran alone, after.

| quantity | p50 | p99 | max | target |
|---|---|---|---|---|
| end-to-end: nav published -> first CAN frame of its command | {drv[key + '.p50'] * ms:.3f} ms | {drv[key + '.p99'] * ms:.2f} ms | {drv[key + '.max'] * ms:.2f} ms | p50 <= 1 ms |
| floor: raw UDP chain over the same 3 hops, alone | {_pct(chain0, .5) * ms:.3f} ms | {cp99_0 * ms:.2f} ms | {max(chain0) * ms:.2f} ms | |
| floor: the same, beside the rig | {_pct(chain, .5) * ms:.3f} ms | {cp99 * ms:.2f} ms | {max(chain) * ms:.2f} ms | |
| rig / floor at p99 (alone / beside) | | **{drv[key + '.p99'] / cp99_0:.2f}x / {drv[key + '.p99'] / cp99:.2f}x** | | <= 1.5x |
| floor: the same 2 Zenoh hops, no work, alone ({len(zf)} samples) | {_pct(zf, .5) * ms:.3f} ms | {_pct(zf, .99) * ms:.2f} ms | {max(zf) * ms:.2f} ms | |
| control-tick lateness (plant's 10 Hz timer) | {pl['tick_lateness_s.p50'] * ms:.3f} ms | {pl['tick_lateness_s.p99'] * ms:.2f} ms | {pl['tick_lateness_s.max'] * ms:.2f} ms | p50 <= 0.2 ms |
| floor: busy-wait 100 Hz loop lateness, alone | {_pct(busy0, .5) * ms:.3f} ms | {bp99_0 * ms:.3f} ms | {max(busy0) * ms:.2f} ms | |
| floor: the same, beside the rig | {_pct(busy, .5) * ms:.3f} ms | {bp99 * ms:.2f} ms | {max(busy) * ms:.2f} ms | |
| rig / floor at p99 (alone / beside) | | **{pl['tick_lateness_s.p99'] / max(bp99_0, 1e-6):.1f}x / {pl['tick_lateness_s.p99'] / bp99:.2f}x** | | <= 1.5x |
| controller reaction, nav received -> command published | {ctl['reaction_nav_to_command_s.p50'] * ms:.3f} ms | {ctl['reaction_nav_to_command_s.p99'] * ms:.2f} ms | {ctl['reaction_nav_to_command_s.max'] * ms:.2f} ms | |

Where the end-to-end time goes (p50 of the time since nav was published, at each point
of the chain; each node stamps its own point):

| point of the chain | p50 | p99 |
|---|---|---|
| nav received by the controller (hop 1) | {ctl['latency_nav_to_controller_s.p50'] * ms:.3f} ms | {ctl['latency_nav_to_controller_s.p99'] * ms:.2f} ms |
| its command published (controller step + encode) | {ctl['reaction_nav_to_command_s.p50'] * ms:.3f} ms | {ctl['reaction_nav_to_command_s.p99'] * ms:.2f} ms |
| command received by the driver (hop 2) | {drv['latency_nav_to_driver_s.p50'] * ms:.3f} ms | {drv['latency_nav_to_driver_s.p99'] * ms:.2f} ms |
| first CAN frame on the bus (limits, encode, send) | {drv[key + '.p50'] * ms:.3f} ms | {drv[key + '.p99'] * ms:.2f} ms |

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
