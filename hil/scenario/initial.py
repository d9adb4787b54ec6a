"""The initial state of a scenario: the vehicle trimmed on the reference at t = 0."""

from __future__ import annotations

import math
from typing import Any

from controller.reference import Desired
from hil.scenario.loader import Scenario
from plant.actuators import Actuators
from plant.dynamics import make_derivatives


def _body_state(scn: Scenario, des: Desired, theta: float) -> tuple[float, ...]:
    """On the path with the reference's ground velocity, at pitch ``theta``, roll 0."""
    ps = des.psi
    sth, cth, sps, cps = math.sin(theta), math.cos(theta), math.sin(ps), math.cos(ps)
    st, ct = math.sin(des.theta), math.cos(des.theta)
    # ground velocity along the path minus the current = water velocity, into body axes
    cn, ce, cd = scn.current
    wn, we, wd = cps * ct * des.u - cn, sps * ct * des.u - ce, -st * des.u - cd
    u = cps * cth * wn + sps * cth * we - sth * wd
    v = -sps * wn + cps * we
    w = cps * sth * wn + sps * sth * we + cth * wd
    ox, oy, oz = scn.initial_offset
    return (des.x + ox, des.y + oy, des.z + oz, 0.0, theta, ps, u, v, w, 0.0, des.q, des.r)


def initial_state(scn: Scenario, des: Desired) -> tuple[tuple[float, ...], Actuators]:
    """On the path at t = 0 and in trim: the pitch, propeller speed and stern-plane angle for
    which surge, heave and pitch accelerations vanish at the reference's ground velocity
    (roll and sway start at rest). Falls back to the path attitude if no trim exists."""
    from scipy.optimize import fsolve

    f = make_derivatives(scn.vehicle)
    lim = scn.controller

    def resid(x):
        n, ds, th = x
        d = f(_body_state(scn, des, th), (n, ds, 0.0), scn.current)
        return [d[6], d[8], d[10]]

    n0 = scn.vehicle.trim_rpm(max(des.u, 0.0))
    sol, _, ok, _ = fsolve(resid, [n0, 0.0, des.theta], full_output=True)
    n, ds, th = (float(v) for v in sol)
    if ok == 1 and 0.0 <= n <= lim.thruster.n_max and abs(ds) <= lim.fins.delta_max \
            and abs(th - des.theta) < 0.5:
        return _body_state(scn, des, th), Actuators(n, ds, 0.0)
    return _body_state(scn, des, des.theta), Actuators(min(n0, lim.thruster.n_max), 0.0, 0.0)


def trimmed_surge(scn: Scenario, state: tuple[float, ...], act: Actuators) -> Any:
    """The controller's surge model (``controller.tde.SurgeModel``) with its axial drag fitted
    to the trim of :func:`initial_state`: the vehicle's X_uu alone leaves out the drag of its
    angle of attack and fins, so its steady speed at the trim's rpm came out 0.12 m/s fast
    (1.42 against 1.30 m/s on the default figure-eight). The effective X_uu makes the trim
    exact: T_nn |n| n + T_nu |n| u + X_uu,eff |u| u = 0 at the trim's (n, u)."""
    sm = scn.controller.surge
    u, n = state[6], act.n
    if sm is None or not (u > 0.1 and n > 0.0):
        return sm
    x_uu = -(sm.T_nn * abs(n) * n + sm.T_nu * abs(n) * u) / (abs(u) * u)
    return sm._replace(X_uu=x_uu) if x_uu < 0.0 else sm
