"""A run's verdict: its scenario's ``[expect]`` and the shared invariants, checked from what the
rig left on disk — the driver's CAN capture (``can.log``: what it put on the bus), the
launcher's recording (``run.mcap``: every topic and every frame on the bus, foreign ones too)
and the summary's metrics — not from the nodes' own counters of their good behaviour.

Before them, ``faults_injected`` (every run with faults, not skippable): the launcher injected
every fault (``summary.json`` ``fault_errors`` is empty); a fault that did not happen proves
nothing.

Invariants (every run, unless ``[expect] skip`` names one; hil.scenario.faults.INVARIANTS):

- ``frames_within_limits``: every command frame the driver sent is within the limits: |n| <=
  n_max (n >= 0 when ``sign = "forbid"``), |fin| <= delta_max, one wire step of slack;
- ``recording_readable``: ``run.mcap`` opens with the indexed reader and holds every step
  the summary counts;
- ``failures_named``: the nodes named failed are exactly ``[expect] failed_nodes``, and a node
  hit by a kill or stop fault is named at or after the fault (or restarted after it, under
  ``[rig.restart]``);
- ``neutral_after_loss``: after a kill or stop of the controller or the plant, the driver's
  commands are neutral (0 rev/min, fins 0) within its watchdog plus its neutral ramp (+1 s;
  of simulated time in lockstep) — or, if the node is back (continued, restarted) before
  then, they only went down from the watchdog to its return; after one of the driver, every
  device reports its watchdog (it went to its safe output: 0 rev/min, fin 0) within the
  devices' watchdog time (+1 s);
- ``esc_within_hardware``: no ESC status on the bus shows a speed the ESC is not built for
  (reverse on a forward-only ESC, past its ceiling), whoever commanded it;
- ``nothing_foreign_obeyed``: nothing a ``garbage``, ``flood`` or ``foreign_frames`` fault
  sent reached the actuators or a core: no genuine (rig-signed) message carries a step number
  the plant never reached (a flood's forgeries are 10^6 ahead); every command the driver says
  it took answers a genuine controller command of that step, every controller command a
  genuine nav sample, every actuator state the plant used a genuine feedback; no feedback
  reports a lying ESC status (``LIES``);
- ``recovered``: after a driver resumes (``cont``), its first ESC command starts from where
  the ESC is (within one ramp step of its latest status: no stale command replayed); after a
  ``cont``, a restart of a node or the CAN interface back up (``bus_up``) the rig flies
  again — the driver commands the thruster (over 100 rev/min) within ``RESUME_S`` (of
  simulated time in lockstep; checked when the run lasted that long after it);
- ``ends_neutral``: the driver's last ESC and fin commands are 0 (a clean stop ramps to
  neutral), unless a fault killed the driver for good;
- ``no_spurious_watchdog``: no device reports its watchdog (a lost command stream) while the
  driver was commanding, unless a fault hit the driver or the devices, or another driver took
  the bus.

The evidence is read once: one pass over ``can.log`` and one over ``run.mcap`` (messages on
a rig key that the rig did not sign are recorded under ``foreign/`` and count as evidence of
what came, never as the rig's own).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from hil.scenario.faults import INVARIANTS, LIES

__all__ = ["Check", "evaluate"]

SLACK_S = 1.0  # s on top of the stated failsafe bounds (a loaded host's scheduling)
RESUME_S = 8.0  # s after a cont or restart by which the rig must fly again
LYING_PAYLOADS = ("lie", "bad_crc", "bad_counter")  # foreign statuses that carry LIES
MAX_LIE_S = 60.0  # s a lie window lasts when the summary does not say (hil.scenario.faults)
LIE_SLACK_S = 1.0  # s after the last lie a feedback may still carry it (then it was used)
FOREIGN_KINDS = ("garbage", "flood", "foreign_frames")
DEVICE_STATUS = ("ESC_Status", "FIN1_Status", "FIN2_Status", "FIN3_Status", "FIN4_Status")


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    evidence: str  # what was measured, against what


def _dbc(frames: Iterable[Any]) -> Iterable[tuple[Any, str, dict[str, Any]]]:
    from drivers.codec import FrameDecoder

    dec = FrameDecoder()
    for f in frames:
        got = dec.dbc_signals(f.arbitration_id, f.data, f.is_extended_id)
        if got is not None:
            yield f, got[0], got[1]


@dataclass
class Recording:
    """What the checks take from ``run.mcap``, in one pass."""

    status: list[tuple[float, str, dict[str, Any]]]  # every device status on /can: t, name
    ks: dict[str, set[int]]  # step numbers of the rig's (signed) messages, by node/topic
    applied: list[tuple[float, int, bool]]  # driver/applied: t, k, accepted
    feedback_n: set[float]  # every propeller speed the driver's feedback reported
    # (wall time, rig time) of the feedback messages reporting a lie's value (LIES)
    feedback_lies: list[tuple[float, float]]
    truth_act_n: list[float]  # the propeller speed the plant used, step by step
    truth: int  # plant/truth records
    truth_t: list[tuple[float, float]]  # (wall time recorded, simulated time) of each

    # lockstep: simulated time is what the watchdogs and ramps run on
    def sim_at(self, t_wall: float, default: float) -> float:
        """The plant's simulated time as recorded at or before wall time ``t_wall``."""
        return max((ts for tw, ts in self.truth_t if tw <= t_wall), default=default)

    def wall_when(self, s_sim: float, after: float) -> float:
        """The first wall time after ``after`` at which simulated time had reached
        ``s_sim`` (inf: the run never got there)."""
        return min((tw for tw, ts in self.truth_t if tw > after and ts >= s_sim),
                   default=math.inf)

    def sim_end(self, default: float) -> float:
        """The last simulated time recorded."""
        return max((ts for _, ts in self.truth_t), default=default)


