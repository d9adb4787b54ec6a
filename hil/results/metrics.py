"""Run metrics: the paper's Table 1 (RMS errors in {D}) and actuator statistics."""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from drivers.limits import Limit

__all__ = ["path_frame_errors", "table1", "summarize", "table1_row"]


def path_frame_errors(cols: Mapping[str, np.ndarray], prefix: str = "") -> np.ndarray:
    """^D eta_e = R_d^T (eta_d - eta) of the TRUE position, one row per sample (N x 3)."""
    ex = cols["ref_x"] - cols[prefix + "x"]
    ey = cols["ref_y"] - cols[prefix + "y"]
    ez = cols["ref_z"] - cols[prefix + "z"]
    th, ps = cols["ref_theta"], cols["ref_psi"]
    sth, cth, sps, cps = np.sin(th), np.cos(th), np.sin(ps), np.cos(ps)
    return np.stack([cps * cth * ex + sps * cth * ey - sth * ez,
                     -sps * ex + cps * ey,
                     cps * sth * ex + sps * sth * ey + cth * ez], axis=1)


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a)))) if a.size else math.nan


def table1(cols: Mapping[str, np.ndarray]) -> dict[str, float]:
    e = path_frame_errors(cols)
    return {"along_track": _rms(e[:, 0]), "lateral": _rms(e[:, 1]), "vertical": _rms(e[:, 2]),
            "total": _rms(np.linalg.norm(e, axis=1))}


def table1_row(m: Mapping[str, float]) -> str:
    return (f"RMS error in {{D}} [m]  along-track {m['along_track']:.4f}  lateral "
            f"{m['lateral']:.4f}  vertical {m['vertical']:.4f}  total {m['total']:.4f}")


def _share(flags: np.ndarray, bit: Limit) -> float:
    return float(np.mean((flags.astype(np.int64) & int(bit)) != 0)) if flags.size else 0.0


def summarize(scn: Any, cols: Mapping[str, np.ndarray], diverged: bool = False, reason: str = "",
              sensor_events: Mapping[str, int] | None = None) -> dict[str, Any]:
    t = cols["t"]
    # rudder chatter: RMS step-to-step change of the commanded rudder (deg), as in Fig. 9 vs 16
    dr = np.degrees(cols["cmd_delta_r"])
    ds = np.degrees(cols["cmd_delta_s"])
    chatter = {"rudder_deg": _rms(np.diff(dr)), "stern_deg": _rms(np.diff(ds)),
               "thruster_rpm": _rms(np.diff(cols["cmd_n"]))}
    sat = {}
    for ch, key in (("thruster", "lim_n"), ("stern", "lim_s"), ("rudder", "lim_r")):
        sat[ch] = {"magnitude": _share(cols[key], Limit.MAGNITUDE),
                   "rate": _share(cols[key], Limit.RATE),
                   "sign": _share(cols[key], Limit.SIGN)}
    status = cols["status"].astype(np.int64)
    cp = scn.controller
    return {
        "scenario": scn.name,
        "seed": scn.seed,
        "duration_s": float(t[-1]) if t.size else 0.0,
        "samples": int(t.size),
        "diverged": bool(diverged),
        "diverged_reason": reason,
        "table1_rms_m": table1(cols),
        "chatter_rms_step": chatter,
        "saturation_share": sat,
        "controller": {"attitude": cp.attitude, "m_u": cp.m_u, "m_q": cp.m_q, "m_r": cp.m_r,
                       "beta": [cp.beta_u, cp.beta_q, cp.beta_r], "window": cp.window,
                       "anti_windup": cp.anti_windup},
        "held_samples": int(np.count_nonzero(status & 1)),
        "failsafe_samples": int(np.count_nonzero(status & 2)),
        "sensor_events": dict(sensor_events or {}),
        "max_error_m": float(np.max(np.linalg.norm(path_frame_errors(cols), axis=1)))
        if t.size else math.nan,
    }
