"""Declared, typed, validated live parameters of the rig's nodes (pure: no Zenoh, no clock).

Each node declares its parameters once (:data:`DECLARATIONS`): name, type, unit, range or
choices, default, description, when a change takes effect (``next_step``, ``restart``,
``read_only``) and the scenario key it mirrors. That one declaration drives validation, the
``hil param list`` listing, the README's parameter table (:func:`markdown_table`) and the
mapping between live values and scenario TOML (``hil param dump`` / ``load``, ``[[schedule]]``).

A :class:`ParamTable` holds one node's values and version. :meth:`ParamTable.set` is all or
nothing: every name is checked on its own (known, settable, type, range), then the node's
objects are rebuilt from the whole candidate set (the controller refuses non-Hurwitz gains,
naming the polynomial and its poles; the driver refuses limits beyond its DBC ceilings; jitter
and fault settings must make a valid config), and only then committed. The caller holds the
node's step lock around ``set``, so a change lands between two steps, never inside one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping, Sequence

from controller.gains import Gains
from controller.tde import ATTITUDE_FORMS, INERTIA_FRACTIONS, ControllerParams
from drivers.devices import CORRUPT_KINDS, FAULT_PARAMS, FaultSpec
from drivers.devices import DEVICES as _DEVS
from drivers.devices import FAULT_MODES as _FAULT_MODES
from drivers.driver import DriverConfig
from drivers.jitter import DISTRIBUTION_PARAMS, DISTRIBUTIONS, JitterConfig
from drivers.limits import SIGN_POLICIES, ThrusterLimits
from plant.sensors import SensorConfig

__all__ = ["ParamError", "ParamSpec", "SetResult", "ParamTable", "DECLARATIONS", "EFFECTS",
           "NODE_PARAMS", "controller_table", "plant_table", "driver_table", "devices_table",
           "scenario_changes", "to_scenario", "markdown_table", "spec"]

EFFECTS = ("next_step", "restart", "read_only")
TYPES = ("float", "int", "bool", "str")


class ParamError(ValueError):
    """A parameter request that cannot be applied (the message says why)."""


@dataclass(frozen=True)
class ParamSpec:
    name: str
    type: str  # float | int | bool | str
    unit: str
    default: Any  # the built-in scenario default (None: derived from the vehicle, see doc)
    doc: str
    effect: str = "next_step"
    lo: float | None = None  # inclusive bounds unless lo_open / hi_open
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[Any, ...] = ()
    scenario_key: str = ""  # dotted key of the scenario value it mirrors

    def __post_init__(self) -> None:
        assert self.type in TYPES and self.effect in EFFECTS, self

    def range_text(self) -> str:
        if self.choices:
            return " | ".join(str(c) for c in self.choices)
        if self.lo is None and self.hi is None:
            return ""
        lo = "-inf" if self.lo is None else f"{self.lo:g}"
        hi = "inf" if self.hi is None else f"{self.hi:g}"
        return f"{'(' if self.lo_open or self.lo is None else '['}{lo}, {hi}" \
               f"{')' if self.hi_open or self.hi is None else ']'}"

    def check(self, value: Any) -> Any:
        """The value coerced to this parameter's type, or ParamError with the reason."""
        t = self.type
        if t == "bool":
            if not isinstance(value, bool):
                raise ParamError(f"expected true or false, got {_show(value)}")
            return value
        if t == "str":
            if not isinstance(value, str):
                raise ParamError(f"expected one of {self.range_text()}, got {_show(value)}")
            if self.choices and value not in self.choices:
                raise ParamError(f"expected one of {self.range_text()}, got {value!r}")
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamError(f"expected {'an integer' if t == 'int' else 'a number'}, got "
                             f"{_show(value)}")
        if t == "int":
            if isinstance(value, float):
                if not (math.isfinite(value) and value == int(value)):
                    raise ParamError(f"expected an integer, got {value!r}")
                value = int(value)
        else:
            value = float(value)
            if not math.isfinite(value):
                raise ParamError(f"must be finite, got {value!r}")
        lo, hi = self.lo, self.hi
        if (lo is not None and (value < lo or (self.lo_open and value == lo))) or \
                (hi is not None and (value > hi or (self.hi_open and value == hi))):
            raise ParamError(f"{value!r} is outside {self.range_text()}"
                             f"{' ' + self.unit if self.unit else ''}")
        return value

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "type": self.type, "unit": self.unit,
                "default": self.default, "range": self.range_text(), "lo": self.lo,
                "hi": self.hi, "choices": list(self.choices), "effect": self.effect,
                "doc": self.doc, "scenario_key": self.scenario_key}