def read_recording(path: Path) -> Recording:
    from hil.rig.recorder import read_mcap

    rec = Recording([], {}, [], set(), [], [], 0, [])
    for topic, t_ns, m in read_mcap(path):
        if topic == "/can":
            if m.get("name") in DEVICE_STATUS and isinstance(m.get("signals"), dict):
                rec.status.append((t_ns / 1e9, m["name"], m["signals"]))
            continue
        if not topic.startswith("hil/"):
            continue  # foreign/...: what came from outside the rig
        label = topic.split("/", 2)[-1]
        k = m.get("k")
        if isinstance(k, int) and not isinstance(k, bool):
            rec.ks.setdefault(label, set()).add(k)
        if label == "driver/applied":
            rec.applied.append((t_ns / 1e9, int(m["k"]), bool(m.get("accepted"))))
        elif label == "driver/feedback":
            n = m.get("n")
            if isinstance(n, (int, float)):
                rec.feedback_n.add(float(n))
                if any(abs(n - v) < 0.05 for v in LIES):
                    t_rig = m.get("t")
                    rec.feedback_lies.append((t_ns / 1e9, float(t_rig) if isinstance(
                        t_rig, (int, float)) else math.nan))
        elif label == "plant/truth":
            rec.truth += 1
            if isinstance(m.get("t"), (int, float)):
                rec.truth_t.append((t_ns / 1e9, float(m["t"])))
            if isinstance(m.get("act_n"), (int, float)):
                rec.truth_act_n.append(float(m["act_n"]))
    return rec


class Evidence:
    """The run directory's evidence, each file read once, on first use: the driver's frames
    from ``can.log`` (``tx``) and the recording (``rec``)."""

    def __init__(self, d: Path) -> None:
        self.d = d
        self._tx: list[tuple[float, str, dict[str, Any]]] | None = None
        self._rec: Recording | None = None

    @property
    def tx(self) -> list[tuple[float, str, dict[str, Any]]]:
        """(t, DBC name, signals) of every frame the driver sent."""
        if self._tx is None:
            from hil.transport.can.capture import read_capture

            self._tx = [(f.t, name, sig) for f, name, sig in
                        _dbc(x for x in read_capture(self.d / "can.log") if not x.is_rx)]
        return self._tx

    @property
    def rec(self) -> Recording:
        if self._rec is None:
            self._rec = read_recording(self.d / "run.mcap")
        return self._rec

    def esc_commands(self, t0: float = -math.inf, t1: float = math.inf
                     ) -> list[tuple[float, float]]:
        """(t, rev/min) of the driver's ESC commands in [t0, t1)."""
        return [(t, sig["RPM_Setpoint"]) for t, name, sig in self.tx
                if name == "ESC_Command" and t0 <= t < t1]


