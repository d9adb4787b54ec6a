"""drivers.jitter on a real bus: delays and drops measured AT THE RECEIVER, in another process.

A sender loop (this process, wall clock ``time.monotonic``) submits frames every ~1 ms to
:class:`drivers.jitter.JitterSchedule` s, releases due frames with ``pop_due(now)`` (it sleeps
to the next submit or release, the last 200 µs busy: ``hil.runtime.sleep_until``) and sends
them on a ``udp_multicast`` bus (interface-local ff01:: group, hop limit 0, paced at
1 Mbit/s). Each frame carries its stream and sequence number, which map back to its submit
time. A receiver in a spawned process stamps arrivals with ``time.monotonic``
(CLOCK_MONOTONIC: one clock for every process of the host) and reports them back.
Delay = receive - submit.

Three streams run interleaved in the same loop, at the same time (one submit per stream
every 1 ms, staggered by 1/3 ms), 2,000 frames each, each on its own 128 ids (id reuse every
128 ms, far beyond any delay drawn here: no frame is overtaken by a newer one of its id, so
there are no stale drops and the measured delays are the configured ones, not survivors):

- floor: ``uniform`` 2-12 ms with ``drop_prob`` 0.05. Receive time - the schedule's planned
  release of each of its frames is the latency the loop, the bus (collisions included) and
  the receiver add; measured at the same moments, under the same traffic and the same host
  stalls as the tested streams. Its drops are counted at the receiver;
- ``uniform`` 2-12 ms; ``lognormal`` median 5 ms, sigma 0.5.

Thresholds:
- distributions: two-sample Kolmogorov-Smirnov test of a stream's measured delays against
  50,000 synthetic delays = draws from scipy's distribution of its configuration (not from
  drivers.jitter) + floor latencies resampled; the top 2 % of both samples is trimmed (host
  stalls of 20-60 ms hit ~1 % of the time here, see docs/environment.md). Pass if p > 0.001;
  negative control: the same measured delays against a wrong configuration (upper bound /
  median 20 % too large) must give p < 0.001. The seeds (1, 2) are fixed, so the schedules
  draw the same delays every run (one-sample KS against the exact CDF: p = 0.96 / 0.57), which
  leaves the margin of the test to what varies from run to run: the bus, the loop and the host;
- drops: frames missing at the receiver = the schedule's random drops (the paced bus loses
  nothing), within 4 binomial standard deviations of N * 0.05;
- order: per id, frames arrive in submission order; nothing arrives twice or under another id.

If a KS check fails while a host stall (> 10 ms beyond a planned release, seen at the
receiver) hit the run, the run is repeated once; a failure without a stall fails at once.
Everything is bounded: the receiver's start, the run, the report, the join.
"""

from __future__ import annotations

import math
import multiprocessing
import struct
import time

import numpy as np
import pytest
from scipy import stats

from drivers.jitter import JitterConfig, JitterSchedule
from hil.runtime import sleep_until
from hil.testing import free_udp_port, wait_for
from hil.transport.can.bus import open_bus
from hil.transport.can.config import BusConfig, unique_udp_channel

N = 2000  # frames per stream
PERIOD = 1e-3  # s between two submits of one stream
N_IDS = 128  # ids per stream
BASE_ID = 0x400
END_ID = 0x7FF
BITRATE = 1_000_000
P_KS = 1e-3
TRIM = 0.98  # keep delays up to this quantile of each sample
N_SYNTH = 50_000
STALL = 10e-3  # s beyond a planned release: the host stalled the run
DROP_P = 0.05
RUN_LIMIT = N * PERIOD + 20.0  # s, hard bound of one run
_PAYLOAD = struct.Struct("<BxIxx")  # stream, seq

FLOOR = JitterConfig("uniform", low=2e-3, high=12e-3, drop_prob=DROP_P, seed=11)
CASES = {
    # name: (config, wrong config for the negative control)
    "uniform": (JitterConfig("uniform", low=2e-3, high=12e-3, seed=1),
                JitterConfig("uniform", low=2e-3, high=14e-3)),
    "lognormal": (JitterConfig("lognormal", median=5e-3, sigma=0.5, seed=2),
                  JitterConfig("lognormal", median=6e-3, sigma=0.5)),
}
STREAMS = (FLOOR, *(cfg for cfg, _ in CASES.values()))

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]  # a spawned receiver process


# --------------------------------------------------------------------------- receiver


def _receiver(cfg: dict, ready, count, results, limit: float) -> None:
    """Spawned: stamp every frame until the END frame (or ``limit`` s), report by queue;
    ``count`` is the number of frames stamped so far."""
    rows: list[tuple[int, int, int, float]] = []
    with open_bus(BusConfig.from_dict(cfg)) as bus:
        ready.set()
        end = time.monotonic() + limit
        while time.monotonic() < end:
            f = bus.recv(0.2)
            if f is None:
                continue
            if f.arbitration_id == END_ID:
                break
            stream, seq = _PAYLOAD.unpack(f.data)
            rows.append((stream, seq, f.arbitration_id, f.t))
            count.value = len(rows)
    results.put(rows)