def _show(v: Any) -> str:
    text = repr(v)
    return (text[:40] + "...") if len(text) > 43 else text


def _f(name: str, unit: str, default: Any, doc: str, key: str, lo: float | None = None,
       hi: float | None = None, *, lo_open: bool = False, hi_open: bool = False,
       effect: str = "next_step", type: str = "float") -> ParamSpec:
    return ParamSpec(name, type, unit, default, doc, effect, lo, hi, lo_open, hi_open, (), key)


def _c(name: str, choices: Sequence[Any], default: Any, doc: str, key: str,
       effect: str = "next_step") -> ParamSpec:
    return ParamSpec(name, "str", "", default, doc, effect, choices=tuple(choices),
                     scenario_key=key)


def _b(name: str, default: bool, doc: str, key: str, effect: str = "next_step") -> ParamSpec:
    return ParamSpec(name, "bool", "", default, doc, effect, scenario_key=key)


# ----------------------------------------------------------------------------- declarations

# Defaults come from the dataclasses the values end up in (one source for each); the scenario
# defaults (hil.scenario.loader.DEFAULTS) take theirs from these declarations.
_CP = ControllerParams()
_THR = ThrusterLimits()
_JIT = JitterConfig()
_DRV = DriverConfig()
_FAULT = FaultSpec()

_GAIN_DOCS = {  # unit, doc; the defaults are controller.gains.Gains'
    "K_x": ("1/s^2", "along-track position gain (p_cx)"),
    "K_u": ("1/s", "surge speed gain (p_cx)"),
    "K_y": ("1/s^3", "cross-track position gain (p_cy)"),
    "K_psi": ("1/s^2", "heading gain (p_cy)"),
    "K_r": ("1/s", "yaw-rate gain (p_cy)"),
    "K_z": ("1/s^3", "depth gain (p_cz)"),
    "K_theta": ("1/s^2", "pitch gain (p_cz)"),
    "K_q": ("1/s", "pitch-rate gain (p_cz)"),
    "alpha_u": ("", "alpha constant, surge (eq. 10)"),
    "alpha_psi": ("", "alpha constant, heading (eq. 11)"),
    "alpha_theta": ("", "alpha constant, pitch (eq. 12)"),
    "alpha_r": ("", "alpha constant, yaw rate"),
}

_LIMITS = (
    _f("n_max", "rev/min", None, "propeller speed limit (default: the vehicle's)", "limits.n_max",
       0.0, None, lo_open=True),
    _f("ndot_max", "rev/min/s", None, "propeller acceleration limit (default: the vehicle's)",
       "limits.ndot_max", 0.0, None, lo_open=True),
    _c("sign", SIGN_POLICIES, _THR.sign,
       "thrust reversal: forbidden, allowed, or allowed after reverse_dwell at zero",
       "limits.sign"),
    _f("reverse_dwell", "s", _THR.reverse_dwell,
       "time at zero before a reversal (allow_after_stop)",
       "limits.reverse_dwell", 0.0, None),
    _f("fin_max_deg", "deg", None, "fin angle limit (default: the vehicle's)",
       "limits.fin_max_deg", 0.0, 90.0, lo_open=True),
    _f("fin_rate_deg", "deg/s", None, "fin rate limit (default: the vehicle's)",
       "limits.fin_rate_deg", 0.0, None, lo_open=True),
)

