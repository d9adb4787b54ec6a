"""In-process scenario runner (``hil sim``): sensors -> controller -> actuators -> plant.

Deterministic: the same scenario and seed give the same numbers. The controller runs at its
period L; the plant integrates with classical RK4 at ``run.plant_rate`` with the actuator
dynamics solved exactly inside each step (plant/actuators.py).

Two command paths (``run.command_path``):

- ``direct`` (default): the controller's command drives the actuator dynamics at once.
- ``driver``: the command goes through the CAN driver's pure core and the emulated devices,
  the same objects and settings as the rig's driver and devices nodes
  (:class:`drivers.driver.ActuatorDriver` built by
  :func:`hil.scenario.actuation.driver_config`, with
  ``rig.driver`` and ``rig.jitter``; :class:`drivers.devices.DeviceBank` built by
  :func:`hil.scenario.actuation.device_config`, with ``rig.devices``; both speaking
  ``rig.driver.protocol``, by :func:`hil.scenario.actuation.protocol_profile`), frames passed
  in memory:
  command -> ``poll`` -> frames -> ``DeviceBank.on_frame`` at their release time; each step
  the devices' status frames go back to ``ActuatorDriver.on_frame``, and the controller's
  anti-windup gets what the driver put on the wire, as in the rig. Time is simulated: a
  plant RK4 step is split at every driver deadline inside it (a jitter release, a watchdog
  neutral frame), so each frame acts from its exact release time, and the plant sees the
  devices' physical outputs (``DeviceBank.actuators``), solved exactly between events.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from controller.reference import Desired
from controller.tde import Command, Diagnostics, initial_memory, step
from controller.timing import ReferenceClock
from drivers.devices import DeviceBank
from drivers.driver import ActuatorDriver
from drivers.jitter import JitterConfig
from hil.results.metrics import summarize
from hil.scenario.faults import sensor_outages
from hil.scenario.initial import initial_state, trimmed_surge
from hil.scenario.loader import Scenario
from plant.actuators import Actuators, actuators_at
from plant.dynamics import STATE_NAMES, make_derivatives, rk4_step
from plant.sensors import Measurement, Sensors

DIVERGED_ERROR = 50.0  # m: a run whose tracking error exceeds this is stopped as diverged


_MEAS = tuple(f"meas_{k}" for k in Measurement._fields[1:])


_DES = tuple(f"ref_{k}" for k in Desired._fields)  # ref_t: the reference's own time


_CMD = tuple(f"cmd_{k}" for k in Command._fields)


_ACT = tuple(f"act_{k}" for k in Actuators._fields)


COLUMNS = ("t",) + STATE_NAMES + _MEAS + _DES + _CMD + tuple(Diagnostics._fields) + _ACT


# driver path only: what the driver put on the wire for this step's command (rpm, rad), whether
# it accepted it, and its state (drivers.codec.DriverState value) after the step's poll
DRIVER_COLUMNS = ("wire_n", "wire_delta_s", "wire_delta_r", "drv_accepted", "drv_state")


_SPLIT_EPS = 1e-9  # s: a driver deadline this close to a step boundary is handled on it


@dataclass
class SimResult:
    scenario: Scenario
    columns: dict[str, np.ndarray]
    summary: dict[str, Any]
    wall_time: float  # s, the loop only


def _schedule_faults(bank: Any, cfg: Any, t: float, now: dict[str, Any]) -> None:
    """A scheduled change of device fault modes (rig.devices.faults.*): set what differs
    from ``now`` (device -> FaultSpec in force, updated)."""
    from drivers.devices import DEVICES, FaultSpec

    for dev in DEVICES:
        want = cfg.faults.get(dev) or FaultSpec()
        if now.get(dev, bank.config.faults.get(dev) or FaultSpec()) != want:
            bank.set_fault(dev, want.mode, t=t, **want.params())
            now[dev] = want


def _divergence(ref: Desired, s: tuple[float, ...], t: float) -> str:
    """Why the run stops as diverged at ``t`` ("" while the tracking error is below
    DIVERGED_ERROR; a NaN position diverges too)."""
    ex, ey, ez = ref.x - s[0], ref.y - s[1], ref.z - s[2]
    if ex * ex + ey * ey + ez * ez < DIVERGED_ERROR ** 2:
        return ""
    return f"tracking error above {DIVERGED_ERROR} m at t = {t:.1f} s"


def _start(scn: Scenario) -> tuple:
    """What both command paths start from: controller params, period, sample count, the
    reference at every sample, the dynamics, the sensors, the trimmed initial state and
    actuators, and the controller's initial memory."""
    cp = scn.controller
    L = cp.period
    K = int(math.floor(scn.duration / L + 1e-9)) + 1  # samples t = 0, L, ..., duration
    darr = scn.reference.desired_array(np.arange(K) * L)
    refs = [Desired(*row) for row in zip(*(darr[k].tolist() for k in Desired._fields))]
    s, act = initial_state(scn, refs[0])
    cp = replace(cp, surge=trimmed_surge(scn, s, act))
    mem = initial_memory(cp, n0=act.n, delta_s0=act.delta_s, delta_r0=act.delta_r)
    sensors = Sensors(scn.sensors, scn.seed, L, sensor_outages(scn.faults))
    return (cp, L, K, refs, make_derivatives(scn.vehicle), sensors, s, act, mem)


