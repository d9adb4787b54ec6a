"""Emulated CAN actuator devices: one ESC and four fin servos, with faults that can be injected.

Pure: no bus, no clock; time ``t`` (s) is an argument. The multi-process rig wraps a
:class:`DeviceBank` in a CAN shell and feeds :meth:`DeviceBank.actuators` to the plant;
``hil sim`` can run the same object in simulated time.

Dynamics are those of :mod:`plant.actuators` (the one implementation, :func:`lag_rate`), solved
exactly between events, so the result does not depend on how often :meth:`DeviceBank.advance`
is called: ESC first-order lag toward its setpoint with its own ramp limit; servo first-order
lag with rate limit toward a setpoint clipped at the mechanical stop. Events that change a
setpoint inside an interval (device watchdog expiry, the overtemp ramp crossing a threshold)
split the interval at their exact time. The ESC temperature (a first-order thermal model driven
by I²) is integrated with the trapezoidal mean of I² over pieces of at most 50 ms of each
interval: nearly, not exactly, step-size independent (its time constant is a minute).

Hardware ceilings, as an ESC configured for the vehicle has them: ``esc_n_max`` (the speed it
goes to at most), ``esc_reverse`` (False: forward only, a negative setpoint means 0) and its
own ramp (``actuators.thruster_rate``); a servo stops at ``actuators.fin_max`` and slews at
``actuators.fin_rate``. A command beyond them is obeyed only up to them (counted as
``rx.esc.clamped_speed`` / ``rx.esc.clamped_direction``), whoever sent it.

Device watchdog: a device that hears no valid command for ``watchdog_timeout`` (counted from
boot, the first call, if it never heard one) goes to its safe setpoint (0 rpm, fin 0; the
output follows with the device's own dynamics) and sets its ``Fault_Watchdog`` bit until a
fresh valid command arrives. A command with Enable = 0 is valid and means a neutral setpoint.

Status frames: each device sends one every ``esc_status_period`` / ``fin_status_period``
from boot, sampled at the :meth:`DeviceBank.poll` time (a late poll skips missed slots).

Fault modes (:data:`FAULT_MODES`, per device, in the config or by :meth:`DeviceBank.set_fault`):

- ``none``;
- ``stuck``: the output freezes at its present value; ``Fault_Stuck`` (servo) /
  ``Fault_Stall`` (ESC) is set unless ``silent=True``;
- ``no_reply``: commands are accepted, no status frames;
- ``late_reply``: every status frame is delivered ``delay`` s after it was sampled;
- ``corrupt``: status frames carry a bad checksum or a repeated counter
  (``corrupt="checksum" | "counter" | "random"``, with probability ``prob`` per frame);
- ``overtemp`` (ESC only): the temperature ramps at ``ramp`` degC/s from its present value;
  at ``derate_temp`` the ESC scales its setpoint by ``derate_fraction`` and sets
  ``Fault_Overtemp``, at ``cutoff_temp`` it cuts to 0 rpm;
- ``bus_silence``: the device neither accepts commands nor replies (its watchdog still runs).

Protocols (``protocol=``, :mod:`drivers.protocol`): the devices speak what the profile says —
the rig's DBC by default, DroneCAN (an ESC node and a servo node, each with its NodeStatus),
or VESC for the ESC — with the same dynamics and fault modes. ``corrupt`` breaks what the
protocol can check: the DBC's CRC-8 or counter, DroneCAN's transfer CRC or transfer id; VESC
frames carry neither, so a corrupted VESC status is sent truncated (a length the driver
rejects). Status frames of one poll go out housekeeping first (DroneCAN NodeStatus), then
each device's status, the message the driver waits for last.
"""

from __future__ import annotations

import heapq
import math
import random
from dataclasses import dataclass, field, fields
from types import MappingProxyType
from typing import Any, Mapping, NamedTuple

from drivers.codec import fin_status_name, mix_fins, unmix_fins
from drivers.limits import table_kwargs
from drivers.protocol import DeviceCodec, Profile, ProtocolConfigError, WireFrame, make_profile
from plant.actuators import ActuatorParams, Actuators, lag_rate

