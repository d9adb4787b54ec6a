"""Sensor models: navigation position, AHRS, gyro and DVL, each with its own seeded stream.

Every sensor adds white noise and an optional random-walk bias. The DVL can drop out (its
outputs become NaN for a while: the controller must hold) and glitch (a velocity spike of a
few samples, like the bottom-lock bounces of the paper's Fig. 15). Random numbers are drawn in
blocks from one ``numpy.random.Generator`` per sensor, so enabling one model never changes the
noise of another, and the same seed gives the same samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple, Sequence

import numpy as np

__all__ = ["SensorConfig", "SensorConfigError", "Measurement", "Sensors"]


class SensorConfigError(ValueError):
    pass


class Measurement(NamedTuple):
    """What the vehicle's navigation hands the controller at one sample (NaN = not available)."""

    t: float
    x: float  # m, NED
    y: float
    z: float
    phi: float  # rad
    theta: float
    psi: float
    u: float  # m/s, surge over ground (DVL)
    q: float  # rad/s
    r: float
    vn: float  # m/s, ground velocity in NED (DVL rotated by the AHRS attitude)
    ve: float
    vd: float


@dataclass(frozen=True)
class SensorConfig:
    pos_std: float = 0.05  # m
    att_std: float = 0.003  # rad (phi, theta, psi)
    rate_std: float = 0.002  # rad/s (p, q, r)
    vel_std: float = 0.01  # m/s per DVL beam axis (body u, v, w)
    pos_bias_walk: float = 0.0  # m/sqrt(s), navigation drift
    rate_bias_walk: float = 0.0  # rad/s/sqrt(s), gyro bias drift
    dvl_dropout_rate: float = 0.0  # dropouts per second
    dvl_dropout_mean: float = 1.0  # s, mean dropout length (exponential)
    dvl_glitch_rate: float = 0.0  # glitches per second
    dvl_glitch_std: float = 0.3  # m/s, size of a glitch (normal, body x)
    dvl_glitch_samples: int = 3  # samples a glitch lasts

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise SensorConfigError(f"sensors.{f.name} must be a finite number >= 0, got {v!r}")
        if self.dvl_dropout_mean <= 0:
            raise SensorConfigError("sensors.dvl_dropout_mean must be > 0")


class _Stream:
    """Standard normals and uniforms from one generator, drawn in blocks of Python floats."""

    __slots__ = ("_rng", "_n", "_ni", "_u", "_ui")

    def __init__(self, seed: Sequence[int]):
        self._rng = np.random.Generator(np.random.PCG64(list(seed)))
        self._n: list[float] = []
        self._ni = 0
        self._u: list[float] = []
        self._ui = 0

    def normal(self) -> float:
        if self._ni >= len(self._n):
            self._n = self._rng.standard_normal(1024).tolist()
            self._ni = 0
        x = self._n[self._ni]
        self._ni += 1
        return x

    def uniform(self) -> float:
        if self._ui >= len(self._u):
            self._u = self._rng.random(256).tolist()
            self._ui = 0
        x = self._u[self._ui]
        self._ui += 1
        return x


