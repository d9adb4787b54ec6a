"""Actuator driver core: controller command -> limits -> CAN frames, watchdog, heartbeat, feedback.

Pure: no bus, no clock, no threads. Time ``t`` (s) is an argument of every call, so a thin
Zenoh/CAN shell runs it on wall time and ``hil sim`` runs the same object in simulated time.

Per controller command (:meth:`ActuatorDriver.command`), in this order:

1. inputs that are absent (None), not real numbers (bools included) or not finite (NaN, inf,
   an int too large for a float) are **rejected**: counted per reason, no frame, the previous
   output stands and the watchdog keeps running;
2. the fins are mixed (``fin_mix``, default :func:`drivers.codec.mix_fins`), then
   :func:`~drivers.limits.limit_thruster` runs on n and :func:`~drivers.limits.limit_fin` on
   each of the four fin angles, over the actual elapsed time since the previous output;
3. each output is put on the wire grid (0.1 rev/min, 0.01 deg) rounding **toward zero**, so
   a value on the wire never exceeds a magnitude limit; the rate error this adds is below one
   resolution step between two frames;
4. the setpoints are encoded by the protocol profile (``protocol=``, :mod:`drivers.protocol`;
   default the rig's DBC: ESC_Command and FIN1..4_Command by
   :class:`~drivers.codec.FrameEncoder`) and submitted to the
   :class:`~drivers.jitter.JitterSchedule` (no delay unless configured).

The protocol changes only the frames and the addressing: DroneCAN (``esc.RPMCommand`` /
``RawCommand``, ``actuator.ArrayCommand``, ``NodeStatus`` as the heartbeat) or VESC
(``SET_RPM`` in ERPM, no heartbeat) put the same limited values on their own wire grids
(integer rev/min, float16 rad, 1/pole_pairs rev/min), again rounding toward zero.

:meth:`ActuatorDriver.poll` releases due frames and runs the time-driven parts: the watchdog
(no valid command for ``watchdog_timeout`` -> neutral, i.e. 0 rpm and fins 0, sent *through the
limiter* every ``neutral_period``, so the outputs ramp down) and ``Driver_Heartbeat`` every
``heartbeat_period``. :meth:`ActuatorDriver.next_deadline` says when to call it next.

What holds on the wire, for every frame id (tests/test_driver.py checks it by decoding with
cantools): |value| <= the magnitude limit; for two consecutive frames of one id,
|Δvalue| <= rate_max * Δt + one resolution step, where Δt is the time between the *commands*
that produced them (``OutFrame.t_submit``). Without jitter the release time is that time.
With jitter, frames of one id are never reordered, but delays change the spacing and a
dropped frame makes the next step span a longer interval: the bound holds on command times,
not on release times. Lowering a limit at run time below the present output makes that
channel ramp down at its rate limit (a step would break the rate limit).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace
from numbers import Real
from typing import Any, Mapping, NamedTuple

from drivers.codec import (
    CHANNEL_BITS,
    Ceilings,
    DriverState,
    fin_command_name,
    hardware_ceilings,
    mix_fins,
    unmix_fins,
    wire_field,
)
from drivers.jitter import JitterConfig, JitterConfigError, JitterSchedule, JitterStats
from drivers.limits import (
    ChannelState,
    FinLimits,
    Limit,
    LimitConfigError,
    ThrusterLimits,
    ThrusterState,
    limit_fin,
    limit_thruster,
    table_kwargs,
)
from drivers.protocol import DriverCodec, Profile, ProtocolConfigError, RxEvent, make_profile

__all__ = [
    "CHANNELS",
    "DEFAULT_FIN_MIX",
    "ChannelFlags",
    "CommandResult",
    "DriverConfig",
    "DriverConfigError",
    "EscFaults",
    "Feedback",
    "FinFaults",
    "OutFrame",
    "ActuatorDriver",
    "RxEvent",
]

# Channel names used in counters ("limits.<channel>.<limit>") and in ChannelFlags.
CHANNELS = ("thruster", "fin1", "fin2", "fin3", "fin4")
_CHANNEL_BIT = (CHANNEL_BITS["ESC"], CHANNEL_BITS["FIN1"], CHANNEL_BITS["FIN2"],
                CHANNEL_BITS["FIN3"], CHANNEL_BITS["FIN4"])
_DEVICES = ("esc", "fin1", "fin2", "fin3", "fin4")
_LIMIT_BITS = tuple(f for f in Limit if f and f is not Limit.NONFINITE)


def _limit_name(bit: Limit) -> str:
    assert bit.name is not None  # a member of the class (not a combination) has a name
    return bit.name.lower()


_isfinite = math.isfinite
# A poll within this of a deadline counts as on it: float time grids do not add up exactly
# (3 * 0.1 != 0.3), and a shell polling on its own grid must not miss a slot by 1e-17 s.
_EPS = 1e-9  # s


BUS_CONFLICT_POLICIES = ("neutral", "report")
# the status plausibility check: a device's status may move as fast as the device can over
# the time since its previous one plus this much (delivery jitter: a status sampled late and
# the next on time), and a little more (a fraction of the limit) for sensor noise
STATUS_SLACK_S = 0.1
STATUS_TOLERANCE = 0.02
# a status whose rolling counter does not follow its predecessor's is not used (a lost frame
# costs the one after it; a second sender's frame, interleaved, is never taken), and a stream
# whose counter jumped this often in its last COUNTER_WINDOW frames is implausible (a lost
# frame now and then jumps it once; two senders interleaved, nearly every frame)
COUNTER_JUMPS = 4
COUNTER_WINDOW = 16
# statuses after a jump, each within reach of the one before it and in counter order, spanning
# at least STATUS_STREAK_S (three lockstep steps, 15 statuses at 50 Hz), after which the
# device is believed to be where they say (it really moved: a reboot, a trip); a status within
# reach of where it was ends the streak
STATUS_STREAK = 3
STATUS_STREAK_S = 0.3
# how far a device may have moved since its previous status grows with the time between
# them up to this much: past it (a silence: the device's process stalled, or the whole
# machine), a status far from where the device was is a jump, believed only after the
# streak; a stream of its own rolling counter says nothing of who sent it (a burst of another
# sender's statuses after a stall runs through every counter value in 16 frames)
STATUS_AGE_CAP_S = 0.2


class DriverConfigError(ValueError):
    """A driver configuration that cannot be used (the message names the field)."""


# --------------------------------------------------------------------------- ceilings


# --------------------------------------------------------------------------- config


def _mix_matrix() -> tuple[tuple[float, float], ...]:
    # Rows (d fin / d delta_s, d fin / d delta_r) of the codec's (linear) mixing.
    a, b = mix_fins(1.0, 0.0), mix_fins(0.0, 1.0)
    return tuple((float(a[k]), float(b[k])) for k in range(4))


DEFAULT_FIN_MIX = _mix_matrix()  # FIN1..FIN4 rows of (coefficient on delta_s, on delta_r)


def _positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, Real):
        raise DriverConfigError(f"{name} must be a number of seconds > 0, got {value!r}")
    v = float(value)
    if not (_isfinite(v) and v > 0.0):
        raise DriverConfigError(f"{name} must be finite and > 0 s, got {value!r}")
    return v


def _check_mix(value: Any) -> tuple[tuple[float, float], ...]:
    try:
        rows = tuple(tuple(r) for r in value)
    except TypeError:
        raise DriverConfigError(f"fin_mix must be 4 rows of 2 numbers, got {value!r}") from None
    if len(rows) != 4 or any(len(r) != 2 for r in rows):
        raise DriverConfigError(f"fin_mix must be 4 rows (FIN1..FIN4) of 2 numbers, got {value!r}")
    out = []
    for k, r in enumerate(rows):
        for x in r:
            if isinstance(x, bool) or not isinstance(x, Real) or not _isfinite(float(x)):
                raise DriverConfigError(f"fin_mix[{k}] must hold finite numbers, got {r!r}")
        out.append((float(r[0]), float(r[1])))
    if _pinv(out) is None:
        raise DriverConfigError(
            "fin_mix must let delta_s and delta_r be recovered from the four fins (rank 2)"
        )
    return tuple(out)


def _pinv(rows: Any) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
    """Least-squares unmixing (A^T A)^-1 A^T of a 4x2 mixing matrix; None if singular."""
    s00 = sum(a * a for a, _ in rows)
    s01 = sum(a * b for a, b in rows)
    s11 = sum(b * b for _, b in rows)
    det = s00 * s11 - s01 * s01
    if not det > 1e-12 * max(s00 * s11, 1e-300):
        return None
    i00, i01, i11 = s11 / det, -s01 / det, s00 / det
    return (
        tuple(i00 * a + i01 * b for a, b in rows),
        tuple(i01 * a + i11 * b for a, b in rows),
    )


@dataclass(frozen=True)
class DriverConfig:
    """Validated driver settings. Times in seconds.

    ``watchdog_timeout``: no valid command for this long -> neutral (3 periods at 10 Hz);
    ``neutral_period``: neutral is re-sent this often while the watchdog holds;
    ``heartbeat_period``: Driver_Heartbeat cadence; ``status_timeout``: device feedback older
    than this is stale; ``max_command_age``: a command whose age (given by the caller: the
    time since its navigation sample was taken) exceeds this is refused as ``stale_age`` —
    a stalled driver must not replay the commands queued meanwhile (``inf``: no bound);
    ``fin_mix``: FIN1..4 rows of (coefficient on δ_s, on δ_r), default the
    codec's mixing. Limits must stay within :func:`hardware_ceilings`.

    ``on_bus_conflict``: what the driver does when a frame only it may send (its command
    ids, its heartbeat, its node id) comes from the bus — another transmitter is commanding
    its devices: ``neutral`` (default) latches the conflict, refuses every later command
    (``rejected.bus_conflict``) and ramps to neutral as on a stop; ``report`` only counts and
    flags it. ``status_n_max`` (rev/min), ``status_ndot_max`` (rev/min/s), ``status_fin_max``
    (rad), ``status_fin_rate`` (rad/s): what the devices can physically do (inf: unchecked);
    a status beyond them, or moving faster than them since the device's previous status, is
    implausible and not used (``feedback.implausible``), as is a status stream whose rolling
    counter jumps too often (two senders interleaved).
    """

    thruster: ThrusterLimits = ThrusterLimits()
    fins: FinLimits = FinLimits()
    watchdog_timeout: float = 0.3
    heartbeat_period: float = 0.1
    status_timeout: float = 0.5
    neutral_period: float = 0.1
    max_command_age: float = 0.25  # s: 2.5 control periods
    fin_mix: tuple[tuple[float, float], ...] = DEFAULT_FIN_MIX
    on_bus_conflict: str = "neutral"
    status_n_max: float = math.inf
    status_ndot_max: float = math.inf
    status_fin_max: float = math.inf
    status_fin_rate: float = math.inf

    def __post_init__(self) -> None:
        if not isinstance(self.thruster, ThrusterLimits):
            raise DriverConfigError(f"thruster must be a ThrusterLimits, got {self.thruster!r}")
        if not isinstance(self.fins, FinLimits):
            raise DriverConfigError(f"fins must be a FinLimits, got {self.fins!r}")
        ceil = hardware_ceilings()
        if self.thruster.n_max > ceil.n_max:
            raise DriverConfigError(
                f"thruster.n_max = {self.thruster.n_max!r} rev/min exceeds the hardware ceiling "
                f"{ceil.n_max:g} rev/min (auv.dbc ESC_Command.RPM_Setpoint range)"
            )
        if self.fins.delta_max > ceil.delta_max:
            raise DriverConfigError(
                f"fins.delta_max = {self.fins.delta_max!r} rad "
                f"({math.degrees(self.fins.delta_max):.4g} deg) exceeds the hardware ceiling "
                f"{ceil.delta_max:.6g} rad ({math.degrees(ceil.delta_max):g} deg, auv.dbc "
                "FINk_Command.Angle range)"
            )
        for name in ("watchdog_timeout", "heartbeat_period", "status_timeout", "neutral_period"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        age = self.max_command_age  # inf: no bound (hosts without a shared clock)
        if isinstance(age, bool) or not isinstance(age, Real) or not float(age) > 0.0:
            raise DriverConfigError(f"max_command_age must be > 0 s or inf, got {age!r}")
        object.__setattr__(self, "max_command_age", float(age))
        object.__setattr__(self, "fin_mix", _check_mix(self.fin_mix))
        if self.on_bus_conflict not in BUS_CONFLICT_POLICIES:
            raise DriverConfigError(f"on_bus_conflict must be one of {BUS_CONFLICT_POLICIES}, "
                                    f"got {self.on_bus_conflict!r}")
        for name in ("status_n_max", "status_ndot_max", "status_fin_max", "status_fin_rate"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, Real) or not float(v) > 0.0:
                raise DriverConfigError(f"{name} must be > 0 or inf, got {v!r}")
            object.__setattr__(self, name, float(v))

    @property
    def neutral_time(self) -> float:
        """s a stop takes at most to ramp every output from its limit to 0 at the rate limits,
        plus two neutral resends (the driver's stop budget; the launcher waits for it)."""
        thr, fins = self.thruster, self.fins
        return max(thr.n_max / thr.ndot_max, fins.delta_max / fins.rate_max) \
            + 2 * self.neutral_period

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> DriverConfig:
        """Build from plain data (e.g. TOML): ``thruster`` / ``fins`` may be tables of the
        limit fields. Unknown keys, at either level, raise :class:`DriverConfigError`."""
        kwargs = table_kwargs(cls, d, "driver config", DriverConfigError)
        for key in ("thruster", "fins"):
            if key in kwargs:
                kwargs[key] = _limits_from(key, kwargs[key])
        return cls(**kwargs)


def _limits_from(key: str, value: Any) -> ThrusterLimits | FinLimits:
    lcls = ThrusterLimits if key == "thruster" else FinLimits
    if isinstance(value, lcls):
        return value
    if not isinstance(value, Mapping):
        raise DriverConfigError(f"{key} must be a {lcls.__name__} or a table, got {value!r}")
    kwargs = table_kwargs(lcls, value, key, DriverConfigError)
    try:
        return lcls(**kwargs)
    except (LimitConfigError, TypeError) as e:
        raise DriverConfigError(f"{key}: {e}") from None


# --------------------------------------------------------------------------- value objects


class ChannelFlags(NamedTuple):
    """Limit flags of one command, per channel."""

    thruster: Limit = Limit.NONE
    fin1: Limit = Limit.NONE
    fin2: Limit = Limit.NONE
    fin3: Limit = Limit.NONE
    fin4: Limit = Limit.NONE

    @property
    def combined(self) -> Limit:
        """OR over the channels (Driver_Heartbeat.Limit_Flags)."""
        a, b, c, d, e = self
        return Limit(int(a) | int(b) | int(c) | int(d) | int(e))

    @property
    def channel_bits(self) -> int:
        """Channels with any flag, as ``CHANNEL_BITS`` (Driver_Heartbeat.Limited_Channels)."""
        return sum(bit for bit, f in zip(_CHANNEL_BIT, self) if f)


_NO_FLAGS = ChannelFlags()


class CommandResult(NamedTuple):
    """Outcome of one controller command. ``n`` (rev/min), ``delta_s``, ``delta_r`` (rad) and
    ``fins`` (FIN1..4, rad) are the outputs in force afterwards, exactly as on the wire (the
    previous ones if the command was rejected); ``reason`` is "" when accepted."""

    t: float
    accepted: bool
    reason: str
    n: float
    delta_s: float
    delta_r: float
    fins: tuple[float, float, float, float]
    flags: ChannelFlags
    seq: int | None = None

    @property
    def limited(self) -> bool:
        return any(self.flags)

    # Per controller channel (n, delta_s, delta_r), by fin role (codec.FIN_ROLES): FIN1/FIN2
    # are the rudder fins, FIN3/FIN4 the stern planes.
    @property
    def flags_n(self) -> Limit:
        return self.flags.thruster

    @property
    def flags_s(self) -> Limit:
        return Limit(int(self.flags.fin3) | int(self.flags.fin4))

    @property
    def flags_r(self) -> Limit:
        return Limit(int(self.flags.fin1) | int(self.flags.fin2))


class OutFrame(NamedTuple):
    """A frame to put on the bus: release time (s), id, data bytes (8 for the DBC), ``kind``
    ("command", "neutral" or "heartbeat"), ``t_submit``, the time the driver produced it,
    and ``is_extended_id`` (29-bit id: DroneCAN, VESC)."""

    t_release: float
    arbitration_id: int
    data: bytes
    kind: str
    t_submit: float
    is_extended_id: bool = False


class EscFaults(NamedTuple):
    overtemp: bool = False
    overcurrent: bool = False
    undervoltage: bool = False
    stall: bool = False
    watchdog: bool = False


class FinFaults(NamedTuple):
    stuck: bool = False
    overload: bool = False
    watchdog: bool = False


class Feedback(NamedTuple):
    """Latest device status as seen at time ``t``; None where a device was never heard.

    ``age`` / ``stale`` are per device (ESC, FIN1..4): seconds since its last accepted status
    frame, stale when older than ``status_timeout`` or never heard.
    """

    t: float
    n: float | None  # rev/min
    current: float | None  # A
    voltage: float | None  # V
    temperature: float | None  # degC
    esc_faults: EscFaults
    fin_angles: tuple[float | None, ...]  # FIN1..4, rad
    fin_faults: tuple[FinFaults, ...]
    delta_s: float | None  # rad, unmixed from the fins
    delta_r: float | None
    age: tuple[float | None, ...]
    stale: tuple[bool, ...]

    @property
    def any_fault(self) -> bool:
        return any(self.esc_faults) or any(any(f) for f in self.fin_faults)

    @property
    def any_stale(self) -> bool:
        return any(self.stale)

    def fault_bits(self) -> dict[str, int]:
        """Fault bits per device: ESC bit0 overtemp, bit1 overcurrent, bit2 undervoltage,
        bit3 stall, bit4 watchdog; fins bit0 stuck, bit1 overload, bit2 watchdog."""
        out = {"esc": sum(1 << i for i, b in enumerate(self.esc_faults) if b)}
        for k, ff in enumerate(self.fin_faults):
            out[f"fin{k + 1}"] = sum(1 << i for i, b in enumerate(ff) if b)
        return out

    def as_message(self, t: float | None = None, k: int = -1) -> dict[str, Any]:
        """Fields of the rig's ``feedback`` message (hil/transport/messages.py); NaN = never
        heard."""
        nan = math.nan

        def f(x: float | None) -> float:
            return nan if x is None else float(x)

        return {
            "k": k,
            "t": self.t if t is None else t,
            "n": f(self.n),
            "delta_s": f(self.delta_s),
            "delta_r": f(self.delta_r),
            "fins": [f(a) for a in self.fin_angles],
            "current": f(self.current),
            "voltage": f(self.voltage),
            "temperature": f(self.temperature),
            "faults": self.fault_bits(),
            "stale": self.any_stale,
        }


def _jitter_config(cfg: Any) -> JitterConfig:
    if cfg is None:
        return JitterConfig()
    if isinstance(cfg, Mapping):
        try:
            return JitterConfig(**cfg)
        except (JitterConfigError, TypeError) as e:
            raise DriverConfigError(f"jitter: {e}") from None
    if not isinstance(cfg, JitterConfig):
        raise DriverConfigError(f"jitter must be a JitterConfig, a table or None, got {cfg!r}")
    return cfg


def _bad_reason(x: Any) -> str | None:
    if x is None:
        return "absent"
    if isinstance(x, bool) or not isinstance(x, Real):
        return "type"
    try:
        return None if _isfinite(float(x)) else "nonfinite"
    except (OverflowError, TypeError, ValueError):
        return "nonfinite"


# --------------------------------------------------------------------------- driver


class ActuatorDriver:
    """The driver core; see the module docstring for the rules.

    State: ``init`` (no valid command yet: only heartbeats are sent), ``active``,
    ``neutral_watchdog`` (commands timed out; neutral is being sent) and ``fault`` (commands
    fresh, but a device reports a fault bit, or a device heard before has gone stale). The
    state is reported, it does not change the commands: faults are data for the controller.
    Time-driven state changes happen in :meth:`poll`.

    ``seq`` (optional, int): a command whose seq is not above the last accepted one is
    rejected as ``stale_seq`` (a duplicate or reordered message), except in ``init`` /
    ``neutral_watchdog``, where a lower seq is taken as a restarted controller.
    """

    def __init__(
        self,
        config: DriverConfig | None = None,
        jitter: JitterConfig | Mapping[str, Any] | None = None,
        initial: tuple[float, float, float] | None = None,
        protocol: Profile | Mapping[str, Any] | str | None = None,
        jitter_heartbeat: bool = True,
    ) -> None:
        """``initial`` = (n, delta_s, delta_r) the actuators are at when the driver starts
        (the limiter ramps from there); default at rest. ``protocol``: what each device
        speaks (a :class:`drivers.protocol.Profile`, a ``protocol`` table, a name, or None
        for the rig's DBC). ``jitter_heartbeat=False``: heartbeats bypass the jitter schedule
        (released when produced, after the step's other frames) — the lockstep rig's step
        mark, which must close the step it belongs to; commands are still delayed."""
        if config is None:
            config = DriverConfig()
        if not isinstance(config, DriverConfig):
            raise DriverConfigError(f"config must be a DriverConfig, got {config!r}")
        wire = {wire_field(fin_command_name(i), "Angle")[1:] for i in (1, 2, 3, 4)}
        if len(wire) != 1:  # the DBC quantization is shared by the four fins
            raise DriverConfigError("auv.dbc: the four FINk_Command.Angle fields must match")
        try:
            self._profile = make_profile(protocol)
            codecs = self._profile.driver_codecs()
        except ProtocolConfigError as e:
            raise DriverConfigError(str(e)) from None
        self._codecs = codecs
        self._esc_codec = next(k for k in codecs if 0 in k.devices)
        self._fin_codec = next(k for k in codecs if 1 in k.devices)
        # frames no codec claims go to the DBC codec (it counts unknown ids), if there is one
        self._fallback = next((k for k in codecs if k.name == "dbc"), None)
        self._foreign = 0
        we, wf = self._esc_codec.wire(), self._fin_codec.wire()
        # each codec carries its devices: the ESC's has the ESC fields, the fins' the fin ones
        assert we.n_max is not None and we.n_resolution is not None
        assert wf.delta_max is not None and wf.delta_resolution is not None
        ceil = Ceilings(we.n_max, wf.delta_max, we.n_resolution, wf.delta_resolution)
        self._ceil = ceil
        self._qn = self._esc_codec.quantize_n
        self._qf = self._fin_codec.quantize_fin
        self.last_event: RxEvent | None = None

        self._sched = JitterSchedule(_jitter_config(jitter))
        self._jitter_hb = bool(jitter_heartbeat)
        self._apply_config(config)

        n0, s0, r0 = (0.0, 0.0, 0.0) if initial is None else (float(v) for v in initial)
        f1, f2, f3, f4 = (a * s0 + b * r0 for a, b in self._cfg.fin_mix)  # 4 rows (_check_mix)
        fins0 = (f1, f2, f3, f4)
        self._th = ThrusterState(n0, None, None, 0 if n0 == 0 else (1 if n0 > 0 else -1))
        self._fin_st = [ChannelState(a, None) for a in fins0]
        self._out_n = n0
        self._out_fins = fins0
        self._out_s, self._out_r = s0, r0
        self._flags = _NO_FLAGS
        self._state = DriverState.INIT
        self._last_valid_t: float | None = None
        self._wd_deadline = math.inf
        self._tripped = False
        self._stopped = False
        self._next_neutral = math.inf
        self._next_hb: float | None = None
        self._last_seq: int | None = None
        self._rx_t: list[float | None] = [None] * 5
        # when each device's last used status arrived (the bus's timestamp, in this driver's
        # time; the read time where the bus has none): a stalled driver reads old frames now
        self._rx_arrived: list[float | None] = [None] * 5
        self._resync_t = -math.inf  # the limiter's last resync (:meth:`_resync`)
        self._rx_sig: list[Any] = [None] * 5  # drivers.protocol.Status per device
        self._rx_fault = [False] * 5
        # the plausibility check: (t, value, counter) of each device's last status, used or
        # not, and whether each of its last COUNTER_WINDOW counters jumped
        self._rx_last: list[tuple[float, float | None, int | None] | None] = [None] * 5
        self._jumps: list[deque[bool]] = [deque(maxlen=COUNTER_WINDOW) for _ in range(5)]
        # the physics check's reference: where each device was (t, value: its last status
        # within reach of the one before), and how many statuses elsewhere in a row agreed
        # with each other (a device that really moved)
        self._rx_ref: list[tuple[float, float] | None] = [None] * 5
        self._streak = [0] * 5
        self._streak_t0 = [0.0] * 5
        self._halt_reason = "stopped"
        self._conflict_t: float | None = None
        self._sent: dict[tuple[int, bool], deque] = {}  # own frames released, to know echoes

        names = [
            "commands.received", "commands.accepted", "commands.seq_gap",
            "rejected.absent", "rejected.type", "rejected.nonfinite", "rejected.out_of_range",
            "rejected.time",
            "rejected.stale_seq", "rejected.bad_seq", "rejected.stale_age", "rejected.bad_age",
            "rejected.stopped", "rejected.bus_conflict", "bus.conflict_frames", "bus.echoes",
            "frames.produced", "frames.command", "frames.neutral", "frames.heartbeat",
            "frames.sent", "frames.dropped_jitter",
            "watchdog.trips", "watchdog.neutral_commands", "watchdog.recoveries",
            "watchdog.resumed_from_status", "limiter.resyncs", "stops",
            "feedback.accepted", "feedback.rejected", "feedback.ignored",
            "feedback.implausible",
        ]
        names += [f"limits.{ch}.{_limit_name(bit)}" for ch in CHANNELS for bit in _LIMIT_BITS]
        self._c: dict[str, int] = dict.fromkeys(names, 0)
        # per channel: flag value -> counter keys to increment (int lookups, no enum ops)
        self._limit_keys = tuple(
            {v: tuple(f"limits.{ch}.{_limit_name(bit)}" for bit in _LIMIT_BITS if v & bit)
             for v in range(1, 2 * max(Limit))}
            for ch in CHANNELS
        )

    # ------------------------------------------------------------------ configuration

    def _apply_config(self, cfg: DriverConfig) -> None:
        ceil = self._ceil
        if cfg.thruster.n_max > ceil.n_max:
            raise DriverConfigError(
                f"thruster.n_max = {cfg.thruster.n_max!r} rev/min exceeds what the ESC's "
                f"protocol ({self._profile.config.esc}) carries: {ceil.n_max:g} rev/min")
        if cfg.fins.delta_max > ceil.delta_max:
            raise DriverConfigError(
                f"fins.delta_max = {cfg.fins.delta_max!r} rad exceeds what the fins' protocol "
                f"({self._profile.config.fins}) carries: {ceil.delta_max:.6g} rad")
        self._cfg = cfg
        self._default_mix = cfg.fin_mix == DEFAULT_FIN_MIX
        self._stall_gap = max(cfg.watchdog_timeout + cfg.neutral_period, cfg.status_timeout)
        self._unmix = _pinv(cfg.fin_mix)

    @property
    def config(self) -> DriverConfig:
        return self._cfg

    @property
    def profile(self) -> Profile:
        """The protocols the devices speak."""
        return self._profile

    @property
    def ceilings(self) -> Ceilings:
        """What the profile's command frames can carry (commands beyond are garbage)."""
        return self._ceil

    @property
    def jitter(self) -> JitterConfig:
        return self._sched.config

    @property
    def jitter_stats(self) -> JitterStats:
        return self._sched.stats

    def set_limits(
        self,
        thruster: ThrusterLimits | Mapping[str, Any] | None = None,
        fins: FinLimits | Mapping[str, Any] | None = None,
    ) -> None:
        """Replace limits from the next command on; on refusal (DriverConfigError) the old
        ones stay. A lowered magnitude limit is reached by a ramp at the rate limit."""
        changes: dict[str, Any] = {}
        if thruster is not None:
            changes["thruster"] = _limits_from("thruster", thruster)
        if fins is not None:
            changes["fins"] = _limits_from("fins", fins)
        self._apply_config(replace(self._cfg, **changes))

    def set_jitter(self, cfg: JitterConfig | Mapping[str, Any] | None) -> None:
        """Switch the jitter model (None = no delay, no drops) for frames produced from now
        on; pending frames keep their release times and per-id order is kept."""
        self._sched.set_config(_jitter_config(cfg))

    # ------------------------------------------------------------------ read-outs

    @property
    def state(self) -> DriverState:
        """The state as on the bus (Driver_Heartbeat.State)."""
        return self._state

    @property
    def state_name(self) -> str:
        """The state as text: init, active, neutral_watchdog or fault."""
        return self._state.name.lower()

    @property
    def counters(self) -> dict[str, int]:
        """Counters (a live dict; the jitter and decoder entries are refreshed on access)."""
        c = self._c
        st = self._sched.stats
        c["frames.dropped_jitter"] = st.dropped_random + st.dropped_burst + st.dropped_stale
        for cod in self._codecs:
            for k, v in cod.rx_counters().items():
                c[f"rx.{k}"] = v
        if self._fallback is None:
            c["rx.foreign"] = self._foreign
        return c

    @property
    def last_flags(self) -> ChannelFlags:
        return self._flags

    @property
    def outputs(self) -> tuple[float, float, float]:
        """(n rev/min, delta_s rad, delta_r rad) now in force on the wire."""
        return (self._out_n, self._out_s, self._out_r)

    # ------------------------------------------------------------------ commands

    def command(
        self, t: float, n: float, delta_s: float, delta_r: float, seq: int | None = None,
        age: float | None = None,
    ) -> CommandResult:
        """One controller command at time ``t`` (s): n rev/min, delta_s / delta_r rad.

        Rejection reasons (counted as ``rejected.<reason>``, no frame): ``absent`` (None),
        ``type`` (not a real number, or a bool), ``nonfinite`` (NaN, inf, an int beyond
        float range, or a custom mix overflowing), ``out_of_range`` (beyond the hardware
        ceilings of the DBC: no controller asks for that, so it is garbage, not a request to
        limit), ``time`` (bad ``t``), ``stale_seq`` / ``bad_seq`` (see the class docstring),
        ``stale_age`` (``age``, s since the command's navigation sample, above
        ``max_command_age``), ``bad_age`` (``age`` below ``-max_command_age``: from the
        future), ``stopped`` (after :meth:`stop`).
        Requests within the ceilings but beyond the configured limits are limited, not
        rejected.
        """
        c = self._c
        c["commands.received"] += 1
        if self._stopped:
            return self._reject(t, self._halt_reason, (False, False, False), seq)
        if not (type(t) is float and type(n) is float and type(delta_s) is float
                and type(delta_r) is float and _isfinite(t) and _isfinite(n)
                and _isfinite(delta_s) and _isfinite(delta_r)):
            reason = _bad_reason(t) and "time"
            bad = (False, False, False)
            if reason is None:
                rs = (_bad_reason(n), _bad_reason(delta_s), _bad_reason(delta_r))
                reason = next((r for r in rs if r is not None), None)
                bad = (rs[0] is not None, rs[1] is not None, rs[2] is not None)
            if reason is not None:
                return self._reject(t, reason, bad, seq)
            t, n, delta_s, delta_r = float(t), float(n), float(delta_s), float(delta_r)
        ceil = self._ceil
        if abs(n) > ceil.n_max or abs(delta_s) > ceil.delta_max or abs(delta_r) > ceil.delta_max:
            return self._reject(t, "out_of_range", (abs(n) > ceil.n_max,
                                                   abs(delta_s) > ceil.delta_max,
                                                   abs(delta_r) > ceil.delta_max), seq)
        if self._default_mix:
            angles: tuple[float, ...] = mix_fins(delta_s, delta_r)
        else:
            angles = tuple(a * delta_s + b * delta_r for a, b in self._cfg.fin_mix)
            if not all(_isfinite(x) for x in angles):  # the mix overflowed
                return self._reject(t, "nonfinite", (True, True, True), seq)
        if age is not None:  # garbage is counted as garbage first, then a sound one's age
            if not age <= self._cfg.max_command_age:  # NaN is too old too
                return self._reject(t, "stale_age", (False, False, False), seq)
            if age < -self._cfg.max_command_age:  # stamped in the future: a forged clock
                return self._reject(t, "bad_age", (False, False, False), seq)
        if seq is not None:
            if isinstance(seq, bool) or not isinstance(seq, int):
                return self._reject(t, "bad_seq", (False, False, False), seq)
            last = self._last_seq
            if last is not None:
                if seq <= last:
                    if not (self._tripped or self._last_valid_t is None):
                        return self._reject(t, "stale_seq", (False, False, False), seq)
                elif seq != last + 1:
                    c["commands.seq_gap"] += 1
            self._last_seq = seq
        if self._tripped:
            self._resume_from_status(t)
        flags = self._apply(t, n, angles, "command")
        c["commands.accepted"] += 1
        lv = self._last_valid_t
        if lv is None or t > lv:
            self._last_valid_t = lv = t
        self._wd_deadline = lv + self._cfg.watchdog_timeout
        if self._tripped:
            self._tripped = False
            self._next_neutral = math.inf
            c["watchdog.recoveries"] += 1
            self._update_state(t)
        elif self._state is DriverState.INIT:
            self._update_state(t)
        return CommandResult(t, True, "", self._out_n, self._out_s, self._out_r,
                             self._out_fins, flags, seq)

    def _resume_from_status(self, t: float) -> None:
        """Leaving neutral: the thruster's ramp starts from where the ESC is by its last
        plausible status (fresh), not from the driver's own ramp-down, which the ESC lags
        (a bumpless return: the rate limit holds against the shaft's real speed; from the
        setpoint, a controller restarted mid-run had the thruster held hundreds of rev/min
        below the speed it was still turning at, the vehicle slowing for seconds more)."""
        st, rt, ra = self._rx_sig[0], self._rx_t[0], self._rx_arrived[0]
        # (not a status that arrived before a resync — read up to it, or after it: what a
        # stalled driver finds queued is as old as the stall, however late it reads it)
        if st is None or rt is None or ra is None or t - ra > self._cfg.status_timeout \
                or st.fault or rt <= self._resync_t or ra <= self._resync_t:
            return
        n = st.values[0]
        if n is None or not _isfinite(n):
            return
        lim = self._cfg.thruster.n_max
        n = max(-lim, min(lim, float(n)))
        th = self._th
        if n * th.direction < 0.0:  # turning the other way than commanded: not ours to trust
            return
        self._th = th._replace(value=n, zero_since=th.zero_since if n == 0.0 else None)
        self._c["watchdog.resumed_from_status"] += 1

    def _reject(self, t: Any, reason: str, bad: tuple[bool, bool, bool], seq: Any) -> CommandResult:
        self._c[f"rejected.{reason}"] += 1
        if reason == "time":
            bad = (True, True, True)
        th = Limit.NONFINITE if bad[0] else Limit.NONE
        fins = []
        for a, b in self._cfg.fin_mix:
            fins.append(Limit.NONFINITE if (bad[1] and a) or (bad[2] and b) else Limit.NONE)
        self._flags = ChannelFlags(th, *fins)
        return CommandResult(t, False, reason, self._out_n, self._out_s, self._out_r,
                             self._out_fins, self._flags, seq)

    def _apply(self, t: float, n: float, angles: tuple[float, ...], kind: str) -> ChannelFlags:
        """Limit, quantize, encode and submit one full set of outputs."""
        cfg = self._cfg
        c = self._c
        last = self._th.t
        if last is not None and t - last > self._stall_gap:
            self._resync(t)
        n_out, f_th, self._th = limit_thruster(n, t, self._th, cfg.thruster)
        n_q = self._qn(n_out)
        frames = self._esc_codec.encode_esc(t, n_q)
        flim = cfg.fins
        fst = self._fin_st
        qf = self._qf
        ff = []
        qs = []
        key = None
        for i in range(4):
            a, st = angles[i], fst[i]
            if key != (a, st):  # a fin pair fed alike stays alike: same result, computed once
                key = (a, st)
                v, f, new = limit_fin(a, t, st, flim)
                q = qf(v)
            fst[i] = new
            ff.append(f)
            qs.append(q)
        frames += self._fin_codec.encode_fins(t, tuple(qs))
        self._submit(t, frames, kind)
        flags = ChannelFlags(f_th, ff[0], ff[1], ff[2], ff[3])
        if f_th or ff[0] or ff[1] or ff[2] or ff[3]:
            for f, keys in zip(flags, self._limit_keys):
                if f:
                    for name in keys[f]:
                        c[name] += 1
        self._flags = flags
        self._out_n = n_q
        fins = (qs[0], qs[1], qs[2], qs[3])
        self._out_fins = fins
        if self._default_mix:
            self._out_s, self._out_r = unmix_fins(*fins)
        else:
            us, ur = self._unmix  # type: ignore[misc]
            self._out_s = sum(k * x for k, x in zip(us, fins))
            self._out_r = sum(k * x for k, x in zip(ur, fins))
        return flags

    # ------------------------------------------------------------------ time-driven part

    def poll(self, t: float) -> list[OutFrame]:
        """Run the watchdog and heartbeat due at ``t`` (s) and return the frames released
        by then, in release order."""
        if not _isfinite(t):
            raise ValueError(f"poll time must be finite, got {t!r}")
        cfg = self._cfg
        c = self._c
        te = t + _EPS
        if self._tripped:
            if te >= self._next_neutral:
                self._neutral(t)
        elif self._last_valid_t is not None and te >= self._wd_deadline:
            self._tripped = True
            c["watchdog.trips"] += 1
            self._neutral(t)
        self._update_state(t)
        hb = self._next_hb
        now: list[OutFrame] = []  # heartbeats that bypass the jitter (jitter_heartbeat=False)
        if hb is None or te >= hb:
            fl = self._flags
            frames = []
            for cod in self._codecs:
                if cod.has_heartbeat:
                    frames += cod.encode_heartbeat(t, self._state, int(fl.combined),
                                                     fl.channel_bits)
            if self._jitter_hb:
                self._submit(t, frames, "heartbeat")
            else:
                now = [OutFrame(t, fid, data, "heartbeat", t, ext) for fid, data, ext in frames]
                self._count_produced(len(now), "heartbeat")
            p = cfg.heartbeat_period
            hb = t + p if hb is None else hb + p
            self._next_hb = hb if hb > te else t + p
        rel = self._sched.pop_due(te)
        if not rel and not now:
            return []
        out = [OutFrame(r.t_release, r.payload[3], r.payload[0], r.payload[1], r.t_submit,
                        r.payload[2]) for r in rel] + now
        c["frames.sent"] += len(out)
        sent = self._sent
        for f in out:  # an interface that echoes our own frames back is not a second sender
            key = (f.arbitration_id, f.is_extended_id)
            d = sent.get(key)
            if d is None:
                d = sent[key] = deque(maxlen=4)
            d.append(f.data)
        return out

    def _submit(self, t: float, frames: list, kind: str) -> None:
        submit = self._sched.submit
        for fid, data, ext in frames:
            # the jitter keeps per-id order; an extended id is another id than a standard one
            submit(fid | (1 << 29) if ext else fid, t, (data, kind, ext, fid))
        self._count_produced(len(frames), kind)

    def _count_produced(self, n: int, kind: str) -> None:
        c = self._c
        c["frames.produced"] += n
        c["frames." + kind] += n

    @property
    def stall_gap(self) -> float:
        """s without output that only a stalled driver shows: one polled at its deadlines sends
        at least every ``watchdog_timeout + neutral_period``; and past ``status_timeout`` (the
        devices' watchdog time) the devices no longer hold the last output."""
        return self._stall_gap

    def _resync(self, t: float) -> None:
        """After a gap in the driver's own output longer than :attr:`stall_gap` (it was
        stalled: nothing was polled or commanded) the devices have gone to their
        safe output (0 rev/min, fins 0): the limiter ramps on from there, not from the last
        output, which the hardware no longer holds. (Not from the last status read: the
        frames a stalled driver finds queued are as old as the stall.)"""
        self._th = ThrusterState(0.0, t, t, 0)
        self._fin_st = [ChannelState(0.0, t) for _ in range(4)]
        self._resync_t = t
        self._c["limiter.resyncs"] += 1

    def stop(self, t: float) -> None:
        """From ``t`` on, neutral whatever the commands say, as the watchdog sends it (through
        the limiter, re-sent every ``neutral_period`` by :meth:`poll`): the end of a run, or
        a lost supervisor. Later commands are refused as ``stopped``."""
        if self._c["stops"]:
            return
        self._c["stops"] += 1
        self._halt(t, "stopped")

    def _halt(self, t: float, reason: str) -> None:
        if not self._stopped:
            self._stopped, self._halt_reason = True, reason
        if not self._tripped:
            self._tripped = True
            self._neutral(t)
        self._update_state(t)

    @property
    def bus_conflict(self) -> float | None:
        """When another transmitter was first heard on the driver's own ids (None: never)."""
        return self._conflict_t

    @property
    def at_neutral(self) -> bool:
        """Every output on the wire is 0 (rev/min, rad) and no frame waits in the jitter."""
        return (self._out_n == 0.0 and all(f == 0.0 for f in self._out_fins)
                and self._sched.next_release() is None)

    def _neutral(self, t: float) -> None:
        self._apply(t, 0.0, (0.0, 0.0, 0.0, 0.0), "neutral")
        self._c["watchdog.neutral_commands"] += 1
        p = self._cfg.neutral_period
        nn = self._next_neutral + p if _isfinite(self._next_neutral) else t + p
        self._next_neutral = nn if nn > t + _EPS else t + p

    def next_deadline(self) -> float:
        """Earliest time (s) :meth:`poll` must be called next: a jitter release, the watchdog,
        a neutral re-send or a heartbeat. ``-inf`` before the first poll ("now")."""
        if self._next_hb is None:
            return -math.inf
        d = self._next_hb
        r = self._sched.next_release()
        if r is not None and r < d:
            d = r
        w = self._next_neutral if self._tripped else self._wd_deadline
        return w if w < d else d

    def _update_state(self, t: float) -> None:
        if self._tripped:
            self._state = DriverState.NEUTRAL_WATCHDOG
        elif self._last_valid_t is None:
            self._state = DriverState.INIT
        elif self._device_problem(t):
            self._state = DriverState.FAULT
        else:
            self._state = DriverState.ACTIVE

    def _device_problem(self, t: float) -> bool:
        if any(self._rx_fault) or self._conflict_t is not None:
            return True
        limit = self._cfg.status_timeout
        return any(rt is not None and t - rt > limit for rt in self._rx_t)

    # ------------------------------------------------------------------ feedback

    def on_frame(
        self, t: float, arbitration_id: int, data: bytes, is_extended_id: bool = False
    ) -> Feedback | None:
        """A received frame at time ``t`` (s). A valid status frame updates the feedback and
        returns :meth:`feedback` at ``t``; anything else returns None (counted)."""
        ev = self.receive(t, arbitration_id, data, is_extended_id)
        return None if ev.status is None else self.feedback(t)

    def receive(self, t: float, arbitration_id: int, data: bytes,
                is_extended_id: bool = False, arrived: float | None = None) -> RxEvent:
        """Like :meth:`on_frame`, returning what the frame was (:class:`RxEvent`: outcome,
        the status, and which device's status message it completed, if any). ``arrived``:
        when the frame reached this host (the bus's receive timestamp on this driver's
        clock), if earlier than ``t``, the time it was read."""
        if not _isfinite(t):
            raise ValueError(f"receive time must be finite, got {t!r}")
        ext = bool(is_extended_id)
        cod: DriverCodec | None
        for cod in self._codecs:
            if cod.claims(arbitration_id, ext):
                break
        else:
            cod = self._fallback
        c = self._c
        if cod is None:
            self._foreign += 1
            c["feedback.ignored"] += 1
            ev = RxEvent("ignored")
            self.last_event = ev
            return ev
        if cod.is_own(arbitration_id, ext):
            ev = self._own_frame(t, arbitration_id, data, ext)
            self.last_event = ev
            return ev
        ev = cod.decode(t, arbitration_id, data, ext)
        st = ev.status
        if ev.clash and ev.heard is not None:
            # a second sender whose counter runs with the device's took this counter first:
            # as a jump of the device's counter (two senders interleaved), and the end of any
            # streak (the other one is still there), so that neither stream is the clean one
            self._jumps[ev.heard].append(True)
            self._streak[ev.heard] = 0
            key = f"feedback.counter_clash.{_DEVICES[ev.heard]}"
            c[key] = c.get(key, 0) + 1
        if st is not None:
            why = self._implausible(t, st)
            if why == "sequence":  # not used, not a fault: the counter has to follow first
                key = f"feedback.out_of_sequence.{_DEVICES[st.device]}"
                c[key] = c.get(key, 0) + 1
                ev = RxEvent("out_of_sequence", None, ev.heard)
                st = None
            elif why is not None:
                key = f"feedback.implausible.{_DEVICES[st.device]}.{why}"
                c[key] = c.get(key, 0) + 1
                ev = RxEvent("implausible", None, ev.heard)
                st = None
        self.last_event = ev
        key = "feedback." + ev.outcome
        c[key] = c.get(key, 0) + 1
        if st is not None:
            idx = st.device
            self._rx_t[idx] = t
            self._rx_arrived[idx] = t if arrived is None or not _isfinite(arrived) \
                else min(t, arrived)
            self._rx_sig[idx] = st
            self._rx_fault[idx] = st.fault
        return ev

    def _own_frame(self, t: float, arbitration_id: int, data: bytes, ext: bool) -> RxEvent:
        """A frame on one of the driver's own ids that it did not just send: a second
        transmitter commands its devices (``bus_conflict``, policy ``on_bus_conflict``)."""
        c = self._c
        try:
            echo = bytes(data) in self._sent.get((arbitration_id, ext), ())
        except (TypeError, ValueError):
            echo = False
        if echo:
            c["bus.echoes"] += 1
            return RxEvent("echo")
        c["bus.conflict_frames"] += 1
        if self._conflict_t is None:
            self._conflict_t = t
            if self._cfg.on_bus_conflict == "neutral":
                self._halt(t, "bus_conflict")
            else:
                self._update_state(t)
        return RxEvent("conflict")

    def _implausible(self, t: float, st: Any) -> str | None:
        """Why a decoded status cannot be used (None: it can): a rolling counter that keeps
        jumping, a value past what the device can reach, one that moved faster than the
        device can since its previous status — or ``"sequence"``: its counter does not follow
        the previous one's (not a fault: a lost frame, or another sender's frame)."""
        i = st.device
        prev = self._rx_last[i]
        v = st.values[0] if st.values else None
        self._rx_last[i] = (t, v, st.counter)
        jumped = counter_bad = False
        if st.counter is not None and st.counter_modulo and prev is not None \
                and prev[2] is not None:
            jumps = self._jumps[i]
            jumped = (st.counter - prev[2]) % st.counter_modulo != 1
            jumps.append(jumped)
            counter_bad = sum(jumps) >= COUNTER_JUMPS
        if v is None or not _isfinite(v):
            return "counter" if counter_bad else "sequence" if jumped else None
        cfg = self._cfg
        if i == 0:
            vmax, rate, tol = cfg.status_n_max, cfg.status_ndot_max, cfg.thruster.n_max
        else:
            vmax, rate, tol = cfg.status_fin_max, cfg.status_fin_rate, cfg.fins.delta_max
        tol *= STATUS_TOLERANCE

        def reach(a: tuple[float, Any] | None) -> bool:  # v within the device's reach
            return a is None or a[1] is None or rate == math.inf or \
                abs(v - a[1]) <= rate * (min(max(0.0, t - a[0]), STATUS_AGE_CAP_S)
                                         + STATUS_SLACK_S) + tol

        # against where the device was (the last status within its reach of the one before,
        # used or not: a status refused for its counter still says where the device is), not
        # the last heard; one there ends any streak of statuses elsewhere (a second sender's)
        near = abs(v) <= vmax + tol and reach(self._rx_ref[i])
        if near:
            self._streak[i] = 0
            self._rx_ref[i] = (t, v)
        if counter_bad:
            return "counter"
        if abs(v) > vmax + tol:
            self._streak[i] = 0
            return "range"
        if not near:
            # a device that really moved (a reboot, a trip) is believed again once the
            # statuses after the jump agree with it and each other, in counter order, for
            # STATUS_STREAK_S with none where it was (a second sender's lies never get there:
            # the device's own statuses keep coming between them)
            if self._streak[i] and reach(prev) and not jumped:
                self._streak[i] += 1
            else:
                self._streak[i], self._streak_t0[i] = 1, t
            if self._streak[i] <= STATUS_STREAK or t - self._streak_t0[i] < STATUS_STREAK_S:
                return "rate"
        if jumped:
            return "sequence"
        self._rx_ref[i], self._streak[i] = (t, v), 0
        return None

    def feedback(self, t: float) -> Feedback:
        """The latest status of every device, with ages and stale flags at time ``t`` (s)."""
        limit = self._cfg.status_timeout
        ages = tuple(None if rt is None else max(0.0, t - rt) for rt in self._rx_t)
        stale = tuple(a is None or a > limit for a in ages)
        esc = self._rx_sig[0]
        if esc is None:
            n = cur = volt = temp = None
            ef = EscFaults()
        else:
            n, cur, volt, temp = esc.values
            ef = EscFaults(*esc.faults)
        angles: list[float | None] = []
        faults = []
        for sig in self._rx_sig[1:]:
            if sig is None:
                angles.append(None)
                faults.append(FinFaults())
            else:
                angles.append(sig.values[0])
                faults.append(FinFaults(*sig.faults))
        ds, dr = self._unmix_feedback(angles)
        return Feedback(t, n, cur, volt, temp, ef, tuple(angles), tuple(faults), ds, dr,
                        ages, stale)

    def _unmix_feedback(self, a: list[float | None]) -> tuple[float | None, float | None]:
        if self._default_mix:
            ds = None if a[2] is None or a[3] is None else unmix_fins(0, 0, a[2], a[3])[0]
            dr = None if a[0] is None or a[1] is None else unmix_fins(a[0], a[1], 0, 0)[1]
            return ds, dr
        out: list[float | None] = []
        for row in self._unmix:  # type: ignore[union-attr]
            used = [(k, x) for k, x in zip(row, a) if k]
            vals = [x for _, x in used if x is not None]
            if len(vals) < len(used):
                out.append(None)
            else:
                out.append(sum(k * x for (k, _), x in zip(used, vals)))
        return out[0], out[1]
