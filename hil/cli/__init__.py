"""The ``hil`` command: one entry point, a small function per subcommand."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Sequence

from hil.cli.common import (
    Parser,
    _add_zenoh_arguments,
    _rig_overrides,
    _with_params_file,
    dispatch,
)


def _cmd_sim(args: argparse.Namespace) -> int:
    from hil.results.metrics import table1_row
    from hil.results.rundir import make_run_dir, write_run
    from hil.scenario.loader import load_scenario, parse_overrides
    from hil.sim.runner import run

    scn = load_scenario(args.scenario, _with_params_file(args, parse_overrides(args.set or [])))
    res = run(scn)
    run_dir = make_run_dir(scn.output, scn.name, args.out)
    write_run(run_dir, scn.raw, res.summary, res.columns)
    plots: list[str] = []
    if not args.no_plots:
        from hil.results.report import write_report
        plots = [str(p) for p in write_report(run_dir)]
    if args.json:
        print(json.dumps({"run_dir": str(run_dir), **res.summary}, indent=2, default=str))
    else:
        s = res.summary
        m = s["table1_rms_m"]
        t = s["timing"]
        print(f"scenario {scn.name} (seed {scn.seed}, {s['duration_s']:.1f} s, "
              f"attitude {scn.controller.attitude})"
              f"{'  DIVERGED: ' + s['diverged_reason'] if s['diverged'] else ''}")
        print(table1_row(m))
        print(f"rudder chatter {s['chatter_rms_step']['rudder_deg']:.3f} deg/step, saturation "
              f"thruster {s['saturation_share']['thruster']['magnitude']:.1%} stern "
              f"{s['saturation_share']['stern']['magnitude']:.1%} rudder "
              f"{s['saturation_share']['rudder']['magnitude']:.1%}")
        rt, dr = s["reference_timing"], s["dvl_dead_reckoning_samples"]
        if dr or s["dvl_rejected_samples"] or rt["law"] != "fixed":
            print(f"reference timing {rt['law']} (lag at the end {rt['lag_end_s']:.1f} s, "
                  f"at most {rt['lag_max_s']:.1f} s); DVL: {dr * scn.controller.period:.1f} s "
                  f"on dead reckoning, {s['dvl_rejected_samples']} samples refused as spikes")
        print(f"simulated in {t['wall_time_s']:.3f} s ({t['real_time_factor']:.0f}x real time)")
        print(f"run directory: {run_dir}")
        if plots:
            print(f"plots: {run_dir}/*.png ({len(plots)} files)")
    return 1 if res.summary["diverged"] else 0


def _cmd_gains(args: argparse.Namespace) -> int:
    from controller.gains import Gains, polynomials

    base = Gains.from_poles(*args.poles) if args.poles else Gains()
    over = {k: v for k, v in vars(args).items() if k.startswith(("K_", "alpha_")) and v is not None}
    g = Gains(**{**base.as_dict(), **over})
    ok = True
    rows = []
    for p in polynomials(g):
        ok &= p.hurwitz
        rows.append({"axis": p.axis, "polynomial": p.text(), "poles": p.poles_text(),
                     "hurwitz": p.hurwitz})
    if args.json:
        print(json.dumps({"gains": g.as_dict(), "polynomials": rows, "hurwitz": ok}, indent=2))
    else:
        print("gains: " + ", ".join(f"{k}={v:g}" for k, v in g.as_dict().items()))
        for r in rows:
            print(f"p_c{r['axis']}: {r['polynomial']:<40} poles {r['poles']:<32} "
                  f"{'Hurwitz' if r['hurwitz'] else 'NOT HURWITZ'}")
    return 0 if ok else 1


def _cmd_scenarios(args: argparse.Namespace) -> int:
    from hil.scenario.files import builtin_scenarios, resolve_path

    for name in builtin_scenarios():
        first = resolve_path(name).read_text().splitlines()[0].lstrip("# ").strip()
        print(f"{name:<22} {first}")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from hil.results.report import write_report

    for p in write_report(args.run_dir):
        print(p)
    return 0


def _cmd_recover(args: argparse.Namespace) -> int:
    from hil.results.metrics import table1_row
    from hil.rig.recover import recover

    s = recover(args.run_dir, force=args.force)
    r = s["recovered"]
    if args.json:
        print(json.dumps(s, indent=2, default=str))
        return 0
    what = "summary rebuilt" if r["recording_was_complete"] else "run.mcap rewritten whole"
    skipped = f" ({r['skipped']} unreadable)" if r["skipped"] else ""
    print(f"{args.run_dir}: {what} from {r['messages']} recorded messages{skipped}; "
          f"summary.json written")
    if "table1_rms_m" in s:
        print(table1_row(s["table1_rms_m"]))
    if not args.no_plots and (Path(args.run_dir) / "timeseries.parquet").exists():
        from hil.results.report import write_report
        write_report(args.run_dir)
    return 0


def _cmd_node(args: argparse.Namespace) -> int:
    from pathlib import Path

    from hil.scenario.loader import load_scenario

    scn = load_scenario(args.scenario, _rig_overrides(args))
    run_dir = Path(args.run_dir) if args.run_dir else None
    if run_dir:
        run_dir.mkdir(parents=True, exist_ok=True)
    run: Any
    if args.node == "plant":
        from hil.rig.plant import run_plant as run
    elif args.node == "controller":
        from hil.rig.controller import run_controller as run
    elif args.node == "driver":
        from hil.rig.driver import run_driver as run
    else:
        from hil.rig.devices import run_devices as run
    if args.standby:  # everything imported (zenoh too): wait to be told to run
        import zenoh  # noqa: F401

        if sys.stdin.readline().strip() != "go":
            return 0  # the launcher ended (or closed our stdin) without needing us
    return run(scn, run_dir, args.duration, wait_recorder=args.wait_recorder)


def _cmd_launch(args: argparse.Namespace) -> int:
    from hil.results.metrics import table1_row
    from hil.results.rundir import make_run_dir
    from hil.rig.supervisor import launch
    from hil.rig.view_defaults import max_rate_ok
    from hil.scenario.loader import load_scenario

    over = _rig_overrides(args)
    if args.clock:
        over.setdefault("rig", {})["clock"] = args.clock
    if args.time_scale:
        over.setdefault("rig", {})["time_scale"] = args.time_scale
    if args.duration:
        over.setdefault("run", {})["duration"] = args.duration
    if args.view is not None and not 0 < args.view <= 65535:
        raise ValueError(f"--view PORT must be in [1, 65535], got {args.view}")
    if args.view_max_rate is not None:
        if args.view is None:
            raise ValueError("--view-max-rate needs --view")
        if not max_rate_ok(args.view_max_rate):
            raise ValueError(f"--view-max-rate must be >= 0 (0: every message), got "
                             f"{args.view_max_rate}")
    scn = load_scenario(args.scenario, over)
    run_dir = make_run_dir(scn.output, f"{scn.name}-rig", args.out)
    res = launch(scn, run_dir, progress=not args.quiet, view_port=args.view,
                 view_max_rate=args.view_max_rate)
    s = res.summary
    if not args.no_plots and (run_dir / "timeseries.parquet").exists():
        from hil.results.report import write_report
        write_report(run_dir)
    if args.json:
        print(json.dumps({"run_dir": str(run_dir), **s}, indent=2, default=str))
    else:
        print(f"scenario {scn.name} (seed {scn.seed}, clock {scn.rig.clock}, "
              f"{s.get('duration_s', 0.0):.1f} s simulated)")
        if "table1_rms_m" in s:
            print(table1_row(s["table1_rms_m"]))
        t = s["timing"]
        if t.get("real_time_factor"):
            print(f"ran in {t['wall_time_s']:.1f} s ({t['real_time_factor']:.1f}x real time)")
        for name, r in res.nodes.items():
            if r.failed:
                print(f"node {name} (pid {r.pid}) FAILED: {r.failed} at {r.t_failed:.2f} s")
        print(f"run directory: {run_dir}")
    if s.get("interrupted"):
        return 130
    return 0 if res.ok else 1


def _parser() -> argparse.ArgumentParser:
    ap = Parser(prog="hil", description="AUV hardware-in-the-loop rig")
    ap.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("sim", help="run a scenario in one process (deterministic)")
    p.add_argument("scenario", nargs="?", default="figure8",
                   help="scenario TOML file or built-in name (default: figure8)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario value, e.g. controller.beta_r=0.9 (repeatable)")
    p.add_argument("--params", metavar="FILE",
                   help="merge a parameter file (hil param dump) into the scenario, under --set")
    p.add_argument("--out", help="run directory (default: <run.output>/<name>-<time>)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--no-plots", action="store_true", help="do not write PNG plots")
    p.set_defaults(func=_cmd_sim)

    p = sub.add_parser("gains", help="poles of the three closed-loop polynomials")
    p.add_argument("--poles", nargs=3, type=float, metavar=("PX", "PY", "PZ"),
                   help="design K's as (s+px)^2, (s+py)^3, (s+pz)^3 (the paper: 1 0.6 0.5)")
    for k in ("K_x", "K_u", "K_y", "K_psi", "K_r", "K_z", "K_theta", "K_q",
              "alpha_u", "alpha_psi", "alpha_theta", "alpha_r"):
        p.add_argument(f"--{k}", type=float, dest=k)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_gains)

    p = sub.add_parser("scenarios", help="list the built-in scenarios")
    p.set_defaults(func=_cmd_scenarios)

    p = sub.add_parser("node", help="run one rig process (replace any other with hardware)")
    p.add_argument("node", choices=("plant", "controller", "driver", "devices"))
    p.add_argument("scenario", nargs="?", default="figure8")
    p.add_argument("--set", action="append", metavar="KEY=VALUE")
    p.add_argument("--params", metavar="FILE",
                   help="merge a parameter file (hil param dump) into the scenario, under --set")
    p.add_argument("--run-dir", help="directory for this node's logs, capture and counters")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    _add_zenoh_arguments(p)
    p.add_argument("--standby", action="store_true",
                   help="load everything, then run only when a line 'go' comes on stdin "
                        "(hil launch keeps one ready for a node it may restart)")
    p.add_argument("--wait-recorder", action="store_true",
                   help="publish nothing before a recorder (hil launch) is linked to this "
                        "process (the launcher asks it of the plant and of a restarted node)")
    p.set_defaults(func=_cmd_node)

    p = sub.add_parser("launch", help="run the four-process rig over Zenoh and CAN")
    p.add_argument("scenario", nargs="?", default="figure8")
    p.add_argument("--set", action="append", metavar="KEY=VALUE")
    p.add_argument("--params", metavar="FILE",
                   help="merge a parameter file (hil param dump) into the scenario, under --set")
    p.add_argument("--clock", choices=("lockstep", "wall"))
    p.add_argument("--time-scale", type=float, help="wall clock: simulated s per real s")
    p.add_argument("--duration", type=float, help="simulated seconds (default: the scenario)")
    p.add_argument("--out", help="run directory")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--no-plots", action="store_true", help="do not write PNG plots")
    from hil.rig.view_defaults import DEFAULT_PORT, MAX_RATE

    p.add_argument("--view", nargs="?", type=int, const=DEFAULT_PORT, metavar="PORT",
                   help="serve the run to Foxglove with hil view beside the nodes, on "
                        f"ws://127.0.0.1:PORT (default {DEFAULT_PORT}; its log: "
                        "RUN_DIR/view.log)")
    p.add_argument("--view-max-rate", type=float, metavar="HZ",
                   help=f"hil view --max-rate: messages a second per channel at most (default "
                        f"{MAX_RATE:g}: a lockstep run is thinned for the viewer, a wall run "
                        "never; 0: every message)")
    _add_zenoh_arguments(p)
    p.set_defaults(func=_cmd_launch)

    from hil.cli.status import add_parser as add_status_parser
    add_status_parser(sub)
    from hil.cli.can import add_parser as add_can_parser
    add_can_parser(sub)
    from hil.cli.param import add_parser as add_param_parser
    add_param_parser(sub)
    from hil.cli.secure import add_parser as add_secure_parser
    add_secure_parser(sub)
    from hil.cli.vm import add_parser as add_vm_parser
    add_vm_parser(sub)
    from hil.cli.sweep import add_parser as add_sweep_parser
    add_sweep_parser(sub)
    from hil.cli.view import add_parser as add_view_parser
    add_view_parser(sub)
    from hil.cli.test import add_chaos_parser
    from hil.cli.test import add_parser as add_test_parser
    add_test_parser(sub)
    add_chaos_parser(sub)

    p = sub.add_parser("recover", help="make a run whose launcher died whole: a complete "
                       "run.mcap and its summary.json",
                       description="Rewrite a cut run.mcap (the launcher was killed: no "
                                   "footer) into a complete recording and write summary.json, "
                                   "timeseries.parquet and the plots from it.")
    p.add_argument("run_dir")
    p.add_argument("--force", action="store_true",
                   help="rebuild the summary of a run that is already whole")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_cmd_recover)

    p = sub.add_parser("report", help="write PNG plots of a run directory")
    p.add_argument("run_dir")
    p.set_defaults(func=_cmd_report)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    return dispatch(_parser().parse_args(argv))