class Sensors:
    """Stateful sensor suite; ``measure`` is called once per control sample."""

    def __init__(self, cfg: SensorConfig, seed: int, dt: float,
                 outages: Sequence[tuple[float, float, str]] = ()):
        """``outages``: (from, until, "dvl" | "position") — scheduled losses of a sensor (a
        scenario's ``sensor`` faults): its outputs are NaN for from <= t < until."""
        self.cfg = cfg
        self.dt = dt
        for t0, t1, which in outages:
            if which not in ("dvl", "position") or not (math.isfinite(t0) and t1 >= t0):
                raise SensorConfigError(f"a sensor outage is (from, until, dvl|position), got "
                                        f"{(t0, t1, which)!r}")
        self.outages = tuple(outages)
        self._pos = _Stream((seed, 1))
        self._att = _Stream((seed, 2))
        self._gyro = _Stream((seed, 3))
        self._dvl = _Stream((seed, 4))
        self._dvl_events = _Stream((seed, 5))
        self.pos_bias = [0.0, 0.0, 0.0]
        self.rate_bias = [0.0, 0.0, 0.0]
        self._dropout_left = 0.0  # s
        self._glitch_left = 0  # samples left in the current glitch
        self._glitch = 0.0  # m/s added to the DVL surge while glitching
        self.dvl_dropouts = 0
        self.dvl_glitches = 0
        self.dvl_valid = True
        self.dvl_glitching = False

    def measure(self, t: float, s: Sequence[float], current: Sequence[float]) -> Measurement:
        c = self.cfg
        dt = self.dt
        x, y, z, ph, th, ps, u, v, w, p, q, r = s
        # navigation position (white noise + drift)
        if c.pos_bias_walk > 0.0:
            k = c.pos_bias_walk * math.sqrt(dt)
            for i in range(3):
                self.pos_bias[i] += k * self._pos.normal()
        ps_ = self._pos
        sp = c.pos_std
        mx = x + self.pos_bias[0] + sp * ps_.normal()
        my = y + self.pos_bias[1] + sp * ps_.normal()
        mz = z + self.pos_bias[2] + sp * ps_.normal()
        sa = c.att_std
        a = self._att
        mph, mth, mps = ph + sa * a.normal(), th + sa * a.normal(), ps + sa * a.normal()
        if c.rate_bias_walk > 0.0:
            k = c.rate_bias_walk * math.sqrt(dt)
            for i in range(3):
                self.rate_bias[i] += k * self._gyro.normal()
        g = self._gyro
        sr = c.rate_std
        _ = p  # roll rate is measured but the controller neglects roll
        mq = q + self.rate_bias[1] + sr * g.normal()
        mr = r + self.rate_bias[2] + sr * g.normal()
        # DVL: ground velocity in body axes = water-relative velocity + current in body axes
        sph, cph, sth, cth = math.sin(ph), math.cos(ph), math.sin(th), math.cos(th)
        sps, cps = math.sin(ps), math.cos(ps)
        cn, ce, cd = current
        # R^T c (ZYX)
        cu = cps * cth * cn + sps * cth * ce - sth * cd
        cv = ((cps * sth * sph - sps * cph) * cn + (sps * sth * sph + cps * cph) * ce
              + cth * sph * cd)
        cw = ((cps * sth * cph + sps * sph) * cn + (sps * sth * cph - cps * sph) * ce
              + cth * cph * cd)
        d = self._dvl
        sv = c.vel_std
        gu, gv, gw = u + cu + sv * d.normal(), v + cv + sv * d.normal(), w + cw + sv * d.normal()
        ev = self._dvl_events
        if self._dropout_left > 0.0:
            self._dropout_left -= dt
        elif c.dvl_dropout_rate > 0.0 and ev.uniform() < c.dvl_dropout_rate * dt:
            self._dropout_left = -c.dvl_dropout_mean * math.log(1.0 - ev.uniform())
            self.dvl_dropouts += 1
        if self._glitch_left == 0 and c.dvl_glitch_rate > 0.0 \
                and ev.uniform() < c.dvl_glitch_rate * dt:
            self._glitch_left = c.dvl_glitch_samples
            self._glitch = c.dvl_glitch_std * ev.normal()
            self.dvl_glitches += 1
        self.dvl_glitching = self._glitch_left > 0
        if self._glitch_left > 0:
            gu += self._glitch
            self._glitch_left -= 1
        self.dvl_valid = self._dropout_left <= 0.0
        if self.outages:  # scheduled: the random streams above are drawn all the same
            for t0, t1, which in self.outages:
                if t0 <= t < t1:
                    if which == "dvl":
                        self.dvl_valid = False
                    else:
                        mx = my = mz = math.nan
        if not self.dvl_valid:
            nan = math.nan
            return Measurement(t, mx, my, mz, mph, mth, mps, nan, mq, mr, nan, nan, nan)
        # rotate to NED with the measured attitude, as the vehicle's navigation would
        sph, cph, sth, cth = math.sin(mph), math.cos(mph), math.sin(mth), math.cos(mth)
        sps, cps = math.sin(mps), math.cos(mps)
        vn = (cps * cth * gu + (cps * sth * sph - sps * cph) * gv
              + (cps * sth * cph + sps * sph) * gw)
        ve = (sps * cth * gu + (sps * sth * sph + cps * cph) * gv
              + (sps * sth * cph - cps * sph) * gw)
        vd = -sth * gu + cth * sph * gv + cth * cph * gw
        return Measurement(t, mx, my, mz, mph, mth, mps, gu, mq, mr, vn, ve, vd)
