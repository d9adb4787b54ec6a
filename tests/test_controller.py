import math

import pytest

from controller.gains import UnstableGains
from controller.reference import FigureEight
from controller.tde import (
    Command,
    ControllerConfigError,
    ControllerParams,
    Status,
    SurgeModel,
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
    # (through the line-of-sight bound: c tanh(ez / c), c = K_theta * 20 deg / K_z = 2.09 m)
    c = P.gains.K_theta * math.radians(P.max_intercept_pitch_deg) / P.gains.K_z
    assert diag.mu_q == pytest.approx(REF.qdot - P.gains.K_z * c * math.tanh(diag.ez / c),
                                      abs=1e-9)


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


@pytest.mark.parametrize("field", ["x", "z", "q", "r", "theta", "psi"])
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


PATH = FigureEight()
REMUS_SURGE = SurgeModel(m11=31.41, T_nn=1.7156e-06, T_nu=0.0, X_uu=-1.62)


def on_path(k, **changes):
    """Sample k of a vehicle flying the path exactly (from t = 10 s, at 10 Hz): its
    measurement and the reference there."""
    ref = PATH.desired(10.0 + 0.1 * k)
    return meas_on_ref(ref, **changes), ref


def spiked(m, du):
    """The DVL's surge ``du`` off, its ground velocity with it (as plant.sensors glitches)."""
    ct = math.cos(m.theta)
    return m._replace(u=m.u + du, vn=m.vn + du * ct * math.cos(m.psi),
                      ve=m.ve + du * ct * math.sin(m.psi), vd=m.vd - du * math.sin(m.theta))


@pytest.mark.parametrize("attitude", ["flight_path", "paper"])
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_dvl_loss_is_flown_on_dead_reckoning_then_neutral_after_the_outage_limit(attitude, bad):
    """Only the DVL lost: no hold, no neutral — the controller flies on its estimate of the
    surge and the ground velocity (Status.DVL_DEAD_RECKONING) until dvl_outage_s, then goes
    neutral; the first DVL sample back flies on it again."""
    p = P.with_(attitude=attitude, dvl_outage_s=2.0, surge=REMUS_SURGE)
    mem = initial_memory(p, n0=1264.0)
    for k in range(20):
        cmd0, _, mem = step(*on_path(k), p, mem)
    cmds, stats, u_es = [], [], []
    for k in range(20, 45):  # 2.5 s: 20 samples within the limit, then neutral
        m, ref = on_path(k, u=bad, vn=bad, ve=bad, vd=bad)
        cmd, diag, mem = step(m, ref, p, mem)
        assert all(math.isfinite(v) for v in cmd)
        cmds.append(cmd)
        stats.append(Status(diag.status))
        u_es.append(diag.u_e)
        if len(cmds) <= 20:  # flown: the TDE runs on the estimate
            assert math.isfinite(diag.h_u) and math.isfinite(diag.tau_u)
    assert all(s & Status.DVL_DEAD_RECKONING for s in stats)
    assert not any(s & Status.HELD for s in stats[:20])
    # flying on: the estimated surge is the path's speed to a few cm/s, the thruster stays
    assert max(abs(e) for e in u_es[:20]) < 0.03, u_es
    assert all(abs(c.n - cmd0.n) < 30.0 for c in cmds[:20]), [c.n for c in cmds[:20]]
    assert stats[-1] & Status.FAILSAFE and cmds[-1].n < cmds[19].n  # ramping to neutral
    for k in range(45, 105):
        cmd, diag, mem = step(*on_path(k, u=bad, vn=bad, ve=bad, vd=bad), p, mem)
    assert cmd == Command(0.0, 0.0, 0.0)
    cmd, diag, mem = step(*on_path(105), p, mem)
    assert diag.status == Status.OK and mem.dr.dvl_out == 0


def test_a_dvl_spike_is_refused_by_the_innovation_check_and_counted():
    """A DVL surge 0.3 m/s off for 3 samples (the paper's Fig. 15 spikes): each is refused
    (DVL_REJECTED, flown on the estimate), the commands barely move; a DVL that keeps saying
    so for more than dvl_reject_max samples is believed (it is the estimate that is wrong)."""
    p = P.with_(surge=REMUS_SURGE)
    raw_p = p.with_(dvl_gate=10.0)  # no innovation check, for scale
    mem = initial_memory(p, n0=1264.0)
    raw = initial_memory(raw_p, n0=1264.0)
    for k in range(30):
        cmd0, _, mem = step(*on_path(k), p, mem)
        _, _, raw = step(*on_path(k), raw_p, raw)
    m, ref = on_path(30)
    _, d_raw, _ = step(spiked(m, 0.3), ref, raw_p, raw)
    assert d_raw.u_e == pytest.approx(-0.3, abs=1e-6)  # the spike fed through
    for k in range(30, 33):
        m, ref = on_path(k)
        cmd, diag, mem = step(spiked(m, 0.3), ref, p, mem)
        assert Status(diag.status) & Status.DVL_REJECTED
        assert abs(diag.u_e) < 0.01  # the estimate, not the spike
        assert abs(cmd.n - cmd0.n) < 10.0
    _, diag, mem = step(*on_path(33), p, mem)
    assert diag.status == Status.OK and mem.dr.rejected == 0
    # a lasting change: refused dvl_reject_max times, then believed
    stats = []
    for k in range(34, 34 + p.dvl_reject_max + 2):
        m, ref = on_path(k)
        _, diag, mem = step(spiked(m, 0.3), ref, p, mem)
        stats.append(Status(diag.status))
    assert all(s & Status.DVL_REJECTED for s in stats[:p.dvl_reject_max])
    assert stats[p.dvl_reject_max] == Status.OK and stats[-1] == Status.OK


def test_far_from_the_path_the_guidance_heads_for_it_at_the_intercept_angle():
    """20 m to the side: unbounded, K_y ey asks for a heading K_y ey / K_psi = 4 rad off the
    path (the vehicle turns away and circles); the line-of-sight bound asks for at most
    max_intercept_deg, and near the path the term is the paper's to within 0.4 %."""
    g = P.gains
    side = (-math.sin(REF.psi), math.cos(REF.psi))
    for off, bound_deg in ((20.0, 45.0), (-20.0, 45.0), (20.0, 30.0)):
        p = P.with_(max_intercept_deg=bound_deg)
        m = meas_on_ref(x=REF.x - off * side[0], y=REF.y - off * side[1])
        _, diag, _ = step(m, REF, p, initial_memory(p))
        assert diag.ey == pytest.approx(off, rel=1e-6)
        asked = (diag.mu_r - REF.rdot - g.K_r * diag.r_e - g.K_psi * diag.psi_e) / g.K_psi
        assert abs(asked) <= math.radians(bound_deg) * (1 + 1e-9)
        assert abs(asked) > 0.99 * math.radians(bound_deg)
        assert math.copysign(1.0, asked) == math.copysign(1.0, off)
    m = meas_on_ref(x=REF.x - 0.3 * side[0], y=REF.y - 0.3 * side[1], z=REF.z - 0.2)
    _, diag, _ = step(m, REF, P, initial_memory(P))
    asked_y = (diag.mu_r - REF.rdot - g.K_r * diag.r_e - g.K_psi * diag.psi_e) / g.K_y
    assert asked_y == pytest.approx(diag.ey, rel=4e-3)
    asked_z = -(diag.mu_q - REF.qdot - g.K_q * diag.q_e - g.K_theta * diag.theta_e) / g.K_z
    assert asked_z == pytest.approx(diag.ez, rel=4e-3)


def test_a_floor_on_the_water_speed_raises_the_surge_demand_only_below_it():
    """min_water_speed: the surge law asks for at least that speed through the water (the
    dead reckoning's estimate) — here 1.4 m/s against the 1.3 the vehicle flies: u_e 0.1 m/s;
    a floor below the flown speed changes nothing, and 0 is off."""
    base = P.with_(surge=REMUS_SURGE)
    mem = initial_memory(base, n0=1264.0)
    for k in range(10):
        _, _, mem = step(*on_path(k), base, mem)
    out = {floor: step(*on_path(10), base.with_(min_water_speed=floor), mem)[1].u_e
           for floor in (0.0, 1.0, 1.4)}
    assert abs(out[0.0]) < 1e-3 and out[1.0] == out[0.0]
    assert out[1.4] == pytest.approx(0.1, abs=2e-3)
    with pytest.raises(ControllerConfigError):
        base.with_(min_water_speed=-0.1)
