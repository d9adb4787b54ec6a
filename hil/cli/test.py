"""``hil test PATH... [--junit FILE]``: run scenario files and check their expectations."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def cmd_test(args: argparse.Namespace) -> int:
    from hil.campaign.runner import collect, row, run_all, write_junit
    from hil.cli.common import UserError, _rig_overrides
    from hil.results.rundir import make_run_dir

    if args.jobs < 1:
        raise UserError(f"-j/--jobs must be >= 1, got {args.jobs}")
    files = collect(args.paths)
    out = make_run_dir("runs", "test", args.out)
    over = _rig_overrides(args) or None
    print(f"hil test: {len(files)} scenario file(s)"
          + (f", {args.jobs} at a time" if args.jobs > 1 else "")
          + f", run directories in {out}", flush=True)
    results = run_all(files, out, over, on_result=lambda r: print(row(r), flush=True),
                      jobs=args.jobs)
    if args.junit:
        write_junit(results, args.junit)
    bad = [r for r in results if not r.ok]
    print(f"{len(results) - len(bad)} passed, {len(bad)} failed"
          + (f"; JUnit XML: {args.junit}" if args.junit else ""))
    if bad:
        print("failed: " + ", ".join(r.name for r in bad), file=sys.stderr)
    return 1 if bad else 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    from hil.cli.common import _add_zenoh_arguments

    p = subparsers.add_parser(
        "test", help="run scenario files with faults and expectations; JUnit XML",
        description="Run each scenario file (a file, a folder of *.toml, or a glob) by its "
                    "[run] mode (sim, or launch: the four-process rig with its [[fault]] "
                    "campaign), check its [expect] and the shared invariants from the run "
                    "directory (the CAN capture, the recording, the summary), print one row "
                    "per file, exit 1 if any failed.")
    p.add_argument("paths", nargs="+", metavar="PATH")
    p.add_argument("--junit", metavar="FILE", help="write JUnit XML here")
    p.add_argument("-j", "--jobs", type=int, default=1, metavar="N",
                   help="run N files at once, each launch on a rig of its own (Zenoh ports "
                        "from rig.zenoh_port + 10 x its slot, a CAN group of its own and the "
                        "bus port + its slot; udp_multicast buses only); default 1")
    p.add_argument("--out", metavar="DIR", help="run directories under DIR "
                   "(default: runs/test-<UTC time>)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a value in every file, e.g. rig.zenoh_port=7460")
    _add_zenoh_arguments(p)
    p.set_defaults(func=cmd_test)
    return p


def cmd_chaos(args: argparse.Namespace) -> int:
    from hil.campaign.chaos import chaos
    from hil.cli.common import _rig_overrides
    from hil.results.rundir import make_run_dir

    kinds = tuple(k.strip() for k in args.faults.split(",") if k.strip())
    out = make_run_dir("runs", f"chaos-{args.seed}", args.out)
    print(f"hil chaos: {args.runs} run(s) of {args.scenario}, seed {args.seed}, faults "
          f"{', '.join(kinds)}, clock {args.clock}; run directories in {out}", flush=True)

    def show(i: int, row: dict, res: Any) -> None:
        f = row["fault"]
        what = " ".join(f"{k}={v}" for k, v in f.items())
        broken = row["error"] or "; ".join(f"{b['name']}: {b['evidence']}"
                                           for b in row["broken"])
        print(f"{'ok' if row['ok'] else 'FAIL':<5} run-{i:03d} {row['clock']:<8} "
              f"{row['seconds']:6.1f} s  {what}{'  ' + broken if broken else ''}", flush=True)

    rep = chaos(args.scenario, args.runs, args.seed, out, kinds, args.clock, args.duration,
                _rig_overrides(args) or None, on_result=show)
    print(f"{rep['runs'] - rep['broken_runs']} of {rep['runs']} runs held every invariant "
          f"({rep['seconds']:.0f} s); {out / 'chaos.json'}")
    if rep["broken_runs"]:
        print("reproduce a failing run with: hil test RUN_DIR/scenario.toml", file=sys.stderr)
    return 1 if rep["broken_runs"] else 0


def add_chaos_parser(subparsers: Any) -> argparse.ArgumentParser:
    from hil.campaign.chaos import CLOCKS
    from hil.cli.common import _add_zenoh_arguments
    from hil.scenario.faults import DRAWN_KINDS, FAULT_KINDS

    p = subparsers.add_parser(
        "chaos", help="a seeded fault campaign: each run draws a fault, runs the rig, checks "
                      "the shared invariants",
        description="Run SCENARIO --runs times on the four-process rig, each with one fault "
                    "drawn from --seed (kind, target, time, length, clock); hold every run to "
                    "the shared invariants; write chaos.json; exit 1 if any run broke one. A "
                    "run's own scenario.toml reproduces it: hil test RUN_DIR/scenario.toml.")
    p.add_argument("scenario", nargs="?", default="figure8")
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--faults", default=",".join(DRAWN_KINDS),
                   help=f"fault kinds to draw from, of {','.join(FAULT_KINDS)} (default: "
                        f"{','.join(DRAWN_KINDS)}; bus_down needs a socketcan rig)")
    p.add_argument("--clock", choices=CLOCKS, default="mixed",
                   help="wall, lockstep, or mixed (alternating; default)")
    p.add_argument("--duration", type=float, default=30.0, help="s of each run (default 30)")
    p.add_argument("--out", metavar="DIR")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a value of every run, e.g. rig.zenoh_port=7460")
    _add_zenoh_arguments(p)
    p.set_defaults(func=cmd_chaos)
    return p