__all__ = [
    "DEVICES",
    "FAULT_MODES",
    "FAULT_PARAMS",
    "DeviceConfigError",
    "FaultSpec",
    "DeviceConfig",
    "EscSnapshot",
    "FinSnapshot",
    "BankSnapshot",
    "DeviceBank",
]

DEVICES = ("esc", "fin1", "fin2", "fin3", "fin4")
THERMAL_STEP = 0.05  # s: the longest piece the ESC temperature's I² is averaged over


FAULT_MODES = ("none", "stuck", "no_reply", "late_reply", "corrupt", "overtemp", "bus_silence")
CORRUPT_KINDS = ("checksum", "counter", "random")

# Parameters each fault mode uses; the others must keep their defaults.
FAULT_PARAMS = {
    "none": (),
    "stuck": ("silent",),
    "no_reply": (),
    "late_reply": ("delay",),
    "corrupt": ("corrupt", "prob"),
    "overtemp": ("ramp",),
    "bus_silence": (),
}
_SILENT_MODES = ("no_reply", "bus_silence")
_EPS = 1e-9  # s: a poll within this of a status slot counts as on it (float grids)


class DeviceConfigError(ValueError):
    """A device or fault configuration that cannot be used (the message says which and why)."""


def _number(name: str, value: Any, *, minimum: float | None = None, positive: bool = False,
            allow_inf: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DeviceConfigError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise DeviceConfigError(f"{name} must be finite, got {value!r}")
    if positive and not v > 0:
        raise DeviceConfigError(f"{name} must be > 0, got {value!r}")
    if minimum is not None and v < minimum:
        raise DeviceConfigError(f"{name} must be >= {minimum}, got {value!r}")
    return v


@dataclass(frozen=True)
class FaultSpec:
    """One device's fault mode and its parameters (see the module docstring)."""

    mode: str = "none"
    delay: float = 0.0  # late_reply: s
    corrupt: str = "random"  # corrupt: checksum | counter | random
    prob: float = 1.0  # corrupt: probability per status frame
    ramp: float = 5.0  # overtemp: degC/s
    silent: bool = False  # stuck: no fault bit

    def __post_init__(self) -> None:
        if not isinstance(self.mode, str) or self.mode not in FAULT_MODES:
            raise DeviceConfigError(f"fault mode must be one of {FAULT_MODES}, got {self.mode!r}")
        used = FAULT_PARAMS[self.mode]
        for f in fields(self):
            if f.name != "mode" and f.name not in used and getattr(self, f.name) != f.default:
                raise DeviceConfigError(
                    f"{f.name} is not a parameter of fault mode {self.mode!r} "
                    f"(it takes {', '.join(used) or 'none'})"
                )
        if self.mode == "late_reply":
            _number("delay", self.delay, positive=True)
        if self.corrupt not in CORRUPT_KINDS:
            raise DeviceConfigError(f"corrupt must be one of {CORRUPT_KINDS}, got {self.corrupt!r}")
        p = _number("prob", self.prob)
        if not 0.0 <= p <= 1.0:
            raise DeviceConfigError(f"prob must be in [0, 1], got {self.prob!r}")
        _number("ramp", self.ramp, positive=True)
        if not isinstance(self.silent, bool):
            raise DeviceConfigError(f"silent must be a bool, got {self.silent!r}")

    def params(self) -> dict[str, Any]:
        """The parameters of this fault's mode: ``DeviceBank.set_fault(dev, spec.mode,
        **spec.params())`` installs exactly this spec."""
        return {name: getattr(self, name) for name in FAULT_PARAMS[self.mode]}


def _fault_spec(device: str, spec: Any) -> FaultSpec:
    if device not in DEVICES:
        raise DeviceConfigError(f"unknown device {device!r} (devices: {', '.join(DEVICES)})")
    if isinstance(spec, str):
        spec = FaultSpec(spec)
    elif isinstance(spec, Mapping):
        try:
            spec = FaultSpec(**spec)
        except TypeError as e:
            raise DeviceConfigError(f"{device}: {e}") from None
    elif not isinstance(spec, FaultSpec):
        raise DeviceConfigError(f"{device}: a fault is a mode name, a table or a FaultSpec, "
                                f"got {spec!r}")
    if spec.mode == "overtemp" and device != "esc":
        raise DeviceConfigError(f"{device}: overtemp applies to the esc only")
    return spec


@dataclass(frozen=True)
class DeviceConfig:
    """Emulated device settings. Times s, speeds rev/min, currents A, voltages V, degC.

    ESC electrical model: I = ``current_idle`` + ``current_ref`` * (|n| / ``rpm_ref``)³
    (propeller power ∝ n³), V = ``voltage_nominal`` - ``internal_resistance`` * I;
    temperature relaxes with ``thermal_tau`` toward ``ambient_temp`` + ``temp_rise_per_amp2``
    * I². The electrical numbers are plausible placeholders, not a REMUS 100 datasheet.
    """

    actuators: ActuatorParams = ActuatorParams()
    esc_n_max: float = math.inf  # rev/min the ESC is configured to reach at most
    esc_reverse: bool = True  # False: a forward-only ESC (a negative setpoint means 0)
    esc_status_period: float = 0.02
    fin_status_period: float = 0.02
    watchdog_timeout: float = 0.5
    voltage_nominal: float = 24.0
    internal_resistance: float = 0.1  # ohm
    current_idle: float = 0.1
    current_ref: float = 3.0  # A above idle at rpm_ref
    rpm_ref: float = 1500.0
    ambient_temp: float = 20.0
    temp_rise_per_amp2: float = 1.0  # degC per A² at steady state
    thermal_tau: float = 60.0
    derate_temp: float = 70.0
    cutoff_temp: float = 80.0
    derate_fraction: float = 0.5
    overcurrent_limit: float = 10.0
    undervoltage_limit: float = 20.0
    faults: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.actuators, ActuatorParams):
            raise DeviceConfigError(f"actuators must be an ActuatorParams, got {self.actuators!r}")
        if not isinstance(self.esc_reverse, bool):
            raise DeviceConfigError(f"esc_reverse must be true or false, got "
                                    f"{self.esc_reverse!r}")
        object.__setattr__(self, "esc_n_max", _number("esc_n_max", self.esc_n_max,
                                                      positive=True, allow_inf=True))
        for name in ("esc_status_period", "fin_status_period", "watchdog_timeout",
                     "voltage_nominal", "rpm_ref", "thermal_tau"):
            object.__setattr__(self, name, _number(name, getattr(self, name), positive=True))
        for name in ("internal_resistance", "current_idle", "current_ref", "temp_rise_per_amp2",
                     "overcurrent_limit", "undervoltage_limit"):
            object.__setattr__(self, name, _number(name, getattr(self, name), minimum=0.0))
        for name in ("ambient_temp", "derate_temp", "cutoff_temp"):
            object.__setattr__(self, name, _number(name, getattr(self, name)))
        if not self.ambient_temp < self.derate_temp <= self.cutoff_temp:
            raise DeviceConfigError(
                "need ambient_temp < derate_temp <= cutoff_temp, got "
                f"{self.ambient_temp}, {self.derate_temp}, {self.cutoff_temp}"
            )
        f = _number("derate_fraction", self.derate_fraction)
        if not 0.0 <= f <= 1.0:
            raise DeviceConfigError(f"derate_fraction must be in [0, 1], got {f!r}")
        if not isinstance(self.faults, Mapping):
            raise DeviceConfigError(f"faults must be a table device -> fault, got {self.faults!r}")
        faults = {str(k): _fault_spec(k, v) for k, v in self.faults.items()}
        object.__setattr__(self, "faults", MappingProxyType(faults))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> DeviceConfig:
        """From plain data; ``actuators`` may be a table of ActuatorParams fields. Unknown
        keys raise :class:`DeviceConfigError`."""
        kw = table_kwargs(cls, d, "device config", DeviceConfigError)
        act = kw.get("actuators")
        if isinstance(act, Mapping):
            try:
                kw["actuators"] = ActuatorParams(**act)
            except (TypeError, ValueError) as e:
                raise DeviceConfigError(f"actuators: {e}") from None
        return cls(**kw)


