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
           "Status", "step", "initial_memory", "ATTITUDE_FORMS", "SurgeModel", "DeadReckoning"]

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
    DVL_DEAD_RECKONING = 8  # DVL lost or refused: surge and ground velocity estimated
    DVL_REJECTED = 16  # this DVL sample failed the innovation check (a spike)


class SurgeModel(NamedTuple):
    """The vehicle's surge through the water, for dead reckoning without a DVL:

        m11 du/dt = T_nn |n| n + T_nu |n| u + X_uu |u| u

    (the plant's own equation with the cross-flow terms left out; the scenario builds it from
    the vehicle file, ``plant.vehicle.Vehicle``)."""

    m11: float  # kg, m - X_udot
    T_nn: float  # N / rpm^2
    T_nu: float  # N s / (m rpm)
    X_uu: float  # kg / m, < 0

    def accel(self, n: float, u: float) -> float:
        return (self.T_nn * abs(n) * n + self.T_nu * abs(n) * u + self.X_uu * abs(u) * u) \
            / self.m11

    def steady_speed(self, n: float) -> float:
        """The water speed at which thrust at ``n`` (>= 0) balances the drag."""
        a, b, c = -self.X_uu, -self.T_nu * abs(n), -self.T_nn * abs(n) * n
        if n <= 0.0:
            return 0.0
        return (-b + math.sqrt(b * b - 4.0 * a * c)) / (2.0 * a)


# dead reckoning's filter constants (docs/controller.md, "DVL loss"): the position fix
# corrects the estimated position by POS_GAIN of its residual each sample and the current
# estimate by CURRENT_GAIN / L of it (a second-order loop, time constant ~ 4 s, damping ~ 0.7);
# with the DVL, the current estimate follows DVL ground velocity minus the modelled water
# velocity with a time constant of CURRENT_TAU
POS_GAIN = 0.05
CURRENT_GAIN = 0.0015
CURRENT_TAU = 5.0  # s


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
    # DVL loss: fly on dead reckoning for up to dvl_outage_s, then neutral; a DVL surge more
    # than dvl_gate from the prediction is refused as a spike, up to dvl_reject_max in a row
    dvl_outage_s: float = 60.0
    dvl_gate: float = 0.1  # m/s
    dvl_reject_max: int = 5
    surge: SurgeModel | None = None  # None: the water speed is held at its last estimate
    # line-of-sight bound of the guidance: far from the path the position-error terms saturate
    # so that the heading (pitch) they ask for is at most this far off the path's direction
    max_intercept_deg: float = 45.0
    max_intercept_pitch_deg: float = 45.0
    # the surge law asks for at least this speed through the water (by the dead reckoning's
    # estimate; the fins' authority goes with its square): 0 = off
    min_water_speed: float = 0.0

    def __post_init__(self) -> None:
        for k in ("m_u", "m_q", "m_r", "period", "min_ground_speed", "dvl_outage_s", "dvl_gate"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) \
                    or not (math.isfinite(v) and v > 0):
                raise ControllerConfigError(f"{k} must be a finite number > 0, got {v!r}")
        for k in ("beta_u", "beta_q", "beta_r"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0.0 <= v <= 1.0):
                raise ControllerConfigError(f"{k} must be in [0, 1], got {v!r}")
        v = self.min_water_speed
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                math.isfinite(v) and v >= 0.0):
            raise ControllerConfigError(f"min_water_speed must be a finite number >= 0, got {v!r}")
        for k in ("max_intercept_deg", "max_intercept_pitch_deg"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0.0 < v <= 90.0):
                raise ControllerConfigError(f"{k} must be in (0, 90] degrees, got {v!r}")
        if self.surge is not None and not (
                isinstance(self.surge, SurgeModel) and all(map(_isfinite, self.surge))
                and self.surge.m11 > 0 and self.surge.T_nn > 0 and self.surge.X_uu < 0):
            raise ControllerConfigError(
                f"surge must be a SurgeModel with m11 > 0, T_nn > 0, X_uu < 0, got {self.surge!r}")
        for k in ("window", "hold_steps", "dvl_reject_max"):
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


class DeadReckoning(NamedTuple):
    """What the controller knows of its own motion besides the sensors, kept on every sample
    so that it is warm when the DVL goes: the speed through the water (surge model), the
    current (ground velocity the water speed does not explain: what the DVL saw, corrected by
    the position fixes while it is gone) and the estimated position."""

    uw: float  # m/s, speed through the water along the body x axis (NaN: not started)
    cn: float  # m/s, the current estimate, NED
    ce: float
    cd: float
    px: float  # m, estimated position, NED
    py: float
    pz: float
    dvl_out: int  # samples since the last DVL sample used
    rejected: int  # DVL samples refused in a row by the innovation check
    ug: float = math.nan  # m/s, the last ground surge flown on (the DVL's, or the estimate)


_NO_DR = DeadReckoning(math.nan, 0.0, 0.0, 0.0, math.nan, math.nan, math.nan, 0, 0)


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
    dr: DeadReckoning = _NO_DR