# --------------------------------------------------------------------------- sender


class Stream:
    """One schedule's frames: submit / planned release / send / receive time per seq."""

    def __init__(self, index: int, cfg: JitterConfig) -> None:
        self.index, self.cfg = index, cfg
        self.sched = JitterSchedule(cfg)
        self.ids = BASE_ID + index * N_IDS + np.arange(N) % N_IDS
        self.t_submit = np.full(N, np.nan)
        self.t_plan = np.full(N, np.nan)
        self.t_send = np.full(N, np.nan)
        self.t_rx = np.full(N, np.nan)
        self.rx_order: list[int] = []
        self.seq = 0
        self.next_submit = math.inf

    @property
    def stats(self) -> dict[str, int]:
        return self.sched.stats.as_dict()

    @property
    def released(self) -> np.ndarray:
        return np.flatnonzero(np.isfinite(self.t_plan))

    @property
    def received(self) -> np.ndarray:
        return np.flatnonzero(np.isfinite(self.t_rx))

    @property
    def delays(self) -> np.ndarray:
        """Receive - submit of every received frame (s)."""
        k = self.received
        return self.t_rx[k] - self.t_submit[k]

    @property
    def latency(self) -> np.ndarray:
        """Receive - planned release of every received frame (s)."""
        k = self.received
        return self.t_rx[k] - self.t_plan[k]


def _send_all(bus, streams: list[Stream]) -> None:
    """The sender loop: submits every PERIOD per stream, releases due frames, sends them."""
    clock = time.monotonic
    t0 = clock()
    for s in streams:
        s.next_submit = t0 + s.index * PERIOD / len(streams)
    hard = t0 + RUN_LIMIT
    while True:
        now = clock()
        assert now < hard, f"the sender loop did not finish within {RUN_LIMIT} s"
        for s in streams:
            if s.seq < N and now >= s.next_submit:
                k = s.seq
                s.sched.submit(int(s.ids[k]), now, k)
                s.t_submit[k] = now
                s.seq = k + 1
                s.next_submit += PERIOD
                if s.next_submit < now:  # late (a stall): go on from now, no burst
                    s.next_submit = now + PERIOD
        # Due frames of every stream go out in planned-release order, as from one schedule:
        # after a late wake-up no stream waits behind the others' frames by construction.
        now = clock()
        due = sorted((r.t_release, s.index, r) for s in streams for r in s.sched.pop_due(now))
        for t_release, index, r in due:
            s = streams[index]
            k = r.payload
            s.t_plan[k] = t_release
            s.t_send[k] = bus.send(r.frame_id, _PAYLOAD.pack(index, k))
        nxt = math.inf
        for s in streams:
            if s.seq < N:
                nxt = min(nxt, s.next_submit)
            rel = s.sched.next_release()
            if rel is not None:
                nxt = min(nxt, rel)
        if nxt == math.inf:
            return
        sleep_until(nxt)


def _run(request) -> list[Stream]:
    """One run: a receiver process, all streams interleaved on one fresh bus."""
    bus_cfg = BusConfig(channel=unique_udp_channel(request.node.nodeid), port=free_udp_port(),
                        bitrate=BITRATE, pace=True)
    streams = [Stream(i, cfg) for i, cfg in enumerate(STREAMS)]
    limit = RUN_LIMIT + 40.0
    ctx = multiprocessing.get_context("spawn")
    ready, count, results = ctx.Event(), ctx.Value("i", 0, lock=False), ctx.Queue()
    proc = ctx.Process(target=_receiver, args=(bus_cfg.as_dict(), ready, count, results, limit),
                       daemon=True)
    proc.start()
    try:
        assert ready.wait(60.0), "receiver process did not start"
        with open_bus(bus_cfg) as bus:
            _send_all(bus, streams)
            sent = sum(s.released.size for s in streams)
            try:  # the event: the receiver has stamped every frame sent
                wait_for(lambda: count.value >= sent, 30.0, f"the receiver to get {sent} frames")
            except AssertionError:
                pass  # a frame lost on the way: the checks below name it
            for _ in range(3):
                bus.send(END_ID, b"")
        rows = results.get(timeout=30.0)
        proc.join(10.0)
    finally:
        if proc.is_alive():
            proc.kill()
            proc.join(5.0)
    for index, seq, ident, t in rows:
        s = streams[index]
        assert ident == s.ids[seq], f"stream {index} frame {seq} arrived under id {ident:#x}"
        assert math.isnan(s.t_rx[seq]), f"stream {index} frame {seq} arrived twice"
        s.t_rx[seq] = t
        s.rx_order.append(seq)
    return streams


def _stalled(streams: list[Stream]) -> float:
    """Largest receive - planned release of the run (s): a host stall shows here."""
    return max(float(np.max(s.latency)) for s in streams)


