"""What a rig run's summary is made of, collected as the run goes, in bounded memory.

The launcher sees every message of the rig (:class:`Collector.ingest`, from its Zenoh
callback); ``hil recover`` feeds it the messages of a recording instead. The per-step topics
the time series need (truth, nav, command, applied) go to a spool file per topic in the run
directory — fixed-size binary rows of the fields the summary uses, appended as they come — so
the launcher's memory does not grow with the length of a run; :func:`build_summary` reads the
spools back once, at the end, and removes them. The rest (the nodes' last diag, parameter
events, refusal counts, the progress line's last values) is a fixed amount.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from hil.results.metrics import summarize
from hil.results.rundir import write_timeseries
from hil.transport.messages import TopicDecoder
from hil.transport.topics import Topic

__all__ = ["StepSpool", "Collector", "build_summary", "SPOOL_FIELDS"]

STATE = ("x", "y", "z", "phi", "theta", "psi", "u", "v", "w", "p", "q", "r")
TDE = ("ex", "ey", "ez", "h_u", "h_q", "h_r", "hf_u", "hf_q", "hf_r")
#: per-step message type -> the fields of it the summary and the time series use
SPOOL_FIELDS: dict[str, tuple[str, ...]] = {
    "truth": ("t", *STATE, "act_n", "act_delta_s", "act_delta_r"),
    "nav": ("x", "y", "z", "phi", "theta", "psi", "u", "q", "r", "vn", "ve", "vd"),
    "command": ("t_ref", "n", "delta_s", "delta_r", *TDE, "status"),
    "applied": ("lim_n", "lim_s", "lim_r"),
}
SPOOL_PREFIX = ".steps-"  # scratch files of a run in progress (removed by build_summary)


def _num(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


class StepSpool:
    """One per-step topic on disk: a row ``(k, field...)`` per message, 8 bytes a value."""

    def __init__(self, path: Path, fields: tuple[str, ...]):
        self.path, self.fields = Path(path), fields
        self._row = struct.Struct("<q" + "d" * len(fields))
        self._dtype = np.dtype([("k", "<i8")] + [(f, "<f8") for f in fields])
        self._f: Any = None
        self.rows = 0

    def add(self, msg: Mapping[str, Any]) -> None:
        if self._f is None:
            self._f = open(self.path, "wb")
        self._f.write(self._row.pack(int(msg["k"]), *(_num(msg.get(f)) for f in self.fields)))
        self.rows += 1

    def load(self) -> np.ndarray:
        """The rows sorted by step, one per step (the last that came, as a re-sent step
        replaces the first)."""
        if self._f is not None:
            self._f.flush()
        if not self.rows:
            return np.zeros(0, dtype=self._dtype)
        arr = np.fromfile(self.path, dtype=self._dtype, count=self.rows)
        rev = arr[::-1]
        _, first = np.unique(rev["k"], return_index=True)  # the last of each k, sorted
        return rev[first]

    def close(self, remove: bool = True) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
        if remove:
            self.path.unlink(missing_ok=True)


class Collector:
    """The summary's inputs. Not thread-safe: the launcher calls :meth:`ingest` under its
    lock."""

    def __init__(self, run_dir: Path) -> None:
        self.steps = {m: StepSpool(Path(run_dir) / f"{SPOOL_PREFIX}{m}.bin", f)
                      for m, f in SPOOL_FIELDS.items()}
        self.diag: dict[str, dict] = {}
        self.params: list[dict] = []  # parameter events, accepted and refused
        self.faults: list[dict] = []  # faults the launcher injected (launcher/fault)
        self.bus_events: list[dict] = []  # CAN links down / back up (driver|devices/bus)
        self.rejected: dict[str, int] = {}  # "node: topic (reason)" -> messages it refused
        self.last_seen: dict[str, float] = {}  # topic label -> monotonic time
        self.last_k: dict[str, int] = {}  # topic label -> highest step number seen
        self.clock_stop = False
        self.last_t = 0.0
        self.last_err = (math.nan, math.nan, math.nan)
        self.closed = False

    @property
    def started(self) -> bool:
        return self.steps["truth"].rows > 0

    def ingest(self, t: Topic, msg: dict[str, Any], now: float) -> None:
        if self.closed:  # a late message after the summary: nothing to add it to
            return
        label = f"{t.node}/{t.name}"
        self.last_seen[label] = now
        k = msg.get("k")
        if type(k) is int and k > self.last_k.get(label, -1):
            self.last_k[label] = k
        m = t.message
        spool = self.steps.get(m)
        if spool is not None:
            spool.add(msg)
            if m == "truth":
                self.last_t = msg["t"]
            elif m == "command":
                self.last_err = (msg["ex"], msg["ey"], msg["ez"])
        elif m == "diag":
            self.diag[msg["node"]] = msg
        elif m == "param_event":
            self.params.append(msg)
        elif m == "fault":
            self.faults.append(msg)
        elif m == "bus_event":
            self.bus_events.append({**msg, "node": t.node})
        elif m == "rejected":
            what = f"{t.node}: {msg['topic']} ({msg['reason']})"
            self.rejected[what] = self.rejected.get(what, 0) + 1
        elif m == "clock" and msg["stop"]:
            self.clock_stop = True

    def close(self) -> None:
        self.closed = True
        for s in self.steps.values():
            s.close()


def can_link_summary(events: list[dict[str, Any]]) -> dict[str, Any]:
    """Per node: how often its CAN link went down, for how long in all, and every event
    (``bus_down`` in the run's summary)."""
    out: dict[str, Any] = {}
    for e in sorted(events, key=lambda e: e["t_unix"]):
        d = out.setdefault(e["node"], {"downs": 0, "down_s": 0.0, "down_at_end": False,
                                       "events": []})
        if e["state"] == "down":
            d["downs"] += 1
            d["down_at_end"] = True
        else:
            d["down_s"] += float(e["down_s"])
            d["down_at_end"] = False
        d["events"].append({k: e[k] for k in ("t", "state", "reason", "down_s", "t_unix")})
    return out


def _aligned(rows: np.ndarray, ks: np.ndarray, field: str, default: float = math.nan
             ) -> np.ndarray:
    """``rows[field]`` at each step of ``ks`` (``default`` where the topic has no row)."""
    out = np.full(len(ks), default, dtype=float)
    if len(rows):
        pos = np.searchsorted(rows["k"], ks)
        pos_c = np.minimum(pos, len(rows) - 1)
        hit = (pos < len(rows)) & (rows["k"][pos_c] == ks)
        out[hit] = rows[field][pos_c[hit]]
    return out


def build_summary(scn: Any, col: Collector, dec: TopicDecoder, nodes: Mapping[str, Any],
                  wall: float, run_dir: Path) -> dict[str, Any]:
    """``summary.json`` of a run (and its ``timeseries.parquet``); ``nodes``: name ->
    a report with ``pid``, ``returncode``, ``failed``, ``t_failed``, ``t_failed_unix``."""
    truth = col.steps["truth"].load()
    nav, command, applied = (col.steps[m].load() for m in ("nav", "command", "applied"))
    col.close()
    ks = truth["k"]
    out: dict[str, Any] = {"scenario": scn.name, "seed": scn.seed, "clock": scn.rig.clock}
    cols: dict[str, np.ndarray] = {}
    if len(ks):
        t = truth["t"].astype(float)
        cols["t"] = t
        for name in STATE:
            cols[name] = truth[name].astype(float)
        # the reference where the controller tracked it (its clock: controller.timing)
        t_ref = _aligned(command, ks, "t_ref")
        t_ref = np.where(np.isfinite(t_ref), t_ref, t)
        ref = scn.reference.desired_array(t_ref)
        for name, v in ref.items():
            cols[f"ref_{name}"] = np.asarray(v)
        for f in SPOOL_FIELDS["nav"]:
            cols[f"meas_{f}"] = _aligned(nav, ks, f)
        for f in ("n", "delta_s", "delta_r"):
            cols[f"cmd_{f}"] = _aligned(command, ks, f)
            cols[f"act_{f}"] = truth[f"act_{f}"].astype(float)
        for f in TDE:
            cols[f] = _aligned(command, ks, f)
        cols["status"] = _aligned(command, ks, "status", 0)
        for ch in ("n", "s", "r"):
            cols[f"lim_{ch}"] = _aligned(applied, ks, f"lim_{ch}", 0)
        missing = int(len(ks) - np.isin(ks, command["k"]).sum())
        s = summarize(scn, {k: (np.nan_to_num(v, nan=0.0) if k.startswith("cmd_") else v)
                            for k, v in cols.items()})
        out.update(s)
        out["steps"] = {"truth": int(len(ks)), "command": int(len(command)),
                        "applied": int(len(applied)), "missing_command": missing}
        write_timeseries(run_dir, cols)
    out["nodes"] = {n: {"pid": r.pid, "returncode": r.returncode, "failed": r.failed,
                        "t_failed_s": r.t_failed, "t_failed_unix": r.t_failed_unix,
                        "restarts": getattr(r, "restarts", 0)}
                    for n, r in nodes.items()}
    out["failed_nodes"] = [n for n, r in nodes.items() if r.failed]
    out["drops"] = {"launcher_decode_errors": dict(dec.errors)}
    for n, d in col.diag.items():
        out["drops"][f"{n}"] = {k: v for k, v in d["counters"].items()
                                if "error" in k or "drop" in k or "reject" in k or "timeout" in k}
    out["node_stats"] = {n: d["stats"] for n, d in col.diag.items()}

    def pct(node: str, name: str) -> dict[str, float]:
        st = out["node_stats"].get(node, {})
        return {q: st[f"{name}.{q}"] for q in ("p50", "p99", "max", "n") if f"{name}.{q}" in st}

    out["latency"] = {  # seconds; wall clock only (lockstep has no real-time meaning)
        "control_tick_lateness_s": pct("plant", "tick_lateness_s"),
        "nav_to_can_frame_s": pct("driver", "latency_nav_to_can_s"),
        "controller_reaction_s": pct("controller", "reaction_nav_to_command_s"),
    }
    per_minute = col.diag.get("plant", {}).get("per_minute", {}).get("tick_lateness_s")
    if per_minute is not None:  # the plant's own, one row per wall minute of the run
        out["latency"]["control_tick_lateness_per_minute_s"] = per_minute
    out["node_counters"] = {n: d["counters"] for n, d in col.diag.items()}
    drv = col.diag.get("driver", {})
    frames = drv.get("counters", {}).get("bus.conflict_frames", 0)
    if frames:  # another transmitter on the driver's own CAN ids (drivers/driver.py)
        out["bus_conflict"] = {"frames": frames, "t_first_s": drv["stats"].get("bus_conflict_t"),
                               "policy": scn.rig.driver.get("on_bus_conflict", "neutral")}
    # messages the nodes refused on their inputs (not signed by the rig), as reported on
    # <node>/rejected (at most 20 a second each; the counters have every one)
    out["rejected_inputs"] = dict(sorted(col.rejected.items()))
    out["param_changes"] = [{k: e[k] for k in ("t", "k", "node", "who", "source", "outcome",
                                               "version", "old", "new", "refused")}
                            for e in sorted(col.params, key=lambda e: (e["k"], e["node"],
                                                                       e["version"]))]
    if col.faults:
        out["faults"] = [{k: f[k] for k in ("t", "kind", "node", "detail", "t_unix")}
                         for f in col.faults]
    if col.bus_events:
        out["can_link"] = can_link_summary(col.bus_events)
    sim_t = float(cols["t"][-1]) if len(ks) else 0.0
    out["timing"] = {"wall_time_s": wall, "real_time_factor": sim_t / wall if wall else None}
    return out