def initial_memory(params: ControllerParams, n0: float = 0.0, delta_s0: float = 0.0,
                   delta_r0: float = 0.0) -> Memory:
    """Memory before the first sample, with the actuators at the given positions."""
    nan = math.nan
    return Memory(
        k=0, prev_u=nan, prev_q=nan, prev_r=nan,
        tau_u=abs(n0) * n0, tau_q=delta_s0 / params.k_delta_s, tau_r=delta_r0 / params.k_delta_r,
        thr=ThrusterState(n0, None, None, 0 if n0 == 0 else (1 if n0 > 0 else -1)),
        fin_s=ChannelState(delta_s0, None), fin_r=ChannelState(delta_r0, None),
        win_u=(), win_q=(), win_r=(), hf=(0.0, 0.0, 0.0), invalid=0, dr=_NO_DR)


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


def _los(e: float, k_att: float, k_pos: float, deg: float) -> float:
    """The position error as the guidance uses it: ``e`` near the path, at most
    c = k_att * deg / k_pos in size far from it (c tanh(e / c)), so that the attitude offset
    it asks for, k_pos e / k_att, stays under ``deg``. Gains of other signs: ``e``."""
    if k_att <= 0.0 or k_pos <= 0.0:
        return e
    c = k_att * math.radians(deg) / k_pos
    return c * math.tanh(e / c)


def _body_x(theta: float, psi: float) -> tuple[float, float, float]:
    """The body x axis in NED (roll neglected, as everywhere in the controller)."""
    ct = math.cos(theta)
    return ct * math.cos(psi), ct * math.sin(psi), -math.sin(theta)