CONTROLLER: tuple[ParamSpec, ...] = (
    *(_f(k, u, getattr(Gains(), k), doc, f"controller.gains.{k}")
      for k, (u, doc) in _GAIN_DOCS.items()),
    *(_f(f"m_{ax}", unit, None, f"inertial gain m_{ax} (default: {INERTIA_FRACTIONS[ax]} x "
         "the true inertia)", f"controller.m_{ax}", 0.0, None, lo_open=True)
      for ax, unit in (("u", "rpm^2 s^2/m"), ("q", "rad s^2/rad"), ("r", "rad s^2/rad"))),
    _f("window", "samples", _CP.window, "moving-window length N of the TDE noise filter",
       "controller.window", 1, 100_000, type="int"),
    *(_f(f"beta_{ax}", "", getattr(_CP, f"beta_{ax}"),
         f"share of the window average in the filtered TDE ({ax})", f"controller.beta_{ax}",
         0.0, 1.0) for ax in ("u", "q", "r")),
    _b("anti_windup", _CP.anti_windup, "feed the applied (limited) command back into the TDE",
       "controller.anti_windup"),
    _f("hold_steps", "steps", _CP.hold_steps, "invalid samples held before commanding neutral",
       "controller.hold_steps", 1, 10_000, type="int"),
    _f("dvl_outage_s", "s", _CP.dvl_outage_s,
       "DVL outage flown on dead reckoning before commanding neutral",
       "controller.dvl_outage_s", 0.0, None, lo_open=True),
    _f("dvl_gate", "m/s", _CP.dvl_gate,
       "innovation gate: a DVL surge this far from the prediction is refused as a spike",
       "controller.dvl_gate", 0.0, None, lo_open=True),
    _f("dvl_reject_max", "samples", _CP.dvl_reject_max,
       "DVL samples refused in a row before the estimate is taken to be wrong",
       "controller.dvl_reject_max", 1, 10_000, type="int"),
    _f("max_intercept_deg", "deg", _CP.max_intercept_deg,
       "line-of-sight bound: heading offset the cross-track error may ask for",
       "controller.max_intercept_deg", 0.0, 90.0, lo_open=True),
    _f("min_water_speed", "m/s", None,
       "the surge law asks for at least this speed through the water (default: 0.92 x the "
       "path's speed under reference.timing = wait, none under fixed; 0 = none)",
       "controller.min_water_speed", 0.0, None),
    _f("max_intercept_pitch_deg", "deg", _CP.max_intercept_pitch_deg,
       "line-of-sight bound: pitch offset the vertical error may ask for",
       "controller.max_intercept_pitch_deg", 0.0, 90.0, lo_open=True),
    *_LIMITS,
    _c("attitude", ATTITUDE_FORMS, _CP.attitude,
       "error dynamics on (theta, psi) or on the flight-path angles", "controller.attitude",
       effect="read_only"),
    _f("period", "s", _CP.period, "control period L (the rig's clock)", "controller.period",
       effect="read_only"),
)

def _sensor(name: str, unit: str, doc: str, lo: float | None = 0.0, hi: float | None = None,
            **kw: Any) -> ParamSpec:
    """A sensor parameter (``sensors.<name>``); its default is plant.sensors.SensorConfig's."""
    return _f(name, unit, getattr(SensorConfig(), name), doc, f"sensors.{name}", lo, hi, **kw)


PLANT: tuple[ParamSpec, ...] = (
    _f("current_speed", "m/s", 0.1, "water current speed", "current.speed", 0.0, 5.0),
    _f("current_direction_deg", "deg", 0.0, "direction the current flows toward, from north",
       "current.direction_deg", -360.0, 360.0),
    _f("current_vertical", "m/s", 0.0, "vertical current (down positive)", "current.vertical",
       -1.0, 1.0),
    _sensor("pos_std", "m", "navigation position noise"),
    _sensor("att_std", "rad", "attitude noise"),
    _sensor("rate_std", "rad/s", "gyro noise"),
    _sensor("vel_std", "m/s", "DVL noise per beam axis"),
    _sensor("pos_bias_walk", "m/sqrt(s)", "navigation drift"),
    _sensor("rate_bias_walk", "rad/s/sqrt(s)", "gyro bias drift"),
    _sensor("dvl_dropout_rate", "1/s", "DVL dropouts per second"),
    _sensor("dvl_dropout_mean", "s", "mean DVL dropout length", lo_open=True),
    _sensor("dvl_glitch_rate", "1/s", "DVL glitches per second"),
    _sensor("dvl_glitch_std", "m/s", "size of a DVL glitch"),
    _sensor("dvl_glitch_samples", "samples", "samples a DVL glitch lasts", 0, 1000, type="int"),
    _f("seed", "", 1, "random seed of the sensor noise", "run.seed", effect="read_only",
       type="int"),
    _f("plant_rate", "Hz", 10.0, "integration rate", "run.plant_rate", effect="read_only"),
)

