"""Soak benchmark (issues 14, 15): memory, descriptors, threads and timing of a long run.

`python bench/bench_soak.py [--seconds 1800] [--every 10] [--chaos [--fault-every 60]]`

Runs `hil launch figure8 --clock wall` for ``--seconds`` (default 1800) and samples, for the
launcher and each of the four nodes, every ``--every`` seconds: the resident set size (VmRSS),
the open file descriptors (/proc/PID/fd) and the threads (/proc/PID/status Threads). The
anchor is each process's own value at 2 minutes into the run (start-up done): the targets are
at most 5 % RSS and FD growth from there to the end, and the same thread count. Beside it,
the plant's control-tick lateness per wall minute (``summary.json``
``latency.control_tick_lateness_per_minute_s``), the p99 of the last five minutes against the
first five (target at most 1.2x).

``--chaos``: the same run with a fault every ``--fault-every`` s (default 60), each drawn as
``hil chaos`` draws them (seed 1: kind, target, time in the minute, length) from every kind
but those aimed at the plant (the simulation cannot be restarted: a plant killed ends the run),
a second driver (its bus conflict latches the driver to neutral for the rest of the run, by
design) and ``bus_down`` (a socketcan rig's); ``[rig.restart]`` brings back a controller, driver or
devices that a fault killed or hung. The run is then held to the shared invariants
(``hil test``'s, only faulted nodes may fail) and the same growth targets.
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
    ap.add_argument("--chaos", action="store_true", help="a drawn fault every --fault-every s")
    ap.add_argument("--fault-every", type=float, default=60.0)
    args = ap.parse_args()
    if args.seconds < ANCHOR_S + 60:
        ap.error(f"--seconds must be at least {ANCHOR_S + 60:g} (anchor at {ANCHOR_S:g} s)")
    tmp = Path(tempfile.mkdtemp(prefix="hil-soak-"))
    out = tmp / "run"
    rig = isolated_rig("soak")
    target = "figure8"
    faults: list[dict] = []
    if args.chaos:
        faults = _chaos_faults(args.seconds, args.fault_every)
        target = str(_chaos_scenario(tmp / "soak-chaos.toml", faults))
    cmd = [sys.executable, "-m", "hil", "launch", target, "--clock", "wall", "--duration",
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
    summary_path = out / "summary.json"
    if launcher.returncode != 0 and not (args.chaos and summary_path.exists()):
        print((tmp / "launch.log").read_text()[-3000:], file=sys.stderr)
        return 1
    summary = json.loads(summary_path.read_text())
    verdict = ""
    if args.chaos:  # a faulted run is judged by the invariants, not by its exit code
        from hil.campaign.expect import evaluate
        from hil.scenario.loader import load_scenario

        checks = evaluate(load_scenario(out / "scenario.toml"), out, summary)
        broken = [c for c in checks if not c.ok]
        kinds: dict[str, int] = {}
        for f in faults:
            kinds[f["kind"]] = kinds.get(f["kind"], 0) + 1
        verdict = (f"{len(faults)} faults drawn ({', '.join(f'{k} {n}' for k, n in sorted(kinds.items()))}), "
                   f"{len(summary.get('faults', []))} announced (cont and bus_up included), "
                   f"{len(summary.get('restarts', []))} restarts, failed nodes "
                   f"{summary.get('failed_nodes') or 'none'}, fault errors "
                   f"{summary.get('fault_errors') or 'none'}; shared invariants: "
                   + ("all held" if not broken else
                      "BROKEN: " + "; ".join(f"{c.name}: {c.evidence}" for c in broken)))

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
    flag = f" --chaos --fault-every {args.fault_every:g}" if args.chaos else ""
    body = f"""
`python bench/bench_soak.py --seconds {args.seconds:g}{flag}`: one `hil launch {'with a drawn fault every ' + format(args.fault_every, 'g') + ' s' if args.chaos else 'figure8'} --clock wall`
of {args.seconds:g} s (total RMS {summary['table1_rms_m']['total']:.4f} m, {summary['steps']['truth']}
steps, {summary['steps']['missing_command']} without a command); the resident set size (VmRSS),
open file descriptors and threads of every process sampled every {args.every:g} s, on an
otherwise idle machine. Anchor: each process's own values at {ANCHOR_S:g} s into the run;
targets at most 5 % RSS and FD growth after it, threads constant.{chr(10) + chr(10) + verdict + chr(10) if verdict else ''}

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
        if args.chaos:
            write_section("soak-chaos", f"Long wall-clock run with a fault every "
                          f"{args.fault_every:g} s ({args.seconds:g} s): memory, tick "
                          f"lateness, invariants", body)
        else:
            write_section("soak", f"Long wall-clock run ({args.seconds:g} s): memory and "
                          f"tick lateness", body)
    return 0


def _chaos_faults(seconds: float, every: float) -> list[dict]:
    """One drawn fault in each ``every`` s of the run after its first (none at the plant, no
    second driver, no bus_down), at its drawn time within that window."""
    from hil.campaign.chaos import draw
    from hil.scenario.faults import DRAWN_KINDS

    out = []
    for w in range(1, int((seconds - 30.0) // every)):
        for j in range(100):  # redraw one aimed at the plant, or a second driver (its bus
            # conflict latches the driver to neutral for the rest of the run, by design)
            f = draw(1, w * 100 + j, DRAWN_KINDS, every, "wall")["fault"]
            if f.get("node") != "plant" and f.get("payload") != "second_driver":
                break
        out.append({**f, "t": round(w * every + f["t"], 2)})
    return out


def _chaos_scenario(path: Path, faults: list[dict]) -> Path:
    """figure8 with ``faults`` and every restartable node on-failure (at most 100 times)."""
    def value(v: object) -> str:
        return json.dumps(v)  # numbers and strings: TOML and JSON agree

    lines = ['[run]', 'name = "soak-chaos"', 'mode = "launch"', '[expect]',
             'failures = "faulted"', '[rig.restart]']
    lines += [f'{n} = {{ policy = "on-failure", limit = 100 }}'
              for n in ("controller", "driver", "devices")]
    for f in faults:
        lines.append("[[fault]]")
        lines += [f"{k} = {value(v)}" for k, v in f.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


if __name__ == "__main__":
    sys.exit(main())
