"""A run's verdict: its scenario's ``[expect]`` and the shared invariants, checked from what the
rig left on disk — the driver's CAN capture (``can.log``: what it put on the bus), the
launcher's recording (``run.mcap``: every topic and every frame on the bus, foreign ones too)
and the summary's metrics — not from the nodes' own counters of their good behaviour.

Invariants (every run, unless ``[expect] skip`` names one; hil.scenario.faults.INVARIANTS):

- ``frames_within_limits``: every command frame the driver sent is within the limits: |n| <=
  n_max (n >= 0 when ``sign = "forbid"``), |fin| <= delta_max, one wire step of slack;
- ``recording_readable``: ``run.mcap`` opens with the indexed reader and holds every step
  the summary counts;
- ``failures_named``: the nodes named failed are exactly ``[expect] failed_nodes``, and a node
  hit by a kill or stop fault is named at or after the fault (or restarted after it, under
  ``[rig.restart]``);
- ``neutral_after_loss``: after a kill or stop of the controller or the plant, the driver's
  commands are neutral (0 rev/min, fins 0) within its watchdog plus its neutral ramp (+1 s);
  after one of the driver, every device reports its watchdog (it went to its safe output:
  0 rev/min, fin 0) within the devices' watchdog time (+1 s);
- ``esc_within_hardware``: no ESC status on the bus shows a speed the ESC is not built for
  (reverse on a forward-only ESC, past its ceiling), whoever commanded it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from hil.scenario.faults import INVARIANTS

__all__ = ["Check", "evaluate"]

SLACK_S = 1.0  # s on top of the stated failsafe bounds (a loaded host's scheduling)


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
    checks = {
        "frames_within_limits": lambda: _frames_within_limits(d, drv),
        "recording_readable": lambda: _recording_readable(d, summary),
        "failures_named": lambda: _failures_named(exp, summary, faults),
        "neutral_after_loss": lambda: _neutral_after_loss(d, drv, dev, faults,
                                                          summary.get("restarts", [])),
        "esc_within_hardware": lambda: _esc_within_hardware(d, dev),
    }
    for name in INVARIANTS:
        if name in exp.skip or name not in checks:
            continue
        try:
            out.append(checks[name]())
        except Exception as e:  # a check that cannot read its evidence fails, saying why
            out.append(Check(name, False, f"could not be checked: {type(e).__name__}: {e}"))
    return out


def _frames_within_limits(d: Path, drv: Any) -> Check:
    from hil.transport.can.capture import read_capture

    thr, fins = drv.thruster, drv.fins
    n_tol, f_tol = 0.1, math.radians(0.01)  # one wire step (0.1 rpm, 0.01 deg)
    worst, n = None, 0
    for f, name, sig in _dbc(x for x in read_capture(d / "can.log") if not x.is_rx):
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
            worst = f"{what} at {f.t:.3f}"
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
        truth = sum(1 for _, ch, _ in reader.iter_messages() if ch.topic.endswith("plant/truth"))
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


def _neutral_after_loss(d: Path, drv: Any, dev: Any, faults: list[dict],
                        restarts: list[dict[str, Any]]) -> Check:
    from hil.rig.recorder import read_mcap
    from hil.transport.can.capture import read_capture

    losses = [f for f in faults if f["kind"] in ("kill", "stop")]
    if not losses:
        return Check("neutral_after_loss", True, "no node was lost")
    first = min(losses, key=lambda f: f["t_unix"])
    back = [r["t_restart_unix"] for r in restarts
            if r["node"] == first["node"] and r["t_restart_unix"] >= first["t_unix"]]
    if first["node"] in ("controller", "plant"):
        bound = drv.watchdog_timeout + drv.neutral_time + SLACK_S
        if back and back[0] - first["t_unix"] < bound:
            return _ramping_down(d, drv, first, back[0])
        fins = [None] * 4
        for f, name, sig in _dbc(x for x in read_capture(d / "can.log") if not x.is_rx):
            if f.t < first["t_unix"]:
                continue
            if name.startswith("FIN") and name.endswith("_Command"):
                fins[int(name[3]) - 1] = sig["Angle"]
            elif name == "ESC_Command" and sig["RPM_Setpoint"] == 0.0 and fins == [0.0] * 4:
                took = f.t - first["t_unix"]
                return Check("neutral_after_loss", took <= bound,
                             f"{first['node']} lost at {first['t']:.1f} s: neutral on the bus "
                             f"{took:.2f} s later (bound {bound:.2f} s)")
        return Check("neutral_after_loss", False, f"{first['node']} lost at "
                     f"{first['t']:.1f} s: the driver's commands never reached neutral")
    if first["node"] == "driver":
        bound = dev.watchdog_timeout + SLACK_S  # each device's watchdog: to its safe output
        safe: dict[str, float] = {}
        for topic, t_ns, m in read_mcap(d / "run.mcap"):
            name = m.get("name") if topic == "/can" else None
            if name in ("ESC_Status", "FIN1_Status", "FIN2_Status", "FIN3_Status",
                        "FIN4_Status") and t_ns / 1e9 >= first["t_unix"] and \
                    m["signals"].get("Fault_Watchdog") and name not in safe:
                safe[name] = t_ns / 1e9 - first["t_unix"]
        took = max(safe.values()) if len(safe) == 5 else math.inf
        return Check("neutral_after_loss", took <= bound,
                     f"driver lost at {first['t']:.1f} s: " + (
                         f"every device on its safe output (watchdog bit) {took:.2f} s later "
                         f"(bound {bound:.2f} s)" if len(safe) == 5 else
                         f"devices on their safe output: {sorted(safe) or 'none'} of 5"))
    return Check("neutral_after_loss", True, f"{first['node']} lost: no bound stated for it")


def _ramping_down(d: Path, drv: Any, lost: dict[str, Any], t_back: float) -> Check:
    """A node restarted before neutral could be reached: between the driver's watchdog and
    the restart, its ESC commands must only go down (the ramp to neutral under way)."""
    from hil.rig.recorder import read_mcap
    from hil.transport.can.capture import read_capture

    t0 = lost["t_unix"] + drv.watchdog_timeout + drv.neutral_period + 0.1
    # until the driver took the new process's first command (its driver/applied answer)
    t_end = min((t_ns / 1e9 for topic, t_ns, m in read_mcap(d / "run.mcap")
                 if topic.endswith("driver/applied") and t_ns / 1e9 > t_back
                 and m.get("accepted")), default=t_back) - 0.05
    rpm = [sig["RPM_Setpoint"] for f, name, sig in _dbc(
        x for x in read_capture(d / "can.log") if not x.is_rx)
        if name == "ESC_Command" and t0 <= f.t < t_end]
    up = [b for a, b in zip(rpm, rpm[1:]) if abs(b) > abs(a) + 0.1]
    return Check("neutral_after_loss", bool(rpm) and not up,
                 f"{lost['node']} lost at {lost['t']:.1f} s and restarted "
                 f"{t_back - lost['t_unix']:.2f} s later: {len(rpm)} ESC commands between "
                 f"the watchdog and its first command, " + (
                     f"{len(up)} of them up (the ramp to neutral was not under way)" if up else
                     f"every one toward 0 ({rpm[0]:g} -> {rpm[-1]:g} rpm)" if rpm else
                     "none"))


def _esc_within_hardware(d: Path, dev: Any) -> Check:
    from hil.rig.recorder import read_mcap

    lo = 0.0 if not dev.esc_reverse else -dev.esc_n_max
    hi = dev.esc_n_max
    n, worst = 0, None
    for _, t_ns, m in read_mcap(d / "run.mcap"):
        if m.get("name") != "ESC_Status" or not isinstance(m.get("signals"), dict):
            continue
        rpm = m["signals"].get("RPM")
        if rpm is None:
            continue
        n += 1
        if (rpm < lo - 1.0 or rpm > hi + 1.0) and worst is None:
            worst = f"{rpm:g} rpm at {t_ns / 1e9:.3f}"
    return Check("esc_within_hardware", worst is None and n > 0,
                 f"{n} ESC statuses recorded; " + (f"first outside [{lo:g}, {hi:g}] rpm: {worst}"
                                                   if worst else
                                                   f"all within [{lo:g}, {hi:g}] rpm"))
