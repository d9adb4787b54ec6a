import math

import pytest

from controller.gains import UnstableGains
from controller.reference import FigureEight
from controller.tde import (
    Command,
    ControllerConfigError,
    ControllerParams,
    Status,
    initial_memory,
    step,
)
from drivers.limits import Limit
from plant.sensors import Measurement

P = ControllerParams()
REF = FigureEight().desired(10.0)


def meas_on_ref(ref=REF, **changes):
    cth, sth = math.cos(ref.theta), math.sin(ref.theta)
    m = Measurement(t=0.0, x=ref.x, y=ref.y, z=ref.z, phi=0.0, theta=ref.theta, psi=ref.psi,
                    u=ref.u, q=ref.q, r=ref.r, vn=math.cos(ref.psi) * cth * ref.u,
                    ve=math.sin(ref.psi) * cth * ref.u, vd=-sth * ref.u)
    return m._replace(**changes)


def test_zero_error_on_the_reference():
    mem = initial_memory(P, n0=1200.0)
    cmd, diag, mem2 = step(meas_on_ref(), REF, P, mem)
    for k in ("ex", "ey", "ez", "u_e", "theta_e", "psi_e", "q_e", "r_e"):
        assert abs(getattr(diag, k)) < 1e-9, k
    assert mem2.k == 1 and diag.status == Status.OK
    # no acceleration estimate yet: h = tau applied before = n0^2
    assert diag.h_u == pytest.approx(1200.0 ** 2)


def test_errors_in_path_frame_signs():
    # vehicle 1 m behind on the path (along -tangent): positive along-track error
    t = (math.cos(REF.psi) * math.cos(REF.theta), math.sin(REF.psi) * math.cos(REF.theta),
         -math.sin(REF.theta))
    m = meas_on_ref(x=REF.x - t[0], y=REF.y - t[1], z=REF.z - t[2])
    _, diag, _ = step(m, REF, P, initial_memory(P))
    assert diag.ex == pytest.approx(1.0) and abs(diag.ey) < 1e-9 and abs(diag.ez) < 1e-9
    # vehicle 1 m above the path (z smaller): positive vertical error, mu_q gets -K_z * ez
    m = meas_on_ref(z=REF.z - 1.0)
    _, diag, _ = step(m, REF, P, initial_memory(P))
    assert diag.ez == pytest.approx(math.cos(REF.theta), rel=1e-9)
    assert diag.mu_q == pytest.approx(REF.qdot - P.gains.K_z * diag.ez, abs=1e-9)


def test_tde_uses_applied_command_and_window():
    p = P.with_(window=3, beta_u=0.5)
    mem = initial_memory(p, n0=1000.0)
    hs = []
    prev_tau = math.nan  # the applied command of the step before
    for k in range(5):
        m = meas_on_ref(u=REF.u + 0.01 * k)
        cmd, diag, mem = step(m, REF, p, mem)
        hs.append(diag.h_u)
        if k >= 1:
            # h_k = tau_{k-1}^applied - m_u * du / L, tau applied = |n| n of the limited command
            assert diag.h_u == pytest.approx(prev_tau - p.m_u * 0.01 / p.period)
            window = hs[-3:]
            assert diag.hf_u == pytest.approx(0.5 * diag.h_u + 0.5 * sum(window) / len(window))
        prev_tau = abs(cmd.n) * cmd.n


def test_limits_fire_and_anti_windup_feeds_back_limited_command():
    # huge speed error: thrust request far above n_max, rate limit fires first
    m = meas_on_ref(u=0.0)
    mem = initial_memory(P, n0=1500.0)
    cmd, diag, mem = step(m, REF, P, mem)
    assert cmd.n <= P.thruster.n_max and diag.lim_n & Limit.MAGNITUDE
    assert mem.tau_u == pytest.approx(cmd.n ** 2)
    nowind = P.with_(anti_windup=False)
    _, d2, mem2 = step(m, REF, nowind, initial_memory(nowind, n0=1500.0))
    assert mem2.tau_u == pytest.approx(d2.tau_u) and mem2.tau_u > P.thruster.n_max ** 2
    # forward thrust only
    m = meas_on_ref(u=5.0)
    cmd, diag, _ = step(m, REF, P, initial_memory(P, n0=0.0))
    assert cmd.n == 0.0 and diag.lim_n & Limit.SIGN


def test_fin_mapping_signed_k_delta():
    # pitch rate below desired -> need +q acceleration -> k_delta_s = -1 gives negative delta_s
    m = meas_on_ref(q=REF.q - 0.05)
    cmd, diag, _ = step(m, REF, P, initial_memory(P))
    assert diag.tau_q > 0 and cmd.delta_s < 0
    m = meas_on_ref(r=REF.r - 0.05)
    cmd, diag, _ = step(m, REF, P, initial_memory(P))
    assert diag.tau_r > 0 and cmd.delta_r < 0


@pytest.mark.parametrize("field", ["x", "u", "q", "psi", "vn"])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_nan_measurement_holds_then_failsafe_never_nan(field, bad):
    mem = initial_memory(P, n0=1300.0)
    cmd0, _, mem = step(meas_on_ref(), REF, P, mem)
    m = meas_on_ref(**{field: bad})
    cmds = []
    for k in range(P.hold_steps + 30):
        cmd, diag, mem = step(m, REF, P, mem)
        assert all(math.isfinite(v) for v in cmd)
        assert diag.status & Status.HELD
        cmds.append(cmd)
    assert cmds[0] == cmd0  # held
    assert Status(diag.status) & Status.FAILSAFE
    assert cmds[-1] == Command(0.0, 0.0, 0.0)  # ramped to neutral
    # recovery: the next valid sample controls again and flags OK
    cmd, diag, mem = step(meas_on_ref(), REF, P, mem)
    assert diag.status == Status.OK and mem.invalid == 0


def test_paper_form_ignores_ground_velocity():
    p = P.with_(attitude="paper")
    _, diag, _ = step(meas_on_ref(vn=math.nan), REF, p, initial_memory(p))
    assert diag.status == Status.OK


def test_flight_path_uses_course_not_heading():
    # vehicle crabbing: heading 0.1 rad off but ground course on the path -> psi_e = 0
    m = meas_on_ref(psi=REF.psi + 0.1)
    _, diag, _ = step(m, REF, P, initial_memory(P))
    assert abs(diag.psi_e) < 1e-9
    _, diag, _ = step(m, REF, P.with_(attitude="paper"), initial_memory(P))
    assert diag.psi_e == pytest.approx(-0.1)


@pytest.mark.parametrize("change", [{"window": 0}, {"window": 2.5}, {"beta_q": 1.5},
                                    {"beta_r": -0.1}, {"m_u": 0.0}, {"m_q": math.nan},
                                    {"attitude": "sideways"}, {"k_delta_s": 0.0},
                                    {"period": -0.1}])
def test_invalid_params_rejected(change):
    with pytest.raises(ControllerConfigError):
        P.with_(**change)


def test_unstable_gains_rejected():
    with pytest.raises(UnstableGains, match="p_cy"):
        P.with_(K_y=10.0)