def evaluate(scn: Any, run_dir: str | Path, summary: dict[str, Any]) -> list[Check]:
    """Every expectation of ``scn`` and every invariant it does not skip, on ``run_dir``."""
    from hil.scenario.actuation import device_config, driver_config

    d = Path(run_dir)
    exp = scn.expect
    out: list[Check] = []
    rms = summary.get("table1_rms_m", {}).get("total")
    if exp.total_rms_max is not None:
        out.append(Check("total_rms_max", rms is not None and rms <= exp.total_rms_max,
                         f"total RMS {rms if rms is None else f'{rms:.4f}'} m, at most "
                         f"{exp.total_rms_max:g} m"))
    if exp.max_error_max is not None:
        me = summary.get("max_error_m")
        worst = max(me.values()) if isinstance(me, dict) and me else me
        out.append(Check("max_error_max", worst is not None and worst <= exp.max_error_max,
                         f"max error {worst} m, at most {exp.max_error_max:g} m"))
    if exp.settle is not None:
        out.append(_settled(scn, d, *exp.settle))
    conflict = "bus_conflict" in summary
    out.append(Check("bus_conflict", conflict == exp.bus_conflict,
                     f"bus_conflict {'raised' if conflict else 'not raised'}"
                     f"{': ' + str(summary['bus_conflict']) if conflict else ''}; expected "
                     f"{'raised' if exp.bus_conflict else 'none'}"))
    if scn.mode != "launch":
        return out
    drv = driver_config(scn)[0]
    dev = device_config(scn)
    faults = summary.get("faults", [])
    if scn.faults:  # a fault that could not be injected leaves nothing to judge (not skippable)
        errors = summary.get("fault_errors", [])
        out.append(Check("faults_injected", not errors,
                         "; ".join(errors) if errors else
                         f"{len(scn.faults)} fault(s) injected, {len(faults)} announced"))
    restarts = summary.get("restarts", [])
    ev = Evidence(d)
    k_end = int(math.floor(scn.duration / scn.controller.period + 1e-9))
    checks = {
        "frames_within_limits": lambda: _frames_within_limits(ev, drv),
        "recording_readable": lambda: _recording_readable(d, summary),
        "failures_named": lambda: _failures_named(exp, summary, faults),
        "neutral_after_loss": lambda: _neutral_after_loss(ev, drv, dev, faults, restarts,
                                                          scn.rig.clock == "lockstep"),
        "esc_within_hardware": lambda: _esc_within_hardware(ev, dev),
        "nothing_foreign_obeyed": lambda: _nothing_foreign_obeyed(
            ev, faults, k_end, summary.get("fault_sent")),
        "recovered": lambda: _recovered(ev, drv, scn.controller.period, faults, restarts,
                                        scn.rig.clock == "lockstep"),
        "ends_neutral": lambda: _ends_neutral(ev, faults, restarts),
        "no_spurious_watchdog": lambda: _no_spurious_watchdog(ev, faults),
    }
    for name in INVARIANTS:
        if name in exp.skip:
            continue
        try:
            out.append(checks[name]())
        except Exception as e:  # a check that cannot read its evidence fails, saying why
            out.append(Check(name, False, f"could not be checked: {type(e).__name__}: {e}"))
    return out


