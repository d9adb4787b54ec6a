"""Benchmark of the live view (issue 17): `python bench/bench_view.py [--quick] [--write]`.

1. A stalled Foxglove client does not slow the rig. Wall-clock `hil launch` runs of the same
   scenario: three without a view (their spread is the noise of a run), two with `--view` and a
   client reading every channel, two with `--view` and a client that subscribes to every
   channel and stops reading for 10 s (its receive window 4 KiB). Compared: the plant's tick
   lateness p99 (summary.json `latency.control_tick_lateness_s`), and what the bridge counted
   (view-diag.json: `clients.outbox_full`, `drop.queue`, what it sent).
   Target: the stalled runs' p99 within the noise of the runs without it.
2. The view does not slow a lockstep run. Lockstep `hil launch` runs in rounds: without a
   view; with `--view` and no client; with a client on the channels of docs/foxglove-layout.json
   (what a user watching the shipped layout asks for); with a client on every channel, /can
   included. The rate is the plant's stepping rate (its steps over the wall time from the
   first step: plant-diag.json `real_time_factor` x 10) — the launch's own wall time also
   holds five processes' start-up, a quarter of a 20 s run here. Per round the ratio to that
   round's run without a view (the host's speed drifts between rounds); the median of the
   rounds. Target: within 10 %. The CPU steal of the machine in each run is printed: on a
   shared host it is the noise.

`--quick` (a smoke run, a few minutes): one run of each kind, short. `--write` puts the section
into docs/benchmarks.md; without it the markdown is printed only.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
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
from _report import load_average, write_section  # noqa: E402
from view_client import RawClient  # noqa: E402

from hil.testing import as_sets, isolated_rig, reserve_ports  # noqa: E402

LAYOUT = ROOT / "docs" / "foxglove-layout.json"


def _steal() -> int:
    """The machine's CPU steal so far (clock ticks, /proc/stat): time a shared host gave to
    others while this VM wanted to run."""
    try:
        return int(Path("/proc/stat").read_text().split("\n", 1)[0].split()[8])
    except (OSError, IndexError, ValueError):
        return 0


def _cpu_of(run_dir: Path, stop: threading.Event, out: dict) -> None:
    """The CPU seconds (user + system) of the `hil view` process serving ``run_dir``, sampled
    every 0.2 s until ``stop`` (the last sample: it misses at most its last 0.2 s)."""
    tick = os.sysconf("SC_CLK_TCK")
    pid = None
    while not stop.wait(0.2):
        if pid is None:
            for d in Path("/proc").iterdir():
                try:
                    cmd = (d / "cmdline").read_bytes().split(b"\0")
                except (OSError, ValueError):
                    continue
                if b"view" in cmd and str(run_dir).encode() in cmd:
                    pid = d.name
                    break
            continue
        try:
            f = (Path("/proc") / pid / "stat").read_text().rsplit(")", 1)[1].split()
            out["view_cpu"] = (int(f[11]) + int(f[12])) / tick
        except (OSError, IndexError, ValueError):
            pass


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
    s["_plant"] = json.loads((out / "plant-diag.json").read_text())
    return s


def _p99(s: dict) -> float:
    return float(s["latency"]["control_tick_lateness_s"]["p99"])


def _client(port: int, which: str, rcvbuf: int | None = None) -> RawClient:
    """A client subscribed to ``which`` channels: "all", or "layout" (those the shipped
    layout names)."""
    c = RawClient("127.0.0.1", port, rcvbuf=rcvbuf)
    chans = c.channels()
    if which == "layout":
        text = LAYOUT.read_text()
        chans = {k: v for k, v in chans.items() if f'"{k}"' in text}
    c.subscribe(list(chans.values()))
    return c


def _reader(c: RawClient, got: dict) -> threading.Thread:
    def read() -> None:
        try:
            while True:
                kind, _ = c.recv()
                got["n"] += kind == 2
        except Exception:
            return

    th = threading.Thread(target=read, daemon=True)
    th.start()
    return th


def run(out: Path, clock: str, duration: float, client: str | None, view: bool,
        stall_s: float | None = None) -> dict:
    """One `hil launch`: ``view`` with --view; ``client`` None / "layout" / "all"; a client
    that stalls ``stall_s`` s (then leaves) instead of reading."""
    port = reserve_ports() if view else None
    steal0 = _steal()
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = _launch(out, clock, duration, port)
    got: dict = {"n": 0, "view_cpu": 0.0}
    done = threading.Event()
    if view:
        threading.Thread(target=_cpu_of, args=(out, done, got), daemon=True).start()
    if view and client is not None:
        _wait_view(out, proc)
        if stall_s is not None:
            c = _client(port, client, rcvbuf=4096)
            time.sleep(stall_s)  # the client stalls: this is what is measured, not a wait
            c.close()
        else:
            _reader(_client(port, client), got)
    s = _finish(proc, out, duration + 120)
    done.set()
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    s["_cpu"] = ru1.ru_utime + ru1.ru_stime - ru0.ru_utime - ru0.ru_stime  # all of the run
    s["_view_cpu"] = got["view_cpu"]
    s["_received"] = got["n"]
    s["_steal"] = _steal() - steal0
    s["_step_rate"] = 10.0 * float(s["_plant"]["stats"]["real_time_factor"])
    return s


LOCK_KINDS = (("none", False, None), ("view", True, None), ("layout", True, "layout"),
              ("all", True, "all"))
LOCK_LABELS = {"none": "without a view", "view": "with --view, no client",
               "layout": "with --view, a client on the layout's channels",
               "all": "with --view, a client on every channel (/can included)"}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="a short smoke run (a few minutes)")
    ap.add_argument("--write", action="store_true", help="write docs/benchmarks.md")
    ap.add_argument("--rounds", type=int, default=5, help="lockstep rounds (default 5)")
    ap.add_argument("--lockstep-only", action="store_true",
                    help="only part 2 (no --write: the section has both)")
    args = ap.parse_args()
    if args.lockstep_only and args.write:
        ap.error("--lockstep-only does not write docs/benchmarks.md")
    wall_s, stall_s = (12.0, 10.0) if args.quick else (40.0, 10.0)
    n_plain, n_read, n_stall = (1, 1, 1) if args.quick else (3, 2, 2)
    lock_s, rounds = (60.0, 1) if args.quick else (300.0, args.rounds)
    load0 = load_average()
    with TemporaryDirectory(prefix="bench-view-") as tmp:
        t = Path(tmp)
        wall: dict[str, list[dict]] = {"plain": [], "read": [], "stall": []}
        for i in range(0 if args.lockstep_only else max(n_plain, n_read, n_stall)):
            # interleaved: the host's drift hits all kinds alike
            if i < n_plain:
                wall["plain"].append(run(t / f"wall-plain-{i}", "wall", wall_s, None, False))
            if i < n_read:
                wall["read"].append(run(t / f"wall-read-{i}", "wall", wall_s, "all", True))
            if i < n_stall:
                wall["stall"].append(run(t / f"wall-stall-{i}", "wall", wall_s, "all", True,
                                         stall_s))
        lock: dict[str, list[dict]] = {k: [] for k, _, _ in LOCK_KINDS}
        for i in range(rounds):
            for kind, view, client in LOCK_KINDS:
                lock[kind].append(run(t / f"lock-{kind}-{i}", "lockstep", lock_s, client, view))
    rows = lock_rows(lock, lock_s, rounds) if args.lockstep_only else \
        wall_rows(wall, wall_s, stall_s) + [""] + lock_rows(lock, lock_s, rounds)
    steal = [s["_steal"] for v in lock.values() for s in v]
    dec = [sum(v for k, v in s["_view"]["counters"].items() if k.startswith("decimated."))
           for s in lock["all"] if s["_view"]]
    rows += [
        "",
        f"CPU steal per lockstep run: {min(steal)} to {max(steal)} ticks (of "
        f"{os.cpu_count() or 1} x 100 a second). The every-channel client's runs left out "
        f"{', '.join(f'{d:.0f}' for d in dec)} messages for the viewer (--max-rate, counted "
        f"`decimated.<channel>`; run.mcap has every one). Load average at the start: {load0}."
        + (" (--quick: one run of each, no noise.)" if args.quick else ""),
    ]
    body = "\n".join(rows)
    print(body)
    if args.write:
        write_section("view", "Live view (hil view): a stalled client and the lockstep rate",
                      "`python bench/bench_view.py`\n\n" + body)


def wall_rows(wall: dict, wall_s: float, stall_s: float) -> list[str]:
    p = {k: [_p99(s) for s in v] for k, v in wall.items()}
    noise = max(p["plain"]) - min(p["plain"]) if len(p["plain"]) > 1 else float("nan")
    mean_plain = statistics.mean(p["plain"])
    rows = [
        f"| wall run (figure8, {wall_s:.0f} s) | tick lateness p99 (ms) | CPU steal (ticks) |",
        "|---|---|---|",
    ]
    for k, label in (("plain", "without a view"), ("read", "with --view, a client reading "
                                                           "every channel"),
                     ("stall", f"with --view, a client on every channel stalled {stall_s:.0f} "
                               "s")):
        for i, s in enumerate(wall[k]):
            rows.append(f"| {label} ({'abc'[i]}) | {p[k][i] * 1e3:.3f} | {s['_steal']} |")
    worst = max(abs(x - mean_plain) for x in p["stall"])
    cnt = [s["_view"]["counters"] for s in wall["stall"] if s["_view"]]
    stats = [s["_view"]["stats"] for s in wall["stall"] if s["_view"]]
    sent = [sum(v for k, v in c.items() if k.startswith("sent.")) for c in cnt]

    def each(xs: list) -> str:
        return ", ".join(f"{x:.0f}" for x in xs)

    outbox = each([c.get("clients.outbox_full", 0) for c in cnt])
    dropped = each([c.get("drop.queue", 0) for c in cnt])
    depth = each([st.get("queue.depth_max", 0) for st in stats])
    rows += [
        "",
        f"Noise (spread of the runs without a view): {noise * 1e3:.3f} ms. The stalled runs "
        f"differ from their mean by at most {worst * 1e3:.3f} ms "
        f"({'within' if worst <= noise else 'OUTSIDE'} the noise); the reading runs by "
        f"{max(abs(x - mean_plain) for x in p['read']) * 1e3:.3f} ms. In the stalled runs the "
        f"bridge counted `clients.outbox_full` = {outbox}, `drop.queue` = {dropped}, and sent "
        f"{each(sent)} messages (its queue's depth at most {depth}).",
    ]
    return rows


def lock_rows(lock: dict, lock_s: float, rounds: int) -> list[str]:
    rows = [
        f"| lockstep run (figure8, {lock_s:.0f} s simulated) | stepping rate (steps/s), by "
        f"round | median ratio to the round's run without a view | launch-level rate "
        f"(median) | CPU ms a step: rig / view (median) | messages the client received "
        f"(median) |",
        "|---|---|---|---|---|---|",
    ]
    base = [s["_step_rate"] for s in lock["none"]]
    for kind, _, client in LOCK_KINDS:
        rates = [s["_step_rate"] for s in lock[kind]]
        ratio = statistics.median(r / b for r, b in zip(rates, base))
        launch_rate = statistics.median(10.0 * float(s["timing"]["real_time_factor"])
                                        for s in lock[kind])
        recv = statistics.median(s["_received"] for s in lock[kind]) if client else 0
        steps = lock_s * 10.0
        rig_ms = statistics.median((s["_cpu"] - s["_view_cpu"]) / steps * 1e3 for s in lock[kind])
        view_ms = statistics.median(s["_view_cpu"] / steps * 1e3 for s in lock[kind])
        rows.append(f"| {LOCK_LABELS[kind]} | {' / '.join(f'{r:.1f}' for r in rates)} | "
                    f"{(ratio - 1) * 100:+.1f} % | {launch_rate:.1f} | {rig_ms:.2f} / "
                    f"{view_ms:.2f} | {recv:.0f} |")
    return rows

if __name__ == "__main__":
    main()