def _dead_reckon(meas: MeasurementLike, p: ControllerParams, dr: DeadReckoning, n: float,
                 dvl_ok: bool) -> tuple[DeadReckoning, bool, float, float, float, float]:
    """One sample of the estimator (position and attitude valid): the new state, whether
    the DVL sample was used, and the ground surge and velocity (NED) to fly on — the DVL's
    if it was used, the estimate's otherwise."""
    L = p.period
    bx, by, bz = _body_x(meas.theta, meas.psi)
    x, y, z = meas.x, meas.y, meas.z
    sm = p.surge
    if not _isfinite(dr.uw):  # the first sample: the water speed the thrust holds
        if sm is not None:
            uw = sm.steady_speed(n)
        else:
            uw = meas.u if dvl_ok else 0.0
        cn = ce = cd = 0.0
        if dvl_ok:
            cn, ce, cd = meas.vn - uw * bx, meas.ve - uw * by, meas.vd - uw * bz
        dr = DeadReckoning(uw, cn, ce, cd, x, y, z, 0 if dvl_ok else 1, 0,
                           meas.u if dvl_ok else uw)
        if dvl_ok:
            return dr, True, meas.u, meas.vn, meas.ve, meas.vd
        return dr, False, uw + cn * bx + ce * by + cd * bz, uw * bx + cn, uw * by + ce, \
            uw * bz + cd
    uw = dr.uw + L * sm.accel(n, dr.uw) if sm is not None else dr.uw
    if not _isfinite(uw):
        uw = dr.uw
    cn, ce, cd = dr.cn, dr.ce, dr.cd
    u_pred = uw + cn * bx + ce * by + cd * bz  # ground surge: water speed + current along x
    # the innovation: against the last ground surge flown on moved by the model's change in
    # water speed over the period (what the model does not know, the current, the sway of
    # a turn, changes slowly; the DVL noise is differenced once)
    u_next = dr.ug + (uw - dr.uw) if _isfinite(dr.ug) else u_pred
    rejected = dr.rejected
    # an estimate flown on past the outage limit (the thrust gone to neutral) is no gate
    reseed = dr.dvl_out * L > p.dvl_outage_s
    if dvl_ok and not reseed and abs(meas.u - u_next) > p.dvl_gate:
        if rejected < p.dvl_reject_max:  # a spike: flown through on the estimate
            dvl_ok, rejected = False, rejected + 1
        else:  # the DVL has said so for too long: it is the estimate that is wrong
            reseed = True
    used = dvl_ok
    if used:
        rejected = 0
        k = 1.0 if reseed else min(1.0, L / CURRENT_TAU)
        vn, ve, vd = meas.vn, meas.ve, meas.vd
        if _isfinite(vn) and _isfinite(ve) and _isfinite(vd):
            tn, te, td = vn - uw * bx, ve - uw * by, vd - uw * bz
        else:  # the paper's form needs only the surge: the current along the body x axis;
            # the ground velocity is the measured surge plus the current across the axis
            du = meas.u - u_pred
            tn, te, td = cn + du * bx, ce + du * by, cd + du * bz
            cb = cn * bx + ce * by + cd * bz
            vn, ve, vd = (meas.u * bx + cn - cb * bx, meas.u * by + ce - cb * by,
                          meas.u * bz + cd - cb * bz)
        cn += k * (tn - cn)
        ce += k * (te - ce)
        cd += k * (td - cd)
        u = meas.u
    else:
        vn, ve, vd = uw * bx + cn, uw * by + ce, uw * bz + cd
        u = u_pred
    # the position: predicted with the ground velocity, corrected by the fix
    px, py, pz = dr.px + L * vn, dr.py + L * ve, dr.pz + L * vd
    rx, ry, rz = x - px, y - py, z - pz
    px, py, pz = px + POS_GAIN * rx, py + POS_GAIN * ry, pz + POS_GAIN * rz
    if not used:  # what the fixes say of the velocity goes into the current
        g = CURRENT_GAIN / L
        cn, ce, cd = cn + g * rx, ce + g * ry, cd + g * rz
        vn, ve, vd = uw * bx + cn, uw * by + ce, uw * bz + cd
        u = uw + cn * bx + ce * by + cd * bz
    dvl_out = 0 if used else dr.dvl_out + 1
    new = DeadReckoning(uw, cn, ce, cd, px, py, pz, dvl_out, rejected, u)
    if not all(map(_isfinite, new[:7])):  # never carry a NaN: start again next sample
        new = _NO_DR._replace(dvl_out=dvl_out)
    return new, used, u, vn, ve, vd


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
    q, r = meas.q, meas.r
    valid = (_isfinite(x) and _isfinite(y) and _isfinite(z) and _isfinite(th_m)
             and _isfinite(ps_m) and _isfinite(q) and _isfinite(r))
    dvl_ok = _isfinite(meas.u) and (not flight_path or (
        _isfinite(meas.vn) and _isfinite(meas.ve) and _isfinite(meas.vd)))
    if not valid:  # position, attitude or gyro lost: hold, then neutral; the estimator
        # starts again when they are back (its position would be stale by the outage)
        est = _NO_DR._replace(dvl_out=0 if dvl_ok else mem.dr.dvl_out + 1)
        return _hold(p, mem._replace(dr=est), thr, fs, fr, tau_u_prev, tau_q_prev, tau_r_prev,
                     t, status)
    est, used, u, vn, ve, vd = _dead_reckon(meas, p, mem.dr, thr.value, dvl_ok)
    if not used:
        status |= Status.DVL_DEAD_RECKONING
        if dvl_ok:
            status |= Status.DVL_REJECTED
        if est.dvl_out * p.period > p.dvl_outage_s:  # too long without it: neutral
            return _hold(p, mem._replace(dr=est, invalid=max(mem.invalid, p.hold_steps)), thr,
                         fs, fr, tau_u_prev, tau_q_prev, tau_r_prev, t, status)
    if flight_path:
        vg = math.sqrt(vn * vn + ve * ve + vd * vd)
        if vg >= p.min_ground_speed:
            th_m = -math.asin(max(-1.0, min(1.0, vd / vg)))
            ps_m = math.atan2(ve, vn)
        else:
            status |= Status.NO_FLIGHT_PATH

    # tracking errors in the path frame {D}: ^D eta_e = R_d^T (eta_d - eta)
    ex_w, ey_w, ez_w = ref.x - x, ref.y - y, ref.z - z
    sth, cth = math.sin(ref.theta), math.cos(ref.theta)
    sps, cps = math.sin(ref.psi), math.cos(ref.psi)
    ex = cps * cth * ex_w + sps * cth * ey_w - sth * ez_w
    ey = -sps * ex_w + cps * ey_w
    ez = cps * sth * ex_w + sps * sth * ey_w + cth * ez_w
    u_d = ref.u
    if p.min_water_speed > 0.0 and _isfinite(est.uw):  # ground = water speed + what it is not
        u_d = max(u_d, p.min_water_speed + (u - est.uw))
    u_e = u_d - u
    q_e = ref.q - q
    r_e = ref.r - r
    th_e = ref.theta - th_m
    ps_e = _wrap(ref.psi - ps_m)
    g = p.gains
    # line-of-sight bound: the heading (pitch) the position error asks for, K_y ey / K_psi,
    # is at most max_intercept_deg (K_z ez / K_theta at most max_intercept_pitch_deg): far off
    # the path the vehicle heads for it at that angle instead of turning away (identity to
    # within 0.4 % of the term for errors under a tenth of the bound: 0.39 m, 0.47 m here)
    ey_g = _los(ey, g.K_psi, g.K_y, p.max_intercept_deg)
    ez_g = _los(ez, g.K_theta, g.K_z, p.max_intercept_pitch_deg)
    mu_u = ref.udot + g.K_u * u_e + g.K_x * ex
    mu_q = ref.qdot + g.K_q * q_e + g.K_theta * th_e - g.K_z * ez_g
    mu_r = ref.rdot + g.K_r * r_e + g.K_psi * ps_e + g.K_y * ey_g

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
                 win_u, win_q, win_r, (hf_u, hf_q, hf_r), 0, est)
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