_JITTER_DISTS = tuple(d for d in DISTRIBUTIONS if d != "empirical")  # samples: scenario only
DRIVER: tuple[ParamSpec, ...] = (
    *(ParamSpec(s.name, s.type, s.unit, s.default, s.doc + ", at the driver (within the "
                "DBC's ceilings)", s.effect, s.lo, s.hi, s.lo_open, s.hi_open, s.choices,
                s.scenario_key) for s in _LIMITS),
    _c("jitter.distribution", _JITTER_DISTS, _JIT.distribution,
       "command-frame delay distribution (empirical: in the scenario only)",
       "rig.jitter.distribution"),
    *(_f(f"jitter.{k}", "s", getattr(_JIT, k), doc, f"rig.jitter.{k}", 0.0, 10.0)
      for k, doc in (("delay", "constant delay"), ("low", "uniform: lower bound"),
                     ("high", "uniform: upper bound"), ("mean", "normal: mean"),
                     ("std", "normal: standard deviation"), ("median", "lognormal: median"))),
    _f("jitter.sigma", "", _JIT.sigma, "lognormal: sigma of log(delay)", "rig.jitter.sigma",
       0.0, 10.0),
    _f("jitter.drop_prob", "", _JIT.drop_prob, "probability a command frame is dropped",
       "rig.jitter.drop_prob", 0.0, 1.0),
    _f("jitter.ge_p_good_to_bad", "", _JIT.ge_p_good_to_bad,
       "Gilbert-Elliott: P(good -> bad) per frame",
       "rig.jitter.ge_p_good_to_bad", 0.0, 1.0),
    _f("jitter.ge_p_bad_to_good", "", _JIT.ge_p_bad_to_good,
       "Gilbert-Elliott: P(bad -> good) per frame",
       "rig.jitter.ge_p_bad_to_good", 0.0, 1.0),
    _f("jitter.ge_drop_bad", "", _JIT.ge_drop_bad,
       "Gilbert-Elliott: drop probability in the bad state",
       "rig.jitter.ge_drop_bad", 0.0, 1.0),
    _f("watchdog_timeout", "s", _DRV.watchdog_timeout, "no valid command for this long -> neutral",
       "rig.driver.watchdog_timeout", effect="restart"),
)

DEVICES: tuple[ParamSpec, ...] = tuple(
    spec for dev in _DEVS for spec in (
        _c(f"{dev}.fault", _FAULT_MODES if dev == "esc" else tuple(m for m in _FAULT_MODES
                                                                    if m != "overtemp"),
           _FAULT.mode, f"fault mode of the {dev} (see drivers/devices.py)",
           f"rig.devices.faults.{dev}.mode"),
        _f(f"{dev}.delay", "s", _FAULT.delay, "late_reply: status delay",
           f"rig.devices.faults.{dev}.delay",
           0.0, 10.0),
        _c(f"{dev}.corrupt", CORRUPT_KINDS, _FAULT.corrupt,
           "corrupt: what is corrupted", f"rig.devices.faults.{dev}.corrupt"),
        _f(f"{dev}.prob", "", _FAULT.prob, "corrupt: probability per status frame",
           f"rig.devices.faults.{dev}.prob", 0.0, 1.0),
        *((_f(f"{dev}.ramp", "degC/s", _FAULT.ramp, "overtemp: temperature ramp",
              f"rig.devices.faults.{dev}.ramp", 0.0, None),) if dev == "esc" else ()),
        _b(f"{dev}.silent", _FAULT.silent, "stuck: without the fault bit",
           f"rig.devices.faults.{dev}.silent"),
    ))

DECLARATIONS: dict[str, tuple[ParamSpec, ...]] = {
    "controller": CONTROLLER, "plant": PLANT, "driver": DRIVER, "devices": DEVICES}
NODE_PARAMS = tuple(DECLARATIONS)
_BY_NAME = {(node, s.name): s for node, specs in DECLARATIONS.items() for s in specs}
_BY_KEY = {s.scenario_key: s for specs in DECLARATIONS.values() for s in specs}


def scenario_default(key: str) -> Any:
    """The declared default of the live parameter behind scenario key ``key`` (e.g.
    ``current.direction_deg``): the scenario defaults take theirs from here."""
    try:
        return _BY_KEY[key].default
    except KeyError:
        raise ParamError(f"no parameter is declared for scenario key {key!r}") from None


