import math

import numpy as np
import pytest

from plant.actuators import ActuatorParams, Actuators, actuators_at, lag_rate
from plant.dynamics import linearize, make_derivatives, rk4_step
from plant.vehicle import VehicleError, load_vehicle

VEH = load_vehicle("remus100")
F = make_derivatives(VEH)
CRUISE = (0, 0, 5, 0, 0, 0, 1.3, 0, 0, 0, 0, 0)
NTRIM = VEH.trim_rpm(1.3)
STILL = (0.0, 0.0, 0.0)


def d(state=CRUISE, n=NTRIM, ds=0.0, dr=0.0):
    return np.array(F(state, (n, ds, dr), STILL))


def test_sign_conventions_of_remus100_md():
    base = d()
    # +delta_s: trailing edge down -> nose-down pitch acceleration
    assert d(ds=0.1)[10] < base[10] - 0.1
    # +delta_r: trailing edge to port -> nose-to-port (negative) yaw acceleration
    assert d(dr=0.1)[11] < base[11] - 0.1
    # thrust accelerates forward; at trim rpm the surge acceleration is ~0
    assert d(n=1500)[6] > 0.02 and abs(base[6]) < 1e-3
    # slightly buoyant: at rest and level the vehicle accelerates upward (z down)
    rest = np.array(F((0, 0, 5, 0, 0, 0, 0, 0, 0, 0, 0, 0), (0, 0, 0), STILL))
    assert rest[8] < 0
    # CG below CB: a roll angle gives a restoring roll acceleration
    rolled = np.array(F((0, 0, 5, 0.2, 0, 0, 0, 0, 0, 0, 0, 0), (0, 0, 0), STILL))
    assert rolled[9] < 0
    # propeller torque rolls the hull (negative K at positive rpm)
    assert d(n=1500)[9] < 0


def test_current_adds_to_kinematics_only():
    c = (0.1, -0.2, 0.05)
    a = np.array(F(CRUISE, (NTRIM, 0, 0), c))
    b = d()
    np.testing.assert_allclose(a[:3] - b[:3], c, atol=1e-12)
    np.testing.assert_allclose(a[3:], b[3:], atol=1e-12)


@pytest.mark.parametrize("U,lat,vert", [(1.2, 0.80, (0.30, 0.37)), (1.54, 1.02, (0.43, 0.17))])
def test_open_loop_unstable_in_both_planes(U, lat, vert):
    s = (0, 0, 5, 0, 0, 0, U, 0, 0, 0, 0, 0)
    J = linearize(F, s, (VEH.trim_rpm(U), 0, 0))
    e_lat = np.linalg.eigvals(J[np.ix_([7, 11], [7, 11])])
    e_vert = np.linalg.eigvals(J[np.ix_([8, 10, 4], [8, 10, 4])])
    unstable_lat = max(e_lat.real)
    assert unstable_lat > 0 and unstable_lat == pytest.approx(lat, abs=0.05)
    z = e_vert[np.argmax(e_vert.real)]
    assert z.real > 0 and z.real == pytest.approx(vert[0], abs=0.02)
    assert abs(z.imag) == pytest.approx(vert[1], abs=0.03)


def _energy(s):
    nu = np.array(s[6:])
    kin = 0.5 * nu @ VEH.mass_matrix() @ nu
    return kin


def test_coasting_neutral_vehicle_loses_energy():
    """No thrust, fins neutral, neutrally buoyant with CG at CB: kinetic energy only decays."""
    import dataclasses
    neutral = dataclasses.replace(VEH, buoyancy=VEH.weight, cg=(0.0, 0.0, 0.0))
    f = make_derivatives(neutral)
    s = (0, 0, 5, 0, 0, 0, 1.5, 0.05, -0.05, 0.1, 0.05, -0.05)
    e0 = _energy(s)
    energies = [e0]
    for _ in range(300):
        s = rk4_step(f, s, (0, 0, 0), (0, 0, 0), (0, 0, 0), STILL, 0.01)
        energies.append(_energy(s))
    assert np.all(np.diff(energies) <= 1e-9)
    assert energies[-1] < 0.75 * e0


