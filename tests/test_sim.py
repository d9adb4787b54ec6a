"""Whole-scenario acceptance tests of the core (issue 2)."""

import json
import math

import numpy as np
import pytest

from hil.cli import main
from hil.results.rundir import read_summary, read_timeseries
from hil.scenario.loader import ScenarioError, load_scenario
from hil.sim.runner import run


def total(summary):
    return summary["table1_rms_m"]["total"]


@pytest.fixture(scope="module")
def default_run():
    return run(load_scenario("figure8"))


@pytest.mark.slow  # a whole lap (188 s)
def test_default_flight_path_tracks_within_015(default_run):
    s = default_run.summary
    assert not s["diverged"]
    assert s["duration_s"] == pytest.approx(187.7, abs=0.1)
    assert total(s) <= 0.15


@pytest.mark.slow  # a whole lap
def test_paper_form_tracks_within_055():
    s = run(load_scenario("figure8-paper")).summary
    assert not s["diverged"] and total(s) <= 0.55
    # the paper's structural vertical offset shows up (docs/controller.md, "Two forms of the
    # attitude error"): worse than the flight-path form
    assert s["table1_rms_m"]["vertical"] > 0.2


@pytest.mark.slow  # whole laps
def test_same_seed_same_numbers_different_seed_different_noise(default_run):
    again = run(load_scenario("figure8"))
    a, b = default_run.summary, again.summary
    for k in ("table1_rms_m", "chatter_rms_step", "saturation_share", "max_error_m"):
        assert a[k] == b[k], k
    np.testing.assert_array_equal(default_run.columns["meas_x"], again.columns["meas_x"])
    other = run(load_scenario("figure8", {"run": {"seed": 2}}))
    assert not np.array_equal(default_run.columns["meas_x"], other.columns["meas_x"])
    assert total(other.summary) != total(a)


@pytest.mark.slow  # whole laps, 3 seeds
def test_noise_filter_ablation_at_true_inertia():
    """Paper's form, m_q and m_r = the true inertia (through the full mass matrix, at the
    reference speed): the paper's beta gives at most 0.6x the rudder chatter of beta = 0, at no
    more than 10 % more total RMS (mean of 3 seeds). m_u stays at 0.3x: at 1x the differenced
    surge noise drives the thruster bang-bang (docs/controller.md)."""
    from plant.vehicle import load_vehicle

    true = load_vehicle().command_inertia(1.3, full_mass_matrix=True)
    base = {"m_u_frac": 0.3, "m_q": true["m_q"], "m_r": true["m_r"]}

    def mean(beta):
        out = []
        for seed in (1, 2, 3):
            s = run(load_scenario("figure8-paper", {
                "run": {"seed": seed},
                "controller": {**base, "beta_u": beta[0], "beta_q": beta[1], "beta_r": beta[2]},
            })).summary
            out.append((total(s), s["chatter_rms_step"]["rudder_deg"]))
        return np.mean(out, axis=0)

    rms_f, chat_f = mean((0.7, 0.5, 0.9))
    rms_0, chat_0 = mean((0.0, 0.0, 0.0))
    assert chat_f <= 0.6 * chat_0
    assert rms_f <= 1.10 * rms_0


def _windup_run(anti_windup):
    # straight line at 1.45 m/s (the fins keep authority when the vehicle is slowed: the
    # stern-plane trim is already -13 deg at 1.3 m/s); thruster limited to 1300 rpm, 20-50 s
    return run(load_scenario({
        "run": {"name": "windup", "duration": 110.0},
        "reference": {"type": "line", "length": 200.0, "speed": 1.45},
        "controller": {"anti_windup": anti_windup},
        "schedule": [{"t": 20.0, "set": {"limits.n_max": 1300.0}},
                     {"t": 50.0, "set": {"limits.n_max": 1525.0}}],
    }))


@pytest.mark.slow  # 110 s flown
def test_anti_windup_keeps_tde_bounded_and_recovers():
    aw, no = _windup_run(True), _windup_run(False)
    t = aw.columns["t"]
    sat = (t >= 20.0) & (t < 50.0)
    h_aw = np.abs(aw.columns["h_u"][sat])
    # with anti-windup the TDE stays near the thrust the limited thruster can give
    assert h_aw.max() < 3 * 1525.0 ** 2
    # without it the estimate winds up far beyond anything the thruster can produce
    assert np.abs(no.columns["h_u"][sat]).max() > 5 * h_aw.max()
    ex_aw = np.abs(aw.columns["ex"])
    ex_no = np.abs(no.columns["ex"])
    late = t > 100.0
    assert ex_aw[late].max() < 0.3  # caught up after the saturation ended, no overshoot
    # the wound-up estimate keeps the thruster at full power long after: it overshoots
    assert ex_no[late].max() > 1.0 and no.columns["ex"][-1] < -1.0


@pytest.mark.slow  # 60 s flown
def test_dvl_dropouts_are_flown_on_dead_reckoning_spikes_refused_never_nan():
    r = run(load_scenario("figure8", {"run": {"duration": 60.0}, "sensors": {
        "dvl_dropout_rate": 0.05, "dvl_dropout_mean": 1.0, "dvl_glitch_rate": 0.05}}))
    s = r.summary
    assert s["sensor_events"]["dvl_dropouts"] > 0 and s["sensor_events"]["dvl_glitches"] > 0
    assert s["dvl_dead_reckoning_samples"] > 0 and s["dvl_rejected_samples"] > 0
    assert s["held_samples"] == 0 and s["failsafe_samples"] == 0  # never held, never neutral
    for k in ("cmd_n", "cmd_delta_s", "cmd_delta_r"):
        assert np.all(np.isfinite(r.columns[k]))
    assert not s["diverged"] and total(s) < 0.5