def spec(node: str, name: str) -> ParamSpec:
    return _BY_NAME[(node, name)]


# ----------------------------------------------------------------------------- the table


@dataclass
class SetResult:
    accepted: bool
    version: int
    old: dict[str, Any] = field(default_factory=dict)
    new: dict[str, Any] = field(default_factory=dict)
    refused: dict[str, str] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"outcome": "accepted" if self.accepted else "refused", "version": self.version,
                "old": self.old, "new": self.new, "refused": self.refused}


class ParamTable:
    """One node's parameters: values, version, validation, atomic set.

    ``build(values)`` makes the node's objects from a complete candidate set of values (raise
    ValueError with the reason to refuse); ``commit(obj, changed)`` installs them. Not
    thread-safe on its own: the node calls :meth:`set` under its step lock."""

    def __init__(self, node: str, specs: Iterable[ParamSpec], values: Mapping[str, Any],
                 build: Callable[[dict[str, Any]], Any],
                 commit: Callable[[Any, dict[str, Any]], None] | None = None):
        self.node = node
        self.specs = {s.name: s for s in specs}
        missing = set(self.specs) - set(values)
        assert not missing, f"{node}: no value for {sorted(missing)}"
        self.values = {k: values[k] for k in self.specs}
        self._build = build
        self._commit = commit
        self.version = 0
        self.obj = build(dict(self.values))

    def describe(self) -> list[dict[str, Any]]:
        return [{**s.describe(), "value": self.values[n]} for n, s in self.specs.items()]

    def get(self, names: Iterable[str] | None = None) -> dict[str, Any]:
        if names is None:
            return dict(self.values)
        unknown = [n for n in names if n not in self.specs]
        if unknown:
            raise ParamError(f"unknown parameter(s) of {self.node}: {', '.join(unknown)}")
        return {n: self.values[n] for n in names}

    def set(self, changes: Any, expect_version: Any = None,
            allow_restart: bool = False) -> SetResult:
        """All or nothing. ``expect_version``: refuse unless the table is at this version
        (compare-and-set). ``allow_restart``: accept ``restart`` parameters too (a scenario
        loaded before the run starts)."""
        if not isinstance(changes, Mapping) or not changes:
            return SetResult(False, self.version,
                             refused={"*": "a set needs a non-empty table of name = value"})
        if expect_version is not None and (isinstance(expect_version, bool) or
                                           not isinstance(expect_version, int)):
            return SetResult(False, self.version,
                             refused={"*": f"expect_version must be an integer, got "
                                           f"{_show(expect_version)}"})
        if expect_version is not None and expect_version != self.version:
            return SetResult(False, self.version, refused={
                "*": f"version is {self.version}, the set expected {expect_version} (someone "
                     f"else changed {self.node}'s parameters: get them and retry)"})
        refused: dict[str, str] = {}
        coerced: dict[str, Any] = {}
        for name, value in changes.items():
            s = self.specs.get(name) if isinstance(name, str) else None
            if s is None:
                refused[str(name)[:60]] = f"unknown parameter of {self.node}"
                continue
            if s.effect == "read_only" or (s.effect == "restart" and not allow_restart):
                refused[name] = ("read-only" if s.effect == "read_only" else
                                 "takes effect only at a restart: change it in the scenario")
                continue
            try:
                coerced[name] = s.check(value)
            except ParamError as e:
                refused[name] = str(e)
        if refused:
            return SetResult(False, self.version, refused=refused)
        candidate = {**self.values, **coerced}
        try:
            obj = self._build(dict(candidate))
        except (ParamError, ValueError, TypeError) as e:
            return SetResult(False, self.version, refused={n: str(e) for n in coerced})
        old = {n: self.values[n] for n in coerced}
        if self._commit is not None:
            self._commit(obj, dict(coerced))
        self.obj = obj
        self.values = candidate
        self.version += 1
        return SetResult(True, self.version, old=old, new=dict(coerced))


# ----------------------------------------------------------------------------- per node


def _limit_values(thr: Any, fins: Any) -> dict[str, Any]:
    return {"n_max": thr.n_max, "ndot_max": thr.ndot_max, "sign": thr.sign,
            "reverse_dwell": thr.reverse_dwell, "fin_max_deg": math.degrees(fins.delta_max),
            "fin_rate_deg": math.degrees(fins.rate_max)}


