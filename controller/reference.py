"""Reference trajectories for the trajectory-tracking controller (docs/controller.md, "Reference").

Every path is a geometric curve ``P(φ)`` (NED, z positive down, metres) re-timed by ARC LENGTH so
that it is flown at the constant commanded ground speed ``speed``:

    η_d(t) = P(φ(s)),   s = speed · t,

where ``φ(s)`` inverts the arc-length function ``s(φ) = ∫₀^φ |P_φ| dφ``.  (A literal parametric
timing such as ``x = A sin ωt`` is not flyable: docs/controller.md, "Flyable paths".)

How ``φ(s)`` is obtained
    * ``s(φ)`` is tabulated on a fine φ-grid with a 10-point Gauss–Legendre rule per interval
      (for the spline, every spline piece is subdivided, so no interval straddles a knot);
    * on a uniform s-grid the knots ``φ_j = φ(s_j)`` are solved by Newton's method on that table
      (to ~1e-15 rad), and ``φ(s)`` between knots is the quintic Hermite interpolant of
      ``φ, φ' = 1/|P_φ|, φ'' = −m'/m³`` (``m = |P_φ|``).  The construction checks the result at
      every interval midpoint against the Gauss–Legendre arc length and refines the grid until
      the along-track error is below ~1e-12·length (typically ~1e-11 m);
    * the DERIVATIVES are NOT differentiated from the table: with ``φ`` known, ``φ' = 1/m``,
      ``φ'' = −m'/m³`` and ``φ''' = −m''/m⁴ + 3m'²/m⁵`` are evaluated analytically from the
      shape's exact φ-derivatives, and the chain rule gives

          η̇ = P'·ṡ,  η̈ = P''·ṡ²,  η⃛ = P'''·ṡ³     (' = d/ds, ṡ = speed)
          P' = P_φ φ',  P'' = P_φφ φ'² + P_φ φ'',  P''' = P_φφφ φ'³ + 3 P_φφ φ' φ'' + P_φ φ'''

      so ``|η̇| = speed`` holds to rounding everywhere.
    * ``StraightLine`` and ``Helix`` have constant ``|P_φ|``; for them ``φ = s/|P_φ|`` exactly.

Outside ``[0, duration]`` (documented choice)
    The reference continues along the end tangent at ``speed``: for ``t > duration``
    ``η_d = η_d(T) + η̇_d(T)·(t − T)`` with ``η̈ = η⃛ = 0`` (and symmetrically backwards along the
    initial tangent for ``t < 0``), so the desired speed stays constant and ``ψ_d``, ``θ_d`` stay at
    their end values.  Position and velocity are continuous at the ends; ``η̈`` (curvature) jumps to
    zero there.  The runner only asks for ``t ∈ [0, duration]``.

Desired states (docs/controller.md) are returned by ``desired(t)`` (scalar, pure ``math``, floats)
and ``desired_array(t)`` (vectorised numpy, same numbers to ~1e-12).  ``ψ_d`` is continuous
(unwrapped): the winding number of ``atan2`` is precomputed on the s-grid at construction, so
``desired(t)`` stays a pure function of ``t``.

Validation (``InvalidPath``): non-finite / non-positive speed and sizes, too few or repeated
consecutive waypoints, stationary points (|P_φ| = 0), vertical tangents (V_h = 0) and tangents
steeper than ``max_pitch_deg`` (default 60°), checked on a dense sample (all Gauss–Legendre nodes
of the arc-length table, ≥ ~10 samples per metre of path).

This module is pure and deterministic; it does no I/O.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass
from operator import mul
from typing import Any, Mapping, NamedTuple

import numpy as np

__all__ = [
    "InvalidPath",
    "Desired",
    "DESIRED_FIELDS",
    "ReferencePath",
    "Path",
    "FigureEight",
    "StraightLine",
    "Helix",
    "WaypointSpline",
    "path_from_config",
]

_TWO_PI = 2.0 * math.pi

# 10-point Gauss–Legendre nodes/weights on [0, 1].
_GL_X, _GL_W = np.polynomial.legendre.leggauss(10)
_GL_X = 0.5 * (_GL_X + 1.0)
_GL_W = 0.5 * _GL_W


class InvalidPath(ValueError):
    """A path (or path configuration) that cannot be flown or is malformed."""


class Desired(NamedTuple):
    """Desired states (docs/controller.md, "Reference") at time ``t`` (all Python floats)."""

    t: float
    x: float  # η_d, m (NED)
    y: float
    z: float
    u: float  # u_d = V = |η̇_d|, m/s
    udot: float  # (η̇·η̈)/V, m/s²
    theta: float  # θ_d = −asin(ż_d/V), rad (nose up positive)
    psi: float  # ψ_d = atan2(ẏ_d, ẋ_d), rad, continuous (unwrapped) along the path
    q: float  # q_d = θ̇_d = −(z̈ V − ż V̇)/(V V_h), rad/s
    r: float  # r_d = ψ̇_d cos θ_d, ψ̇_d = (ẋÿ − ẏẍ)/V_h², rad/s
    qdot: float  # q̇_d, rad/s² (analytic, uses η⃛)
    rdot: float  # ṙ_d, rad/s² (analytic, uses η⃛)


DESIRED_FIELDS: tuple[str, ...] = Desired._fields


# --------------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------------
def _num(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InvalidPath(f"{name} must be a real number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise InvalidPath(f"{name} must be finite, got {value!r}")
    return v


def _pos(name: str, value: Any) -> float:
    v = _num(name, value)
    if v <= 0.0:
        raise InvalidPath(f"{name} must be > 0, got {value!r}")
    return v


def _vec3(name: str, value: Any) -> tuple[float, float, float]:
    try:
        items = list(value)
    except TypeError:
        raise InvalidPath(f"{name} must be a sequence of 3 numbers, got {value!r}") from None
    if len(items) != 3:
        raise InvalidPath(f"{name} must have 3 components (x, y, z), got {value!r}")
    return tuple(_num(f"{name}[{i}]", items[i]) for i in range(3))  # type: ignore[return-value]


def _max_pitch(value: Any) -> float:
    v = _num("max_pitch_deg", value)
    if not 0.0 < v < 90.0:
        raise InvalidPath(f"max_pitch_deg must be in (0, 90), got {value!r}")
    return v


# --------------------------------------------------------------------------------------------
# chain rule + the desired-state table of docs/controller.md (scalar and vectorised path)
# --------------------------------------------------------------------------------------------
def _hermite5(p0, v0, a0, p1, v1, a1):
    """Quintic Hermite coefficients (ascending powers of w ∈ [0,1]); v, a pre-scaled by h, h²."""
    d = p1 - p0
    c3 = 10.0 * d - 6.0 * v0 - 4.0 * v1 - 1.5 * a0 + 0.5 * a1
    c4 = -15.0 * d + 8.0 * v0 + 7.0 * v1 + 1.5 * a0 - a1
    c5 = 6.0 * d - 3.0 * (v0 + v1) - 0.5 * (a0 - a1)
    return p0, v0, 0.5 * a0, c3, c4, c5


class ReferencePath:
    """Base of all reference paths (arc-length re-timed curve ``P(φ)``, φ ∈ [0, φ_end]).

    Subclasses are frozen dataclasses that provide ``speed``, ``max_pitch_deg``, ``_phi_end``,
    ``_curve(φ, xp)`` (P, P_φ, P_φφ, P_φφφ as 12 values, xp = math or numpy; or both
    ``_eval(φ)`` for floats and ``_eval_array(φ)`` for arrays),
    ``_forward_grid()`` (φ breakpoints of the arc-length table) and call ``_setup()``.
    Shapes with constant |P_φ| set ``_const_m`` and skip the inverse table.
    """

    speed: float
    max_pitch_deg: float
    # set by the subclass's __post_init__ (object.__setattr__: the subclasses are frozen)
    _phi_end: float  # φ at the end of the path
    _const_m: float | None  # constant |P_φ|, or None (set to None by ``_setup`` if not given)
    # set by ``_setup``
    _L: float  # arc length, m
    _T: float  # duration, s
    _fgrid: np.ndarray  # φ breakpoints of the Gauss–Legendre arc-length table
    _fS: np.ndarray  # s at those breakpoints
    _inv_m: float  # 1/|P_φ| (only for a constant |P_φ|)
    _n: int  # intervals of the uniform s-grid
    _hs: float  # its spacing L/n, m
    _inv_hs: float  # n/L
    _coef_np: np.ndarray | None  # (n, 6) quintic Hermite coefficients of φ(s); None: φ = s/m
    _coef: list[tuple[float, ...]] | None  # the same as Python floats
    _psi_nodes_np: np.ndarray  # unwrapped ψ on the s-grid nodes
    _psi_nodes: list[float]
    _inverse_error: float  # along-track error of the φ(s) table, m

    # ---- to be provided by subclasses -------------------------------------------------------
    def _curve(self, phi: Any, xp: Any) -> tuple[Any, ...]:  # pragma: no cover - abstract
        """P, P_φ, P_φφ, P_φφφ (12 values) with ``xp`` = math (floats) or numpy (arrays)."""
        raise NotImplementedError

    def _eval(self, phi: float) -> tuple[float, ...]:
        return self._curve(phi, math)

    def _eval_array(self, phi: np.ndarray) -> tuple[np.ndarray, ...]:
        zero = np.zeros_like(phi)
        return tuple(zero + v for v in self._curve(phi, np))  # constants become arrays

    def _forward_grid(self) -> np.ndarray:
        n = max(64, int(math.ceil(self._phi_end / _TWO_PI * 512)))
        return np.linspace(0.0, self._phi_end, n + 1)

    # ---- public -----------------------------------------------------------------------------
    @property
    def length(self) -> float:
        """Arc length of the path, m."""
        return self._L

    @property
    def duration(self) -> float:
        """Time to fly the path once at ``speed``, s."""
        return self._T

    def desired(self, t: float) -> Desired:
        """The desired states of docs/controller.md at time ``t`` (pure function of t; floats)."""
        t = float(t)
        if t != t or t in (math.inf, -math.inf):
            raise ValueError(f"t must be finite, got {t!r}")
        (x, y, z, vx, vy, vz, ax, ay, az, jx, jy, jz, j) = self._kin(t)
        return self._table(t, x, y, z, vx, vy, vz, ax, ay, az, jx, jy, jz, j)

    def sample(self, t: float):
        """``(η, η̇, η̈, η⃛)`` at time ``t`` as 3-tuples of floats (NED, m and s)."""
        t = float(t)
        if t != t or t in (math.inf, -math.inf):
            raise ValueError(f"t must be finite, got {t!r}")
        k = self._kin(t)
        return (k[0], k[1], k[2]), (k[3], k[4], k[5]), (k[6], k[7], k[8]), (k[9], k[10], k[11])

    def desired_array(self, t: Any) -> dict[str, np.ndarray]:
        """Vectorised ``desired``: dict of arrays keyed by ``Desired`` field names."""
        t = np.asarray(t, dtype=float)
        shape = t.shape
        t = t.ravel()
        if not np.all(np.isfinite(t)):
            raise ValueError("t must be finite")
        c = self.speed
        L = self._L
        s = c * t
        sc = np.clip(s, 0.0, L)
        ext = (s < 0.0) | (s > L)
        phi, j = self._phi_of_s_array(sc)
        P = self._eval_array(phi)
        v, a, jk = self._chain_array(P)
        x, y, z = P[0], P[1], P[2]
        vx, vy, vz = v
        ax, ay, az = a
        jx, jy, jz = jk
        if np.any(ext):
            dt = np.where(ext, t - sc / c, 0.0)
            x = x + vx * dt
            y = y + vy * dt
            z = z + vz * dt
            keep = ~ext
            ax, ay, az = ax * keep, ay * keep, az * keep
            jx, jy, jz = jx * keep, jy * keep, jz * keep
        V2 = vx * vx + vy * vy + vz * vz
        V = np.sqrt(V2)
        Vh2 = vx * vx + vy * vy
        Vh = np.sqrt(Vh2)
        va = vx * ax + vy * ay + vz * az
        Vd = va / V
        Vdd = (ax * ax + ay * ay + az * az + vx * jx + vy * jy + vz * jz - Vd * Vd) / V
        Vhd = (vx * ax + vy * ay) / Vh
        theta = -np.arcsin(np.clip(vz / V, -1.0, 1.0))
        raw = np.arctan2(vy, vx)
        ref = self._psi_nodes_np[j]
        psi = raw + _TWO_PI * np.round((ref - raw) / _TWO_PI)
        D = V * Vh
        Dd = Vd * Vh + V * Vhd
        N = az * V - vz * Vd
        Nd = jz * V - vz * Vdd
        q = -N / D
        qdot = -(Nd * D - N * Dd) / (D * D)
        M = vx * ay - vy * ax
        Md = vx * jy - vy * jx
        r = M / D
        rdot = (Md * D - M * Dd) / (D * D)
        out = {
            "t": t, "x": x, "y": y, "z": z, "u": V, "udot": Vd, "theta": theta, "psi": psi,
            "q": q, "r": r, "qdot": qdot, "rdot": rdot,
        }
        return {k: np.array(vv, dtype=float).reshape(shape) for k, vv in out.items()}

    # ---- construction -----------------------------------------------------------------------
    def _setup(self) -> None:
        st = object.__setattr__
        st(self, "_const_m", getattr(self, "_const_m", None))
        grid = np.asarray(self._forward_grid(), dtype=float)
        h = np.diff(grid)
        nodes = (grid[:-1, None] + h[:, None] * _GL_X[None, :]).ravel()
        m_nodes = self._m_array(nodes)
        self._check_geometry(np.concatenate([grid, nodes]))
        seg = (m_nodes.reshape(-1, _GL_X.size) * _GL_W[None, :]).sum(axis=1) * h
        S = np.concatenate([[0.0], np.cumsum(seg)])
        L = float(S[-1])
        if self._const_m is not None:  # exact for constant |P_φ|
            L = float(self._const_m * self._phi_end)
        if not (L > 0.0 and math.isfinite(L)):
            raise InvalidPath(f"path length must be finite and > 0, got {L!r}")
        st(self, "_L", L)
        st(self, "_T", L / self.speed)
        st(self, "_fgrid", grid)
        st(self, "_fS", S)
        if self._const_m is not None:
            st(self, "_inv_m", 1.0 / self._const_m)
        n = max(64, int(math.ceil(L / 0.25)))
        tol = 1e-12 * max(1.0, L)
        while True:
            sj = np.linspace(0.0, L, n + 1)
            if self._const_m is None:
                coef, err = self._build_inverse(sj)
            else:
                coef, err = None, 0.0
            psi_ok, psi_nodes = self._build_winding(sj, coef)
            if err <= tol and psi_ok:
                break
            if n > 2_000_000:
                raise InvalidPath(
                    f"{type(self).__name__}: could not tabulate the arc-length inverse "
                    f"(error {err:.3g} m); is the path nearly stationary or kinked?"
                )
            n *= 2
        st(self, "_n", n)
        st(self, "_hs", L / n)
        st(self, "_inv_hs", n / L)
        st(self, "_coef_np", coef)
        st(self, "_coef", None if coef is None else [tuple(r) for r in coef.tolist()])
        st(self, "_psi_nodes_np", psi_nodes)
        st(self, "_psi_nodes", psi_nodes.tolist())
        st(self, "_inverse_error", float(err))

    def _m_array(self, phi: np.ndarray) -> np.ndarray:
        P = self._eval_array(phi)
        return np.sqrt(P[3] ** 2 + P[4] ** 2 + P[5] ** 2)

    def _check_geometry(self, phi: np.ndarray) -> None:
        P = self._eval_array(phi)
        x1, y1, z1 = P[3], P[4], P[5]
        m = np.sqrt(x1 * x1 + y1 * y1 + z1 * z1)
        Vh = np.sqrt(x1 * x1 + y1 * y1)
        name = type(self).__name__
        scale = float(np.max(m)) if m.size else 0.0
        if not np.all(np.isfinite(m)):
            raise InvalidPath(f"{name}: path is not finite")
        i = int(np.argmin(m))
        if not scale > 0.0 or m[i] <= 1e-9 * scale:
            raise InvalidPath(
                f"{name}: path has a stationary point (|dP/dφ| = 0) near φ = {phi[i]:.6g}"
            )
        ratio = Vh / m
        i = int(np.argmin(ratio))
        if ratio[i] <= 1e-9:
            raise InvalidPath(
                f"{name}: path has a vertical tangent (horizontal speed V_h = 0) near "
                f"φ = {phi[i]:.6g}, point {tuple(float(P[k][i]) for k in range(3))}; ψ_d is "
                "undefined there"
            )
        pitch = math.degrees(math.acos(min(1.0, float(ratio[i]))))
        if pitch > self.max_pitch_deg:
            raise InvalidPath(
                f"{name}: path tangent is {pitch:.2f}° from horizontal near φ = {phi[i]:.6g}, "
                f"steeper than max_pitch_deg = {self.max_pitch_deg:g}°"
            )

    def _s_of_phi_array(self, phi: np.ndarray, i: np.ndarray) -> np.ndarray:
        """Gauss–Legendre arc length s(φ), with φ inside forward interval i."""
        g0 = self._fgrid[i]
        d = phi - g0
        pts = g0[:, None] + d[:, None] * _GL_X[None, :]
        m = self._m_array(pts.ravel()).reshape(pts.shape)
        return self._fS[i] + d * (m * _GL_W[None, :]).sum(axis=1)

    def _phi_exact_array(self, s: np.ndarray) -> np.ndarray:
        """Newton solve of s(φ) = s on the Gauss–Legendre table (construction only)."""
        grid, S = self._fgrid, self._fS
        i = np.clip(np.searchsorted(S, s, side="right") - 1, 0, grid.size - 2)
        lo, hi = grid[i], grid[i + 1]
        phi = lo + (hi - lo) * (s - S[i]) / (S[i + 1] - S[i])
        for _ in range(30):
            f = self._s_of_phi_array(phi, i) - s
            step = f / self._m_array(phi)
            phi = np.clip(phi - step, lo, hi)
            if np.max(np.abs(step)) <= 1e-15 * max(1.0, self._phi_end):
                break
        return phi

    def _dphi_array(self, phi: np.ndarray):
        P = self._eval_array(phi)
        x1, y1, z1, x2, y2, z2 = P[3:9]
        mm = x1 * x1 + y1 * y1 + z1 * z1
        m = np.sqrt(mm)
        mp = (x1 * x2 + y1 * y2 + z1 * z2) / m
        return 1.0 / m, -mp / (m * mm)

    def _build_inverse(self, sj: np.ndarray):
        L = self._L
        phi = self._phi_exact_array(sj)
        phi[0], phi[-1] = 0.0, self._phi_end
        d1, d2 = self._dphi_array(phi)
        h = sj[1] - sj[0]
        coef = np.stack(
            _hermite5(phi[:-1], h * d1[:-1], h * h * d2[:-1], phi[1:], h * d1[1:], h * h * d2[1:]),
            axis=1,
        )
        # check at the midpoints, where the Hermite error w³(1−w)³ peaks
        smid = 0.5 * (sj[:-1] + sj[1:])
        w = 0.5
        ph = ((((coef[:, 5] * w + coef[:, 4]) * w + coef[:, 3]) * w + coef[:, 2]) * w
              + coef[:, 1]) * w + coef[:, 0]
        i = np.clip(np.searchsorted(self._fgrid, ph, side="right") - 1, 0, self._fgrid.size - 2)
        err = float(np.max(np.abs(self._s_of_phi_array(ph, i) - smid))) if L > 0 else 0.0
        if not np.all(np.diff(phi) > 0):
            err = math.inf
        return coef, err

    def _build_winding(self, sj: np.ndarray, coef):
        # unwrap ψ on nodes and midpoints; must move < 1 rad between consecutive samples
        s2 = np.linspace(0.0, self._L, 2 * (sj.size - 1) + 1)
        if coef is None:
            phi = s2 * self._inv_m
        else:
            phi, _ = self._phi_of_s_array_with(s2, coef, sj.size - 1)
        P = self._eval_array(phi)
        raw = np.arctan2(P[4], P[3])
        un = np.unwrap(raw)
        ok = bool(np.max(np.abs(np.diff(un)), initial=0.0) < 1.0)
        return ok, np.ascontiguousarray(un[::2])

    # ---- φ(s) ---------------------------------------------------------------------------------
    def _phi_of_s_array_with(self, s: np.ndarray, coef, n: int):
        inv_h = n / self._L
        u = s * inv_h
        j = np.clip(np.floor(u).astype(np.int64), 0, n - 1)
        w = u - j
        c = coef[j]
        phi = ((((c[:, 5] * w + c[:, 4]) * w + c[:, 3]) * w + c[:, 2]) * w + c[:, 1]) * w + c[:, 0]
        return phi, j

    def _phi_of_s_array(self, s: np.ndarray):
        if self._coef_np is None:
            n = self._n
            j = np.clip(np.floor(s * self._inv_hs).astype(np.int64), 0, n - 1)
            return s * self._inv_m, j
        return self._phi_of_s_array_with(s, self._coef_np, self._n)

    # ---- scalar kinematics ---------------------------------------------------------------------
    def _kin(self, t: float):
        c = self.speed
        L = self._L
        s = c * t
        ext = False
        if s < 0.0:
            sc, ext = 0.0, True
        elif s > L:
            sc, ext = L, True
        else:
            sc = s
        n = self._n
        j = int(sc * self._inv_hs)
        if j >= n:
            j = n - 1
        coef = self._coef
        if coef is None:
            phi = sc * self._inv_m
        else:
            e0, e1, e2, e3, e4, e5 = coef[j]
            w = sc * self._inv_hs - j
            phi = ((((e5 * w + e4) * w + e3) * w + e2) * w + e1) * w + e0
        (x, y, z, x1, y1, z1, x2, y2, z2, x3, y3, z3) = self._eval(phi)
        mm = x1 * x1 + y1 * y1 + z1 * z1
        m = math.sqrt(mm)
        mp = (x1 * x2 + y1 * y2 + z1 * z2) / m
        mpp = (x2 * x2 + y2 * y2 + z2 * z2 + x1 * x3 + y1 * y3 + z1 * z3) / m - mp * mp / m
        f1 = 1.0 / m
        m4 = mm * mm
        f2 = -mp / (m * mm)
        f3 = -mpp / m4 + 3.0 * mp * mp / (m4 * m)
        c2 = c * c
        c3 = c2 * c
        k1 = c * f1
        vx, vy, vz = x1 * k1, y1 * k1, z1 * k1
        a2 = c2 * f1 * f1
        a1 = c2 * f2
        ax, ay, az = x2 * a2 + x1 * a1, y2 * a2 + y1 * a1, z2 * a2 + z1 * a1
        b3 = c3 * f1 * f1 * f1
        b2 = 3.0 * c3 * f1 * f2
        b1 = c3 * f3
        jx = x3 * b3 + x2 * b2 + x1 * b1
        jy = y3 * b3 + y2 * b2 + y1 * b1
        jz = z3 * b3 + z2 * b2 + z1 * b1
        if ext:
            dt = t - sc / c
            x += vx * dt
            y += vy * dt
            z += vz * dt
            ax = ay = az = jx = jy = jz = 0.0
        return x, y, z, vx, vy, vz, ax, ay, az, jx, jy, jz, j

    def _table(self, t, x, y, z, vx, vy, vz, ax, ay, az, jx, jy, jz, j) -> Desired:
        V2 = vx * vx + vy * vy + vz * vz
        V = math.sqrt(V2)
        Vh = math.sqrt(vx * vx + vy * vy)
        Vd = (vx * ax + vy * ay + vz * az) / V
        Vdd = (ax * ax + ay * ay + az * az + vx * jx + vy * jy + vz * jz - Vd * Vd) / V
        Vhd = (vx * ax + vy * ay) / Vh
        sz = vz / V
        if sz > 1.0:
            sz = 1.0
        elif sz < -1.0:
            sz = -1.0
        theta = -math.asin(sz)
        raw = math.atan2(vy, vx)
        psi = raw + _TWO_PI * round((self._psi_nodes[j] - raw) / _TWO_PI)
        D = V * Vh
        Dd = Vd * Vh + V * Vhd
        N = az * V - vz * Vd
        Nd = jz * V - vz * Vdd
        D2 = D * D
        M = vx * ay - vy * ax
        Md = vx * jy - vy * jx
        return Desired(
            t, x, y, z, V, Vd, theta, psi,
            -N / D, M / D, -(Nd * D - N * Dd) / D2, (Md * D - M * Dd) / D2,
        )

    def _chain_array(self, P):
        """Vectorised chain rule (same operation order as the scalar ``_kin``)."""
        x1, y1, z1, x2, y2, z2, x3, y3, z3 = P[3:12]
        c = self.speed
        mm = x1 * x1 + y1 * y1 + z1 * z1
        m = np.sqrt(mm)
        mp = (x1 * x2 + y1 * y2 + z1 * z2) / m
        mpp = (x2 * x2 + y2 * y2 + z2 * z2 + x1 * x3 + y1 * y3 + z1 * z3) / m - mp * mp / m
        f1 = 1.0 / m
        m4 = mm * mm
        f2 = -mp / (m * mm)
        f3 = -mpp / m4 + 3.0 * mp * mp / (m4 * m)
        c2 = c * c
        c3 = c2 * c
        k1 = c * f1
        a2 = c2 * f1 * f1
        a1 = c2 * f2
        b3 = c3 * f1 * f1 * f1
        b2 = 3.0 * c3 * f1 * f2
        b1 = c3 * f3
        return (
            (x1 * k1, y1 * k1, z1 * k1),
            (x2 * a2 + x1 * a1, y2 * a2 + y1 * a1, z2 * a2 + z1 * a1),
            (x3 * b3 + x2 * b2 + x1 * b1, y3 * b3 + y2 * b2 + y1 * b1, z3 * b3 + z2 * b2 + z1 * b1),
        )


Path = ReferencePath


# --------------------------------------------------------------------------------------------
# shapes
# --------------------------------------------------------------------------------------------
def _set(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


@dataclass(frozen=True, eq=True)
class FigureEight(ReferencePath):
    """Figure-eight ``x = x0 + a sin φ, y = y0 + b sin 2φ, z = z0 + dz sin φ``, φ ∈ [0, 2π·laps].

    Flown at constant ground speed by arc-length re-timing.  Default scenario: one lap of the
    default shape is 244.0437 m long, i.e. ``duration`` = 187.726 s at 1.3 m/s (≈ 188 s); its
    minimum horizontal turn radius is 8.350 m (at φ ≈ 4.04 rad and symmetric points) and
    max |r_d| = 0.1553 rad/s.  Starts at (x0, z0 side) heading atan2(2b, a) = 45° for the defaults.
    """

    a: float = 40.0
    b: float = 20.0
    z0: float = 5.0
    dz: float = 2.0
    speed: float = 1.3
    laps: float = 1.0
    x0: float = 0.0
    y0: float = 0.0
    max_pitch_deg: float = 60.0

    def __post_init__(self) -> None:
        _set(self, "a", _pos("a", self.a))
        _set(self, "b", _pos("b", self.b))
        _set(self, "z0", _num("z0", self.z0))
        _set(self, "dz", _num("dz", self.dz))
        _set(self, "speed", _pos("speed", self.speed))
        _set(self, "laps", _pos("laps", self.laps))
        _set(self, "x0", _num("x0", self.x0))
        _set(self, "y0", _num("y0", self.y0))
        _set(self, "max_pitch_deg", _max_pitch(self.max_pitch_deg))
        _set(self, "_phi_end", _TWO_PI * self.laps)
        self._setup()

    def _curve(self, phi, xp):
        a, b, dz = self.a, self.b, self.dz
        sp = xp.sin(phi)
        cp = xp.cos(phi)
        s2 = 2.0 * sp * cp
        c2 = cp * cp - sp * sp
        return (
            self.x0 + a * sp, self.y0 + b * s2, self.z0 + dz * sp,
            a * cp, 2.0 * b * c2, dz * cp,
            -a * sp, -4.0 * b * s2, -dz * sp,
            -a * cp, -8.0 * b * c2, -dz * cp,
        )


@dataclass(frozen=True, eq=True)
class StraightLine(ReferencePath):
    """Straight line from ``start`` with heading ``heading_deg`` (from north toward east) and
    flight-path pitch ``pitch_deg`` (nose-up positive: climbing, i.e. z decreasing)."""

    start: tuple[float, float, float] = (0.0, 0.0, 5.0)
    heading_deg: float = 0.0
    pitch_deg: float = 0.0
    length: float = 200.0  # m; equals the arc length (the base class ``length`` property)
    speed: float = 1.3
    max_pitch_deg: float = 60.0

    def __post_init__(self) -> None:
        _set(self, "start", _vec3("start", self.start))
        _set(self, "heading_deg", _num("heading_deg", self.heading_deg))
        _set(self, "pitch_deg", _num("pitch_deg", self.pitch_deg))
        _set(self, "length", _pos("length", self.length))
        _set(self, "speed", _pos("speed", self.speed))
        _set(self, "max_pitch_deg", _max_pitch(self.max_pitch_deg))
        pitch_deg = self.pitch_deg
        if abs(self.pitch_deg) >= 90.0:
            raise InvalidPath(
                f"StraightLine: pitch_deg = {pitch_deg!r} gives a vertical (or reversed) line; "
                "ψ_d is undefined at vertical — |pitch_deg| must be < 90"
            )
        if abs(self.pitch_deg) > self.max_pitch_deg:
            raise InvalidPath(
                f"StraightLine: |pitch_deg| = {abs(self.pitch_deg):g}° is steeper than "
                f"max_pitch_deg = {self.max_pitch_deg:g}°"
            )
        th = math.radians(self.pitch_deg)
        ps = math.radians(self.heading_deg)
        ct = math.cos(th)
        _set(self, "_dir", (ct * math.cos(ps), ct * math.sin(ps), -math.sin(th)))
        _set(self, "_phi_end", self.length)
        _set(self, "_const_m", 1.0)
        self._setup()

    def _forward_grid(self) -> np.ndarray:
        return np.linspace(0.0, self._phi_end, 65)

    def _curve(self, phi, xp):
        dx, dy, dz = self._dir
        x0, y0, z0 = self.start
        return (x0 + dx * phi, y0 + dy * phi, z0 + dz * phi, dx, dy, dz,
                0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True, eq=True)
class Helix(ReferencePath):
    """Helix about a vertical axis through ``center`` (NED).

    Point: ``center + (R cos α, R sin α, climb_per_turn·φ/2π)`` with ``α = α0 ± φ``,
    φ ∈ [0, 2π·turns]; ``α0 = start_angle_deg`` is measured from north toward east, so the path
    starts at ``center + R(cos α0, sin α0, 0)``.  ``clockwise=True`` (seen from above in NED, i.e.
    north → east → south) means ψ_d increases.  ``climb_per_turn`` is metres of z per turn
    (negative = ascending, since z is down).
    """

    center: tuple[float, float, float] = (0.0, 0.0, 5.0)
    radius: float = 20.0
    climb_per_turn: float = -2.0
    turns: float = 2.0
    clockwise: bool = True
    start_angle_deg: float = 0.0
    speed: float = 1.3
    max_pitch_deg: float = 60.0

    def __post_init__(self) -> None:
        _set(self, "center", _vec3("center", self.center))
        _set(self, "radius", _pos("radius", self.radius))
        _set(self, "climb_per_turn", _num("climb_per_turn", self.climb_per_turn))
        _set(self, "turns", _pos("turns", self.turns))
        if not isinstance(self.clockwise, (bool, np.bool_)):
            raise InvalidPath(f"clockwise must be a bool, got {self.clockwise!r}")
        _set(self, "clockwise", bool(self.clockwise))
        _set(self, "start_angle_deg", _num("start_angle_deg", self.start_angle_deg))
        _set(self, "speed", _pos("speed", self.speed))
        _set(self, "max_pitch_deg", _max_pitch(self.max_pitch_deg))
        kz = self.climb_per_turn / _TWO_PI
        pitch = math.degrees(math.atan2(abs(kz), self.radius))
        if pitch > self.max_pitch_deg:
            raise InvalidPath(
                f"Helix: flight-path angle {pitch:.2f}° (climb_per_turn {self.climb_per_turn:g} m "
                f"on radius {self.radius:g} m) is steeper than max_pitch_deg = "
                f"{self.max_pitch_deg:g}°"
            )
        _set(self, "_kz", kz)
        _set(self, "_sigma", 1.0 if self.clockwise else -1.0)
        _set(self, "_alpha0", math.radians(self.start_angle_deg))
        _set(self, "_phi_end", _TWO_PI * self.turns)
        _set(self, "_const_m", math.sqrt(self.radius * self.radius + kz * kz))
        self._setup()

    def _curve(self, phi, xp):
        R, sg, kz = self.radius, self._sigma, self._kz
        al = self._alpha0 + sg * phi
        ca = xp.cos(al)
        sa = xp.sin(al)
        cx, cy, cz = self.center
        return (
            cx + R * ca, cy + R * sa, cz + kz * phi,
            -sg * R * sa, sg * R * ca, kz,
            -R * ca, -R * sa, 0.0,
            sg * R * sa, -sg * R * ca, 0.0,
        )


@dataclass(frozen=True, eq=True)
class WaypointSpline(ReferencePath):
    """Interpolating spline of odd degree ``degree`` ≥ 5 through ``waypoints`` (≥ 3 points).

    Parameter: cumulative chord length.  End conditions: "natural" — derivatives of orders
    (k+1)/2 … k−1 vanish at both ends (orders 3 and 4 for the quintic), which makes the spline
    C^(k−1) and lets it interpolate as few as 3 waypoints (scipy ``make_interp_spline`` with these
    ``bc_type``; its not-a-knot default would need ≥ k+1 points).  Re-timed by arc length.
    """

    waypoints: tuple[tuple[float, float, float], ...] = ()
    speed: float = 1.3
    degree: int = 5
    max_pitch_deg: float = 60.0

    def __post_init__(self) -> None:
        from scipy.interpolate import BSpline, PPoly, make_interp_spline

        # the piecewise-polynomial tables, set below (not dataclass fields)
        self._breaks_np: np.ndarray  # piece boundaries (chord-length parameter)
        self._breaks: list[float]
        self._npieces: int
        self._C_np: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # P, P_φ, P_φφ, P_φφφ
        # per piece, the 12 ascending coefficient tuples of x, y, z and their derivatives
        self._C: list[tuple[tuple[float, ...], ...]]
        try:
            raw = list(self.waypoints)
        except TypeError:
            raise InvalidPath(
                f"waypoints must be a sequence of (x, y, z), got {self.waypoints!r}"
            ) from None
        wps = tuple(_vec3(f"waypoints[{i}]", w) for i, w in enumerate(raw))
        _set(self, "waypoints", wps)
        _set(self, "speed", _pos("speed", self.speed))
        _set(self, "max_pitch_deg", _max_pitch(self.max_pitch_deg))
        k = self.degree
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 5 or k % 2 == 0 \
                or k > 9:
            raise InvalidPath(f"degree must be an odd integer in 5..9, got {k!r}")
        k = int(k)
        _set(self, "degree", k)
        if len(wps) < 3:
            raise InvalidPath(
                f"WaypointSpline needs at least 3 waypoints, got {len(wps)} "
                "(use StraightLine for two points)"
            )
        pts = np.array(wps, dtype=float)
        chord = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        tol = 1e-9 * max(1.0, float(np.max(np.abs(pts))))
        for i, d in enumerate(chord):
            if d <= tol:
                raise InvalidPath(
                    f"WaypointSpline: repeated consecutive waypoints {i} and {i + 1} "
                    f"({wps[i]} and {wps[i + 1]})"
                )
        u = np.concatenate([[0.0], np.cumsum(chord)])
        half = (k + 1) // 2
        bc = [(o, np.zeros(3)) for o in range(half, k)]
        try:
            spl = make_interp_spline(u, pts, k=k, bc_type=(bc, bc))
        except (ValueError, np.linalg.LinAlgError) as e:  # pragma: no cover - defensive
            raise InvalidPath(f"WaypointSpline: interpolation failed: {e}") from e
        # piecewise-polynomial form: per piece, ascending Taylor coefficients about its left end
        comps = [PPoly.from_spline(BSpline(spl.t, spl.c[:, d], k)) for d in range(3)]
        x = comps[0].x
        keep = np.nonzero(np.diff(x) > 0)[0]
        breaks = x[np.r_[keep, keep[-1] + 1]]
        # PPoly c: (k+1, pieces) highest power first -> (pieces, 3, k+1) ascending
        C = np.stack([cp.c[::-1, keep].T for cp in comps], axis=1)
        D1 = C[:, :, 1:] * np.arange(1, k + 1)
        D2 = D1[:, :, 1:] * np.arange(1, k)
        D3 = D2[:, :, 1:] * np.arange(1, k - 1)
        _set(self, "_breaks_np", breaks)
        _set(self, "_breaks", breaks.tolist())
        _set(self, "_npieces", int(breaks.size - 1))
        _set(self, "_C_np", (C, D1, D2, D3))
        _set(self, "_C", [
            (tuple(C[i, 0].tolist()), tuple(C[i, 1].tolist()), tuple(C[i, 2].tolist()),
             tuple(D1[i, 0].tolist()), tuple(D1[i, 1].tolist()), tuple(D1[i, 2].tolist()),
             tuple(D2[i, 0].tolist()), tuple(D2[i, 1].tolist()), tuple(D2[i, 2].tolist()),
             tuple(D3[i, 0].tolist()), tuple(D3[i, 1].tolist()), tuple(D3[i, 2].tolist()))
            for i in range(breaks.size - 1)
        ])
        _set(self, "_phi_end", float(breaks[-1]))
        self._setup()

    def _forward_grid(self) -> np.ndarray:
        b = self._breaks_np
        parts = []
        for i in range(b.size - 1):
            n = max(32, int(math.ceil((b[i + 1] - b[i]) / 0.5)))
            parts.append(np.linspace(b[i], b[i + 1], n + 1)[:-1])
        parts.append(b[-1:])
        return np.concatenate(parts)

    def _eval(self, phi: float):
        i = bisect_right(self._breaks, phi) - 1
        if i < 0:
            i = 0
        elif i >= self._npieces:
            i = self._npieces - 1
        d = phi - self._breaks[i]
        k = self.degree
        pw = [1.0, d]
        for _ in range(k - 1):
            pw.append(pw[-1] * d)
        pw1, pw2, pw3 = pw[:k], pw[:k - 1], pw[:k - 2]
        c = self._C[i]
        return (
            sum(map(mul, c[0], pw)), sum(map(mul, c[1], pw)), sum(map(mul, c[2], pw)),
            sum(map(mul, c[3], pw1)), sum(map(mul, c[4], pw1)), sum(map(mul, c[5], pw1)),
            sum(map(mul, c[6], pw2)), sum(map(mul, c[7], pw2)), sum(map(mul, c[8], pw2)),
            sum(map(mul, c[9], pw3)), sum(map(mul, c[10], pw3)), sum(map(mul, c[11], pw3)),
        )

    def _eval_array(self, phi):
        phi = np.asarray(phi, dtype=float)
        i = np.clip(np.searchsorted(self._breaks_np, phi, side="right") - 1, 0, self._npieces - 1)
        d = phi - self._breaks_np[i]
        k = self.degree
        pw = d[:, None] ** np.arange(k + 1)[None, :]
        out = []
        for n, A in enumerate(self._C_np):
            Ai = A[i]  # (M, 3, k+1-n)
            val = np.einsum("mcn,mn->mc", Ai, pw[:, : k + 1 - n])
            out.extend((val[:, 0], val[:, 1], val[:, 2]))
        return tuple(out)


# --------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------
_TYPES: dict[str, type] = {
    "figure8": FigureEight,
    "line": StraightLine,
    "helix": Helix,
    "spline": WaypointSpline,
}

_KEYS: dict[str, tuple[str, ...]] = {
    "figure8": ("a", "b", "z0", "dz", "speed", "laps", "x0", "y0", "max_pitch_deg"),
    "line": ("start", "heading_deg", "pitch_deg", "length", "speed", "max_pitch_deg"),
    "helix": ("center", "radius", "climb_per_turn", "turns", "clockwise", "start_angle_deg",
              "speed", "max_pitch_deg"),
    "spline": ("waypoints", "speed", "degree", "max_pitch_deg"),
}


def path_from_config(cfg: Mapping[str, Any]) -> ReferencePath:
    """Build a path from a dict such as ``{"type": "figure8", "a": 40, "speed": 1.3}``.

    Types: ``figure8`` (FigureEight), ``line`` (StraightLine), ``helix`` (Helix),
    ``spline`` (WaypointSpline); other keys are the constructor arguments.  An unknown type, an
    unknown key or an invalid value raises ``InvalidPath`` naming it.
    """
    if not isinstance(cfg, Mapping):
        raise InvalidPath(f"path config must be a mapping, got {type(cfg).__name__}")
    if "type" not in cfg:
        raise InvalidPath(f"path config needs a 'type' (one of {sorted(_TYPES)})")
    kind = cfg["type"]
    if not isinstance(kind, str) or kind not in _TYPES:
        raise InvalidPath(f"unknown path type {kind!r}; expected one of {sorted(_TYPES)}")
    allowed = _KEYS[kind]
    kwargs = {}
    for key, value in cfg.items():
        if key == "type":
            continue
        if key not in allowed:
            raise InvalidPath(
                f"unknown key {key!r} for path type {kind!r}; allowed: {', '.join(allowed)}"
            )
        kwargs[key] = value
    return _TYPES[kind](**kwargs)