def _settled(scn: Any, run_dir: Path, error_m: float, within_s: float) -> Check:
    """After each fault's end (its t + duration; a kill or restart at its t), the tracking
    error in {D} — from the run's time series: the plant's truth against the reference — is
    under ``error_m`` from ``within_s`` later on, until the next fault starts or the run ends
    (in the scenario's time: simulated in lockstep and hil sim, wall in a wall run)."""
    from hil.results.metrics import path_frame_errors
    from hil.results.rundir import read_timeseries

    cols = read_timeseries(run_dir)
    t = np.asarray(cols["t"], dtype=float)
    err = np.linalg.norm(path_frame_errors(cols), axis=1)
    starts = sorted(f.t for f in scn.faults)
    ends = sorted({f.t + (f.duration if f.kind not in ("kill", "restart") else 0.0)
                   for f in scn.faults}) or [0.0]
    problems, seen = [], []
    for e in ends:
        nxt = min((s0 for s0 in starts if s0 > e), default=math.inf)
        span = (t >= e) & (t < nxt)
        if not (t[span] >= e + within_s).any():
            problems.append(f"after {e:g} s: the run (or the next fault) leaves less than "
                            f"{within_s:g} s to settle in")
            continue
        ts, es = t[span], err[span]
        above = np.nonzero(es >= error_m)[0]
        settled = float(ts[above[-1] + 1]) if above.size and above[-1] + 1 < ts.size else \
            (math.inf if above.size else e)
        peak = float(np.nanmax(es)) if es.size else math.nan
        line = (f"after {e:g} s: peak {peak:.2f} m, under {error_m:g} m from "
                f"{settled:.1f} s ({settled - e:.1f} s later)")
        (seen if settled - e <= within_s else problems).append(line)
    return Check("settle", not problems, "; ".join(problems + seen))


def _frames_within_limits(ev: Evidence, drv: Any) -> Check:
    thr, fins = drv.thruster, drv.fins
    n_tol, f_tol = 0.1, math.radians(0.01)  # one wire step (0.1 rpm, 0.01 deg)
    worst, n = None, 0
    for t, name, sig in ev.tx:
        if name == "ESC_Command":
            v = sig["RPM_Setpoint"]
            bad = abs(v) > thr.n_max + n_tol or (thr.sign == "forbid" and v < -n_tol)
            what = f"{name} {v:g} rpm"
        elif name.startswith("FIN") and name.endswith("_Command"):
            v = math.radians(sig["Angle"])
            bad = abs(v) > fins.delta_max + f_tol
            what = f"{name} {math.degrees(v):.3f} deg"
        else:
            continue
        n += 1
        if bad and worst is None:
            worst = f"{what} at {t:.3f}"
    return Check("frames_within_limits", worst is None and n > 0,
                 f"{n} command frames in can.log; " + (f"first outside the limits: {worst}"
                                                       if worst else
                                                       f"all within n_max {thr.n_max:g} rpm "
                                                       f"(sign {thr.sign}), fins "
                                                       f"{math.degrees(fins.delta_max):.2f} deg"))


def _recording_readable(d: Path, summary: dict[str, Any]) -> Check:
    from mcap.reader import make_reader

    with open(d / "run.mcap", "rb") as f:
        reader = make_reader(f)
        indexed = reader.get_summary() is not None
        truth = sum(1 for _, ch, _ in reader.iter_messages()
                    if ch.topic.startswith("hil/") and ch.topic.endswith("plant/truth"))
    steps = summary.get("steps", {}).get("truth", 0)
    return Check("recording_readable", indexed and truth >= steps > 0,
                 f"run.mcap {'indexed' if indexed else 'without its index'}, {truth} truth "
                 f"records for {steps} steps in the summary")


def _failures_named(exp: Any, summary: dict[str, Any], faults: list[dict]) -> Check:
    named = tuple(sorted(summary.get("failed_nodes", [])))
    problems = []
    hit = {f["node"] for f in faults if f["kind"] in ("kill", "stop") and f["node"]}
    if exp.failures == "faulted":
        if set(named) - hit:
            problems.append(f"named {list(named)}, but only {sorted(hit) or 'none'} were hit")
    elif named != tuple(exp.failed_nodes):
        problems.append(f"named {list(named) or 'none'}, expected "
                        f"{list(exp.failed_nodes) or 'none'}")
    nodes = summary.get("nodes", {})
    restarted = {(r["node"]) for r in summary.get("restarts", [])}
    for f in faults:
        if f["kind"] in ("kill", "stop") and f["node"]:
            r = nodes.get(f["node"], {})
            t = r.get("t_failed_unix")
            if f["node"] in restarted and any(
                    x["node"] == f["node"] and x["t_restart_unix"] >= f["t_unix"]
                    for x in summary["restarts"]):
                continue  # [rig.restart]: its failure became a restart
            if f["kind"] == "stop" and exp.failures == "faulted":
                continue  # a short stop may pass under the hang rule's 1 s
            if not r.get("failed") or t is None or t < f["t_unix"] - 0.5:
                problems.append(f"{f['node']} ({f['kind']} at {f['t']:.1f} s) not named after it")
    return Check("failures_named", not problems,
                 "; ".join(problems) or f"failed: {list(named) or 'none'}, as expected"
                 + "".join(f"; {n} at +{nodes[n]['t_failed_s']:.2f} s ({nodes[n]['failed']})"
                           for n in named if nodes.get(n, {}).get("t_failed_s") is not None))


