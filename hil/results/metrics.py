"""Run metrics: the paper's Table 1 (RMS errors in {D}) and actuator statistics."""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from controller.tde import Status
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


def _timing(scn: Any, t: np.ndarray, cols: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """Which reference timing law ran (controller.timing) and how far the reference's clock
    fell behind the run's: the lag t - t_ref, at the end and at most (s)."""
    tm = getattr(scn, "timing", None)
    out: dict[str, Any] = {"law": tm.law if tm is not None else "fixed"}
    if tm is not None and tm.law == "wait":
        out.update(wait_error_m=tm.wait_error, wait_span_m=tm.wait_span)
    t_ref = cols.get("ref_t")
    lag = (t - t_ref) if t_ref is not None and t.size else np.zeros(0)
    lag = lag[np.isfinite(lag)]
    out["lag_end_s"] = float(lag[-1]) if lag.size else 0.0
    out["lag_max_s"] = float(np.max(lag)) if lag.size else 0.0
    return out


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
        "held_samples": int(np.count_nonzero(status & Status.HELD)),
        "failsafe_samples": int(np.count_nonzero(status & Status.FAILSAFE)),
        "dvl_dead_reckoning_samples": int(np.count_nonzero(status & Status.DVL_DEAD_RECKONING)),
        "dvl_rejected_samples": int(np.count_nonzero(status & Status.DVL_REJECTED)),
        "reference_timing": _timing(scn, t, cols),
        "sensor_events": dict(sensor_events or {}),
        "max_error_m": float(np.max(np.linalg.norm(path_frame_errors(cols), axis=1)))
        if t.size else math.nan,
    }
