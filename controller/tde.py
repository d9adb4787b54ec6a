"""The trajectory-tracking controller of Cho et al. 2023 as one pure step function.

    command, diagnostics, memory = step(measurement, desired, params, memory)

Coupled error dynamics (eq. 14, 17 with the erratum +K_theta theta_e), time-delay estimation
(eq. 18) with the moving-window noise filter (Fig. 4), the thrust map n = sgn(tau) sqrt|tau| and
the limiter f(n) (eq. 25-26) with anti-windup through the *applied* command (Fig. 5), and the fin
map delta = k_delta tau. No clock, no I/O: time enters only through the sample index and the
control period, and all memory is in the returned value (so a step can be replayed).
See docs/controller.md for the spec this implements and its readings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from enum import IntFlag
from typing import NamedTuple, Protocol

from drivers.limits import (
    ChannelState,
    FinLimits,
    ThrusterLimits,
    ThrusterState,
    limit_fin,
    limit_thruster,
)

from .gains import Gains, require_hurwitz

__all__ = ["ControllerParams", "ControllerConfigError", "Memory", "Command", "Diagnostics",
           "Status", "step", "initial_memory", "ATTITUDE_FORMS"]

ATTITUDE_FORMS = ("paper", "flight_path")
_TWO_PI = 2.0 * math.pi


class ControllerConfigError(ValueError):
    pass


class MeasurementLike(Protocol):
    x: float
    y: float
    z: float
    theta: float
    psi: float
    u: float
    q: float
    r: float
    vn: float
    ve: float
    vd: float


class DesiredLike(Protocol):
    x: float
    y: float
    z: float
    u: float
    udot: float
    theta: float
    psi: float
    q: float
    r: float
    qdot: float
    rdot: float


class Status(IntFlag):
    OK = 0
    HELD = 1  # measurement invalid: last command held
    FAILSAFE = 2  # invalid for longer than hold_steps: commanding neutral
    NO_FLIGHT_PATH = 4  # flight-path form fell back to (theta, psi): ground speed too small


# m̄ of each channel as a fraction of the vehicle's true inertia (in command units, at the
# reference speed): the scenario's default inertial gains (docs/controller.md)
INERTIA_FRACTIONS = {"u": 0.2, "q": 0.3, "r": 0.3}


@dataclass(frozen=True)
class ControllerParams:
    """Everything the step needs besides measurement, reference and memory.

    m_u is in rpm^2 per m/s^2 (tau_u = |n| n), m_q and m_r in rad of fin per rad/s^2.
    beta is the share of the window average in the filtered TDE (beta = 0: plain TDE).
    """

    gains: Gains = field(default_factory=Gains)
    m_u: float = 3.0e6
    m_q: float = 0.25
    m_r: float = 0.25
    window: int = 128
    beta_u: float = 0.7
    beta_q: float = 0.0
    beta_r: float = 0.0
    period: float = 0.1  # s
    k_delta_s: float = -1.0
    k_delta_r: float = -1.0
    attitude: str = "flight_path"
    thruster: ThrusterLimits = field(default_factory=ThrusterLimits)
    fins: FinLimits = field(default_factory=FinLimits)
    anti_windup: bool = True
    hold_steps: int = 5  # invalid samples to hold the last command before going neutral
    min_ground_speed: float = 0.2  # m/s, below it the flight-path form uses theta, psi

    def __post_init__(self) -> None:
        for k in ("m_u", "m_q", "m_r", "period", "min_ground_speed"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) \
                    or not (math.isfinite(v) and v > 0):
                raise ControllerConfigError(f"{k} must be a finite number > 0, got {v!r}")
        for k in ("beta_u", "beta_q", "beta_r"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0.0 <= v <= 1.0):
                raise ControllerConfigError(f"{k} must be in [0, 1], got {v!r}")
        for k in ("window", "hold_steps"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ControllerConfigError(f"{k} must be an integer >= 1, got {v!r}")
        for k in ("k_delta_s", "k_delta_r"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v != 0):
                raise ControllerConfigError(f"{k} must be a finite non-zero number, got {v!r}")
        if self.attitude not in ATTITUDE_FORMS:
            raise ControllerConfigError(
                f"attitude must be one of {ATTITUDE_FORMS}, got {self.attitude!r}")
        require_hurwitz(self.gains)

    def with_(self, **changes) -> "ControllerParams":
        """A validated copy with some fields (or gains, by gain name) changed."""
        gain_names = {f.name for f in fields(Gains)}
        g = {k: changes.pop(k) for k in list(changes) if k in gain_names}
        if g:
            changes["gains"] = replace(self.gains, **g)
        return replace(self, **changes)


class Command(NamedTuple):
    """Actuator command after the limiter: propeller rpm, stern plane and rudder angle (rad)."""

    n: float
    delta_s: float
    delta_r: float


class Diagnostics(NamedTuple):
    ex: float  # ^D x_e, along-track error, m
    ey: float  # ^D y_e, cross-track
    ez: float  # ^D z_e, vertical
    u_e: float
    theta_e: float
    psi_e: float
    q_e: float
    r_e: float
    mu_u: float
    mu_q: float
    mu_r: float
    h_u: float  # raw TDE
    h_q: float
    h_r: float
    hf_u: float  # noise-filtered TDE
    hf_q: float
    hf_r: float
    tau_u: float  # requested, before the limiter
    tau_q: float
    tau_r: float
    lim_n: int  # drivers.limits.Limit flags per channel
    lim_s: int
    lim_r: int
    status: int  # Status flags


class Memory(NamedTuple):
    k: int  # samples taken
    prev_u: float  # last valid measurement (NaN: none yet)
    prev_q: float
    prev_r: float
    tau_u: float  # tau applied over the last period (what produced the last acceleration)
    tau_q: float
    tau_r: float
    thr: ThrusterState
    fin_s: ChannelState
    fin_r: ChannelState
    win_u: tuple[float, ...]  # last <= N raw TDE values
    win_q: tuple[float, ...]
    win_r: tuple[float, ...]
    hf: tuple[float, float, float]  # last filtered TDE (for diagnostics while holding)
    invalid: int  # consecutive invalid samples


def initial_memory(params: ControllerParams, n0: float = 0.0, delta_s0: float = 0.0,
                   delta_r0: float = 0.0) -> Memory:
    """Memory before the first sample, with the actuators at the given positions."""
    nan = math.nan
    return Memory(
        k=0, prev_u=nan, prev_q=nan, prev_r=nan,
        tau_u=abs(n0) * n0, tau_q=delta_s0 / params.k_delta_s, tau_r=delta_r0 / params.k_delta_r,
        thr=ThrusterState(n0, None, None, 0 if n0 == 0 else (1 if n0 > 0 else -1)),
        fin_s=ChannelState(delta_s0, None), fin_r=ChannelState(delta_r0, None),
        win_u=(), win_q=(), win_r=(), hf=(0.0, 0.0, 0.0), invalid=0)


def _wrap(a: float) -> float:
    """Wrap to (-pi, pi]."""
    a = math.fmod(a + math.pi, _TWO_PI)
    if a <= 0.0:
        a += _TWO_PI
    return a - math.pi


def _filtered(win: tuple[float, ...], h: float, n: int, beta: float
              ) -> tuple[tuple[float, ...], float]:
    win = (win + (h,))[-n:] if len(win) >= n else win + (h,)
    return win, (1.0 - beta) * h + beta * (sum(win) / len(win))


_isfinite = math.isfinite


def step(meas: MeasurementLike, ref: DesiredLike, p: ControllerParams, mem: Memory,
         applied: Command | None = None) -> tuple[Command, Diagnostics, Memory]:
    """One control period. ``applied``: what the actuators were really given over the last
    period (driver feedback), if known; otherwise the controller's own limited output is used.
    """
    t = mem.k * p.period
    thr, fs, fr = mem.thr, mem.fin_s, mem.fin_r
    tau_u_prev, tau_q_prev, tau_r_prev = mem.tau_u, mem.tau_q, mem.tau_r
    if applied is not None and _isfinite(applied.n) and _isfinite(applied.delta_s) \
            and _isfinite(applied.delta_r):
        thr = thr._replace(value=applied.n)
        fs = fs._replace(value=applied.delta_s)
        fr = fr._replace(value=applied.delta_r)
        if p.anti_windup:
            tau_u_prev = abs(applied.n) * applied.n
            tau_q_prev = applied.delta_s / p.k_delta_s
            tau_r_prev = applied.delta_r / p.k_delta_r
    status = Status.OK
    flight_path = p.attitude == "flight_path"
    x, y, z, th_m, ps_m = meas.x, meas.y, meas.z, meas.theta, meas.psi
    u, q, r = meas.u, meas.q, meas.r
    valid = (_isfinite(x) and _isfinite(y) and _isfinite(z) and _isfinite(th_m)
             and _isfinite(ps_m) and _isfinite(u) and _isfinite(q) and _isfinite(r))
    if valid and flight_path:
        vn, ve, vd = meas.vn, meas.ve, meas.vd
        if _isfinite(vn) and _isfinite(ve) and _isfinite(vd):
            vg = math.sqrt(vn * vn + ve * ve + vd * vd)
            if vg >= p.min_ground_speed:
                th_m = -math.asin(max(-1.0, min(1.0, vd / vg)))
                ps_m = math.atan2(ve, vn)
            else:
                status |= Status.NO_FLIGHT_PATH
        else:
            valid = False
    if not valid:
        return _hold(p, mem, thr, fs, fr, tau_u_prev, tau_q_prev, tau_r_prev, t, status)

    # tracking errors in the path frame {D}: ^D eta_e = R_d^T (eta_d - eta)
    ex_w, ey_w, ez_w = ref.x - x, ref.y - y, ref.z - z
    sth, cth = math.sin(ref.theta), math.cos(ref.theta)
    sps, cps = math.sin(ref.psi), math.cos(ref.psi)
    ex = cps * cth * ex_w + sps * cth * ey_w - sth * ez_w
    ey = -sps * ex_w + cps * ey_w
    ez = cps * sth * ex_w + sps * sth * ey_w + cth * ez_w
    u_e = ref.u - u
    q_e = ref.q - q
    r_e = ref.r - r
    th_e = ref.theta - th_m
    ps_e = _wrap(ref.psi - ps_m)
    g = p.gains
    mu_u = ref.udot + g.K_u * u_e + g.K_x * ex
    mu_q = ref.qdot + g.K_q * q_e + g.K_theta * th_e - g.K_z * ez
    mu_r = ref.rdot + g.K_r * r_e + g.K_psi * ps_e + g.K_y * ey

    # time-delay estimation: h_k = tau_{k-1}^applied - m (v_k - v_{k-1}) / L
    L = p.period
    if _isfinite(mem.prev_u):
        h_u = tau_u_prev - p.m_u * (u - mem.prev_u) / L
        h_q = tau_q_prev - p.m_q * (q - mem.prev_q) / L
        h_r = tau_r_prev - p.m_r * (r - mem.prev_r) / L
    else:  # first sample (or first after an outage): no acceleration estimate, take it as 0
        h_u, h_q, h_r = tau_u_prev, tau_q_prev, tau_r_prev
    N = p.window
    win_u, hf_u = _filtered(mem.win_u, h_u, N, p.beta_u)
    win_q, hf_q = _filtered(mem.win_q, h_q, N, p.beta_q)
    win_r, hf_r = _filtered(mem.win_r, h_r, N, p.beta_r)

    tau_u = hf_u + p.m_u * mu_u
    tau_q = hf_q + p.m_q * mu_q
    tau_r = hf_r + p.m_r * mu_r

    n_req = math.copysign(math.sqrt(abs(tau_u)), tau_u)
    n, lim_n, thr = limit_thruster(n_req, t, thr, p.thruster)
    ds, lim_s, fs = limit_fin(p.k_delta_s * tau_q, t, fs, p.fins)
    dr, lim_r, fr = limit_fin(p.k_delta_r * tau_r, t, fr, p.fins)
    if p.anti_windup:
        tau_u_app, tau_q_app, tau_r_app = abs(n) * n, ds / p.k_delta_s, dr / p.k_delta_r
    else:  # the unlimited request is fed back (the windup the paper's Fig. 5 removes)
        tau_u_app, tau_q_app, tau_r_app = tau_u, tau_q, tau_r
    cmd = Command(n, ds, dr)
    diag = Diagnostics(ex, ey, ez, u_e, th_e, ps_e, q_e, r_e, mu_u, mu_q, mu_r, h_u, h_q, h_r,
                       hf_u, hf_q, hf_r, tau_u, tau_q, tau_r, int(lim_n), int(lim_s), int(lim_r),
                       int(status))
    mem = Memory(mem.k + 1, u, q, r, tau_u_app, tau_q_app, tau_r_app, thr, fs, fr,
                 win_u, win_q, win_r, (hf_u, hf_q, hf_r), 0)
    return cmd, diag, mem


def _hold(p: ControllerParams, mem: Memory, thr: ThrusterState, fs: ChannelState,
          fr: ChannelState, tau_u: float, tau_q: float, tau_r: float, t: float,
          status: Status) -> tuple[Command, Diagnostics, Memory]:
    """Invalid measurement: hold the last command, then ramp to neutral after hold_steps."""
    invalid = mem.invalid + 1
    if invalid <= p.hold_steps:
        status |= Status.HELD
        n_t, ds_t, dr_t = thr.value, fs.value, fr.value
    else:
        status |= Status.HELD | Status.FAILSAFE
        n_t = ds_t = dr_t = 0.0
    n, lim_n, thr = limit_thruster(n_t, t, thr, p.thruster)
    ds, lim_s, fs = limit_fin(ds_t, t, fs, p.fins)
    dr, lim_r, fr = limit_fin(dr_t, t, fr, p.fins)
    nan = math.nan
    hf = mem.hf
    diag = Diagnostics(nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan,
                       hf[0], hf[1], hf[2], nan, nan, nan, int(lim_n), int(lim_s), int(lim_r),
                       int(status))
    # the TDE restarts from zero acceleration after the outage
    new = mem._replace(k=mem.k + 1, prev_u=nan, prev_q=nan, prev_r=nan,
                       tau_u=abs(n) * n, tau_q=ds / p.k_delta_s, tau_r=dr / p.k_delta_r,
                       thr=thr, fin_s=fs, fin_r=fr, invalid=invalid)
    return Command(n, ds, dr), diag, new

