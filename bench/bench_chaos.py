"""Chaos campaign benchmark (issue 15): `hil chaos figure8 --runs 100 --seed 1` end to end.

`python bench/bench_chaos.py [--runs 100] [--seed 1] [--report DIR]`

Runs the seeded campaign (wall and lockstep in turn, every fault kind ``hil chaos`` draws by
default) on its own ports and CAN group, and writes to docs/benchmarks.md how long it took,
the split by clock and by fault kind, and every run that broke an invariant with its evidence.
``--report DIR``: write the section from a campaign that already ran into DIR (its
``chaos.json``), without running it again; ``--rejudge``: also hold each of its runs to the
invariants as this checkout states them (a check fixed after the campaign ran), beside the
verdict it got.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import pct, write_section  # noqa: E402

from hil.testing import as_sets, isolated_rig  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--report", metavar="DIR", help="an existing campaign's directory")
    ap.add_argument("--rejudge", action="store_true",
                    help="with --report: re-check each run with this checkout's invariants")
    ap.add_argument("--no-doc", action="store_true", help="print only")
    args = ap.parse_args()
    if args.report:
        out = Path(args.report)
    else:
        out = Path(tempfile.mkdtemp(prefix="hil-chaos-")) / "c"
        sets = sum((["--set", s] for s in as_sets(isolated_rig("bench-chaos"))), [])
        subprocess.run([sys.executable, "-m", "hil", "chaos", "figure8", "--runs",
                        str(args.runs), "--seed", str(args.seed), "--out", str(out), *sets],
                       check=False)
    rep = json.loads((out / "chaos.json").read_text())
    rows = rep["results"]
    by_clock: dict[str, list[float]] = {}
    by_kind: dict[str, list[dict]] = {}
    for r in rows:
        by_clock.setdefault(r["clock"], []).append(r["seconds"])
        by_kind.setdefault(r["fault"]["kind"], []).append(r)
    clock_rows = [f"| {c} | {len(xs)} | {sum(xs):.0f} | {pct(xs, 0.5):.1f} | {max(xs):.1f} |"
                  for c, xs in sorted(by_clock.items())]
    kind_rows = [f"| {k} | {len(rs)} | {sum(1 for r in rs if not r['ok'])} |"
                 for k, rs in sorted(by_kind.items())]
    broken = [f"- run {r['i']:03d} ({r['clock']}, {r['fault']}): " + "; ".join(
        f"{b['name']}: {b['evidence']}" for b in r["broken"]) + (
        f" {r['error']}" if r.get("error") else "") for r in rows if not r["ok"]]
    rejudged = ""
    if args.rejudge:
        from hil.campaign.expect import evaluate
        from hil.scenario.loader import load_scenario

        still = []
        for r in rows:
            d = out / f"run-{r['i']:03d}"
            summary = json.loads((d / "summary.json").read_text())
            bad = [c for c in evaluate(load_scenario(d / "scenario.toml"), d, summary)
                   if not c.ok]
            if bad:
                still.append(f"- run {r['i']:03d}: " + "; ".join(
                    f"{c.name}: {c.evidence}" for c in bad))
        rejudged = (f"\nRe-judged with the invariants of this commit (`--rejudge`: the same "
                    f"run directories, each check run again): **{len(still)} of {len(rows)} "
                    f"runs broke one**." + ("\n\n" + "\n".join(still) if still else "") + "\n")
    body = f"""
`hil chaos {rep['scenario']} --runs {rep['runs']} --seed {rep['seed']}` (clock {rep['clock']},
{rep['duration_s']:g} s runs, fault kinds {', '.join(rep['kinds'])}): **{rep['seconds']:.0f} s**
for the campaign ({rep['seconds'] / 60:.1f} min), **{rep['broken_runs']} of {rep['runs']} runs
broke an invariant**. A run's time is the launch (start-up, the run, the teardown) and its
verdict; a run a failure ends early is shorter.

| clock | runs | s in all | p50 s a run | max s |
|---|---|---|---|---|
{chr(10).join(clock_rows)}

| fault kind | runs | broken |
|---|---|---|
{chr(10).join(kind_rows)}

{('Broken runs, as the campaign judged them:' + chr(10) + chr(10).join(broken)) if broken else 'No run broke an invariant.'}
{rejudged}"""
    print(body)
    if not args.no_doc:
        write_section("chaos", f"Chaos campaign ({rep['runs']} runs, seed {rep['seed']})",
                      body)
    return 1 if rep["broken_runs"] else 0


if __name__ == "__main__":
    sys.exit(main())