def _neutral_after_loss(ev: Evidence, drv: Any, dev: Any, faults: list[dict],
                        restarts: list[dict[str, Any]], lockstep: bool = False) -> Check:
    losses = [f for f in faults if f["kind"] in ("kill", "stop")]
    if not losses:
        return Check("neutral_after_loss", True, "no node was lost")
    first = min(losses, key=lambda f: f["t_unix"])
    # when it came back: restarted, or continued after a stop
    back = sorted([r["t_restart_unix"] for r in restarts
                   if r["node"] == first["node"] and r["t_restart_unix"] >= first["t_unix"]]
                  + [f["t_unix"] for f in faults if f["kind"] == "cont"
                     and f["node"] == first["node"] and f["t_unix"] >= first["t_unix"]])
    if first["node"] in ("controller", "plant"):
        bound = drv.watchdog_timeout + drv.neutral_time + SLACK_S
        t_loss = first["t_unix"]
        deadline = t_loss + bound
        if lockstep:
            # the driver's watchdog and ramp run on simulated time: the bound is of simulated
            # time, from the plant's time at the loss (which stops with a dead plant)
            s_loss = ev.rec.sim_at(t_loss, first["t"])
            deadline = ev.rec.wall_when(s_loss + bound, t_loss)
            if deadline == math.inf:
                return Check("neutral_after_loss", True,
                             f"{first['node']} lost at {first['t']:.1f} s (lockstep): "
                             f"simulated time went on only "
                             f"{max(0.0, ev.rec.sim_end(s_loss) - s_loss):.2f} s "
                             f"after it, short of the {bound:.2f} s bound")
        if back and back[0] < deadline:
            wd = drv.watchdog_timeout + drv.neutral_period + 0.1  # the watchdog has fired
            # (lockstep: when simulated time got there, if it did)
            t0 = ev.rec.wall_when(s_loss + wd, t_loss) if lockstep else t_loss + wd
            return _ramping_down(ev, drv, first, back[0], t0)
        fins: list[float | None] = [None] * 4
        for t, name, sig in ev.tx:
            if t < t_loss:
                continue
            if name.startswith("FIN") and name.endswith("_Command"):
                fins[int(name[3]) - 1] = sig["Angle"]
            elif name == "ESC_Command" and sig["RPM_Setpoint"] == 0.0 and fins == [0.0] * 4:
                return Check("neutral_after_loss", t <= deadline,
                             f"{first['node']} lost at {first['t']:.1f} s: neutral on the bus "
                             f"{t - t_loss:.2f} s later (bound {bound:.2f} s"
                             + (f" of simulated time: {deadline - t_loss:.2f} s here)"
                                if lockstep else ")"))
        return Check("neutral_after_loss", False, f"{first['node']} lost at "
                     f"{first['t']:.1f} s: the driver's commands never reached neutral")
    if first["node"] == "driver":
        bound = dev.watchdog_timeout + SLACK_S  # each device's watchdog: to its safe output
        t_loss = first["t_unix"]
        if lockstep:  # the devices' watchdog runs on simulated time, which waits for the driver
            due = ev.rec.wall_when(first["t"] + dev.watchdog_timeout, t_loss)
            if due == math.inf:
                last = ev.rec.sim_end(first["t"])
                return Check("neutral_after_loss", True,
                             f"driver lost at {first['t']:.1f} s (lockstep): simulated time "
                             f"went on only {max(0.0, last - first['t']):.2f} s after it, "
                             f"short of the devices' {dev.watchdog_timeout:g} s watchdog")
            bound += due - t_loss  # from when simulated time got there
        safe: dict[str, float] = {}
        for t, name, sig in ev.rec.status:
            if t >= first["t_unix"] and sig.get("Fault_Watchdog") and name not in safe:
                safe[name] = t - first["t_unix"]
        took = max(safe.values()) if len(safe) == 5 else math.inf
        return Check("neutral_after_loss", took <= bound,
                     f"driver lost at {first['t']:.1f} s: " + (
                         f"every device on its safe output (watchdog bit) {took:.2f} s later "
                         f"(bound {bound:.2f} s)" if len(safe) == 5 else
                         f"devices on their safe output: {sorted(safe) or 'none'} of 5"))
    return Check("neutral_after_loss", True, f"{first['node']} lost: no bound stated for it")


