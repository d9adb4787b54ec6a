"""Soak benchmark (issues 14, 15): memory, descriptors, threads and timing of a long run.

`python bench/bench_soak.py [--seconds 1800] [--every 10]`

Runs `hil launch figure8 --clock wall` for ``--seconds`` (default 1800) and samples, for the
launcher and each of the four nodes, every ``--every`` seconds: the resident set size (VmRSS),
the open file descriptors (/proc/PID/fd) and the threads (/proc/PID/status Threads). The
anchor is each process's own value at 2 minutes into the run (start-up done): the targets are
at most 5 % RSS and FD growth from there to the end, and the same thread count. Beside it,
the plant's control-tick lateness per wall minute (``summary.json``
``latency.control_tick_lateness_per_minute_s``), the p99 of the last five minutes against the
first five (target at most 1.2x).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import write_section  # noqa: E402

from hil.testing import as_sets, isolated_rig  # noqa: E402

ANCHOR_S = 120.0


def _sample(pid: int) -> tuple[float, int, int] | None:
    """(RSS MiB, open FDs, threads) of a process, None if it is gone."""
    try:
        rss = threads = None
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1]) / 1024.0
            elif line.startswith("Threads:"):
                threads = int(line.split()[1])
        fds = len(list(Path(f"/proc/{pid}/fd").iterdir()))
    except OSError:
        return None
    if rss is None or threads is None:
        return None
    return rss, fds, threads


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=1800.0)
    ap.add_argument("--every", type=float, default=10.0)
    ap.add_argument("--no-doc", action="store_true", help="print only")
    args = ap.parse_args()
    if args.seconds < ANCHOR_S + 60:
        ap.error(f"--seconds must be at least {ANCHOR_S + 60:g} (anchor at {ANCHOR_S:g} s)")
    tmp = Path(tempfile.mkdtemp(prefix="hil-soak-"))
    out = tmp / "run"
    rig = isolated_rig("soak")
    cmd = [sys.executable, "-m", "hil", "launch", "figure8", "--clock", "wall", "--duration",
           str(args.seconds), "--quiet", "--no-plots", "--json", "--out", str(out),
           *sum((["--set", s] for s in as_sets(rig)), [])]
    log = open(tmp / "launch.log", "wb")
    launcher = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    pids: dict[str, int] = {}
    while not pids and launcher.poll() is None:
        try:
            pids = json.loads((out / "pids.json").read_text() or "{}")
        except (OSError, ValueError):
            time.sleep(0.2)
    procs = {"launcher": launcher.pid, **pids}
    t0 = time.monotonic()
    samples: dict[str, list[tuple[float, float, int, int]]] = {n: [] for n in procs}
    while launcher.poll() is None:
        t = time.monotonic() - t0
        for name, pid in procs.items():
            r = _sample(pid)
            if r is not None:
                samples[name].append((t, *r))
        time.sleep(args.every)
    log.close()
    if launcher.returncode != 0:
        print((tmp / "launch.log").read_text()[-3000:], file=sys.stderr)
        return 1
    summary = json.loads((out / "summary.json").read_text())

    rows = []
    worst = worst_fd = 0.0
    threads_same = True
    for name, xs in samples.items():
        after = [x for x in xs if x[0] >= ANCHOR_S]
        if len(after) < 2:
            continue
        (_, anchor, fd0, _), (_, end, fd1, _) = after[0], after[-1]
        peak = max(x[1] for x in after)
        growth = 100.0 * (end - anchor) / anchor
        worst = max(worst, 100.0 * (peak - anchor) / anchor)
        fd_peak = max(x[2] for x in after)
        worst_fd = max(worst_fd, 100.0 * (fd_peak - fd0) / fd0)
        ths = sorted({x[3] for x in after})
        threads_same = threads_same and len(ths) == 1
        rows.append(f"| {name} | {xs[0][1]:.1f} | {anchor:.1f} | {end:.1f} | {peak:.1f} | "
                    f"{growth:+.2f} % | {fd0} -> {fd1} (peak {fd_peak}) | "
                    f"{', '.join(map(str, ths))} |")
    lat = summary["latency"]
    per_min = lat.get("control_tick_lateness_per_minute_s", [])
    mrows = [f"| {int(r['minute'])}{' (partial)' if r.get('partial') else ''} | {int(r['n'])} | "
             f"{1e3 * r['p50']:.3f} | {1e3 * r['p99']:.3f} | {1e3 * r['max']:.2f} |"
             for r in per_min]
    tot = lat["control_tick_lateness_s"]
    full = [r for r in per_min if not r.get("partial")]
    first5 = max((r["p99"] for r in full[:5]), default=float("nan"))
    last5 = max((r["p99"] for r in full[-5:]), default=float("nan"))
    body = f"""
`python bench/bench_soak.py --seconds {args.seconds:g}`: one `hil launch figure8 --clock wall`
of {args.seconds:g} s (total RMS {summary['table1_rms_m']['total']:.4f} m, {summary['steps']['truth']}
steps, {summary['steps']['missing_command']} without a command); the resident set size (VmRSS),
open file descriptors and threads of every process sampled every {args.every:g} s, on an
otherwise idle machine. Anchor: each process's own values at {ANCHOR_S:g} s into the run;
targets at most 5 % RSS and FD growth after it, threads constant.

| process | RSS at start, MiB | at {ANCHOR_S:g} s (anchor) | at the end | peak after the anchor | end vs anchor | open FDs, anchor -> end | threads after the anchor |
|---|---|---|---|---|---|---|---|
{chr(10).join(rows)}

Largest RSS rise of any process above its anchor (peak): **{worst:.2f} %** (target <= 5 %);
largest FD rise: **{worst_fd:.1f} %** (target <= 5 %); threads constant in every process:
**{'yes' if threads_same else 'NO'}**. Tick-lateness p99, worst minute of the last five
against the worst of the first five: **{last5 / first5:.2f}x** ({1e3 * last5:.3f} ms /
{1e3 * first5:.3f} ms; target <= 1.2x).

Control-tick lateness of the plant's 10 Hz timer per wall minute (`summary.json`
`latency.control_tick_lateness_per_minute_s`), ms; the whole run: p50
{1e3 * tot['p50']:.3f}, p99 {1e3 * tot['p99']:.3f}, max {1e3 * tot['max']:.2f} over
{int(tot['n'])} ticks.

| minute | ticks | p50 | p99 | max |
|---|---|---|---|---|
{chr(10).join(mrows)}
"""
    print(body)
    if not args.no_doc:
        write_section("soak", f"Long wall-clock run ({args.seconds:g} s): memory and "
                      f"tick lateness", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
