"""``hil test PATH... [--junit FILE]``: run scenario files and check their expectations."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def cmd_test(args: argparse.Namespace) -> int:
    from hil.campaign.runner import collect, row, run_all, write_junit
    from hil.cli.common import _rig_overrides
    from hil.results.rundir import make_run_dir

    files = collect(args.paths)
    out = make_run_dir("runs", "test", args.out)
    over = _rig_overrides(args) or None
    print(f"hil test: {len(files)} scenario file(s), run directories in {out}", flush=True)
    results = run_all(files, out, over, on_result=lambda r: print(row(r), flush=True))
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
    p.add_argument("--out", metavar="DIR", help="run directories under DIR "
                   "(default: runs/test-<UTC time>)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a value in every file, e.g. rig.zenoh_port=7460")
    _add_zenoh_arguments(p)
    p.set_defaults(func=cmd_test)
    return p
