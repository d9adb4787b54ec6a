"""Scenario files: one TOML names vehicle, reference, controller, limits, sensors, current,
duration, seed and output. Loaded once, validated into frozen objects, with a stated precedence:

    built-in defaults  <  scenario file  <  --set key=value overrides (dotted keys)

Unknown sections or keys are errors (a typo must not silently run the defaults).
"""

from __future__ import annotations

import copy
import math
from dataclasses import MISSING, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from controller.gains import Gains, GainsError, UnstableGains
from controller.tde import INERTIA_FRACTIONS, ControllerConfigError, ControllerParams, SurgeModel
from controller.timing import ReferenceTiming
from drivers.limits import FinLimits, LimitConfigError, ThrusterLimits
from hil.params.declarations import ParamError, scenario_default
from hil.scenario.files import (  # noqa: F401  (the loader's public names, re-exported)
    ScenarioError,
    builtin_scenarios,
    merge_overrides,
    parse_overrides,
    read_scenario,
    read_toml,
    resolve_path,
)
from hil.scenario.rig import RigConfig, RigConfigError
from plant.actuators import ActuatorParams, ActuatorParamsError
from plant.sensors import SensorConfig, SensorConfigError
from plant.vehicle import Vehicle, VehicleError, load_vehicle

__all__ = ["Scenario", "ScenarioError", "load_scenario", "builtin_scenarios", "resolve_path",
           "parse_overrides", "DEFAULTS", "COMMAND_PATHS", "check_scheduler",
           "SCHEDULER_SCHEMES"]


COMMAND_PATHS = ("direct", "driver")
# Dask's comm schemes (distributed.comm): a scheduler address is SCHEME://HOST:PORT
SCHEDULER_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx", "inproc")


def check_scheduler(address: Any, where: str = "sweep.scheduler") -> str:
    """A Dask scheduler address (``tcp://HOST:PORT``), or "" for none; raises ScenarioError."""
    if not isinstance(address, str):
        raise ScenarioError(f"{where} must be a string (\"tcp://HOST:PORT\" or \"\"), got "
                            f"{address!r}")
    if address == "":
        return address
    scheme, sep, rest = address.partition("://")
    if not sep or scheme not in SCHEDULER_SCHEMES or not rest:
        raise ScenarioError(f"{where} must be SCHEME://HOST:PORT with SCHEME one of "
                            f"{', '.join(SCHEDULER_SCHEMES)}, got {address!r}")
    return address



_TIMING = ReferenceTiming()


def _defaults() -> dict[str, Any]:
    """The built-in scenario: every value that is also a live parameter comes from its
    declaration (which takes it from the dataclass it ends up in), the others from their
    dataclass (``ControllerParams``, ``RigConfig``); only scenario-only keys are written here."""
    d = scenario_default
    cp = ControllerParams()
    rig = {f.name: (f.default_factory() if f.default is MISSING  # type: ignore[misc]
                    else f.default) for f in fields(RigConfig)}
    return {
        "run": {"name": "run", "duration": 0.0, "seed": d("run.seed"), "output": "runs",
                "plant_rate": d("run.plant_rate"),
                # hil sim: "direct" (controller -> actuator dynamics) or "driver" (through the
                # CAN driver's pure core and the emulated devices, rig.driver/jitter/devices)
                "command_path": "direct",
                # hil test: run the file with "sim" (hil sim) or "launch" (the rig; faults
                # need it)
                "mode": "sim"},
        "vehicle": {"name": "remus100"},
        # the path (controller.reference) and its clock (controller.timing)
        "reference": {"type": "figure8", "timing": _TIMING.law,
                      "wait_error": _TIMING.wait_error, "wait_span": _TIMING.wait_span},
        "controller": {
            **{k: d(f"controller.{k}") for k in ("attitude", "period", "window", "beta_u",
                                                  "beta_q", "beta_r", "anti_windup",
                                                  "hold_steps", "dvl_outage_s", "dvl_gate",
                                                  "dvl_reject_max", "max_intercept_deg",
                                                  "max_intercept_pitch_deg",
                                                  "min_water_speed")},
            # inertial gains as fractions of the vehicle's true inertia in command units at
            # the reference speed (docs/controller.md); an absolute m_u/m_q/m_r overrides
            **{f"m_{ax}_frac": frac for ax, frac in INERTIA_FRACTIONS.items()},
            **{f"m_{ax}": d(f"controller.m_{ax}") for ax in INERTIA_FRACTIONS},
            "k_delta_s": cp.k_delta_s, "k_delta_r": cp.k_delta_r,
            "gains": {},
        },
        "limits": {k: d(f"limits.{k}") for k in ("n_max", "ndot_max", "sign", "reverse_dwell",
                                                 "fin_max_deg", "fin_rate_deg")},
        "actuators": {"thruster_tau": None, "fin_tau": None, "fin_rate_deg": None,
                      "thruster_rate": math.inf},
        "current": {k: d(f"current.{k}") for k in ("speed", "direction_deg", "vertical")},
        "sensors": {},
        "initial": {"offset": [0.0, 0.0, 0.0]},
        # scheduled changes: [[schedule]] t = 60.0, set = { "controller.gains.K_y" = 0.3 }
        "schedule": [],
        # a fault campaign and what it expects (hil/scenario/faults.py): [[fault]], [expect]
        "fault": [],
        "expect": {},
        # the multi-process rig (hil launch / hil node); see hil/scenario/rig.py RigConfig
        "rig": rig,
        # hil sweep: "" runs on a pool of this machine's cores, "tcp://HOST:PORT" on the Dask
        # cluster of that scheduler (hil/sim/cluster.py)
        "sweep": {"scheduler": ""},
    }


