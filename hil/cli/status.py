"""``hil status``: a snapshot (or ``--watch``) of a running rig from any machine that reaches it."""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from typing import Any


def _rig_from_args(args: argparse.Namespace) -> Any:
    from hil.rig.monitor import StatusError
    from hil.scenario.files import load_rig, parse_overrides

    d = args.duration
    if not (isinstance(d, (int, float)) and math.isfinite(d) and 0 < d <= 3600):
        raise StatusError(f"--duration must be a number of seconds in (0, 3600], got {d!r}")
    rig = load_rig(args.scenario, parse_overrides(args.set or []))
    if args.vehicle is not None:
        rig = replace(rig, vehicle=args.vehicle)  # validated by RigConfig.__post_init__
    from hil.cli.common import with_credentials

    return with_credentials(rig, args)


def cmd_status(args: argparse.Namespace) -> int:
    from hil.rig.monitor import StatusError, _dumps, collect, render_text

    rig = _rig_from_args(args)
    if not args.watch:
        try:
            snap = collect(rig, float(args.duration), handle_signals=True)
        except ValueError:
            raise
        except Exception as e:  # zenoh's own errors (bad endpoint syntax, ...)
            raise StatusError(f"cannot open a Zenoh session: {e}") from None
        if args.json:
            print(_dumps(snap))
        else:
            print(render_text(snap))
        if not snap["reached"]:
            if args.json:
                print(f"no rig node reachable at {snap['endpoints']}", file=sys.stderr)
            return 1
        return 0
    return _watch(rig, float(args.duration), args.json)


def _watch(rig: Any, window: float, as_json: bool) -> int:
    """Refresh every second (rates over the last ``window`` s) until Ctrl-C or SIGTERM."""
    from hil.rig.monitor import Monitor, StatusError, _dumps, render_text
    from hil.runtime import install_stop_handlers
    from hil.transport.participant import Participant
    from hil.transport.session import connect_only, endpoints_text

    eps = endpoints_text(rig)
    tty = sys.stdout.isatty() and not as_json
    try:
        node = Participant("status", connect_only(rig), listen=False)
    except ValueError:
        raise
    except Exception as e:
        raise StatusError(f"cannot open a Zenoh session: {e}") from None
    reached = False
    with node:
        install_stop_handlers(node.stop)  # SIGINT/SIGTERM end the loop; the session closes
        mon = Monitor(node.session, rig.vehicle, window)
        try:
            mon.start(get_timeout=min(1.0, window))
            while not node.stop.is_set():
                node.stop.wait(1.0)
                snap = mon.snapshot(rig)
                snap["endpoints"] = eps
                reached |= snap["reached"]
                if as_json:
                    print(_dumps(snap, indent=None), flush=True)
                else:
                    text = render_text(snap)
                    sys.stdout.write(("\x1b[H\x1b[2J" if tty else "\n") + text + "\n")
                    sys.stdout.flush()
        except KeyboardInterrupt:
            pass
        finally:
            mon.close()
    if not reached:
        print(f"no rig node reachable at {eps}", file=sys.stderr)
        return 1
    return 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "status", help="live nodes, topic rates and diagnostics of a running rig",
        description="Join the rig as a connect-only Zenoh peer (the scenario's [rig] endpoints) "
                    "and show the live nodes, every topic's rate, age, decode errors and "
                    "staleness, and each node's latest diagnostics. Exit 0 if a node answered, "
                    "1 if none did, 2 for a user error.")
    p.add_argument("scenario", nargs="?", default="figure8",
                   help="scenario TOML (e.g. a run directory's scenario.toml) or built-in name "
                        "giving the rig's endpoints (default: figure8)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario value, e.g. rig.zenoh_port=7460 (repeatable)")
    p.add_argument("--vehicle", help="vehicle name (default: the scenario's rig.vehicle)")
    p.add_argument("--duration", type=float, default=2.0,
                   help="seconds to watch (the rate window; default 2)")
    p.add_argument("--watch", action="store_true",
                   help="refresh every second until Ctrl-C (rates over the last --duration s)")
    p.add_argument("--json", action="store_true",
                   help="print JSON (with --watch: one JSON object per line)")
    from hil.cli.common import _add_credentials_argument

    _add_credentials_argument(p)
    p.set_defaults(func=cmd_status)
    return p