# --------------------------------------------------------------------------- checks


def _config_draws(cfg: JitterConfig, n: int, rng: np.random.Generator) -> np.ndarray:
    """n delays of ``cfg`` from scipy's distribution of it (not from drivers.jitter)."""
    if cfg.distribution == "uniform":
        dist = stats.uniform(loc=cfg.low, scale=cfg.high - cfg.low)
    elif cfg.distribution == "lognormal":
        dist = stats.lognorm(s=cfg.sigma, scale=cfg.median)
    else:  # pragma: no cover - only the two above are used here
        raise ValueError(cfg.distribution)
    return dist.rvs(size=n, random_state=rng)


def _trim(x: np.ndarray) -> np.ndarray:
    return x[x <= np.quantile(x, TRIM)]


def _ks(measured: np.ndarray, cfg: JitterConfig, floor: np.ndarray, seed: int) -> float:
    """Two-sample KS p of measured delays against delays of ``cfg`` + the floor latency."""
    rng = np.random.default_rng(seed)
    synth = _config_draws(cfg, N_SYNTH, rng) + rng.choice(floor, size=N_SYNTH, replace=True)
    return float(stats.ks_2samp(_trim(measured), _trim(synth)).pvalue)


def _check_delivery(s: Stream) -> None:
    """Every released frame arrived (and nothing else), in submission order per id."""
    assert s.seq == N
    np.testing.assert_array_equal(s.received, s.released)
    st = s.stats
    assert st["dropped_stale"] == 0 and st["dropped_burst"] == 0
    assert st["released"] == s.received.size
    assert (s.t_send[s.released] >= s.t_plan[s.released] - 1e-9).all()
    last: dict[int, int] = {}
    for seq in s.rx_order:
        ident = int(s.ids[seq])
        assert seq > last.get(ident, -1), f"id {ident:#x}: frame {seq} after {last[ident]}"
        last[ident] = seq


@pytest.fixture(scope="module")
def run(request) -> list[Stream]:
    return _run(request)


def test_every_frame_arrives_once_in_order_per_id(run) -> None:
    for s in run:
        _check_delivery(s)
    for s in run[1:]:
        assert s.received.size == N  # no drops configured


def test_drops_measured_at_the_receiver(run) -> None:
    s = run[0]
    missing = N - s.received.size
    assert missing == s.stats["dropped_random"]  # the paced bus lost nothing
    sd = math.sqrt(N * DROP_P * (1 - DROP_P))
    assert abs(missing - N * DROP_P) <= 4 * sd, (
        f"{missing} of {N} frames missing at the receiver, expected {N * DROP_P:.0f} ± "
        f"{4 * sd:.0f} (4 sigma)")


def test_floor_latency(run) -> None:
    """Scheduled release -> receiver: well within a millisecond at p50 (docs/environment.md: bus
    one-way p50 67 µs in docs/benchmarks.md); the tail is the host's and is not asserted."""
    lat = run[0].latency
    assert (lat > 0).all()
    assert np.median(lat) < 1e-3, f"floor latency p50 {np.median(lat) * 1e6:.0f} µs"


@pytest.mark.parametrize("name", sorted(CASES))
def test_delays_at_the_receiver_match_the_configuration(request, run, name: str) -> None:
    cfg, wrong = CASES[name]
    index = STREAMS.index(cfg)
    streams, note = run, ""
    p = _ks(streams[index].delays, cfg, streams[0].latency, seed=101)
    if p <= P_KS and _stalled(streams) > STALL:
        note = f" (a re-run: the first run had a {_stalled(streams) * 1e3:.0f} ms host stall)"
        streams = _run(request)
        for s in streams:
            _check_delivery(s)
        p = _ks(streams[index].delays, cfg, streams[0].latency, seed=102)
    d, floor = streams[index].delays, streams[0].latency
    assert d.size == N
    assert p > P_KS, (
        f"{name}: KS p = {p:.3g} <= {P_KS} against the configuration + floor{note}; "
        f"measured p50 {np.median(d) * 1e3:.2f} ms, floor p50 {np.median(floor) * 1e6:.0f} µs, "
        f"worst latency {_stalled(streams) * 1e3:.1f} ms")
    p_wrong = _ks(d, wrong, floor, seed=103)
    assert p_wrong < P_KS, f"{name}: negative control not rejected (p = {p_wrong:.3g}){note}"


def test_sender_loop_releases_on_time(run) -> None:
    """The loop sends each frame at its planned release (its bus slot aside), so the delays
    at the receiver are the schedule's, not the loop's: p50 of send - planned < 0.5 ms."""
    for s in run:
        k = s.released
        late = s.t_send[k] - s.t_plan[k]
        assert np.isfinite(late).all()
        assert np.median(late) < 0.5e-3, f"stream {s.index}: p50 {np.median(late) * 1e6:.0f} µs"