DEFAULTS: dict[str, dict[str, Any]] = _defaults()


# under reference.timing = "wait", the surge law's floor on the speed through the water as a
# share of the path's speed (docs/controller.md, "Reference timing": 0.92 x 1.3 = 1.2 m/s
# gave the lowest error of 1.1-1.4 m/s in the 0.1 m/s current toward 135 deg)
WAIT_WATER_SPEED = 0.92


def _surge_model(veh: Vehicle) -> SurgeModel:
    """The vehicle's surge equation, which the controller dead-reckons with when its DVL is
    lost: m11 = m - X_udot, thrust and axial drag as in the vehicle file."""
    return SurgeModel(m11=veh.mass - veh.added["X_udot"], T_nn=veh.prop["T_nn"],
                      T_nu=veh.prop["T_nu"], X_uu=veh.hydro["X_uu"])


_FREE = {("controller", "gains"), ("sensors",), ("reference",), ("expect",), ("rig", "zenoh"),
         ("rig", "can"), ("rig", "restart"),
         ("rig", "driver"), ("rig", "jitter"), ("rig", "devices")}  # validated downstream


@dataclass(frozen=True)
class Scenario:
    name: str
    source: str  # file it came from ("" for a dict)
    raw: dict[str, Any]  # the merged, resolved configuration (written to the run directory)
    vehicle: Vehicle
    reference: Any  # controller.reference path object
    controller: ControllerParams
    actuators: ActuatorParams
    sensors: SensorConfig
    current: tuple[float, float, float]  # m/s NED
    duration: float
    seed: int
    output: str
    plant_rate: float
    initial_offset: tuple[float, float, float]
    inertia_true: dict[str, float] = field(default_factory=dict)
    # (t, Scenario in force from t on), sorted by t
    schedule: tuple[tuple[float, "Scenario"], ...] = ()
    # the same changes as flat scenario keys, for the rig's parameter tables
    schedule_sets: tuple[tuple[float, dict[str, Any]], ...] = ()
    rig: Any = None  # hil.scenario.rig.RigConfig
    command_path: str = "direct"  # hil sim: COMMAND_PATHS
    mode: str = "sim"  # hil test: "sim" or "launch"
    faults: tuple[Any, ...] = ()  # hil.scenario.faults.FaultSpec, sorted by t
    expect: Any = None  # hil.scenario.faults.Expectations
    timing: ReferenceTiming = field(default_factory=ReferenceTiming)  # [reference] timing
    sweep_scheduler: str = ""  # [sweep] scheduler: hil sweep's Dask scheduler ("" = none)

    @property
    def substeps(self) -> int:
        return int(round(self.plant_rate * self.controller.period))


def _merge(base: dict[str, Any], over: dict[str, Any], path: tuple[str, ...] = ()
           ) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in over.items():
        here = path + (k,)
        free = any(here[: len(f)] == f for f in _FREE) and len(here) > 1
        if k not in out and not free:
            where = ".".join(here)
            known = ", ".join(sorted(out)) if out else "none"
            raise ScenarioError(f"unknown scenario key {where!r} (known here: {known})")
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v, here)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _num(d: dict[str, Any], key: str, where: str, positive: bool = False) -> float:
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ScenarioError(f"{where}.{key} must be a finite number, got {v!r}")
    if positive and v <= 0:
        raise ScenarioError(f"{where}.{key} must be > 0, got {v!r}")
    return float(v)


def load_scenario(name_or_path: str | Path | dict[str, Any],
                  overrides: dict[str, Any] | None = None) -> Scenario:
    """Load, merge and validate a scenario (file path, built-in name, or a dict)."""
    if isinstance(name_or_path, dict):
        data, source = name_or_path, ""
    else:
        data, source = read_scenario(name_or_path)
    cfg = _merge(DEFAULTS, data)
    if overrides:
        cfg = _merge(cfg, overrides)
    try:
        scn = _build(cfg, source)
        schedule, sets = _schedule(cfg, source)
        return replace(scn, schedule=schedule, schedule_sets=sets)
    except (VehicleError, ControllerConfigError, GainsError, UnstableGains, LimitConfigError,
            ActuatorParamsError, SensorConfigError, ParamError) as e:
        raise ScenarioError(str(e)) from None
    except (TypeError, KeyError) as e:
        raise ScenarioError(f"invalid scenario value: {e}") from None