def _reference_clock(scn: Scenario) -> tuple[Any, ReferenceClock, bool, float]:
    """The path, its clock (controller.timing), whether it is ``fixed`` (the reference of
    every step is then the precomputed one at t), and the last along-track error (none yet)."""
    return scn.reference, ReferenceClock(scn.timing), scn.timing.law == "fixed", math.nan


def run(scn: Scenario) -> SimResult:
    """Fly ``scn`` on its ``command_path``; see the module docstring."""
    if scn.command_path == "driver":
        return _run_driver(scn)
    cp, L, K, refs, f, sensors, s, act, mem = _start(scn)
    ap = scn.actuators
    sub = scn.substeps
    h = L / sub
    cur = scn.current
    rows = []
    schedule = list(scn.schedule)
    diverged = False
    reason = ""
    path, clock, fixed, ex = _reference_clock(scn)
    t0 = time.perf_counter()
    for k in range(K):
        t = k * L
        while schedule and schedule[0][0] <= t + 1e-9:  # applied between two steps
            cp, cur = replace(schedule[0][1].controller, surge=cp.surge), schedule[0][1].current
            sensors.cfg = schedule[0][1].sensors
            schedule.pop(0)
        ref = refs[k] if fixed else path.desired(clock.at(t, ex))
        meas = sensors.measure(t, s, cur)
        cmd, diag, mem = step(meas, ref, cp, mem)
        ex = diag.ex
        rows.append((t, *s, *meas[1:], *ref, *cmd, *diag, *act))
        reason = _divergence(ref, s, t)
        if reason:
            diverged = True
            break
        if k == K - 1:
            break
        a0 = act
        for _ in range(sub):
            am = actuators_at(a0, cmd, ap, 0.5 * h)
            a1 = actuators_at(a0, cmd, ap, h)
            s = rk4_step(f, s, a0, am, a1, cur, h)
            a0 = a1
        act = a0
        if not math.isfinite(s[0] + s[1] + s[2] + s[6]):
            diverged, reason = True, f"plant state not finite after t = {t:.1f} s"
            break
    wall = time.perf_counter() - t0
    return _result(scn, rows, COLUMNS, diverged, reason, sensors, wall)


def _result(scn: Scenario, rows: list, names: tuple[str, ...], diverged: bool, reason: str,
            sensors: Sensors, wall: float, extra: dict[str, Any] | None = None) -> SimResult:
    arr = np.array(rows, dtype=float)
    cols = {name: arr[:, i] for i, name in enumerate(names)}
    summary = summarize(scn, cols, diverged=diverged, reason=reason,
                        sensor_events={"dvl_dropouts": sensors.dvl_dropouts,
                                       "dvl_glitches": sensors.dvl_glitches})
    summary["command_path"] = scn.command_path
    if scn.faults:  # hil sim takes sensor faults only (the loader refuses the others)
        summary["faults"] = [{"t": f.t, "kind": f.kind, "node": "", "detail": f.describe()}
                             for f in scn.faults]
    summary["param_changes"] = scheduled_changes(scn, float(cols["t"][-1]) if len(rows) else 0.0)
    if extra:
        summary.update(extra)
    summary["timing"] = {"wall_time_s": wall,
                         "real_time_factor": (cols["t"][-1] / wall) if wall > 0 else None}
    return SimResult(scn, cols, summary, wall)