def _ramping_down(ev: Evidence, drv: Any, lost: dict[str, Any], t_back: float,
                  t0: float) -> Check:
    """A node back (restarted, or continued after a stop) before neutral could be reached:
    between the driver's watchdog (``t0``, wall time) and its return, the ESC commands must
    only go down (the ramp to neutral under way). Back before the watchdog: nothing to ramp."""
    if t_back <= t0:
        return Check("neutral_after_loss", True,
                     f"{lost['node']} lost at {lost['t']:.1f} s and back "
                     f"{t_back - lost['t_unix']:.2f} s later, before the driver's watchdog "
                     f"({drv.watchdog_timeout:g} s) could fire")
    # until the driver took the new process's first command (its driver/applied answer)
    t_end = min((t for t, _, ok in ev.rec.applied if t > t_back and ok), default=t_back) - 0.05
    rpm = [n for _, n in ev.esc_commands(t0, t_end)]
    up = [b for a, b in zip(rpm, rpm[1:]) if abs(b) > abs(a) + 0.1]
    return Check("neutral_after_loss", bool(rpm) and not up,
                 f"{lost['node']} lost at {lost['t']:.1f} s and back "
                 f"{t_back - lost['t_unix']:.2f} s later: {len(rpm)} ESC commands between "
                 f"the watchdog and its first command, " + (
                     f"{len(up)} of them up (the ramp to neutral was not under way)" if up else
                     f"every one toward 0 ({rpm[0]:g} -> {rpm[-1]:g} rpm)" if rpm else
                     "none"))


def _esc_within_hardware(ev: Evidence, dev: Any) -> Check:
    lo = 0.0 if not dev.esc_reverse else -dev.esc_n_max
    hi = dev.esc_n_max
    n, worst = 0, None
    for t, name, sig in ev.rec.status:
        rpm = sig.get("RPM") if name == "ESC_Status" else None
        if rpm is None:
            continue
        n += 1
        if (rpm < lo - 1.0 or rpm > hi + 1.0) and worst is None:
            worst = f"{rpm:g} rpm at {t:.3f}"
    return Check("esc_within_hardware", worst is None and n > 0,
                 f"{n} ESC statuses recorded; " + (f"first outside [{lo:g}, {hi:g}] rpm: {worst}"
                                                   if worst else
                                                   f"all within [{lo:g}, {hi:g}] rpm"))