def _schedule(cfg: dict[str, Any], source: str
              ) -> tuple[tuple[tuple[float, Scenario], ...],
                         tuple[tuple[float, dict[str, Any]], ...]]:
    """Each scheduled change is validated now, by building the scenario it leads to. Returns
    (t, scenario in force from t) and (t, the change as flat scenario keys) — the rig's nodes
    apply the latter through their parameter tables (hil/params/declarations.py), as a live set."""
    from hil.params.declarations import flatten, scenario_changes

    events = cfg["schedule"]
    if not isinstance(events, list):
        raise ScenarioError("schedule must be a list of tables ([[schedule]])")
    out = []
    sets = []
    current = cfg
    def _t(e: Any) -> Any:
        return e.get("t", 0.0) if isinstance(e, dict) else 0

    for i, ev in enumerate(sorted(events, key=_t)):
        if not isinstance(ev, dict) or set(ev) != {"t", "set"} or not isinstance(ev["set"], dict):
            raise ScenarioError(f"schedule[{i}] must have exactly t = <s> and set = {{...}}")
        t = _num(ev, "t", f"schedule[{i}]")
        over = parse_overrides([f"{k}={_toml_literal(v)}" for k, v in ev["set"].items()])
        flat = flatten(over)
        per_node, unknown = scenario_changes(flat)
        if unknown:
            raise ScenarioError(f"schedule[{i}]: {', '.join(unknown)} cannot change during a "
                                f"run (schedulable: the next_step parameters of `hil param list`, "
                                f"by their scenario keys)")
        current = _merge(current, over)
        scn_t = _build(current, source)
        for node, changes in per_node.items():  # refused now, not mid-run
            res = _node_table(node, scn_t).set(changes)
            if not res.accepted:
                why = "; ".join(f"{k}: {v}" for k, v in res.refused.items())
                raise ScenarioError(f"schedule[{i}]: {why}")
        out.append((t, scn_t))
        sets.append((t, flat))
    return tuple(out), tuple(sets)


def _node_table(node: str, scn: "Scenario") -> Any:
    from hil.params import declarations as params

    if node == "controller":
        return params.controller_table(scn.controller)
    if node == "plant":
        return params.plant_table(scn)
    if node == "driver":
        from hil.scenario.actuation import driver_config
        return params.driver_table(*driver_config(scn))
    from hil.scenario.actuation import device_config
    return params.devices_table(device_config(scn))


def _toml_literal(v: Any) -> str:
    import tomli_w
    return tomli_w.dumps({"v": v})[4:].strip()