def _limits_of(v: Mapping[str, Any], thr0: Any, fins0: Any) -> tuple[Any, Any]:
    from dataclasses import replace

    thr = replace(thr0, n_max=v["n_max"], ndot_max=v["ndot_max"], sign=v["sign"],
                  reverse_dwell=v["reverse_dwell"])
    fins = replace(fins0, delta_max=math.radians(v["fin_max_deg"]),
                   rate_max=math.radians(v["fin_rate_deg"]))
    return thr, fins


# controller parameters that are set as they are named (ControllerParams fields)
_CP_EXTRA = ("dvl_outage_s", "dvl_gate", "dvl_reject_max", "max_intercept_deg",
             "max_intercept_pitch_deg", "min_water_speed")


def controller_table(cp: Any, commit: Callable[[Any, dict], None] | None = None) -> ParamTable:
    """Parameters of the controller; the object is a ``ControllerParams``."""
    from dataclasses import replace

    values = {**cp.gains.as_dict(), "m_u": cp.m_u, "m_q": cp.m_q, "m_r": cp.m_r,
              "window": cp.window, "beta_u": cp.beta_u, "beta_q": cp.beta_q,
              "beta_r": cp.beta_r, "anti_windup": cp.anti_windup, "hold_steps": cp.hold_steps,
              **{k: getattr(cp, k) for k in _CP_EXTRA},
              **_limit_values(cp.thruster, cp.fins), "attitude": cp.attitude,
              "period": cp.period}

    def build(v: dict[str, Any]) -> Any:
        thr, fins = _limits_of(v, cp.thruster, cp.fins)
        return replace(cp, gains=Gains(**{k: v[k] for k in _GAIN_DOCS}), m_u=v["m_u"],
                       m_q=v["m_q"], m_r=v["m_r"], window=v["window"], beta_u=v["beta_u"],
                       beta_q=v["beta_q"], beta_r=v["beta_r"], anti_windup=v["anti_windup"],
                       hold_steps=v["hold_steps"], thruster=thr, fins=fins,
                       **{k: v[k] for k in _CP_EXTRA})

    return ParamTable("controller", CONTROLLER, values, build, commit)


def plant_table(scn: Any, commit: Callable[[Any, dict], None] | None = None) -> ParamTable:
    """Parameters of the plant; the object is ``(current NED tuple, SensorConfig)``."""
    from dataclasses import asdict

    cur = scn.raw["current"]
    values = {"current_speed": float(cur["speed"]),
              "current_direction_deg": float(cur["direction_deg"]),
              "current_vertical": float(cur["vertical"]), **asdict(scn.sensors),
              "seed": scn.seed, "plant_rate": scn.plant_rate}

    def build(v: dict[str, Any]) -> Any:
        d = math.radians(v["current_direction_deg"])
        current = (v["current_speed"] * math.cos(d), v["current_speed"] * math.sin(d),
                   v["current_vertical"])
        sensors = SensorConfig(**{k: v[k] for k in asdict(scn.sensors)})
        return current, sensors

    return ParamTable("plant", PLANT, values, build, commit)


_JITTER_KEYS = ("distribution", "delay", "low", "high", "mean", "std", "median", "sigma",
                "drop_prob", "ge_p_good_to_bad", "ge_p_bad_to_good", "ge_drop_bad")


def driver_table(cfg: Any, jitter: Any, commit: Callable[[Any, dict], None] | None = None
                 ) -> ParamTable:
    """Parameters of the driver; the object is ``(DriverConfig, JitterConfig)``."""
    from drivers.driver import DriverConfig
    from drivers.jitter import JitterConfig

    jit = jitter if jitter is not None else JitterConfig()
    values = {**_limit_values(cfg.thruster, cfg.fins),
              **{f"jitter.{k}": getattr(jit, k) for k in _JITTER_KEYS},
              "watchdog_timeout": cfg.watchdog_timeout}
    if values["jitter.distribution"] == "empirical":
        raise ParamError("an empirical jitter distribution cannot be tuned live")

    def build(v: dict[str, Any]) -> Any:
        thr, fins = _limits_of(v, cfg.thruster, cfg.fins)
        new_cfg = DriverConfig(**{**{f: getattr(cfg, f) for f in cfg.__dataclass_fields__},
                                  "thruster": thr, "fins": fins,
                                  "watchdog_timeout": v["watchdog_timeout"]})
        dist = v["jitter.distribution"]
        # parameters of other distributions are kept in the table but not passed on
        kw = {k: v[f"jitter.{k}"] for k in DISTRIBUTION_PARAMS[dist]}
        kw.update({k: v[f"jitter.{k}"] for k in ("drop_prob", "ge_p_good_to_bad",
                                                 "ge_p_bad_to_good", "ge_drop_bad")})
        return new_cfg, JitterConfig(distribution=dist, seed=jit.seed, **kw)

    return ParamTable("driver", DRIVER, values, build, commit)


