"""6-DOF nonlinear equations of motion of a torpedo AUV (Prestero 2001 form).

State (a tuple of 12 floats): x, y, z (NED position of the CB, m), phi, theta, psi (ZYX Euler
angles, rad), u, v, w (body velocity *relative to the water*, m/s), p, q, r (body rates, rad/s).
Input: actuator positions (n rpm, delta_s rad, delta_r rad) and the ocean current in NED (m/s).

For a current that is constant in NED the rigid-body kinetics hold unchanged in the relative
velocity (Fossen 2011, Property 8.1), so the hydrodynamics use (u, v, w) directly and only the
kinematics add the current: d(eta)/dt = R(Theta) nu_r + v_c.

Everything is plain ``math`` on Python floats: the derivative is evaluated ~15,000 times per
simulated lap and numpy's per-call overhead would dominate.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

from .vehicle import Vehicle

__all__ = ["STATE_NAMES", "make_derivatives", "rk4_step", "Derivatives", "linearize"]

STATE_NAMES = ("x", "y", "z", "phi", "theta", "psi", "u", "v", "w", "p", "q", "r")

State = tuple[float, ...]
Derivatives = Callable[[Sequence[float], Sequence[float], Sequence[float]], State]


def make_derivatives(veh: Vehicle) -> Derivatives:
    """Return f(state, actuators, current) -> d(state)/dt for one vehicle."""
    m = veh.mass
    W = veh.weight
    B = veh.buoyancy
    xg, yg, zg = veh.cg
    xb, yb, zb = veh.cb
    ixx, iyy, izz = veh.inertia
    h = veh.hydro
    X_uu, X_wq, X_qq, X_vr, X_rr = h["X_uu"], h["X_wq"], h["X_qq"], h["X_vr"], h["X_rr"]
    Y_vv, Y_rr, Y_uv, Y_ur, Y_wp, Y_pq, Y_uudr = (h[k] for k in (
        "Y_vv", "Y_rr", "Y_uv", "Y_ur", "Y_wp", "Y_pq", "Y_uudr"))
    Z_ww, Z_qq, Z_uw, Z_uq, Z_vp, Z_rp, Z_uuds = (h[k] for k in (
        "Z_ww", "Z_qq", "Z_uw", "Z_uq", "Z_vp", "Z_rp", "Z_uuds"))
    K_pp = h["K_pp"]
    M_ww, M_qq, M_uw, M_uq, M_vp, M_rp, M_uuds = (h[k] for k in (
        "M_ww", "M_qq", "M_uw", "M_uq", "M_vp", "M_rp", "M_uuds"))
    N_vv, N_rr, N_uv, N_ur, N_wp, N_pq, N_uudr = (h[k] for k in (
        "N_vv", "N_rr", "N_uv", "N_ur", "N_wp", "N_pq", "N_uudr"))
    T_nn, T_nu, Q_nn = veh.prop["T_nn"], veh.prop["T_nu"], veh.prop["Q_nn"]
    WB = W - B
    # hydrostatic moment arms: r_g x f_g + r_b x f_b
    # with f = (-s_th, c_th s_ph, c_th c_ph) * (W, -B)
    gx, gy, gz = xg * W - xb * B, yg * W - yb * B, zg * W - zb * B
    mi = np.linalg.inv(veh.mass_matrix()).tolist()
    (a00, a01, a02, a03, a04, a05), (a10, a11, a12, a13, a14, a15), \
        (a20, a21, a22, a23, a24, a25), (a30, a31, a32, a33, a34, a35), \
        (a40, a41, a42, a43, a44, a45), (a50, a51, a52, a53, a54, a55) = mi
    sin, cos, tan = math.sin, math.cos, math.tan

    def f(s: Sequence[float], a: Sequence[float], c: Sequence[float]) -> State:
        _, _, _, ph, th, ps, u, v, w, p, q, r = s
        n, ds, dr = a
        sph, cph = sin(ph), cos(ph)
        sth, cth = sin(th), cos(th)
        sps, cps = sin(ps), cos(ps)
        uu = u * u
        an = abs(n)
        cth_sph, cth_cph = cth * sph, cth * cph
        # external forces and moments, acceleration terms excluded (they are in M)
        X = (-WB * sth + X_uu * u * abs(u) + X_wq * w * q + X_qq * q * q + X_vr * v * r
             + X_rr * r * r + T_nn * an * n + T_nu * an * u)
        Y = (WB * cth_sph + Y_vv * v * abs(v) + Y_rr * r * abs(r) + Y_ur * u * r + Y_wp * w * p
             + Y_pq * p * q + Y_uv * u * v + Y_uudr * uu * dr)
        Z = (WB * cth_cph + Z_ww * w * abs(w) + Z_qq * q * abs(q) + Z_uq * u * q + Z_vp * v * p
             + Z_rp * r * p + Z_uw * u * w + Z_uuds * uu * ds)
        K = gy * cth_cph - gz * cth_sph + K_pp * p * abs(p) + Q_nn * an * n
        M = (-gz * sth - gx * cth_cph + M_ww * w * abs(w) + M_qq * q * abs(q) + M_uq * u * q
             + M_vp * v * p + M_rp * r * p + M_uw * u * w + M_uuds * uu * ds)
        N = (gx * cth_sph + gy * sth + N_vv * v * abs(v) + N_rr * r * abs(r) + N_ur * u * r
             + N_wp * w * p + N_pq * p * q + N_uv * u * v + N_uudr * uu * dr)
        # rigid-body Coriolis/centripetal terms (Prestero eq. 3.x), moved to the right side
        X -= m * (-v * r + w * q - xg * (q * q + r * r) + yg * p * q + zg * p * r)
        Y -= m * (-w * p + u * r - yg * (r * r + p * p) + zg * q * r + xg * q * p)
        Z -= m * (-u * q + v * p - zg * (p * p + q * q) + xg * r * p + yg * r * q)
        K -= (izz - iyy) * q * r + m * (yg * (-u * q + v * p) - zg * (-w * p + u * r))
        M -= (ixx - izz) * r * p + m * (zg * (-v * r + w * q) - xg * (-u * q + v * p))
        N -= (iyy - ixx) * p * q + m * (xg * (-w * p + u * r) - yg * (-v * r + w * q))
        du = a00 * X + a01 * Y + a02 * Z + a03 * K + a04 * M + a05 * N
        dv = a10 * X + a11 * Y + a12 * Z + a13 * K + a14 * M + a15 * N
        dw = a20 * X + a21 * Y + a22 * Z + a23 * K + a24 * M + a25 * N
        dp = a30 * X + a31 * Y + a32 * Z + a33 * K + a34 * M + a35 * N
        dq = a40 * X + a41 * Y + a42 * Z + a43 * K + a44 * M + a45 * N
        dr_ = a50 * X + a51 * Y + a52 * Z + a53 * K + a54 * M + a55 * N
        # kinematics (ZYX Euler), current added in NED
        sth_cph, sth_sph = sth * cph, sth * sph
        dx = (cps * cth * u + (cps * sth_sph - sps * cph) * v
              + (cps * sth_cph + sps * sph) * w + c[0])
        dy = (sps * cth * u + (sps * sth_sph + cps * cph) * v
              + (sps * sth_cph - cps * sph) * w + c[1])
        dz = -sth * u + cth_sph * v + cth_cph * w + c[2]
        qs_rc = q * sph + r * cph
        dph = p + qs_rc * tan(th)
        dth = q * cph - r * sph
        dps = qs_rc / cth
        return (dx, dy, dz, dph, dth, dps, du, dv, dw, dp, dq, dr_)

    return f


def rk4_step(f: Derivatives, s: State, a0: Sequence[float], am: Sequence[float],
             a1: Sequence[float], c: Sequence[float], h: float) -> State:
    """One classical RK4 step; the actuator positions at t, t + h/2 and t + h are given."""
    k1 = f(s, a0, c)
    hh = 0.5 * h
    k2 = f([si + hh * ki for si, ki in zip(s, k1)], am, c)
    k3 = f([si + hh * ki for si, ki in zip(s, k2)], am, c)
    k4 = f([si + h * ki for si, ki in zip(s, k3)], a1, c)
    h6 = h / 6.0
    return tuple(si + h6 * (d1 + 2.0 * (d2 + d3) + d4)
                 for si, d1, d2, d3, d4 in zip(s, k1, k2, k3, k4))


def linearize(f: Derivatives, s: Sequence[float], a: Sequence[float],
              c: Sequence[float] = (0.0, 0.0, 0.0), eps: float = 1e-6) -> np.ndarray:
    """Jacobian d f / d state by central differences (12 x 12)."""
    s = list(s)
    J = np.zeros((12, 12))
    for j in range(12):
        sp, sm = list(s), list(s)
        sp[j] += eps
        sm[j] -= eps
        J[:, j] = (np.array(f(sp, a, c)) - np.array(f(sm, a, c))) / (2 * eps)
    return J
