"""``hil can``: dump, send, replay and decode CAN frames of the rig's bus (DBC: drivers/auv.dbc).

Signal values are shown and taken in the codec's API units (``drivers.codec``): fin angles in
rad, speeds rev/min, current A, voltage V, temperature degC, bits 0/1.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections import Counter
from typing import TYPE_CHECKING, Any, Callable

from hil.options import OptionError, parse_assignments
from hil.transport.can.config import BusConfig, BusConfigError, Frame

if TYPE_CHECKING:
    from drivers.codec import FrameDecoder

__all__ = ["add_parser", "add_bus_arguments", "bus_config_from_args", "CanCliError"]

_API_UNITS = {"deg": "rad"}  # DBC unit -> unit at the codec API (drivers.codec converts)
_REASONS = ("unknown_id", "bad_dlc", "bad_checksum", "bad_counter")


class CanCliError(ValueError):
    """A user error of ``hil can``: one ``error: ...`` line, exit status 2."""


# --------------------------------------------------------------------------- bus options


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """``--bus KEY=VALUE`` (repeatable): the keys of :class:`hil.transport.can.config.BusConfig`."""
    parser.add_argument(
        "--bus", action="append", default=[], metavar="KEY=VALUE",
        help="bus option, repeatable: interface=udp_multicast|virtual|socketcan or any "
             "python-can interface (pcan, kvaser, slcan, gs_usb, socketcand, ...), "
             "channel=..., port=..., bitrate=..., pace=true|false, options.KEY=VALUE "
             "(python-can's keyword arguments) (default: udp_multicast on the rig's group "
             "ff01::7079:6863:616e port 43113, 1 Mbit/s)")


def bus_config_from_args(args: argparse.Namespace) -> BusConfig:
    """The :class:`BusConfig` of ``--bus`` options (later ones win)."""
    return BusConfig.from_dict(_bus_overrides(args))


def _bus_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """``--bus`` options as BusConfig keys (later ones win; ``options.KEY`` nested)."""
    try:
        over = dict(parse_assignments(getattr(args, "bus", None) or [], "--bus"))
    except OptionError as e:
        raise BusConfigError(str(e)) from None
    return _nest_options(over)


def _describe(cfg: BusConfig) -> str:
    if cfg.interface == "udp_multicast":
        return f"udp_multicast [{cfg.channel}]:{cfg.port} at {cfg.bitrate} bit/s"
    return f"{cfg.interface} {cfg.channel} at {cfg.bitrate} bit/s"


# --------------------------------------------------------------------------- formatting


def _frame_text(f: Frame) -> str:
    ident = f"{f.arbitration_id:08X}" if f.is_extended_id else f"{f.arbitration_id:03X}"
    return f"{ident}  [{len(f.data)}]  {f.data.hex(' ').upper():<23}"


def _value_text(sig: Any, v: Any) -> str:
    if isinstance(v, bool):
        return str(int(v))
    if isinstance(v, float):
        text = f"{v:.6g}"
    else:
        text = str(v)
    if sig.choices and sig.length > 1:
        choice = sig.choices.get(int(v)) if float(v).is_integer() else None
        if choice is not None:
            text += f" ({choice})"
    unit = _API_UNITS.get(sig.unit or "", sig.unit or "")
    return f"{text} {unit}" if unit else text


class _Annotator:
    """Decodes frames with the DBC and says why a frame is rejected (decoder counter deltas)."""

    def __init__(self) -> None:
        from drivers.codec import FrameDecoder

        self.decoder: FrameDecoder = FrameDecoder()
        self.db = self.decoder.database
        self.per_id: dict[tuple[int, bool], Counter[str]] = {}

    def name(self, f: Frame) -> str:
        if f.is_extended_id:
            return "-"
        try:
            return str(self.db.get_message_by_frame_id(f.arbitration_id).name)
        except KeyError:
            return "-"

    def __call__(self, f: Frame) -> str:
        c = self.decoder.counters
        before = dict(c)
        dec = self.decoder.decode(f.arbitration_id, f.data, f.t, f.is_extended_id)
        changed = [k for k in c if c[k] != before[k]]
        tally = self.per_id.setdefault((f.arbitration_id, f.is_extended_id), Counter())
        tally["frames"] += 1
        if dec is None:
            reason = next((k for k in changed if k in _REASONS), "rejected")
            tally[reason] += 1
            name = self.name(f)
            clash = ""
            if "counter_clash" in changed:  # the last one's counter, other bytes
                tally["counter_clash"] += 1
                clash = " (counter clash: other bytes, a second sender)"
            return f"{name + ' ' if name != '-' else ''}REJECT {reason}{clash}"
        tally["accepted"] += 1
        msg = self.db.get_message_by_name(dec.name)
        parts = [dec.name]
        for sig in msg.signals:
            if sig.name in dec.signals:
                parts.append(f"{sig.name}={_value_text(sig, dec.signals[sig.name])}")
        if "counter_gap" in changed:
            tally["counter_gap"] += 1
            parts.append("(counter gap)")
        return " ".join(parts)

    def summary(self) -> list[str]:
        lines = [f"{'id':>8}  {'message':<18} {'frames':>7} {'accepted':>8}  rejects"]
        for (ident, ext), t in sorted(self.per_id.items()):
            rejects = ", ".join(f"{k} {t[k]}" for k in (*_REASONS, "rejected") if t[k])
            if t["counter_gap"]:
                rejects += (", " if rejects else "") + f"(counter gaps {t['counter_gap']})"
            if t["counter_clash"]:
                rejects += f" (of them clashes {t['counter_clash']})"
            idt = f"{ident:08X}" if ext else f"{ident:03X}"
            name = self.name(Frame(0.0, ident, b"", ext))
            lines.append(f"{idt:>8}  {name:<18} {t['frames']:>7} {t['accepted']:>8}  "
                         f"{rejects or '-'}")
        return lines


# --------------------------------------------------------------------------- commands


def _positive(kind: Callable[[str], Any], what: str) -> Callable[[str], Any]:
    def parse(s: str) -> Any:
        try:
            v = kind(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be a number, got {s!r}") from None
        if not (v > 0 and math.isfinite(v)):
            raise argparse.ArgumentTypeError(f"{what} must be > 0, got {s!r}")
        return v
    return parse


def _cmd_dump(args: argparse.Namespace) -> int:
    from hil.transport.can.bus import open_bus

    cfg = bus_config_from_args(args)
    ann = None if args.raw else _Annotator()
    n = 0
    with open_bus(cfg) as bus:
        print(f"listening on {_describe(cfg)}", file=sys.stderr, flush=True)
        t0 = time.monotonic()
        deadline = None if args.duration is None else t0 + args.duration
        try:
            while args.count is None or n < args.count:
                timeout = 0.25
                if deadline is not None:
                    timeout = min(timeout, deadline - time.monotonic())
                    if timeout <= 0:
                        break
                f = bus.recv(timeout)
                if f is None:
                    continue
                n += 1
                line = f"{f.t - t0:12.6f}  {_frame_text(f)}"
                if ann is not None:
                    line += f"  {ann(f)}"
                print(line, flush=True)
        except KeyboardInterrupt:
            pass
        st = bus.stats()
    extra = ""
    if ann is not None:
        c = ann.decoder.counters
        extra = "; " + ", ".join(f"{k} {c[k]}" for k in c)
    print(f"{n} frames, load {st['load']:.1%}{extra}", file=sys.stderr)
    return 0


def _parse_raw(text: str) -> tuple[int, bytes, bool]:
    ident, _, hexdata = text.partition("#")
    if not ident or len(ident) > 8 or hexdata.upper().startswith("R") or hexdata.startswith("#"):
        raise CanCliError(f"frame must be ID#HEX (candump syntax, classic data frame), "
                          f"got {text!r}")
    try:
        arbitration_id = int(ident, 16)
        data = bytes.fromhex(hexdata.replace(".", ""))
    except ValueError:
        raise CanCliError(f"frame must be ID#HEX with hex digits, got {text!r}") from None
    ext = len(ident) > 3
    if len(data) > 8:
        raise CanCliError(f"classic CAN carries at most 8 data bytes, got {len(data)}")
    if arbitration_id > (0x1FFFFFFF if ext else 0x7FF):
        raise CanCliError(f"id {ident} is out of range for a "
                          f"{'29' if ext else '11'}-bit identifier")
    return arbitration_id, data, ext


def _cmd_send(args: argparse.Namespace) -> int:
    from hil.runtime import sleep_until
    from hil.transport.can.bus import open_bus

    frames: list[tuple[int, bytes, bool]] = []
    if "#" in args.frame:
        if args.signals:
            raise CanCliError("ID#HEX takes no SIGNAL=VALUE arguments")
        frames = [_parse_raw(args.frame)] * args.repeat
    else:
        from drivers.codec import FrameEncoder

        try:
            signals: dict[str, Any] = dict(parse_assignments(args.signals, "a signal"))
        except OptionError as e:
            raise CanCliError(f"signals are SIGNAL=VALUE: {e}") from None
        for key, value in signals.items():
            if not isinstance(value, (bool, int, float)):
                raise CanCliError(f"signal value must be a number or true/false, got "
                                  f"{key}={value!r}")
        enc = FrameEncoder()
        if args.frame not in enc.counters:
            raise CanCliError(f"unknown message {args.frame!r} (known: "
                              f"{', '.join(sorted(enc.counters))})")
        enc.counters[args.frame] = args.counter % 16
        frames = [(*enc.encode(args.frame, **signals), False) for _ in range(args.repeat)]
    cfg = bus_config_from_args(args)
    failed = 0
    with open_bus(cfg) as bus:
        start = time.monotonic()
        for i, (ident, data, ext) in enumerate(frames):
            if i:
                sleep_until(start + i * args.period)
            if math.isnan(bus.send(ident, data, ext)):
                failed += 1
            print(f"{_frame_text(Frame(0.0, ident, data, ext))}  sent")
    if failed:
        raise CanCliError(f"{failed} of {len(frames)} frames failed to send on {_describe(cfg)}")
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from hil.runtime import sleep_until
    from hil.transport.can.bus import open_bus
    from hil.transport.can.capture import read_capture

    if not (args.speed >= 0 and math.isfinite(args.speed)):
        raise CanCliError(f"--speed must be >= 0 (0 = as fast as the bus allows), got {args.speed}")
    frames = read_capture(args.file)
    if args.direction != "all":
        frames = [f for f in frames if f.is_rx == (args.direction == "rx")]
    if not frames:
        raise CanCliError(f"{args.file}: no frames to replay")
    cfg = bus_config_from_args(args)
    failed = 0
    with open_bus(cfg) as bus:
        start = time.monotonic()
        t_first = frames[0].t
        for f in frames:
            if args.speed > 0:
                sleep_until(start + (f.t - t_first) / args.speed)
            if math.isnan(bus.send(f.arbitration_id, f.data, f.is_extended_id)):
                failed += 1
        elapsed = time.monotonic() - start
        st = bus.stats()
    print(f"replayed {len(frames) - failed} of {len(frames)} frames in {elapsed:.3f} s on "
          f"{_describe(cfg)}; load {st['load']:.1%}")
    return 1 if failed else 0


def _cmd_decode(args: argparse.Namespace) -> int:
    from hil.transport.can.capture import read_capture

    frames = read_capture(args.file)
    ann = _Annotator()
    t0 = frames[0].t if frames else 0.0
    for f in frames:
        text = ann(f)
        if not args.summary:
            print(f"{f.t - t0:12.6f}  {'Rx' if f.is_rx else 'Tx'}  {_frame_text(f)}  {text}")
    c = ann.decoder.counters
    print(f"{len(frames)} frames: " + ", ".join(f"{k} {c[k]}" for k in c))
    for line in ann.summary():
        print(line)
    return 0


def _cmd_check(args: argparse.Namespace) -> int:
    """Bring-up: the bus as configured, what it carries, and with --probe the devices."""
    import json

    from hil.rig.bringup import driver_ids, listen, probe
    from hil.scenario.actuation import protocol_profile
    from hil.scenario.loader import load_scenario, parse_overrides
    from hil.transport.can.bus import open_bus

    scn = load_scenario(args.scenario, parse_overrides(args.set or []))
    cfg = BusConfig.from_dict({**dict(scn.rig.can), **_bus_overrides(args), "pace": False})
    profile = protocol_profile(scn)
    out: dict[str, Any] = {"interface": cfg.interface, "channel": cfg.channel,
                           "bitrate": cfg.bitrate, "options": dict(cfg.options),
                           "protocol": {"esc": profile.config.esc, "fins": profile.config.fins}}
    say = (lambda *a: None) if args.json else print
    say(f"bus: {cfg.interface} {cfg.channel if cfg.channel is not None else '(python-can config)'}"
        f" at {cfg.bitrate} bit/s" + (f", options {dict(cfg.options)}" if cfg.options else ""))
    say(f"protocol: ESC {profile.config.esc}, fins {profile.config.fins}")
    with open_bus(cfg) as bus:
        heard = listen(bus, args.listen, profile)
        out["heard"] = [{"id": h.ident, "extended": h.extended, "frames": h.frames,
                         "rate_hz": round(h.rate(args.listen), 1), "name": h.name}
                        for _, h in sorted(heard.items())]
        say(f"heard in {args.listen:g} s: {len(heard)} id{'s' * (len(heard) != 1)}")
        for h in out["heard"]:
            say(f"  {h['id']:>8}  {h['rate_hz']:7.1f} Hz  {h['frames']:6d}  {h['name']}")
        missing: list[str] = []
        if args.probe:
            driver = [k for k in driver_ids(profile) if k in heard]
            if driver:
                ident = f"{driver[0][0]:08X}" if driver[0][1] else f"{driver[0][0]:03X}"
                raise CanCliError(f"--probe refused: a driver is on the bus (its heartbeat "
                                  f"{ident} was heard); stop it first")
            alive = _rig_driver_alive(scn.rig, args)
            if alive:
                raise CanCliError(f"--probe refused: the rig's driver is running ({alive}); "
                                  "stop the rig first")
            answers = probe(bus, profile, args.probe_time)
            out["devices"] = []
            say(f"probe ({args.probe_time:g} s of neutral commands):")
            for a in answers:
                rt = a.round_trip()
                d = {"device": a.name, "protocol": a.protocol, "answered": a.answered,
                     "statuses": a.statuses,
                     "round_trip_ms": None if rt is None else {"median": rt[0] * 1e3,
                                                               "max": rt[1] * 1e3},
                     "faults": list(a.faults), "node_info": a.node_info}
                out["devices"].append(d)
                if not a.answered:
                    missing.append(a.name)
                    say(f"  {a.name:<5} {a.protocol:<9} NO ANSWER")
                    continue
                info = ""
                if a.node_info:
                    n = a.node_info
                    info = (f"  node {n['node_id']} {n['name']} sw {n['software_version']} "
                            f"hw {n['hardware_version']}")
                rtt = "-" if rt is None else f"{rt[0] * 1e3:.1f} ms (max {rt[1] * 1e3:.1f})"
                say(f"  {a.name:<5} {a.protocol:<9} answered, {a.statuses} statuses, "
                    f"command -> status {rtt}, flags {','.join(a.faults) or 'none'}{info}")
        out["stats"] = bus.stats()
    out["missing"] = missing
    if args.json:
        from hil.transport.messages import json_safe

        print(json.dumps(json_safe(out), indent=2))
    if missing:
        print(f"error: no answer from {', '.join(missing)}", file=sys.stderr)
        return 1
    return 0


def _nest_options(over: dict[str, Any]) -> dict[str, Any]:
    """``options.KEY=VALUE`` of ``--bus`` into the ``options`` table."""
    out: dict[str, Any] = {}
    for k, v in over.items():
        if k.startswith("options."):
            out.setdefault("options", {})[k.split(".", 1)[1]] = v
        else:
            out[k] = v
    return out


def _rig_driver_alive(rig: Any, args: argparse.Namespace) -> str:
    """"" or a description of the rig's driver node seen alive over Zenoh."""
    from hil.cli.common import with_credentials
    from hil.rig.monitor import collect

    snap = collect(with_credentials(rig, args), 0.5)
    return "alive over Zenoh on " + snap["endpoints"] if "driver" in snap["nodes_alive"] else ""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``can`` and its subcommands on an ``add_subparsers()`` object."""
    p = subparsers.add_parser("can", help="CAN bus tools: check, dump, send, replay, decode",
                              description="CAN bus tools (DBC: drivers/auv.dbc)")
    sub = p.add_subparsers(dest="can_cmd", required=True,
                           metavar="{check,dump,send,replay,decode}")

    q = sub.add_parser("check", help="bring-up: the configured bus, what it carries, and "
                                     "with --probe whether every device answers")
    q.add_argument("scenario", nargs="?", default="figure8",
                   help="scenario whose [rig.can] and protocol to check (default figure8)")
    q.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario value (repeatable)")
    q.add_argument("--bus", action="append", default=[], metavar="KEY=VALUE",
                   help="override a [rig.can] key (options.KEY=VALUE for its options)")
    q.add_argument("--listen", type=_positive(float, "--listen"), default=1.0,
                   help="seconds to listen before anything else (default 1)")
    q.add_argument("--probe", action="store_true",
                   help="send neutral commands (thrust 0, fins 0) and report each device's "
                        "answer; refused while a driver runs. Exit 1 if a device is missing")
    q.add_argument("--probe-time", type=_positive(float, "--probe-time"), default=1.0,
                   help="seconds of neutral commands (default 1)")
    q.add_argument("--json", action="store_true", help="print the findings as JSON")
    from hil.cli.common import _add_credentials_argument

    _add_credentials_argument(q)
    q.set_defaults(func=_cmd_check)

    q = sub.add_parser("dump", help="print live frames, decoded with the DBC")
    add_bus_arguments(q)
    q.add_argument("--count", type=_positive(int, "--count"), help="stop after N frames")
    q.add_argument("--duration", type=_positive(float, "--duration"),
                   help="stop after S seconds")
    q.add_argument("--raw", action="store_true", help="do not decode")
    q.set_defaults(func=_cmd_dump)

    q = sub.add_parser("send", help="send ID#HEX or MESSAGE SIGNAL=VALUE ...")
    q.add_argument("frame", metavar="ID#HEX|MESSAGE",
                   help="candump syntax (100#E803...) or a DBC message name")
    q.add_argument("signals", nargs="*", metavar="SIGNAL=VALUE",
                   help="every signal of MESSAGE but Counter/Checksum, API units (angles rad)")
    q.add_argument("--counter", type=int, default=0, help="Counter of the first frame (0..15)")
    q.add_argument("--repeat", type=_positive(int, "--repeat"), default=1,
                   help="send N frames (Counter increments)")
    q.add_argument("--period", type=_positive(float, "--period"), default=0.1,
                   help="seconds between repeated frames (default 0.1)")
    add_bus_arguments(q)
    q.set_defaults(func=_cmd_send)

    q = sub.add_parser("replay", help="send a capture file with its original timing")
    q.add_argument("file", help="capture (.log candump, .asc, .blf)")
    q.add_argument("--speed", type=float, default=1.0,
                   help="time scale (2 = twice as fast; 0 = as fast as the bus allows)")
    q.add_argument("--direction", choices=("all", "rx", "tx"), default="all",
                   help="replay only frames received (rx) or sent (tx) by the capturing node")
    add_bus_arguments(q)
    q.set_defaults(func=_cmd_replay)

    q = sub.add_parser("decode", help="decode a capture file offline: frames, per-id counts")
    q.add_argument("file", help="capture (.log candump, .asc, .blf)")
    q.add_argument("--summary", action="store_true", help="only the per-id table")
    q.set_defaults(func=_cmd_decode)
    return p
