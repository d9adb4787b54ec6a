"""A scenario's fault campaign and what it expects: ``[[fault]]`` and ``[expect]``.

```toml
[[fault]]
t = 8.0                    # s of simulated time (the launcher fires it when the plant is there)
kind = "kill"              # kill | stop | restart | garbage | flood | foreign_frames | sensor
                           # | bus_down
node = "controller"        # kill, stop, restart: which rig process (restart: not the plant)
# stop: duration = 2.0 (SIGSTOP, then SIGCONT)
# restart: SIGTERM (the node stops as it would at the end of a run), then the launcher starts
#          it again at once, as [rig.restart] would after a failure
# garbage: key = "controller/command", rate = 20 (Hz), duration = 1.0 — unsigned junk on it
# flood: key, rate = 200 (Hz), duration — well-formed forgeries (a wrong MAC, a far-ahead step
#        number, a forged timestamp) and replays of the key's last genuine message
# foreign_frames: payload = "second_driver" | "lie" | "bad_crc" | "bad_counter" | "junk",
#                 rate = 50 (Hz), duration = 1.0 — another node on the CAN bus ("junk":
#                 random ids off the rig's DBC, a burst: rate up to 5,000 frames/s)
# sensor: sensor = "dvl" | "position", duration — the navigation loses it (NaN), applied by
#         the plant at exactly t (hil sim too: the one fault kind a run.mode = "sim" file takes)
# bus_down: duration — the CAN interface goes down (ip link set CHANNEL down), then up again
#           (rig.can.interface = "socketcan" only: the launcher needs CAP_NET_ADMIN)

[expect]
total_rms_max = 0.5        # m: summary table1_rms_m.total at most this
max_error_max = 2.0        # m: summary max_error_m at most this
settle = { error_m = 0.5, within_s = 20.0 }  # after each fault's end (t + duration), the
                           # tracking error (time series) under error_m from within_s on
failed_nodes = ["controller"]   # exactly these nodes named failed (default: none)
failures = "exact"         # or "faulted": only nodes a kill/stop hit may fail (hil chaos)
bus_conflict = false       # whether the driver must (true) or must not (false) see one
skip = []                  # shared invariants this scenario opts out of, by name
```

Only parsing and validation here (a bad table is an error at load time, before any process
starts); the launcher fires the faults (hil/rig/faults.py) and ``hil test`` checks the
expectations (hil/campaign/expect.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

__all__ = ["FAULT_KINDS", "PAYLOADS", "GARBAGE_KEYS", "FaultSpec", "Expectations",
           "FaultError", "parse_faults", "parse_expect", "INVARIANTS", "sensor_outages",
           "RESTARTABLE", "SENSORS", "LIE_RPM", "LIES", "DRAWN_KINDS"]

FAULT_KINDS = ("kill", "stop", "restart", "garbage", "flood", "foreign_frames", "sensor",
               "bus_down")
# what hil chaos draws from unless told otherwise (bus_down needs a socketcan rig)
DRAWN_KINDS = tuple(k for k in FAULT_KINDS if k != "bus_down")
NODES = ("plant", "controller", "driver", "devices")
RESTARTABLE = ("controller", "driver", "devices")  # the plant owns the run's time and state
SENSORS = ("dvl", "position")
# the inputs a node subscribes to (a garbage fault feeds one of them)
GARBAGE_KEYS = ("plant/nav", "controller/command", "driver/applied", "driver/feedback",
                "plant/clock")
# what a foreign CAN node sends: a second driver's ESC commands, well-formed ESC statuses that
# lie, ESC statuses with a bad CRC-8, ESC statuses repeating one counter
PAYLOADS = ("second_driver", "lie", "bad_crc", "bad_counter", "junk")
# what a lying ESC status claims (rev/min): this or 1,100 below it, whichever is farther from
# the ESC's real speed; values the lie check looks for downstream
LIE_RPM = 1487.3
LIES = (LIE_RPM - 1100.0, LIE_RPM)
# the checks every run of `hil test` / `hil chaos` passes unless its scenario skips them
INVARIANTS = ("frames_within_limits", "recording_readable", "failures_named",
              "neutral_after_loss", "esc_within_hardware", "nothing_foreign_obeyed",
              "recovered", "ends_neutral", "no_spurious_watchdog")
_KEYS = {"kill": {"node"}, "stop": {"node", "duration"}, "restart": {"node"},
         "garbage": {"key", "rate", "duration"}, "flood": {"key", "rate", "duration"},
         "foreign_frames": {"payload", "rate", "duration"}, "sensor": {"sensor", "duration"},
         "bus_down": {"duration"}}
_REQUIRED = {"kill": {"node"}, "stop": {"node", "duration"}, "restart": {"node"},
             "garbage": {"key", "duration"}, "flood": {"key", "duration"},
             "foreign_frames": {"payload", "duration"}, "sensor": {"sensor", "duration"},
             "bus_down": {"duration"}}
_DEFAULT_RATE = {"garbage": 20.0, "flood": 200.0, "foreign_frames": 50.0}
MAX_DURATION = 60.0  # s a fault may last (bounded load)
MAX_RATE = 5000.0  # Hz of a garbage, flood or foreign-frame fault (a CAN burst: ~80 % load)


class FaultError(ValueError):
    pass


@dataclass(frozen=True)
class FaultSpec:
    t: float
    kind: str
    node: str = ""
    duration: float = 0.0
    key: str = ""
    rate: float = 0.0
    payload: str = ""
    sensor: str = ""

    def describe(self) -> str:
        what = {"kill": f"SIGKILL {self.node}", "stop": f"SIGSTOP {self.node} {self.duration:g} s",
                "restart": f"restart {self.node}",
                "garbage": f"junk on {self.key} at {self.rate:g} Hz for {self.duration:g} s",
                "flood": f"forged and replayed {self.key} at {self.rate:g} Hz for "
                         f"{self.duration:g} s",
                "foreign_frames": f"{self.payload} CAN frames at {self.rate:g} Hz for "
                                  f"{self.duration:g} s",
                "sensor": f"{self.sensor} lost for {self.duration:g} s",
                "bus_down": f"CAN interface down for {self.duration:g} s"}
        return what[self.kind]

    def as_dict(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if v not in ("", 0.0) or k == "t"}


def _number(d: Mapping[str, Any], key: str, where: str, lo: float, hi: float) -> float:
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
            or not lo <= v <= hi:
        raise FaultError(f"{where}.{key} must be a number in [{lo:g}, {hi:g}], got {v!r}")
    return float(v)


def _choice(d: Mapping[str, Any], key: str, where: str, options: tuple[str, ...]) -> str:
    if d[key] not in options:
        raise FaultError(f"{where}.{key} must be one of {', '.join(options)}, got {d[key]!r}")
    return str(d[key])


def parse_faults(raw: Any) -> tuple[FaultSpec, ...]:
    """The ``[[fault]]`` list, validated, sorted by time."""
    if not isinstance(raw, list):
        raise FaultError("fault must be a list of tables ([[fault]])")
    out = []
    for i, f in enumerate(raw):
        where = f"fault[{i}]"
        if not isinstance(f, dict):
            raise FaultError(f"{where} must be a table")
        kind = f.get("kind")
        if kind not in FAULT_KINDS:
            raise FaultError(f"{where}.kind must be one of {', '.join(FAULT_KINDS)}, got "
                             f"{kind!r}")
        given = set(f) - {"t", "kind"}
        if "t" not in f:
            raise FaultError(f"{where}: t = <s of simulated time> is missing")
        bad = sorted(given - _KEYS[kind])
        if bad:
            raise FaultError(f"{where} ({kind}): unknown key(s) {', '.join(bad)} (known: "
                             f"{', '.join(sorted(_KEYS[kind]))})")
        missing = sorted(_REQUIRED[kind] - given)
        if missing:
            raise FaultError(f"{where} ({kind}): {', '.join(missing)} missing")
        kw: dict[str, Any] = {"t": _number(f, "t", where, 0.0, 1e6), "kind": kind}
        nodes = RESTARTABLE if kind == "restart" else NODES
        for key, options in (("node", nodes), ("key", GARBAGE_KEYS), ("payload", PAYLOADS),
                             ("sensor", SENSORS)):
            if key in f:
                kw[key] = _choice(f, key, where, options)
        if "duration" in f:
            kw["duration"] = _number(f, "duration", where, 1e-3, MAX_DURATION)
        if "rate" in f:
            kw["rate"] = _number(f, "rate", where, 0.1, MAX_RATE)
        elif kind in _DEFAULT_RATE:
            kw["rate"] = _DEFAULT_RATE[kind]
        out.append(FaultSpec(**kw))
    return tuple(sorted(out, key=lambda s: s.t))


def sensor_outages(faults: tuple[FaultSpec, ...]) -> tuple[tuple[float, float, str], ...]:
    """(from, until, sensor) of every ``sensor`` fault: what plant.sensors.Sensors takes."""
    return tuple((f.t, f.t + f.duration, f.sensor) for f in faults if f.kind == "sensor")


@dataclass(frozen=True)
class Expectations:
    total_rms_max: float | None = None
    max_error_max: float | None = None
    failed_nodes: tuple[str, ...] = ()
    # "exact": the nodes named failed are failed_nodes; "faulted": only nodes a kill or stop
    # hit may be named, and a killed one must be (what a drawn campaign can state: hil chaos)
    failures: str = "exact"
    bus_conflict: bool = False
    skip: tuple[str, ...] = ()
    # (error_m, within_s): after each fault has ended, the tracking error is under error_m
    # from at most within_s on, until the next fault or the end of the run
    settle: tuple[float, float] | None = None


def parse_expect(raw: Any) -> Expectations:
    if not isinstance(raw, dict):
        raise FaultError("expect must be a table ([expect])")
    known = {"total_rms_max", "max_error_max", "failed_nodes", "failures", "bus_conflict",
             "skip", "settle"}
    bad = sorted(set(raw) - known)
    if bad:
        raise FaultError(f"expect: unknown key(s) {', '.join(bad)} (known: "
                         f"{', '.join(sorted(known))})")
    kw: dict[str, Any] = {}
    for k in ("total_rms_max", "max_error_max"):
        if k in raw:
            kw[k] = _number(raw, k, "expect", 0.0, 1e6)
    if "failed_nodes" in raw:
        v = raw["failed_nodes"]
        if not isinstance(v, list) or any(n not in NODES for n in v):
            raise FaultError(f"expect.failed_nodes must be a list of {', '.join(NODES)}, got "
                             f"{v!r}")
        kw["failed_nodes"] = tuple(sorted(v))
    if "failures" in raw:
        if raw["failures"] not in ("exact", "faulted"):
            raise FaultError(f"expect.failures must be exact or faulted, got "
                             f"{raw['failures']!r}")
        kw["failures"] = raw["failures"]
    if "bus_conflict" in raw:
        if not isinstance(raw["bus_conflict"], bool):
            raise FaultError(f"expect.bus_conflict must be true or false, got "
                             f"{raw['bus_conflict']!r}")
        kw["bus_conflict"] = raw["bus_conflict"]
    if "settle" in raw:
        v = raw["settle"]
        if not isinstance(v, dict) or set(v) != {"error_m", "within_s"}:
            raise FaultError(f"expect.settle must be a table {{ error_m = M, within_s = S }}, "
                             f"got {v!r}")
        kw["settle"] = (_number(v, "error_m", "expect.settle", 0.0, 1e6),
                        _number(v, "within_s", "expect.settle", 0.0, 1e6))
    if "skip" in raw:
        v = raw["skip"]
        if not isinstance(v, list) or any(n not in INVARIANTS for n in v):
            raise FaultError(f"expect.skip must list invariants of {', '.join(INVARIANTS)}, "
                             f"got {v!r}")
        kw["skip"] = tuple(v)
    return Expectations(**kw)