def scheduled_changes(scn: Scenario, t_end: float) -> list[dict[str, Any]]:
    """The scenario's ``[[schedule]]`` as the rig's parameter events would report them (per
    node: the step k and time it acts from, old -> new), for the summary and the report's
    marks; changes after ``t_end`` (the run ended first) are left out."""
    from hil.params.declarations import scenario_changes
    from hil.scenario.loader import _node_table

    L = scn.controller.period
    out: list[dict[str, Any]] = []
    prev = scn
    versions: dict[str, int] = {}
    for (t, flat), (_, nxt) in zip(scn.schedule_sets, scn.schedule):
        k = int(math.ceil(t / L - 1e-9))
        if k * L > t_end + 1e-9:
            break
        per_node, _ = scenario_changes(flat)
        for node, changes in per_node.items():
            versions[node] = versions.get(node, 0) + 1
            old = _node_table(node, prev).get(list(changes))
            out.append({"t": k * L, "k": k, "node": node, "who": "schedule",
                        "source": "schedule", "outcome": "accepted",
                        "version": versions[node], "old": old, "new": dict(changes),
                        "refused": {}})
        prev = nxt
    return out


def _run_driver(scn: Scenario) -> SimResult:
    """The ``driver`` command path (module docstring): the rig's driver and devices cores in
    simulated time, the plant integrated piecewise between their events."""
    from hil.scenario.actuation import device_config, driver_config, protocol_profile

    cp, L, K, refs, f, sensors, s, act0, mem = _start(scn)
    sub = scn.substeps
    h = L / sub
    cur = scn.current
    dcfg, jit = driver_config(scn)
    drv = ActuatorDriver(dcfg, jitter=jit, initial=tuple(act0), protocol=protocol_profile(scn))
    bank = DeviceBank(device_config(scn), seed=scn.seed, t0=0.0, initial=act0,
                      protocol=protocol_profile(scn))
    deliver = bank.on_frame
    to_driver = drv.on_frame
    bank_at = bank.actuators

    def poll(t: float) -> None:
        for fr in drv.poll(t):
            deliver(t, fr.arbitration_id, fr.data, fr.is_extended_id)

    def integrate(s: tuple[float, ...], a: float, b: float) -> tuple[float, ...]:
        s = rk4_step(f, s, bank_at(a), bank_at(0.5 * (a + b)), bank_at(b), cur, b - a)
        bank.advance(b)
        return s

    rows = []
    schedule = list(scn.schedule)
    faults_now: dict[str, Any] = {}
    diverged = False
    reason = ""
    applied: Command | None = None
    path, clock, fixed, ex = _reference_clock(scn)
    t0 = time.perf_counter()
    for k in range(K):
        t = k * L
        while schedule and schedule[0][0] <= t + 1e-9:
            nxt = schedule[0][1]
            cp, cur = replace(nxt.controller, surge=cp.surge), nxt.current
            sensors.cfg = nxt.sensors
            new_cfg, new_jit = driver_config(nxt)
            drv.set_limits(thruster=new_cfg.thruster, fins=new_cfg.fins)
            if (new_jit or JitterConfig()) != drv.jitter:
                drv.set_jitter(new_jit)
            _schedule_faults(bank, device_config(nxt), t, faults_now)
            schedule.pop(0)
        # the devices' status frames of the step that ended at t (the rig's lockstep order)
        for fr in bank.poll_frames(t):
            to_driver(t, fr.arbitration_id, fr.data, fr.is_extended_id)
        ref = refs[k] if fixed else path.desired(clock.at(t, ex))
        meas = sensors.measure(t, s, cur)
        cmd, diag, mem = step(meas, ref, cp, mem, applied)
        ex = diag.ex
        res = drv.command(t, cmd.n, cmd.delta_s, cmd.delta_r, seq=k)
        applied = Command(res.n, res.delta_s, res.delta_r) if res.accepted else None
        poll(t)
        rows.append((t, *s, *meas[1:], *ref, *cmd, *diag, *bank_at(t),
                     res.n, res.delta_s, res.delta_r, float(res.accepted), float(drv.state)))
        reason = _divergence(ref, s, t)
        if reason:
            diverged = True
            break
        if k == K - 1:
            break
        for j in range(sub):
            a = t + j * h
            b = (k + 1) * L if j == sub - 1 else t + (j + 1) * h
            d = drv.next_deadline()
            while d < b - _SPLIT_EPS:  # a frame release (or neutral frame) inside the step
                if d > a + _SPLIT_EPS:
                    s = integrate(s, a, d)
                    a = d
                poll(a)
                d = drv.next_deadline()
            s = integrate(s, a, b)
        if not math.isfinite(s[0] + s[1] + s[2] + s[6]):
            diverged, reason = True, f"plant state not finite after t = {t:.1f} s"
            break
    wall = time.perf_counter() - t0
    extra = {"driver": {"state": drv.state_name, "counters": dict(drv.counters),
                        "jitter": drv.jitter_stats.as_dict()},
             "devices": {"counters": dict(bank.counters)}}
    return _result(scn, rows, COLUMNS + DRIVER_COLUMNS, diverged, reason, sensors, wall, extra)
