"""What every ``hil`` subcommand shares: the user error, the dispatcher, the scenario and
Zenoh options."""

from __future__ import annotations

import argparse
import sys
from typing import Any, Callable


class Parser(argparse.ArgumentParser):
    """Options anywhere: a command with no subcommands of its own reads its arguments
    intermixed, so ``hil param set --expect-version 3 controller window=64`` and
    ``hil param set controller window=64 --expect-version 3`` are the same (plain argparse
    refuses the first: a ``*`` positional is consumed, empty, before the option). Commands
    with a ``--``-style remainder (``hil vm run -- CMD``) keep the plain parse."""

    _parsing_intermixed = False

    def parse_known_args(self, args: Any = None, namespace: Any = None) -> Any:
        if self._parsing_intermixed or self._subparsers is not None or any(
                a.nargs in (argparse.REMAINDER, argparse.PARSER) for a in self._actions):
            return super().parse_known_args(args, namespace)
        self._parsing_intermixed = True  # parse_known_intermixed_args calls us back
        try:
            return self.parse_known_intermixed_args(args, namespace)
        finally:
            self._parsing_intermixed = False


class UserError(Exception):
    """Ends the command with one ``error: ...`` line and exit status 2."""


def _with_params_file(args: argparse.Namespace, over: dict) -> dict:
    """``--params FILE`` (a ``hil param dump``, or any scenario fragment) under ``--set``."""
    path = getattr(args, "params", None)
    if not path:
        return over
    from hil.scenario.files import merge_overrides, read_toml

    return merge_overrides(read_toml(path, "--params"), over)


def _rig_overrides(args: argparse.Namespace) -> dict:
    """--params and --set plus the Zenoh flags: --zenoh KEY=VALUE (JSON values) and
    --zenoh-config FILE."""
    from hil.scenario.files import parse_overrides
    from hil.transport.session import parse_zenoh_overrides

    over = _with_params_file(args, parse_overrides(args.set or []))
    rig = over.setdefault("rig", {})
    if getattr(args, "zenoh", None):
        rig.setdefault("zenoh", {}).update(parse_zenoh_overrides(args.zenoh))
    if getattr(args, "zenoh_config", None):
        rig["zenoh_config"] = args.zenoh_config
    if not rig:
        over.pop("rig")
    return over


def _add_zenoh_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--zenoh", action="append", metavar="KEY=VALUE",
                   help="Zenoh config override, e.g. 'connect/endpoints=[\"tcp/10.0.0.2:7450\"]'")
    p.add_argument("--zenoh-config", metavar="FILE", help="a JSON5 Zenoh config file")


def _add_credentials_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--credentials", metavar="FILE",
                   help="secure profile: this user's credentials file from hil secure init "
                        "(default: $HIL_ZENOH_CREDENTIALS)")


def with_credentials(rig: Any, args: argparse.Namespace) -> Any:
    """The rig config of a client, with its secure-profile credentials (if any) applied."""
    from dataclasses import replace

    from hil.transport.secure import client_overrides

    auth = client_overrides(getattr(args, "credentials", None))
    return replace(rig, zenoh={**auth, **dict(rig.zenoh)}) if auth else rig


def dispatch(args: argparse.Namespace) -> int:
    """Run a parsed subcommand: user errors end as one ``error: ...`` line (exit 2), the
    traceback only with ``--debug``; Ctrl-C exits 130."""
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return int(func(args))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (UserError, ValueError, FileNotFoundError) as e:
        if args.debug:
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2