def devices_table(cfg: Any, commit: Callable[[Any, dict], None] | None = None) -> ParamTable:
    """Parameters of the emulated devices; the object is ``{device: FaultSpec}``."""
    from drivers.devices import FaultSpec

    values: dict[str, Any] = {}
    for dev in _DEVS:
        f = cfg.faults.get(dev) or FaultSpec()
        values.update({f"{dev}.fault": f.mode, f"{dev}.delay": f.delay,
                       f"{dev}.corrupt": f.corrupt, f"{dev}.prob": f.prob,
                       f"{dev}.silent": f.silent})
        if dev == "esc":
            values["esc.ramp"] = f.ramp

    def build(v: dict[str, Any]) -> Any:
        out = {}
        for dev in _DEVS:
            mode = v[f"{dev}.fault"]
            kw = {p: v[f"{dev}.{p}"] for p in FAULT_PARAMS[mode]}
            if mode == "late_reply" and not kw["delay"] > 0:
                raise ParamError(f"{dev}: late_reply needs {dev}.delay > 0")
            out[dev] = FaultSpec(mode=mode, **kw)
        return out

    return ParamTable("devices", DEVICES, values, build, commit)


# ----------------------------------------------------------------------------- scenarios


def scenario_changes(flat: Mapping[str, Any]) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """Scenario-keyed values (``{"controller.gains.K_y": 0.3, "limits.n_max": 1200}``) ->
    per-node parameter sets, and the keys no node declares. A key several nodes mirror (the
    limits: controller and driver) goes to each of them."""
    by_key: dict[str, list[tuple[str, str]]] = {}
    for node, specs in DECLARATIONS.items():
        for s in specs:
            by_key.setdefault(s.scenario_key, []).append((node, s.name))
    out: dict[str, dict[str, Any]] = {}
    unknown = []
    for k, v in flat.items():
        targets = by_key.get(k)
        if not targets:
            unknown.append(k)
            continue
        for node, name in targets:
            out.setdefault(node, {})[name] = v
    return out, unknown


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def to_scenario(values_by_node: Mapping[str, Mapping[str, Any]],
                include_read_only: bool = False) -> dict[str, Any]:
    """Live values -> a nested scenario fragment (what ``hil param dump`` writes)."""
    out: dict[str, Any] = {}
    for node, values in values_by_node.items():
        for name, v in values.items():
            s = _BY_NAME.get((node, name))
            if s is None or not s.scenario_key or v is None:
                continue
            if s.effect == "read_only" and not include_read_only:
                continue
            parts = s.scenario_key.split(".")
            d = out
            for p in parts[:-1]:
                d = d.setdefault(p, {})
            d[parts[-1]] = v
    return out


def markdown_table() -> str:
    """The README's parameter table, from the declarations."""
    lines = ["| node | parameter | type | unit | range | default | takes effect | description |",
             "|---|---|---|---|---|---|---|---|"]
    for node, specs in DECLARATIONS.items():
        for s in specs:
            if node == "devices" and not s.name.startswith(("esc.", "fin1.")):
                continue
            name = s.name if not s.name.startswith("fin1.") else s.name.replace("fin1.", "finN.")
            d = "derived" if s.default is None else (str(s.default).lower()
                                                      if isinstance(s.default, bool)
                                                      else f"{s.default:g}"
                                                      if isinstance(s.default, float)
                                                      else str(s.default))
            lines.append(f"| {node} | `{name}` | {s.type} | {s.unit} | {s.range_text()} | {d} "
                         f"| {s.effect} | {s.doc} |")
    lines.append("")
    lines.append("`finN.*` stands for the same parameters of `fin1` ... `fin4`.")
    return "\n".join(lines)
