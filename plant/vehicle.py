"""Vehicle description loaded from a TOML data file (default: REMUS 100, Prestero 2001)."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import numpy as np

__all__ = ["Vehicle", "VehicleError", "load_vehicle", "builtin_vehicles"]


class VehicleError(ValueError):
    """A vehicle file that is missing a coefficient or holds an invalid one."""


_ADDED = ("X_udot", "Y_vdot", "Z_wdot", "K_pdot", "M_qdot", "N_rdot",
          "Y_rdot", "Z_qdot", "M_wdot", "N_vdot")
_HYDRO = ("X_uu", "X_wq", "X_qq", "X_vr", "X_rr",
          "Y_vv", "Y_rr", "Y_uv", "Y_ur", "Y_wp", "Y_pq", "Y_uudr",
          "Z_ww", "Z_qq", "Z_uw", "Z_uq", "Z_vp", "Z_rp", "Z_uuds",
          "K_pp",
          "M_ww", "M_qq", "M_uw", "M_uq", "M_vp", "M_rp", "M_uuds",
          "N_vv", "N_rr", "N_uv", "N_ur", "N_wp", "N_pq", "N_uudr")
_PROP = ("T_nn", "T_nu", "Q_nn")
_ACT = ("n_max", "ndot_max", "thruster_tau", "fin_max_deg", "fin_rate_deg", "fin_tau", "fin_x")


@dataclass(frozen=True)
class Vehicle:
    """All coefficients of one vehicle, SI units; see plant/data/remus100.toml."""

    name: str
    length: float
    diameter: float
    mass: float
    g: float
    buoyancy: float
    cg: tuple[float, float, float]
    cb: tuple[float, float, float]
    inertia: tuple[float, float, float]
    rho: float
    added: Mapping[str, float]
    hydro: Mapping[str, float]
    prop: Mapping[str, float]
    act: Mapping[str, float]
    source: str = ""
    path: str = field(default="", compare=False)

    @property
    def weight(self) -> float:
        return self.mass * self.g

    def mass_matrix(self) -> np.ndarray:
        """6x6 rigid-body + added mass matrix (body frame, about the CB)."""
        m = self.mass
        xg, yg, zg = self.cg
        ixx, iyy, izz = self.inertia
        a = self.added
        mrb = np.array([
            [m, 0, 0, 0, m * zg, -m * yg],
            [0, m, 0, -m * zg, 0, m * xg],
            [0, 0, m, m * yg, -m * xg, 0],
            [0, -m * zg, m * yg, ixx, 0, 0],
            [m * zg, 0, -m * xg, 0, iyy, 0],
            [-m * yg, m * xg, 0, 0, 0, izz],
        ], dtype=float)
        ma = np.zeros((6, 6))
        ma[0, 0] = -a["X_udot"]
        ma[1, 1] = -a["Y_vdot"]
        ma[1, 5] = -a["Y_rdot"]
        ma[2, 2] = -a["Z_wdot"]
        ma[2, 4] = -a["Z_qdot"]
        ma[3, 3] = -a["K_pdot"]
        ma[4, 2] = -a["M_wdot"]
        ma[4, 4] = -a["M_qdot"]
        ma[5, 1] = -a["N_vdot"]
        ma[5, 5] = -a["N_rdot"]
        return mrb + ma

    def trim_rpm(self, u: float) -> float:
        """Propeller speed (rpm) whose thrust balances the axial drag at water speed u (m/s)."""
        drag = -self.hydro["X_uu"] * u * abs(u)
        t_nn, t_nu = self.prop["T_nn"], self.prop["T_nu"]
        # T_nn n^2 + T_nu n u = drag, n >= 0
        if t_nu == 0.0:
            return math.sqrt(max(drag, 0.0) / t_nn)
        b = t_nu * u
        return (-b + math.sqrt(b * b + 4 * t_nn * max(drag, 0.0))) / (2 * t_nn)

    def command_inertia(self, speed: float, full_mass_matrix: bool = False) -> dict[str, float]:
        """True inertia in the controller's command units at water speed ``speed`` (m/s).

        The controller's inputs are tau_u = |n| n (rpm^2) and tau_q, tau_r in radians of fin
        (delta = k_delta * tau). Then, from m11 du/dt = T_nn tau_u and
        m55 dq/dt = |M_uuds| U^2 delta (likewise yaw):

            m_u = (m - X_udot) / T_nn                   [rpm^2 per m/s^2]
            m_q = (I_yy - M_qdot) / (|M_uuds| U^2)      [rad of fin per rad/s^2]
            m_r = (I_zz - N_rdot) / (|N_uudr| U^2)

        With ``full_mass_matrix`` the pitch/yaw inertia is the one seen through the whole
        coupled mass matrix (heave-pitch and sway-yaw coupling, fin force and moment together).
        """
        if not (math.isfinite(speed) and speed > 0):
            raise VehicleError(f"speed must be > 0, got {speed!r}")
        h = self.hydro
        m_u = (self.mass - self.added["X_udot"]) / self.prop["T_nn"]
        u2 = speed * speed
        if not full_mass_matrix:
            m_q = (self.inertia[1] - self.added["M_qdot"]) / (abs(h["M_uuds"]) * u2)
            m_r = (self.inertia[2] - self.added["N_rdot"]) / (abs(h["N_uudr"]) * u2)
        else:
            minv = np.linalg.inv(self.mass_matrix())
            # generalized force per rad of fin: stern plane (Z, M), rudder (Y, N)
            f_s = np.zeros(6)
            f_s[2], f_s[4] = h["Z_uuds"] * u2, h["M_uuds"] * u2
            f_r = np.zeros(6)
            f_r[1], f_r[5] = h["Y_uudr"] * u2, h["N_uudr"] * u2
            m_q = 1.0 / abs(float((minv @ f_s)[4]))
            m_r = 1.0 / abs(float((minv @ f_r)[5]))
        return {"m_u": m_u, "m_q": m_q, "m_r": m_r}


def _floats(section: Mapping[str, Any], names: tuple[str, ...], where: str) -> dict[str, float]:
    out = {}
    for n in names:
        if n not in section:
            raise VehicleError(f"{where}: missing coefficient {n!r}")
        v = section[n]
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            raise VehicleError(f"{where}: {n} must be a finite number, got {v!r}")
        out[n] = float(v)
    return out


def builtin_vehicles() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("plant").joinpath("data").iterdir()
                  if p.name.endswith(".toml"))


def load_vehicle(name_or_path: str | Path = "remus100") -> Vehicle:
    """Load a vehicle by built-in name (``remus100``) or from a TOML file path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise VehicleError(f"vehicle file not found: {p}")
        text = p.read_text()
        where = str(p)
    else:
        res = resources.files("plant").joinpath("data", f"{name_or_path}.toml")
        if not res.is_file():
            raise VehicleError(
                f"unknown vehicle {name_or_path!r}; built-in: {', '.join(builtin_vehicles())}")
        text = res.read_text()
        where = f"plant/data/{name_or_path}.toml"
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise VehicleError(f"{where}: {e}") from None
    try:
        rb = d["rigid_body"]
        rb_f = _floats(rb, ("length", "diameter", "mass", "g", "buoyancy", "rho"), where)
        vecs: dict[str, tuple[float, float, float]] = {}
        for k in ("cg", "cb", "inertia"):
            v = rb[k]
            if len(v) != 3 or not all(isinstance(x, (int, float)) and math.isfinite(x) for x in v):
                raise VehicleError(f"{where}: rigid_body.{k} must be 3 finite numbers")
            vecs[k] = (float(v[0]), float(v[1]), float(v[2]))
        veh = Vehicle(
            name=str(d.get("name", p.stem)), source=str(d.get("source", "")), path=where,
            cg=vecs["cg"], cb=vecs["cb"], inertia=vecs["inertia"], **rb_f,
            added=_floats(d["added_mass"], _ADDED, where),
            hydro=_floats(d["hydrodynamics"], _HYDRO, where),
            prop=_floats(d["propulsion"], _PROP, where),
            act=_floats(d["actuators"], _ACT, where),
        )
    except KeyError as e:
        raise VehicleError(f"{where}: missing section or key {e}") from None
    if veh.mass <= 0 or min(veh.inertia) <= 0 or veh.prop["T_nn"] <= 0:
        raise VehicleError(f"{where}: mass, inertia and T_nn must be > 0")
    return veh
