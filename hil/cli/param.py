"""``hil param list|get|set|watch|dump|load|table``: the live parameters of a running rig.

Exit status: 0 done (a set accepted), 1 a set refused (the reason per parameter is printed),
2 a user error or no answer (the message says whether the rig was unreachable or the node did
not answer — e.g. access control in the secure profile).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from hil.options import OptionError, parse_assignments
from hil.transport.topics import NODES as NODE_PARAMS  # the nodes that serve parameters


def _declarations() -> Any:  # imported on use: `hil --help` must not load the cores
    from hil.params import declarations

    return declarations

__all__ = ["add_parser", "cmd_param"]


class ParamCliError(ValueError):
    pass


def _rig(args: argparse.Namespace) -> Any:
    from dataclasses import replace

    from hil.cli.common import _rig_overrides, with_credentials
    from hil.scenario.files import load_rig

    rig = load_rig(args.scenario, _rig_overrides(args))
    if args.vehicle:
        rig = replace(rig, vehicle=args.vehicle)
    return with_credentials(rig, args)


def _split_node(words: list[str]) -> tuple[str | None, list[str]]:
    if words and words[0] in NODE_PARAMS:
        return words[0], words[1:]
    return None, words


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _parse_assignments(items: list[str]) -> dict[str, Any]:
    try:
        return dict(parse_assignments(items, "a parameter"))
    except OptionError as e:
        raise ParamCliError(f"expected NAME=VALUE: {e}") from None


def _resolve(node: str | None, values: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Which node each name belongs to (a name several nodes declare needs the node)."""
    if node is not None:
        return {node: values}
    out: dict[str, dict[str, Any]] = {}
    for name, v in values.items():
        owners = [n for n, specs in _declarations().DECLARATIONS.items()
                  if any(s.name == name for s in specs)]
        if not owners:
            raise ParamCliError(f"no node declares a parameter {name!r} (hil param list)")
        if len(owners) > 1:
            raise ParamCliError(f"{name} is a parameter of {' and '.join(owners)}: name the node "
                                f"(e.g. hil param set {owners[0]} {name}=...)")
        out.setdefault(owners[0], {})[name] = v
    return out


def _client(args: argparse.Namespace):
    from hil.params.client import ParamClient

    return ParamClient(_rig(args), timeout=args.timeout, who=getattr(args, "who", None))


def _print_outcome(r: dict[str, Any]) -> None:
    if r.get("outcome") == "accepted":
        changes = ", ".join(f"{k} {_fmt(r['old'].get(k))} -> {_fmt(v)}"
                            for k, v in r["new"].items())
        print(f"{r['node']}: accepted, version {r['version']}, from step {r['k']} "
              f"(t = {r['t']:.3f} s): {changes}")
    else:
        print(f"{r['node']}: REFUSED (version stays {r.get('version')}):")
        for k, why in (r.get("refused") or {}).items():
            print(f"  {k}: {why}")


def cmd_param(args: argparse.Namespace) -> int:
    action = args.action
    words = list(args.words or [])
    if action == "table":
        print(_declarations().markdown_table())
        return 0
    from hil.params.service import ParamServiceError

    try:
        if action in ("list", "get", "dump", "watch"):
            node, rest = _split_node(words)
            if action != "get" and rest:
                raise ParamCliError(f"hil param {action} takes at most a node name, got "
                                    f"{' '.join(rest)!r}")
            node = node or args.node
            if action == "watch":
                return _watch(args, node)
            with _client(args) as c:
                if action == "list":
                    return _list(c.describe(node), args.json)
                if action == "get":
                    return _get(c.get(node, rest or None), args.json)
                return _dump(c.get(node), args)
        if action == "set":
            node, rest = _split_node(words)
            node = node or args.node
            if not rest:
                raise ParamCliError("hil param set [NODE] NAME=VALUE ...")
            targets = _resolve(node, _parse_assignments(rest))
            return _set_all(args, targets)
        if action == "load":
            if not words:
                raise ParamCliError("hil param load FILE [NODE]")
            path = Path(words[0])
            node = words[1] if len(words) > 1 else args.node
            return _set_all(args, _load_targets(path, node), skip_absent=node is None)
    except ParamServiceError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    raise ParamCliError(f"unknown action {action!r}")


def _set_all(args: argparse.Namespace, targets: dict[str, dict[str, Any]],
             skip_absent: bool = False) -> int:
    """One atomic set per node. ``skip_absent`` (a file loaded without naming a node): nodes
    that do not answer are reported and skipped (exit 1), the others are set."""
    if len(targets) > 1 and args.expect_version is not None:
        raise ParamCliError("--expect-version needs a single node")
    rc = 0
    with _client(args) as c:
        if skip_absent and len(targets) > 1:
            present = set(c.nodes())
            for node in sorted(set(targets) - present):
                print(f"{node}: no answer, skipped ({', '.join(sorted(targets[node]))})")
                targets = {n: v for n, v in targets.items() if n != node}
                rc = 1
        for node, values in targets.items():
            r = c.set(node, values, expect_version=args.expect_version)
            if args.json:
                print(json.dumps(r))
            else:
                _print_outcome(r)
            if r.get("outcome") != "accepted":
                rc = 1
    return rc