def test_hydrostatic_potential_balances_when_drifting_up():
    """Unpowered and at rest, the buoyant vehicle rises and settles to a terminal speed."""
    s = (0, 0, 5, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    for _ in range(600):
        s = rk4_step(F, s, (0, 0, 0), (0, 0, 0), (0, 0, 0), STILL, 0.05)
    w_term = -math.sqrt((VEH.buoyancy - VEH.weight) / -VEH.hydro["Z_ww"])
    assert s[8] == pytest.approx(w_term, rel=0.02) and s[2] < 5.0


def test_lag_rate_exact_and_step_independent():
    # pure lag
    assert lag_rate(0.0, 1.0, 0.1, 100.0, 0.1) == pytest.approx(1 - math.exp(-1))
    # rate-limited ramp then exponential tail; integrating in pieces equals one piece
    x, dt = 0.0, 0.001
    for _ in range(500):
        x = lag_rate(x, 0.2, 0.1, math.radians(30), dt)
    assert x == pytest.approx(lag_rate(0.0, 0.2, 0.1, math.radians(30), 0.5), abs=1e-12)
    # never faster than the rate limit
    assert lag_rate(0.0, 1.0, 0.1, 0.5, 0.2) == pytest.approx(0.1)
    # matches a fine Euler integration of clip((c-x)/tau, -R, R)
    y = 0.0
    for _ in range(200000):
        y += 1e-6 * max(-0.5, min(0.5, (0.2 - y) / 0.1))
    assert lag_rate(0.0, 0.2, 0.1, 0.5, 0.2) == pytest.approx(y, abs=1e-5)


def test_actuators_respect_mechanical_fin_stop():
    p = ActuatorParams()
    a = Actuators(0.0, 0.0, 0.0)
    for _ in range(100):
        a = actuators_at(a, Actuators(1000.0, 1.0, -1.0), p, 0.1)
    assert a.delta_s == pytest.approx(p.fin_max) and a.delta_r == pytest.approx(-p.fin_max)
    assert a.n == pytest.approx(1000.0, rel=1e-6)


def test_command_inertia_derivation():
    m = VEH.command_inertia(1.3)
    assert m["m_u"] == pytest.approx(31.41 / 1.716e-6, rel=1e-3)
    assert m["m_q"] == pytest.approx(0.80, abs=0.01) and m["m_r"] == pytest.approx(0.80, abs=0.01)
    full = VEH.command_inertia(1.3, full_mass_matrix=True)
    assert full["m_q"] == pytest.approx(0.83, abs=0.01)


def test_vehicle_file_errors(tmp_path):
    with pytest.raises(VehicleError, match="unknown vehicle"):
        load_vehicle("nope")
    bad = tmp_path / "v.toml"
    text = (load_vehicle.__globals__["resources"].files("plant")
            .joinpath("data", "remus100.toml").read_text())
    bad.write_text(text.replace("X_uu = -1.62", "X_uu = nan"))
    with pytest.raises(VehicleError, match="X_uu"):
        load_vehicle(bad)
    bad.write_text(text.replace("M_uw = 24.0", ""))
    with pytest.raises(VehicleError, match="M_uw"):
        load_vehicle(bad)


@pytest.mark.parametrize("fin,rate_idx,angle_idx", [("ds", 10, 4), ("dr", 11, 5)])
def test_open_loop_fin_step_responses(fin, rate_idx, angle_idx):
    """A +5 deg fin step from steady cruise: +delta_s pitches the nose down (q < 0, theta
    falls), +delta_r turns the nose to port (r < 0, psi falls), as docs/remus100.md states."""
    a_step = (NTRIM, math.radians(5), 0.0) if fin == "ds" else (NTRIM, 0.0, math.radians(5))
    s = CRUISE
    base = CRUISE
    for _ in range(20):  # 2 s
        s = rk4_step(F, s, a_step, a_step, a_step, STILL, 0.1)
        base = rk4_step(F, base, (NTRIM, 0, 0), (NTRIM, 0, 0), (NTRIM, 0, 0), STILL, 0.1)
    assert s[rate_idx] - base[rate_idx] < -0.02
    assert s[angle_idx] - base[angle_idx] < -0.02
