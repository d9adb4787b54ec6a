"""``hil sweep``: the command-line shell of :mod:`hil.sim.sweep`."""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

__all__ = ["add_parser"]


def add_parser(sub: Any) -> None:
    p = sub.add_parser("sweep", help="Monte-Carlo sweep: a scenario over a grid x N seeds")
    p.add_argument("scenario", nargs="?", default=None,
                   help="scenario TOML file or built-in name (default: figure8)")
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="runs per grid point, with seeds FIRST..FIRST+N-1 (default 1)")
    p.add_argument("--first-seed", type=int, default=1, metavar="FIRST",
                   help="the first run seed (default 1)")
    p.add_argument("--grid", action="append", metavar="KEY=V1,V2,...",
                   help="a scenario key and its values (TOML); every combination of the "
                        "--grid keys is run (repeatable)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario value for every run (repeatable)")
    p.add_argument("--jobs", "-j", type=int, default=0, metavar="J",
                   help="worker processes of the local pool (default: one per core)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run on the Dask cluster of this scheduler (default: the scenario's "
                        "[sweep] scheduler; \"\" or none: the local pool)")
    p.add_argument("--resume", metavar="DIR",
                   help="go on with the sweep in DIR: run only the rows it lacks, with its "
                        "scenario, grid, --set and seeds (from DIR/sweep.json)")
    p.add_argument("--out", help="sweep directory (default: <run.output>/<name>-sweep-<time>)")
    p.add_argument("--no-plots", action="store_true", help="do not write PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print sweep.json and the points")
    p.set_defaults(func=_cmd_sweep)


def _fmt(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.4f}" if isinstance(v, float) else str(v)


def _label(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _spec(args: argparse.Namespace) -> tuple[Any, Any, Any]:
    """The sweep's spec, its run directory and its base scenario (the spec's --set applied):
    from the arguments, or from --resume DIR."""
    from pathlib import Path

    from hil.results.rundir import make_run_dir
    from hil.scenario.loader import ScenarioError, load_scenario, parse_overrides
    from hil.sim.sweep import SweepSpec, parse_grid, resume_spec

    if args.resume:
        given = [flag for flag, v in (("SCENARIO", args.scenario), ("--grid", args.grid),
                                      ("--set", args.set), ("--out", args.out),
                                      ("--seeds", args.seeds != 1),
                                      ("--first-seed", args.first_seed != 1)) if v]
        if given:
            raise ScenarioError(f"--resume takes the sweep from DIR/sweep.json: do not give "
                                f"{', '.join(given)}")
        spec = resume_spec(args.resume, jobs=args.jobs)
        return (spec, Path(args.resume),
                load_scenario(spec.scenario, parse_overrides(list(spec.overrides))))
    if args.seeds < 1:
        raise ScenarioError(f"--seeds must be >= 1, got {args.seeds}")
    if args.first_seed < 0:
        raise ScenarioError(f"--first-seed must be >= 0, got {args.first_seed}")
    scenario = args.scenario or "figure8"
    spec = SweepSpec(scenario=scenario, overrides=tuple(args.set or ()),
                     grid=parse_grid(args.grid or ()),
                     seeds=tuple(range(args.first_seed, args.first_seed + args.seeds)),
                     jobs=args.jobs)
    base = load_scenario(scenario, parse_overrides(list(spec.overrides)))
    return spec, make_run_dir(base.output, f"{base.name}-sweep", args.out), base


def _cmd_sweep(args: argparse.Namespace) -> int:
    import json

    from hil.sim.cluster import ClusterError
    from hil.sim.sweep import execute
    from hil.transport.messages import json_safe

    spec, run_dir, base = _spec(args)
    scheduler = base.sweep_scheduler if args.scheduler is None else args.scheduler
    try:
        res = execute(spec, run_dir, progress=not args.quiet, plots=not args.no_plots,
                      scheduler=scheduler, resume=bool(args.resume))
    except ClusterError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(json_safe({"run_dir": str(run_dir), **res.info,
                                    "points": res.points}), indent=2, default=str))
    else:
        info = res.info
        t = info["timing"]
        agg = t['aggregate_real_time_factor']
        where = (f"on the Dask cluster at {info['scheduler']} ({len(info['workers'])} "
                 f"worker{'s' * (len(info['workers']) != 1)}, {info['jobs']} threads)"
                 if info["scheduler"] else
                 f"on {info['jobs']} worker{'s' * (info['jobs'] != 1)}")
        resumed = (f", {info['runs_resumed']} of them from before (--resume)"
                   if info["runs_resumed"] else "")
        print(f"sweep {spec.scenario}: {info['runs_done']}/{info['runs_planned']} runs "
              f"({len(res.points)} grid point{'s' * (len(res.points) != 1)} x {len(spec.seeds)} "
              f"seed{'s' * (len(spec.seeds) != 1)}) in "
              f"{t['wall_time_s']:.1f} s {where}{resumed} ({_fmt(agg and round(agg))}x "
              f"real time in aggregate); ok {info['ok']}, diverged {info['diverged']}, "
              f"error {info['error']}" + ("  INTERRUPTED" if info["interrupted"] else ""))
        keys = [a.key for a in spec.grid]
        head = keys + ["runs", "div", "err", "total mean", "p50", "p95", "max",
                       "along p50", "lat p50", "vert p50"]
        table = [head]
        for p in res.points:
            if not p["runs"]:
                continue
            table.append([_label(p[k]) for k in keys] + [
                str(p["runs"]), str(p["diverged"]), str(p["error"]),
                *(_fmt(p[f"rms_total_m_{k}"]) for k in ("mean", "p50", "p95", "max")),
                *(_fmt(p[f"rms_{a}_m_p50"]) for a in ("along", "lateral", "vertical"))])
        widths = [max(len(r[i]) for r in table) for i in range(len(head))]
        for r in table:
            print("  ".join(c.rjust(w) for c, w in zip(r, widths)))
        print(f"sweep directory: {run_dir}")
        if res.plots:
            print(f"plots: {run_dir}/*.png ({len(res.plots)} files)")
    if res.interrupted:
        return 130
    return 1 if res.info["error"] else 0