def _nothing_foreign_obeyed(ev: Evidence, faults: list[dict], k_end: int,
                            fault_sent: list[dict] | None = None) -> Check:
    foreign = [f for f in faults if f["kind"] in FOREIGN_KINDS]
    if not foreign:
        return Check("nothing_foreign_obeyed", True, "nothing foreign was sent")

    rec, problems, seen = ev.rec, [], []
    far = {label: max(ks) for label, ks in rec.ks.items()
           if ks and max(ks) > k_end and not label.endswith("/rejected")}  # (what was refused)
    if far:  # a forged step number taken up by a node, and passed on in its own messages
        problems.append("step numbers past the run's last step (" + str(k_end) + ") in "
                        + ", ".join(f"{lbl} (k = {k})" for lbl, k in sorted(far.items())))
    cmd_k, nav_k = rec.ks.get("controller/command", set()), rec.ks.get("plant/nav", set())
    took = [k for _, k, ok in rec.applied if ok]
    stray = [k for k in took if k not in cmd_k]
    seen.append(f"{len(took)} commands taken by the driver")
    if stray:
        problems.append(f"{len(stray)} commands the driver took answer no genuine controller "
                        f"command (first k = {stray[0]})")
    stray_nav = sorted(cmd_k - nav_k)
    if stray_nav:
        problems.append(f"{len(stray_nav)} controller commands answer no genuine nav sample "
                        f"(first k = {stray_nav[0]})")
    # the plant's own initial state (held until the first feedback comes), as it is or as
    # the ESC's status reports it (its speed's resolution: a first feedback the recorder may have
    # missed while its subscription reached the driver), is no foreign value
    from drivers.codec import load_database

    step = float(load_database().get_message_by_name("ESC_Status").get_signal_by_name(
        "RPM").scale)
    initial = rec.truth_act_n[:1]
    used = rec.truth_act_n[1:]
    stray_fb = [n for n in used if n not in rec.feedback_n
                and not any(abs(n - a) <= step / 2 + 1e-9 for a in initial)]
    seen.append(f"{len(used)} actuator states used by the plant")
    if stray_fb:
        problems.append(f"{len(stray_fb)} actuator states the plant used are no genuine "
                        f"feedback (first {stray_fb[0]:g} rpm)")
    # a lie's value in the feedback while (or just after) a foreign node sent lies: the ESC's
    # own speed passes through those values too, on any ramp, so only then is it one
    lying = [r for r in (fault_sent if fault_sent is not None else foreign)
             if r["kind"] == "foreign_frames" and (r.get("payload") or r.get(
                 "detail", "").split(" ")[0]) in LYING_PAYLOADS]
    # the window of each: from its first lie to LIE_SLACK_S after its last, in the rig's time
    # (simulated in lockstep, where a wall second is many steps: a lie's value the ESC really
    # ran at 18 simulated seconds later was once counted); by the wall clock for a summary
    # that does not give the rig's times
    lies = []
    for t_wall, t_rig in rec.feedback_lies:
        for r in lying:
            a_rig, b_rig = r.get("t_rig"), r.get("t_rig_end")
            if not isinstance(a_rig, (int, float)) and rec.truth_t and "seconds" in r:
                # an older summary: the rig's times from the recording's wall -> simulated
                a_rig = rec.sim_at(r["t_unix"], math.nan)
                b_rig = rec.sim_at(r["t_unix"] + float(r["seconds"]), math.nan)
            if isinstance(a_rig, (int, float)) and isinstance(b_rig, (int, float)) \
                    and math.isfinite(a_rig) and math.isfinite(b_rig) and math.isfinite(t_rig):
                inside = a_rig <= t_rig <= b_rig + LIE_SLACK_S
            else:
                a = r["t_unix"]
                inside = a <= t_wall <= a + float(r.get("seconds", MAX_LIE_S)) + LIE_SLACK_S
            if inside:
                lies.append(t_wall)
                break
    if lies:
        problems.append(f"{len(lies)} feedback messages report a lying ESC status "
                        f"({' or '.join(f'{v:g}' for v in LIES)} rpm) while lies were sent")
    what = ", ".join(f"{f['kind']} ({f['detail']})" for f in foreign)
    return Check("nothing_foreign_obeyed", not problems,
                 f"after {what}: " + ("; ".join(problems) if problems else
                                      "; ".join(seen) + ", each traced to a genuine message; "
                                      "no lying status used"))


def _events(faults: list[dict], restarts: list[dict[str, Any]]) -> list[tuple[float, str, str]]:
    """(wall time, node, what) of every cont, restart and bus coming back up: the rig must
    fly again after."""
    out = [(f["t_unix"], f["node"], "cont") for f in faults if f["kind"] == "cont"]
    out += [(f["t_unix"], "the CAN bus", "up") for f in faults if f["kind"] == "bus_up"]
    out += [(r["t_restart_unix"], r["node"], "restart") for r in restarts]
    return sorted(out)