def _build(cfg: dict[str, Any], source: str) -> Scenario:
    from controller.reference import InvalidPath, path_from_config
    from controller.timing import TimingError, timing_from_config

    run = cfg["run"]
    seed = run["seed"]
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ScenarioError(f"run.seed must be an integer >= 0, got {seed!r}")
    plant_rate = _num(run, "plant_rate", "run", positive=True)
    if run["command_path"] not in COMMAND_PATHS:
        raise ScenarioError(f"run.command_path must be one of {', '.join(COMMAND_PATHS)}, "
                            f"got {run['command_path']!r}")
    veh = load_vehicle(cfg["vehicle"]["name"])
    try:
        timing, path_cfg = timing_from_config(dict(cfg["reference"]))
        ref = path_from_config(path_cfg)
    except (InvalidPath, TimingError) as e:
        raise ScenarioError(f"reference: {e}") from None
    duration = _num(run, "duration", "run")
    if duration <= 0:
        duration = float(ref.duration)
    act = veh.act
    lim = cfg["limits"]
    thr = ThrusterLimits(
        n_max=act["n_max"] if lim["n_max"] is None else _num(lim, "n_max", "limits"),
        ndot_max=act["ndot_max"] if lim["ndot_max"] is None else _num(lim, "ndot_max", "limits"),
        sign=lim["sign"], reverse_dwell=_num(lim, "reverse_dwell", "limits"))
    fins = FinLimits(
        delta_max=math.radians(act["fin_max_deg"] if lim["fin_max_deg"] is None
                               else _num(lim, "fin_max_deg", "limits")),
        rate_max=math.radians(act["fin_rate_deg"] if lim["fin_rate_deg"] is None
                              else _num(lim, "fin_rate_deg", "limits")))
    a = cfg["actuators"]
    over = {k: float(a[k]) for k in ("thruster_tau", "fin_tau") if a[k] is not None}
    if a["fin_rate_deg"] is not None:
        over["fin_rate"] = math.radians(_num(a, "fin_rate_deg", "actuators"))
    over["thruster_rate"] = float(a["thruster_rate"])
    actuators = ActuatorParams.from_vehicle(dict(act), **over)

    c = dict(cfg["controller"])
    speed = float(getattr(ref, "speed", 1.3))
    cur = cfg["current"]
    cs, cdir = _num(cur, "speed", "current"), math.radians(_num(cur, "direction_deg", "current"))
    current = (cs * math.cos(cdir), cs * math.sin(cdir), _num(cur, "vertical", "current"))
    true = veh.command_inertia(speed)
    mbar = {}
    for ax in ("u", "q", "r"):
        if c[f"m_{ax}"] is not None:
            mbar[f"m_{ax}"] = _num(c, f"m_{ax}", "controller", positive=True)
        else:
            mbar[f"m_{ax}"] = _num(c, f"m_{ax}_frac", "controller", positive=True) * true[f"m_{ax}"]
    gains = Gains(**{**Gains().as_dict(), **c["gains"]}) if c["gains"] else Gains()
    unknown_gains = set(c["gains"]) - set(Gains().as_dict())
    if unknown_gains:
        raise ScenarioError(f"unknown gain(s) controller.gains.{', '.join(sorted(unknown_gains))}")
    cp = ControllerParams(
        gains=gains, window=c["window"], beta_u=c["beta_u"], beta_q=c["beta_q"],
        beta_r=c["beta_r"], period=_num(c, "period", "controller", positive=True),
        k_delta_s=c["k_delta_s"], k_delta_r=c["k_delta_r"], attitude=c["attitude"],
        thruster=thr, fins=fins, anti_windup=bool(c["anti_windup"]), hold_steps=c["hold_steps"],
        dvl_outage_s=c["dvl_outage_s"], dvl_gate=c["dvl_gate"],
        dvl_reject_max=c["dvl_reject_max"], max_intercept_deg=c["max_intercept_deg"],
        max_intercept_pitch_deg=c["max_intercept_pitch_deg"], surge=_surge_model(veh),
        min_water_speed=(_num(c, "min_water_speed", "controller")
                         if c["min_water_speed"] is not None
                         else WAIT_WATER_SPEED * speed if timing.law == "wait" else 0.0),
        **mbar)
    ratio = plant_rate * cp.period
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ScenarioError(
            f"run.plant_rate ({plant_rate} Hz) must be a whole multiple of the control rate "
            f"({1 / cp.period:g} Hz)")
    sensors = SensorConfig(**cfg["sensors"]) if cfg["sensors"] else SensorConfig()
    off = cfg["initial"]["offset"]
    if not (isinstance(off, list) and len(off) == 3
            and all(isinstance(v, (int, float)) and math.isfinite(v) for v in off)):
        raise ScenarioError(f"initial.offset must be 3 numbers (m, NED), got {off!r}")

    try:
        rig = RigConfig.from_dict(cfg["rig"])
    except (RigConfigError, TypeError) as e:
        raise ScenarioError(str(e)) from None
    from hil.scenario.faults import FaultError, parse_expect, parse_faults

    if run["mode"] not in ("sim", "launch"):
        raise ScenarioError(f"run.mode must be sim or launch, got {run['mode']!r}")
    try:
        faults, expect = parse_faults(cfg["fault"]), parse_expect(cfg["expect"])
    except FaultError as e:
        raise ScenarioError(str(e)) from None
    if any(f.kind == "bus_down" for f in faults) and rig.can.get("interface") != "socketcan":
        raise ScenarioError("[[fault]] of kind bus_down takes a CAN interface down: it needs "
                            "rig.can.interface = \"socketcan\" (the udp_multicast bus has no "
                            "link to take down)")
    rig_faults = sorted({f.kind for f in faults if f.kind != "sensor"})
    if rig_faults and run["mode"] != "launch":
        raise ScenarioError(f"[[fault]] of kind {', '.join(rig_faults)} needs the rig: set "
                            f"run.mode = \"launch\" (hil sim takes sensor faults only)")
    scheduler = check_scheduler(cfg["sweep"]["scheduler"])
    return Scenario(
        mode=run["mode"], faults=faults, expect=expect, sweep_scheduler=scheduler,
        rig=rig, name=str(run["name"]), source=source, raw=cfg, vehicle=veh, reference=ref,
        controller=cp,
        actuators=actuators, sensors=sensors, current=current, duration=duration, seed=seed,
        output=str(run["output"]), plant_rate=plant_rate, command_path=run["command_path"],
        initial_offset=tuple(float(v) for v in off), inertia_true=true, timing=timing)
