"""Benchmark of the live view (issue 17): `python bench/bench_view.py [--quick] [--write]`.

1. A stalled Foxglove client does not slow the rig. Wall-clock `hil launch` runs of the same
   scenario: two without a view (their difference is the noise of a run), then one with
   `--view` and a client that connects, subscribes to every channel and stops reading for
   10 s (its receive window 4 KiB). Compared: the plant's tick lateness p99 (summary.json
   `latency.control_tick_lateness_s`), and what the bridge counted (view-diag.json:
   `clients.outbox_full`, `drop.queue`, what it sent).
   Target: the stalled run's p99 within the noise of the two plain runs.
2. The view does not slow a lockstep run. Lockstep `hil launch` runs alternating without and
   with `--view` plus a client that reads every channel; the rate is simulated steps per
   wall second (summary.json `timing.real_time_factor` x 10). Target: within 10 %.

`--quick` (a smoke run, under a minute): one plain wall run, the stalled one, and one lockstep
pair, all short. `--write` puts the section into docs/benchmarks.md; without it the markdown is
printed only.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from tempfile import TemporaryDirectory

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(ROOT / "tests"))
from _report import write_section  # noqa: E402
from view_client import RawClient  # noqa: E402

from hil.testing import as_sets, isolated_rig, reserve_ports  # noqa: E402


def _view_port() -> int:
    """A port for hil view that no rig's Zenoh ports overlap: blocks of 4 never overlap each
    other (hil.testing.reserve_ports), a block of 1 may fall inside one of 4."""
    return reserve_ports(4)


def _launch(out: Path, clock: str, duration: float, view_port: int | None) -> subprocess.Popen:
    rig = isolated_rig(out.name)
    argv = [sys.executable, "-m", "hil", "launch", "figure8", "--clock", clock, "--duration",
            str(duration), "--quiet", "--no-plots", "--out", str(out),
            *sum((["--set", s] for s in as_sets(rig)), [])]
    if view_port is not None:
        argv += ["--view", str(view_port)]
    out.mkdir(parents=True, exist_ok=True)
    log = open(out.parent / f"{out.name}.launch.log", "wb")
    try:
        return subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
    finally:
        log.close()


def _wait_view(out: Path, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    log = out / "view.log"
    while time.monotonic() < end and proc.poll() is None:
        if log.exists() and "ws://" in log.read_text():
            return
        time.sleep(0.05)
    raise RuntimeError(f"hil view did not serve within {timeout} s ({log})")


def _finish(proc: subprocess.Popen, out: Path, timeout: float) -> dict:
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.terminate()
        proc.wait(timeout=60)
    s = json.loads((out / "summary.json").read_text())
    diag = out / "view-diag.json"
    s["_view"] = json.loads(diag.read_text()) if diag.exists() else None
    return s


def _p99(s: dict) -> float:
    return float(s["latency"]["control_tick_lateness_s"]["p99"])


def wall_run(out: Path, duration: float, stall_s: float | None) -> dict:
    port = _view_port() if stall_s is not None else None
    proc = _launch(out, "wall", duration, port)
    if stall_s is not None:
        _wait_view(out, proc)
        c = RawClient("127.0.0.1", port, rcvbuf=4096)
        c.subscribe(list(c.channels().values()))
        time.sleep(stall_s)  # the client stalls: this is what is measured, not a wait
        c.close()
    return _finish(proc, out, duration + 120)


def lockstep_run(out: Path, duration: float, with_view: bool) -> dict:
    port = _view_port() if with_view else None
    proc = _launch(out, "lockstep", duration, port)
    got = {"n": 0}
    if with_view:
        _wait_view(out, proc)
        c = RawClient("127.0.0.1", port)
        c.subscribe(list(c.channels().values()))

        def read() -> None:
            try:
                while True:
                    kind, _ = c.recv()
                    got["n"] += kind == 2
            except Exception:
                return

        threading.Thread(target=read, daemon=True).start()
    s = _finish(proc, out, duration + 120)
    s["_received"] = got["n"]
    return s


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="a short smoke run (under a minute)")
    ap.add_argument("--write", action="store_true", help="write docs/benchmarks.md")
    args = ap.parse_args()
    wall_s, stall_s = (12.0, 10.0) if args.quick else (40.0, 10.0)
    lock_s, pairs = (30.0, 1) if args.quick else (300.0, 3)
    load0 = os.getloadavg()[0]
    with TemporaryDirectory(prefix="bench-view-") as tmp:
        t = Path(tmp)
        plain = [wall_run(t / "wall-plain-a", wall_s, None)]
        if not args.quick:
            plain.append(wall_run(t / "wall-plain-b", wall_s, None))
        stalled = wall_run(t / "wall-stalled", wall_s, stall_s)
        rates: dict[str, list[float]] = {"without": [], "with": []}
        received = []
        for i in range(pairs):
            for label, v in (("without", False), ("with", True)):
                s = lockstep_run(t / f"lock-{label}-{i}", lock_s, v)
                rates[label].append(10.0 * float(s["timing"]["real_time_factor"]))
                if v:
                    received.append(s["_received"])
    p_plain = [_p99(s) for s in plain]
    noise = max(p_plain) - min(p_plain) if len(p_plain) > 1 else float("nan")
    p_st = _p99(stalled)
    vd = stalled["_view"] or {"counters": {}, "stats": {}}
    cnt = vd["counters"]
    sent = sum(v for k, v in cnt.items() if k.startswith("sent."))
    r0, r1 = statistics.median(rates["without"]), statistics.median(rates["with"])
    rows = [
        "| wall run (figure8, %.0f s) | tick lateness p99 (ms) |" % wall_s,
        "|---|---|",
        *(f"| without a view ({'ab'[i]}) | {p * 1e3:.3f} |" for i, p in enumerate(p_plain)),
        f"| with --view, a client stalled {stall_s:.0f} s | {p_st * 1e3:.3f} |",
        "",
        f"Noise (difference of the plain runs): {noise * 1e3:.3f} ms; the stalled run differs "
        f"from their mean by {abs(p_st - statistics.mean(p_plain)) * 1e3:.3f} ms. The bridge "
        f"counted `clients.outbox_full` = {cnt.get('clients.outbox_full', 0):.0f}, `drop.queue` "
        f"= {cnt.get('drop.queue', 0):.0f}, and sent {sent:.0f} messages (its queue's depth at "
        f"most {vd['stats'].get('queue.depth_max', 0):.0f}).",
        "",
        f"| lockstep run (figure8, {lock_s:.0f} s simulated) | steps per wall second (median of "
        f"{pairs}) |",
        "|---|---|",
        f"| without a view | {r0:.1f} |",
        f"| with --view and a client reading every channel | {r1:.1f} ({(r1 / r0 - 1) * 100:+.1f} "
        f"%) |",
        "",
        f"The reading client received {statistics.median(received):.0f} messages a run. Load "
        f"average at the start: {load0:.2f}." + (" (--quick: one plain run, no noise.)"
                                                if args.quick else ""),
    ]
    body = "\n".join(rows)
    print(body)
    if args.write:
        write_section("view", "Live view (hil view): a stalled client and the lockstep rate",
                      "`python bench/bench_view.py`\n\n" + body)


if __name__ == "__main__":
    main()