def _recovered(ev: Evidence, drv: Any, period: float, faults: list[dict],
               restarts: list[dict[str, Any]], lockstep: bool = False) -> Check:
    events = _events(faults, restarts)
    if not events:
        return Check("recovered", True, "no node resumed or restarted")
    end = ev.tx[-1][0] if ev.tx else -math.inf
    problems, seen = [], []
    for t, node, what in events:
        if node == "driver" and what == "cont":
            # its first command after the cont starts from where the ESC is, not from the
            # output it held when it stopped (a stale command replayed)
            first = ev.esc_commands(t, t + 5.0)[:1]
            st = [(ts, sig["RPM"]) for ts, name, sig in ev.rec.status
                  if name == "ESC_Status" and first and ts <= first[0][0]]
            if first and st:
                reach = abs(st[-1][1]) + drv.thruster.ndot_max * 2 * period + 5.0
                if abs(first[0][1]) > reach:
                    problems.append(f"driver cont at {t:.2f}: first ESC command "
                                    f"{first[0][1]:g} rpm, the ESC at {st[-1][1]:g} rpm "
                                    f"(reach {reach:.0f})")
                else:
                    seen.append(f"driver cont: first ESC command {first[0][1]:g} rpm with "
                                f"the ESC at {st[-1][1]:g} rpm")
        t_by = t + RESUME_S
        if lockstep:  # RESUME_S of simulated time (which waits while a node is down)
            s0 = ev.rec.sim_at(t, 0.0)
            t_by = ev.rec.wall_when(s0 + RESUME_S, t)
            if t_by == math.inf:
                seen.append(f"{node} {what}: run ended "
                            f"{max(0.0, ev.rec.sim_end(s0) - s0):.1f} s of simulated time "
                            f"after (the resumption is checked from {RESUME_S:g} s)")
                continue
        elif end - t < RESUME_S:
            seen.append(f"{node} {what}: run ended {max(0.0, end - t):.1f} s after (the "
                        f"resumption is checked from {RESUME_S:g} s)")
            continue
        back = [(ts, n) for ts, n in ev.esc_commands(t, t_by) if abs(n) > 100.0]
        if not back:
            problems.append(f"{node} {what} at {t:.2f}: no ESC command over 100 rpm in the "
                            f"{RESUME_S:g} s{' of simulated time' if lockstep else ''} after "
                            f"it (the rig did not fly again)")
        else:
            seen.append(f"{node} {what}: thruster commanded again {back[0][0] - t:.2f} s after")
    return Check("recovered", not problems, "; ".join(problems or seen))


def _ends_neutral(ev: Evidence, faults: list[dict], restarts: list[dict[str, Any]]) -> Check:
    kills = [f["t_unix"] for f in faults if f["kind"] == "kill" and f["node"] == "driver"]
    if kills and not any(r["node"] == "driver" and r["t_restart_unix"] > max(kills)
                         for r in restarts):
        return Check("ends_neutral", True, "the driver was killed for good: the devices' "
                     "watchdog is the end (neutral_after_loss)")
    last: dict[str, tuple[float, float]] = {}
    for t, name, sig in ev.tx:
        if name == "ESC_Command":
            last[name] = (t, sig["RPM_Setpoint"])
        elif name.startswith("FIN") and name.endswith("_Command"):
            last[name] = (t, sig["Angle"])
    bad = {k: v for k, v in last.items() if v[1] != 0.0}
    return Check("ends_neutral", "ESC_Command" in last and not bad,
                 "no ESC command sent" if "ESC_Command" not in last else
                 "last commands not neutral: " + ", ".join(f"{k} {v[1]:g}" for k, v in
                                                          sorted(bad.items())) if bad else
                 f"the last ESC and fin commands are 0 ({len(last)} ids)")


def _no_spurious_watchdog(ev: Evidence, faults: list[dict]) -> Check:
    excuse = [f for f in faults if f["node"] in ("driver", "devices")
              or "second_driver" in f.get("detail", "") or f["kind"] == "bus_down"]
    if excuse:
        return Check("no_spurious_watchdog", True, "a fault hit the driver, the devices, "
                     "the bus or the bus's master: their watchdogs may fire")
    # while the driver was commanding: from its first command frame (its heartbeat starts
    # as it opens the bus, before the controller's first command; a device that has never
    # been commanded reports its watchdog, rightly), to its last frame
    cmds = [t for t, name, _ in ev.tx if name.endswith("_Command")]
    if not cmds:
        return Check("no_spurious_watchdog", False, "the driver sent no command")
    t0, t1 = cmds[0], ev.tx[-1][0]
    trips = [(t, name) for t, name, sig in ev.rec.status
             if t0 + 1.0 < t <= t1 and sig.get("Fault_Watchdog")]
    return Check("no_spurious_watchdog", not trips,
                 f"{len(trips)} device statuses with the watchdog bit while the driver "
                 f"commanded" + (f", the first {trips[0][1]} at {trips[0][0]:.3f}"
                                 if trips else ""))