# --------------------------------------------------------------------------- snapshots


class EscSnapshot(NamedTuple):
    n: float  # rev/min, physical
    setpoint: float  # rev/min, last valid command (0 when disabled)
    target: float  # rev/min, what the ESC drives toward now (watchdog, derating applied)
    current: float
    voltage: float
    temperature: float
    watchdog: bool
    overtemp: bool
    mode: str


class FinSnapshot(NamedTuple):
    angle: float  # rad, physical
    setpoint: float  # rad, last valid command
    target: float  # rad, after the mechanical stop and the watchdog
    watchdog: bool
    mode: str


class BankSnapshot(NamedTuple):
    t: float
    esc: EscSnapshot
    fins: tuple[FinSnapshot, ...]


# --------------------------------------------------------------------------- devices


class _Device:
    __slots__ = ("name", "idx", "status_name", "period", "boot", "slot", "next_status",
                 "setpoint", "wd_at", "expired", "fault")

    def __init__(self, name: str, status_name: str, period: float) -> None:
        self.name = name
        self.idx = DEVICES.index(name)
        self.status_name = status_name
        self.period = period
        self.boot = 0.0
        self.slot = 0  # status frames are due at boot + slot * period
        self.next_status = math.inf
        self.setpoint = 0.0
        self.wd_at = math.inf  # time the watchdog expires
        self.expired = False
        self.fault = FaultSpec()


