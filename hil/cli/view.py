"""``hil view``: serve a running rig to Foxglove (WebSocket), from any machine that reaches it."""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from typing import Any


def _read_only(rig: Any, args: argparse.Namespace) -> tuple[bool, str]:
    """(read-only, user) of this view: ``--read-only``, or the secure profile's credentials
    of a user other than its tuner (their parameter queries are denied anyway)."""
    from hil.transport.secure import ENV_CREDENTIALS, SecureError, load_profile, read_credentials

    path = args.credentials or os.environ.get(ENV_CREDENTIALS)
    user = read_credentials(path)[0] if path else ""
    if args.read_only:
        return True, user
    if user and rig.secure:
        try:
            return user != load_profile(rig.secure)["tuner"], user
        except SecureError:
            pass  # the profile is not readable here: the nodes' access control decides
    return False, user


def cmd_view(args: argparse.Namespace) -> int:
    from pathlib import Path

    from hil.cli.common import UserError, _rig_overrides, with_credentials
    from hil.rig.view import ViewBridge, ViewError, loopback
    from hil.rig.view_defaults import max_rate_ok
    from hil.runtime import install_stop_handlers
    from hil.scenario.loader import load_scenario
    from hil.transport.auth import key_from_env
    from hil.transport.session import endpoints_text

    if not 0 <= args.port <= 65535:
        raise UserError(f"--port must be in [0, 65535], got {args.port}")
    if not max_rate_ok(args.max_rate):
        raise UserError(f"--max-rate must be >= 0 (0: every message), got {args.max_rate}")
    scn = load_scenario(args.scenario, _rig_overrides(args))
    rig = scn.rig
    if args.vehicle is not None:
        rig = replace(rig, vehicle=args.vehicle)
    read_only, user = _read_only(rig, args)
    rig = with_credentials(rig, args)
    scn = replace(scn, rig=rig)
    run_dir = Path(args.run_dir) if args.run_dir else None
    bridge = ViewBridge(scn, host=args.host, port=args.port, read_only=read_only, user=user,
                        auth_key=key_from_env(), run_dir=run_dir, max_rate=args.max_rate)
    install_stop_handlers(bridge.stop)
    try:
        bridge.start()
    except ViewError as e:
        raise UserError(str(e)) from None
    except ValueError:
        raise
    except Exception as e:  # zenoh's own errors (bad endpoint syntax, ...)
        bridge.close()
        raise UserError(f"cannot open a Zenoh session: {e}") from None
    if not loopback(args.host):
        print(f"warning: serving on {args.host}: anyone who reaches it sees the rig"
              + ("" if read_only else " and can set its parameters"), file=sys.stderr)
    print(f"hil view: rig {rig.vehicle} at {endpoints_text(rig)} on {bridge.url} "
          f"({'read-only' if read_only else 'parameters settable'}); in Foxglove: Open "
          f"connection -> Foxglove WebSocket -> {bridge.url}", file=sys.stderr, flush=True)
    return bridge.run()


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    from hil.rig.view_defaults import DEFAULT_PORT, MAX_RATE

    p = subparsers.add_parser(
        "view", help="serve the running rig to Foxglove: 3-D scene, plots, parameters",
        description="Join the rig as a connect-only Zenoh peer (the scenario's [rig] endpoints, "
                    "like hil status) and serve it over the Foxglove WebSocket protocol: every "
                    "topic with the JSON schemas of run.mcap, /can decoded, node events on "
                    "/log, a 3-D scene (/tf, /scene), and the parameter services as "
                    "Foxglove's Parameters panel. Runs until Ctrl-C.")
    p.add_argument("scenario", nargs="?", default="figure8",
                   help="scenario TOML (e.g. a run directory's scenario.toml) or built-in name "
                        "giving the rig's endpoints, vehicle and path (default: figure8)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"WebSocket port (default {DEFAULT_PORT}; 0: any free port, printed)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario value, e.g. rig.zenoh_port=7460 (repeatable)")
    p.add_argument("--params", metavar="FILE", help=argparse.SUPPRESS)
    p.add_argument("--vehicle", help="vehicle name (default: the scenario's rig.vehicle)")
    p.add_argument("--max-rate", type=float, default=MAX_RATE, metavar="HZ",
                   help=f"messages a wall second per channel at most (default {MAX_RATE:g}, "
                        "/can per frame id): above every rate of a wall-clock run, so only a "
                        "run faster than real time (lockstep) is thinned for the viewer, "
                        "counted as decimated.<channel> in /view/diag; run.mcap has every "
                        "message; 0: send every message")
    p.add_argument("--read-only", action="store_true",
                   help="refuse every parameter set from Foxglove (the panel shows values)")
    p.add_argument("--run-dir", help="write the view's last counters to RUN_DIR/view-diag.json")
    from hil.cli.common import _add_credentials_argument, _add_zenoh_arguments

    _add_zenoh_arguments(p)
    _add_credentials_argument(p)
    p.set_defaults(func=cmd_view)
    return p