def _load_targets(path: Path, node: str | None) -> dict[str, dict[str, Any]]:
    from hil.scenario.files import read_toml

    data = read_toml(path, "hil param load")
    decl = _declarations()
    per_node, unknown = decl.scenario_changes(decl.flatten(data))
    if unknown:
        raise ParamCliError(f"{path}: no live parameter for {', '.join(unknown)}")
    if node is not None:
        per_node = {node: per_node[node]} if node in per_node else {}
    if not per_node:
        raise ParamCliError(f"{path}: nothing to set{' on ' + node if node else ''}")
    return per_node


def _list(replies: dict[str, dict[str, Any]], as_json: bool) -> int:
    if as_json:
        print(json.dumps(replies, indent=2))
        return 0
    for node in sorted(replies):
        r = replies[node]
        print(f"{node} (version {r['version']}, next step {r['k']}):")
        for p in r["params"]:
            unit = f" {p['unit']}" if p["unit"] else ""
            rng = f"  {p['range']}" if p["range"] else ""
            print(f"  {p['name']:<24} = {_fmt(p['value']):<14}{unit:<14} {p['type']:<5} "
                  f"{p['effect']:<9}{rng}  {p['doc']}")
    return 0


def _get(replies: dict[str, dict[str, Any]], as_json: bool) -> int:
    if as_json:
        print(json.dumps(replies, indent=2))
        return 0
    rc = 0
    for node in sorted(replies):
        r = replies[node]
        if r.get("outcome") == "refused":
            _print_outcome(r)
            rc = 1
            continue
        for k, v in r["values"].items():
            print(f"{node}.{k} = {_fmt(v)}")
    return rc


def _dump(replies: dict[str, dict[str, Any]], args: argparse.Namespace) -> int:
    import tomli_w

    frag = _declarations().to_scenario({n: r["values"] for n, r in replies.items()})
    vers = ", ".join(f"{n} v{r['version']}" for n, r in sorted(replies.items()))
    text = (f"# live parameters of vehicle {args.vehicle or 'of the scenario'}, "
            f"{time.strftime('%Y-%m-%d %H:%M:%S')} ({vers})\n# load with `hil param load FILE`, "
            f"or run a scenario with them: `hil sim|launch SCENARIO --params FILE`\n"
            ) + tomli_w.dumps(frag)
    if args.output:
        Path(args.output).write_text(text)
        print(f"wrote {args.output}")
    else:
        sys.stdout.write(text)
    return 0


def _watch(args: argparse.Namespace, node: str | None) -> int:
    import threading

    from hil.runtime import install_stop_handlers

    seen = {"n": 0}
    done = threading.Event()

    def show(ev: dict[str, Any]) -> None:
        if args.json:
            print(json.dumps(ev), flush=True)
        else:
            what = ", ".join(f"{k} {_fmt(ev['old'].get(k))} -> {_fmt(v)}"
                             for k, v in ev["new"].items())
            if ev["outcome"] != "accepted":
                what = "; ".join(f"{k}: {v}" for k, v in ev["refused"].items())
            print(f"t={ev['t']:9.3f} k={ev['k']:<7} {ev['node']:<10} v{ev['version']:<4} "
                  f"{ev['outcome']:<8} {ev['source']:<8} {ev['who']}: {what}", flush=True)
        seen["n"] += 1
        if args.count and seen["n"] >= args.count:
            done.set()

    with _client(args) as c:
        install_stop_handlers(c.node.stop)
        sub = c.watch(show, node or "*")
        end = None if not args.duration else time.monotonic() + args.duration
        try:
            while not (done.is_set() or c.node.stop.is_set()):
                if end is not None and time.monotonic() >= end:
                    break
                done.wait(0.1)
        except KeyboardInterrupt:
            pass
        finally:
            sub.undeclare()
    return 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    from hil.cli.common import _add_credentials_argument, _add_zenoh_arguments

    p = subparsers.add_parser(
        "param", help="live parameters of a running rig (list, get, set, watch, dump, load)",
        description="Talk to the parameter services of a running rig (the scenario's [rig] "
                    "endpoints). Examples: hil param list controller; hil param set controller "
                    "K_y=0.3 K_psi=1.2 (atomic); hil param set driver jitter.distribution="
                    "uniform jitter.low=0.002 jitter.high=0.02; hil param watch; hil param dump "
                    "-o tuned.toml; hil param load tuned.toml. `hil param table` prints the "
                    "declarations (no rig needed).")
    p.add_argument("action", choices=("list", "get", "set", "watch", "dump", "load", "table"))
    p.add_argument("words", nargs="*", metavar="ARG",
                   help="[NODE] and NAME or NAME=VALUE words (load: FILE [NODE])")
    p.add_argument("--node", choices=NODE_PARAMS, help="the node (or give it as the first ARG)")
    p.add_argument("--scenario", default="figure8",
                   help="scenario giving the rig's endpoints (default: figure8)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="scenario override, e.g. rig.zenoh_port=7460")
    p.add_argument("--vehicle", help="vehicle name (default: the scenario's rig.vehicle)")
    p.add_argument("--expect-version", type=int,
                   help="set: refuse unless the node is at this version (compare-and-set)")
    p.add_argument("--who", help="name recorded with a set (default: user@host:pid)")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for answers")
    p.add_argument("--count", type=int, help="watch: stop after this many events")
    p.add_argument("--duration", type=float, help="watch: stop after this many seconds")
    p.add_argument("-o", "--output", help="dump: write to this file")
    p.add_argument("--json", action="store_true")
    _add_credentials_argument(p)
    _add_zenoh_arguments(p)
    p.set_defaults(func=cmd_param)
    return p