class _Esc(_Device):
    __slots__ = ("n", "temp", "ot_t0", "ot_temp0")

    def __init__(self, period: float, temp: float) -> None:
        super().__init__("esc", "ESC_Status", period)
        self.n = 0.0
        self.temp = temp
        self.ot_t0 = 0.0  # overtemp ramp start (time, temperature)
        self.ot_temp0 = temp


class _Fin(_Device):
    __slots__ = ("index", "angle")

    def __init__(self, index: int, period: float) -> None:
        super().__init__(f"fin{index}", fin_status_name(index), period)
        self.index = index
        self.angle = 0.0


class DeviceBank:
    """ESC + four fin servos behind one CAN interface; see the module docstring.

    ``seed`` drives the random choices of the ``corrupt`` fault. Boot (status slots and the
    watchdog start) is at ``t0``, or at the first call if ``t0`` is None.
    """

    def __init__(self, config: DeviceConfig | None = None, seed: int = 0,
                 t0: float | None = None, initial: Actuators | None = None,
                 protocol: Profile | Mapping[str, Any] | str | None = None) -> None:
        """``initial``: the physical actuator positions at boot (default at rest), held as the
        setpoint until the first command. ``protocol``: what the devices speak (a
        :class:`drivers.protocol.Profile`, a ``protocol`` table, a name; None = the DBC)."""
        if config is None:
            config = DeviceConfig()
        if not isinstance(config, DeviceConfig):
            raise DeviceConfigError(f"config must be a DeviceConfig, got {config!r}")
        self._cfg = config
        self._rng = random.Random(seed)
        try:
            self._profile = make_profile(protocol)
            self._codecs = self._profile.device_codecs()
        except ProtocolConfigError as e:
            raise DeviceConfigError(str(e)) from None
        self._by_dev = [next(k for k in self._codecs if i in k.devices) for i in range(5)]
        self._fallback = next((k for k in self._codecs if k.name == "dbc"), None)
        self._mark = self._by_dev[1]  # the fins' protocol carries the step mark (heartbeat)
        self._esc = _Esc(config.esc_status_period, config.ambient_temp)
        self._fins = tuple(_Fin(i, config.fin_status_period) for i in (1, 2, 3, 4))
        self._devices: tuple[_Device, ...] = (self._esc, *self._fins)
        if initial is not None:
            self._esc.n = self._esc.setpoint = float(initial.n)
            for fin, a in zip(self._fins, mix_fins(initial.delta_s, initial.delta_r)):
                fin.angle = fin.setpoint = float(a)
        self._by_name = {d.name: d for d in self._devices}
        # (release, seq, dev, frames)
        self._late: list[tuple[float, int, str, list[WireFrame]]] = []
        self._late_seq = 0
        self._replies: list[WireFrame] = []  # service answers, sent with the next poll
        self._t: float | None = None
        names = ["rx.heartbeat", "rx.ignored", "rx.esc.clamped_direction",
                 "rx.esc.clamped_speed", "rx.service_answered", "rx.service_silenced"]
        if self._fallback is None:
            names.append("rx.foreign")
        for d in DEVICES:
            names += [f"rx.{d}.commands", f"rx.{d}.silenced", f"status.{d}.sent",
                      f"status.{d}.suppressed", f"status.{d}.corrupted",
                      f"status.{d}.dropped_on_mode_change", f"watchdog.{d}.trips"]
        self._c = dict.fromkeys(names, 0)
        for name, spec in config.faults.items():
            self._by_name[name].fault = spec
        if t0 is not None:
            self._boot(_finite_time(t0))

    # ------------------------------------------------------------------ config / faults

    @property
    def config(self) -> DeviceConfig:
        return self._cfg

    @property
    def faults(self) -> dict[str, FaultSpec]:
        return {d.name: d.fault for d in self._devices}

    @property
    def counters(self) -> dict[str, int]:
        """Counters (live dict; the command decoder's entries refreshed on access)."""
        c = self._c
        for codec in self._codecs:
            for k, v in codec.rx_counters().items():
                c[f"rx.{k}"] = v
        return c

    @property
    def profile(self) -> Profile:
        return self._profile

    def is_step_mark(self, arbitration_id: int, data: bytes,
                     is_extended_id: bool = False) -> bool:
        """The frame is the driver's heartbeat in the fins' protocol (the lockstep shell's
        end-of-step mark). Pure classification: nothing is decoded or counted."""
        return self._mark.is_step_mark(arbitration_id, data, bool(is_extended_id))

    def set_fault(self, device: str, mode: str = "none", *, t: float | None = None,
                  **params: Any) -> None:
        """Put ``device`` (esc, fin1..fin4) in fault ``mode`` from time ``t`` (default: the
        last time the bank was advanced to); ``mode="none"`` clears it. Status frames of that
        device still queued by ``late_reply`` are discarded (they would arrive out of order).
        Unknown device/mode/parameter -> :class:`DeviceConfigError`; the previous fault stays.
        """
        if not isinstance(device, str):
            raise DeviceConfigError(f"unknown device {device!r}")
        if not isinstance(mode, str):
            raise DeviceConfigError(f"fault mode must be a name, got {mode!r}")
        spec = _fault_spec(device, {"mode": mode, **params})
        if t is not None:
            self.advance(_finite_time(t))
        dev = self._by_name[device]
        if self._late and any(e[2] == device for e in self._late):
            kept = [e for e in self._late if e[2] != device]
            self._c[f"status.{device}.dropped_on_mode_change"] += len(self._late) - len(kept)
            heapq.heapify(kept)
            self._late = kept
        if spec.mode == "overtemp" and isinstance(dev, _Esc):
            dev.ot_t0 = self._t if self._t is not None else 0.0
            dev.ot_temp0 = dev.temp
        dev.fault = spec

    # ------------------------------------------------------------------ time

    def _boot(self, t: float) -> None:
        self._t = t
        for d in self._devices:
            d.boot = d.next_status = t
            d.slot = 0
            d.wd_at = t + self._cfg.watchdog_timeout
        if self._esc.fault.mode == "overtemp":
            self._esc.ot_t0 = t

    def advance(self, t: float) -> None:
        """Integrate every device from the last time to ``t`` (s); earlier times are ignored."""
        t = _finite_time(t)
        if self._t is None:
            self._boot(t)
            return
        t0 = self._t
        if t <= t0:
            return
        esc = self._esc
        n, temp, expired = self._esc_evolve(esc, t0, t)
        if expired and not esc.expired:
            self._c["watchdog.esc.trips"] += 1
        esc.n, esc.temp, esc.expired = n, temp, expired
        for f in self._fins:
            angle, expired = self._fin_evolve(f, t0, t)
            if expired and not f.expired:
                self._c[f"watchdog.{f.name}.trips"] += 1
            f.angle, f.expired = angle, expired
        self._t = t

    def _esc_target(self, esc: _Esc, expired: bool, temp: float) -> float:
        cfg = self._cfg
        target = 0.0 if expired else esc.setpoint
        if temp >= cfg.cutoff_temp:
            return 0.0
        if temp >= cfg.derate_temp:
            return target * cfg.derate_fraction
        return target

    def _esc_current(self, n: float) -> float:
        cfg = self._cfg
        x = abs(n) / cfg.rpm_ref
        return cfg.current_idle + cfg.current_ref * x * x * x

    def _esc_evolve(self, esc: _Esc, t0: float, t1: float) -> tuple[float, float, bool]:
        """(n, temperature, watchdog expired) at t1 from the state at t0; no side effects."""
        cfg = self._cfg
        p = cfg.actuators
        n, temp, expired = esc.n, esc.temp, esc.expired
        mode = esc.fault.mode
        overtemp = mode == "overtemp"
        stuck = mode == "stuck"
        t = t0
        while t < t1:
            te = t1
            if not expired and esc.wd_at < te:
                te = max(esc.wd_at, t)
            if overtemp:
                ramp = esc.fault.ramp
                for thr in (cfg.derate_temp, cfg.cutoff_temp):
                    tc = esc.ot_t0 + (thr - esc.ot_temp0) / ramp
                    if t < tc < te:
                        te = tc
                # the segment's derating level, from its midpoint (robust at the crossings)
                t_mid = 0.5 * (t + te)
                level_temp = esc.ot_temp0 + ramp * (t_mid - esc.ot_t0)
            else:
                level_temp = temp
            dt = te - t
            n0 = n
            if not stuck:
                n = lag_rate(n, self._esc_target(esc, expired, level_temp), p.thruster_tau,
                             p.thruster_rate, dt)
            if overtemp:
                temp = esc.ot_temp0 + esc.fault.ramp * (te - esc.ot_t0)
            else:  # I² by the trapezoid over pieces of at most THERMAL_STEP: a long
                # interval (the shaft spinning down after a watchdog) is not one straight line
                pieces = max(1, math.ceil(dt / THERMAL_STEP - 1e-9))
                h = dt / pieces
                target = None if stuck else self._esc_target(esc, expired, level_temp)
                na, ia = n0, self._esc_current(n0)
                decay = math.exp(-h / cfg.thermal_tau)
                for j in range(pieces):
                    nb = n if j == pieces - 1 or target is None else lag_rate(
                        na, target, p.thruster_tau, p.thruster_rate, h)
                    ib = self._esc_current(nb)
                    t_ss = cfg.ambient_temp + cfg.temp_rise_per_amp2 * 0.5 * (ia * ia + ib * ib)
                    temp = t_ss + (temp - t_ss) * decay
                    na, ia = nb, ib
            t = te
            if not expired and t >= esc.wd_at:
                expired = True
        return n, temp, expired

    def _fin_evolve(self, fin: _Fin, t0: float, t1: float) -> tuple[float, bool]:
        """(angle, watchdog expired) at t1 from the state at t0; no side effects."""
        p = self._cfg.actuators
        angle, expired = fin.angle, fin.expired
        stuck = fin.fault.mode == "stuck"
        fm = p.fin_max
        t = t0
        while t < t1:
            te = t1
            if not expired and fin.wd_at < te:
                te = max(fin.wd_at, t)
            if not stuck:
                target = 0.0 if expired else min(max(fin.setpoint, -fm), fm)
                angle = lag_rate(angle, target, p.fin_tau, p.fin_rate, te - t)
            t = te
            if not expired and t >= fin.wd_at:
                expired = True
        return angle, expired

    def next_deadline(self) -> float:
        """Earliest time (s) a status frame is due (or a delayed one released); ``-inf``
        before the first call, ``inf`` if no device replies."""
        if self._t is None:
            return -math.inf
        if self._replies:
            return self._t
        d = math.inf
        for dev in self._devices:
            if dev.fault.mode not in _SILENT_MODES and dev.next_status < d:
                d = dev.next_status
        if self._late and self._late[0][0] < d:
            d = self._late[0][0]
        return d

    # ------------------------------------------------------------------ frames

    def on_frame(self, t: float, arbitration_id: int, data: bytes,
                 is_extended_id: bool = False) -> str | None:
        """A frame heard at time ``t`` (s). Returns the device that accepted it as a command
        (the first one, for a DroneCAN ArrayCommand that sets several), else None (rejected
        frames are counted by the protocol's decoder, see :attr:`counters`)."""
        self.advance(t)
        t = self._t  # type: ignore[assignment]
        c = self._c
        ext = bool(is_extended_id)
        codec: DeviceCodec | None
        for codec in self._codecs:
            if codec.claims(arbitration_id, ext):
                break
        else:
            codec = self._fallback
        if codec is None:
            c["rx.foreign"] += 1
            return None
        idx = codec.peek_device(arbitration_id, ext)
        if idx is not None and self._devices[idx].fault.mode == "bus_silence":
            c[f"rx.{DEVICES[idx]}.silenced"] += 1
            return None
        rx = codec.decode(t, arbitration_id, data, ext)
        if rx is None:
            return None
        if rx.replies:  # a service request (GetNodeInfo): answered unless its devices are mute
            if all(self._devices[i].fault.mode in _SILENT_MODES for i in rx.reply_for):
                c["rx.service_silenced"] += 1
            else:
                c["rx.service_answered"] += 1
                self._replies.extend(rx.replies)
            return None
        if not rx.commands:
            if not rx.partial:
                c["rx.heartbeat" if rx.heartbeat else "rx.ignored"] += 1
            return None
        first = None
        for i, value, enable in rx.commands:
            dev = self._devices[i]
            if dev.fault.mode == "bus_silence":
                c[f"rx.{dev.name}.silenced"] += 1
                continue
            value = self._ceiling(dev, value) if enable else 0.0
            dev.setpoint = value
            dev.expired = False
            dev.wd_at = t + self._cfg.watchdog_timeout
            c[f"rx.{dev.name}.commands"] += 1
            first = first or dev.name
        return first

    def _ceiling(self, dev: _Device, value: float) -> float:
        """A setpoint as the device hardware takes it: a forward-only ESC makes a reverse
        one 0, and no ESC goes past the speed it is configured for (a servo's mechanical
        stop is in its dynamics). Counted: obeying a command beyond them is what a second
        transmitter on the bus would get."""
        cfg = self._cfg
        if dev.name != "esc" or not math.isfinite(value):
            return value
        if value < 0.0 and not cfg.esc_reverse:
            self._c["rx.esc.clamped_direction"] += 1
            return 0.0
        if abs(value) > cfg.esc_n_max:
            self._c["rx.esc.clamped_speed"] += 1
            return math.copysign(cfg.esc_n_max, value)
        return value

    def poll(self, t: float) -> list[tuple[int, bytes]]:
        """Advance to ``t`` and return the status frames due by then, oldest first, as
        (id, data): the standard-id view for the DBC profile (see :meth:`poll_frames`)."""
        return [(f.arbitration_id, f.data) for f in self.poll_frames(t)]

    def poll_frames(self, t: float) -> list[WireFrame]:
        """Advance to ``t`` and return the frames due by then, oldest first, with their id
        kind (extended for DroneCAN and VESC)."""
        self.advance(t)
        t = self._t  # type: ignore[assignment]
        c = self._c
        out: list[WireFrame] = self._replies
        self._replies = []
        silent = frozenset(d.idx for d in self._devices if d.fault.mode in _SILENT_MODES)
        faults = None
        for codec in self._codecs:
            if codec.name != "dbc":
                if faults is None:
                    faults = {d.idx: self._faults(d) for d in self._devices}
                out += codec.housekeeping(t, faults, silent)
        late = self._late
        te = t + _EPS
        while late and late[0][0] <= te:
            out += heapq.heappop(late)[3]
        for dev in self._devices:
            if te < dev.next_status:
                continue
            # the next slot after t (a late poll skips the missed ones)
            p = dev.period
            slot = max(dev.slot + 1, math.floor((te - dev.boot) / p) + 1)
            nxt = dev.boot + slot * p
            if nxt <= te:
                slot += 1
                nxt = dev.boot + slot * p
            dev.slot, dev.next_status = slot, nxt
            mode = dev.fault.mode
            if mode in _SILENT_MODES:
                c[f"status.{dev.name}.suppressed"] += 1
                continue
            frames = self._status_frame(dev)
            c[f"status.{dev.name}.sent"] += 1
            if mode == "late_reply":
                heapq.heappush(late, (t + dev.fault.delay, self._late_seq, dev.name, frames))
                self._late_seq += 1
            else:
                out += frames
        return out

    def _faults(self, dev: _Device) -> tuple[bool, ...]:
        """The fault bits a device reports now: ESC (overtemp, overcurrent, undervoltage,
        stall, watchdog), fin (stuck, overload, watchdog)."""
        spec = dev.fault
        stuck = spec.mode == "stuck" and not spec.silent
        if isinstance(dev, _Esc):
            cfg = self._cfg
            cur = self._esc_current(dev.n)
            volt = cfg.voltage_nominal - cfg.internal_resistance * cur
            return (dev.temp >= cfg.derate_temp, cur > cfg.overcurrent_limit,
                    volt < cfg.undervoltage_limit, stuck, dev.expired)
        return (stuck, False, dev.expired)

    def _status_frame(self, dev: _Device) -> list[WireFrame]:
        spec = dev.fault
        codec = self._by_dev[dev.idx]
        rng = self._rng
        corrupt = spec.mode == "corrupt" and rng.random() < spec.prob
        kind = spec.corrupt
        if corrupt and kind == "random":
            kind = "checksum" if rng.random() < 0.5 else "counter"
        if corrupt and kind == "counter" and not codec.can_repeat(dev.idx):
            kind = "checksum"  # nothing accepted yet: a repeat is not possible
        how = kind if corrupt else None
        faults = self._faults(dev)
        t = self._t if self._t is not None else 0.0
        if isinstance(dev, _Esc):
            cfg = self._cfg
            cur = self._esc_current(dev.n)
            volt = cfg.voltage_nominal - cfg.internal_resistance * cur
            frames = codec.esc_status(t, dev.n, cur, volt, dev.temp, faults, how, rng)
        else:
            assert isinstance(dev, _Fin)
            frames = codec.fin_status(t, dev.index, dev.angle, faults, how, rng)
        if corrupt:
            self._c[f"status.{dev.name}.corrupted"] += 1
        return frames

    # ------------------------------------------------------------------ physical outputs

    def actuators(self, t: float) -> Actuators:
        """Physical (n rpm, delta_s rad, delta_r rad) at ``t`` (s), fins unmixed. Does not
        change the bank: a plant integrator may ask at any t >= the last advanced time
        (earlier times give the state at that last time)."""
        t = _finite_time(t)
        t0 = self._t
        if t0 is None or t <= t0:
            n = self._esc.n
            angles = [f.angle for f in self._fins]
        else:
            n = self._esc_evolve(self._esc, t0, t)[0]
            angles = [self._fin_evolve(f, t0, t)[0] for f in self._fins]
        ds, dr = unmix_fins(*angles)
        return Actuators(n, ds, dr)

    def snapshot(self) -> BankSnapshot:
        """Every device's state at the last advanced time (for tests, logs, the plant)."""
        cfg = self._cfg
        esc = self._esc
        cur = self._esc_current(esc.n)
        es = EscSnapshot(esc.n, esc.setpoint, self._esc_target(esc, esc.expired, esc.temp), cur,
                         cfg.voltage_nominal - cfg.internal_resistance * cur, esc.temp,
                         esc.expired, esc.temp >= cfg.derate_temp, esc.fault.mode)
        fm = cfg.actuators.fin_max
        fins = tuple(
            FinSnapshot(f.angle, f.setpoint,
                        0.0 if f.expired else min(max(f.setpoint, -fm), fm),
                        f.expired, f.fault.mode)
            for f in self._fins
        )
        return BankSnapshot(self._t if self._t is not None else math.nan, es, fins)


def _finite_time(t: Any) -> float:
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
        raise ValueError(f"time must be a finite number of seconds, got {t!r}")
    return float(t)