def _rk4_rate_error(overrides):
    fast = run(load_scenario("figure8", {**overrides, "run": {
        **overrides.get("run", {}), "plant_rate": 1000.0}}))
    slow = run(load_scenario("figure8", overrides))
    d = np.sqrt(sum((fast.columns[k] - slow.columns[k]) ** 2 for k in "xyz"))
    return d.max()


@pytest.mark.slow  # whole laps, one at 1 kHz
def test_default_integrator_within_1cm_of_1khz_closed_loop():
    assert _rk4_rate_error({}) < 0.01


@pytest.mark.slow  # 60 s flown twice, once at 1 kHz
def test_default_integrator_within_1cm_of_1khz_open_loop():
    """Open loop: the controller's gains zeroed out is not open loop, so fly fixed actuators
    by scheduling limits that pin them: thruster at 1300 rpm, fins at their rate limit."""
    from plant.actuators import Actuators, actuators_at
    from plant.dynamics import make_derivatives, rk4_step
    from plant.vehicle import load_vehicle

    scn = load_scenario("figure8")
    f = make_derivatives(load_vehicle())

    def fly(rate):
        h = 1.0 / rate
        s = (0.0, 0.0, 5.0, 0.0, 0.0, 0.0, 1.3, 0.0, 0.0, 0.0, 0.0, 0.0)
        a = Actuators(1263.0, 0.0, 0.0)
        out = []
        for k in range(600):  # 60 s, commands change every 0.1 s
            t = k * 0.1
            cmd = Actuators(1300.0 + 200 * math.sin(0.2 * t), math.radians(3) * math.sin(0.3 * t),
                            math.radians(8) * math.sin(0.1 * t))
            for _ in range(int(round(0.1 * rate))):
                am = actuators_at(a, cmd, scn.actuators, h / 2)
                a1 = actuators_at(a, cmd, scn.actuators, h)
                s = rk4_step(f, s, a, am, a1, scn.current, h)
                a = a1
            out.append(s[:3])
        return np.array(out)

    err = np.linalg.norm(fly(1000.0) - fly(scn.plant_rate), axis=1).max()
    assert err < 0.01


def test_hil_sim_cli_writes_run_dir(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["sim", "figure8", "--out", str(out), "--set", "run.duration=30", "--json"])
    assert rc == 0
    printed = json.loads(capsys.readouterr().out)
    s = read_summary(out)
    assert printed["table1_rms_m"] == s["table1_rms_m"]
    cols = read_timeseries(out)
    assert cols["t"][-1] == pytest.approx(30.0) and len(cols["t"]) == 301
    assert (out / "scenario.toml").is_file()
    for name in ("path3d", "positions", "errors", "responses", "actuators"):
        assert (out / f"{name}.png").stat().st_size > 10_000
    # the resolved scenario copy reproduces the run
    again = run(load_scenario(out / "scenario.toml"))
    assert again.summary["table1_rms_m"] == s["table1_rms_m"]


def test_cli_prints_table1_row(tmp_path, capsys):
    assert main(["sim", "figure8", "--out", str(tmp_path), "--no-plots",
                 "--set", "run.duration=20"]) == 0
    out = capsys.readouterr().out
    assert "along-track" in out and "lateral" in out and "vertical" in out and "total" in out


@pytest.mark.parametrize("overrides,match", [
    ({"controller": {"beta_q": 2.0}}, "beta_q"),
    ({"controller": {"gains": {"K_y": 10.0}}}, "not Hurwitz"),
    ({"controller": {"bogus": 1}}, "bogus"),
    ({"reference": {"type": "line", "pitch_deg": 90.0}}, "reference"),
    ({"run": {"plant_rate": 15.0}}, "plant_rate"),
    ({"limits": {"sign": "backwards"}}, "sign"),
    ({"schedule": [{"t": 5.0, "set": {"vehicle.name": "x"}}]}, "cannot change"),
    ({"schedule": [{"t": 5.0, "set": {"controller.window": 0}}]}, "window"),
])
def test_bad_scenarios_rejected_clearly(overrides, match):
    with pytest.raises(ScenarioError, match=match):
        load_scenario("figure8", overrides)


def test_cli_bad_input_is_one_error_line(capsys):
    assert main(["sim", "no-such-scenario"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: scenario not found") and err.count("\n") == 1


@pytest.mark.parametrize("attitude", ["flight_path", "paper"])
def test_far_off_the_path_the_vehicle_heads_for_it_and_a_waiting_reference_is_caught(attitude):
    """Started 20 m to the side and 10 m behind the path's start (heading 45 deg): the
    line-of-sight bound keeps the heading within 60 deg of the path's (before: two full
    circles, never back); with reference.timing = "wait" the error is down to the form's own
    level within 60 s, the reference having waited; with "fixed" it is still metres behind."""
    off = {"offset": [-21.2132, 7.0711, 0.0]}
    form = {"attitude": attitude}
    res = {}
    for timing in ("fixed", "wait"):
        r = run(load_scenario("figure8", {"run": {"duration": 60.0}, "initial": off,
                                          "controller": form,
                                          "reference": {"type": "figure8", "timing": timing}}))
        c = r.columns
        rel = np.unwrap(c["psi"]) - np.unwrap(c["ref_psi"])
        assert np.degrees(np.abs(rel)).max() < 60.0, timing
        e = np.sqrt(c["ex"] ** 2 + c["ey"] ** 2 + c["ez"] ** 2)
        res[timing] = (e[-50:].max(), r.summary["reference_timing"]["lag_end_s"])
    level = 0.25 if attitude == "flight_path" else 0.8
    assert res["wait"][0] < level < 2.0 < res["fixed"][0], res
    assert res["wait"][1] > 5.0 and res["fixed"][1] == 0.0
