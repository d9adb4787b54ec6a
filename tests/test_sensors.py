import math

import numpy as np
import pytest

from plant.sensors import SensorConfig, SensorConfigError, Sensors

STATE = (10.0, -5.0, 5.0, 0.0, -0.05, 1.0, 1.3, 0.0, 0.05, 0.0, 0.01, -0.02)
CUR = (0.1, 0.0, 0.0)


def sample(cfg, seed=1, n=4000):
    s = Sensors(cfg, seed, 0.1)
    return s, [s.measure(0.1 * k, STATE, CUR) for k in range(n)]


def test_white_noise_matches_config():
    _, ms = sample(SensorConfig())
    x = np.array([m.x for m in ms]) - STATE[0]
    th = np.array([m.theta for m in ms]) - STATE[4]
    q = np.array([m.q for m in ms]) - STATE[10]
    assert np.std(x) == pytest.approx(0.05, rel=0.05) and abs(np.mean(x)) < 0.005
    assert np.std(th) == pytest.approx(0.003, rel=0.05)
    assert np.std(q) == pytest.approx(0.002, rel=0.05)


def test_dvl_measures_ground_velocity():
    cfg = SensorConfig(pos_std=0, att_std=0, rate_std=0, vel_std=0)
    _, ms = sample(cfg, n=1)
    m = ms[0]
    # body water velocity rotated to NED plus the current
    cth, sth, cps = math.cos(STATE[4]), math.sin(STATE[4]), math.cos(STATE[5])
    u, w = STATE[6], STATE[8]
    vn = cps * cth * u + cps * sth * w + CUR[0]
    assert m.vn == pytest.approx(vn, abs=1e-12)
    assert m.vd == pytest.approx(-sth * u + cth * w, abs=1e-12)


def test_bias_drift_grows_like_a_random_walk():
    finals = []
    for seed in range(40):
        s, ms = sample(SensorConfig(pos_std=0.0, pos_bias_walk=0.01), seed=seed, n=1000)
        finals.append(ms[-1].x - STATE[0])
    # after 100 s a 0.01 m/sqrt(s) walk has sigma 0.1 m
    assert np.std(finals) == pytest.approx(0.1, rel=0.35)


def test_dropouts_give_nan_dvl_and_glitches_spike():
    s, ms = sample(SensorConfig(dvl_dropout_rate=0.05, dvl_glitch_rate=0.05,
                                dvl_glitch_std=0.5), n=3000)
    nan_u = sum(math.isnan(m.u) for m in ms)
    assert s.dvl_dropouts > 3 and nan_u > 0
    assert all(math.isfinite(m.x) for m in ms)  # navigation position keeps going
    assert s.dvl_glitches > 3
    u = np.array([m.u for m in ms if math.isfinite(m.u)])
    assert np.max(np.abs(u - np.median(u))) > 0.2


def test_streams_independent_and_seeded():
    _, a = sample(SensorConfig(), n=200)
    _, b = sample(SensorConfig(dvl_glitch_rate=0.5, dvl_dropout_rate=0.1), n=200)
    assert [m.x for m in a] == [m.x for m in b]  # DVL events do not shift position noise
    _, c = sample(SensorConfig(), n=200)
    assert a == c
    _, d = sample(SensorConfig(), seed=2, n=200)
    assert [m.x for m in a] != [m.x for m in d]


@pytest.mark.parametrize("bad", [{"pos_std": -1.0}, {"vel_std": math.nan},
                                 {"dvl_dropout_mean": 0.0}])
def test_invalid_config(bad):
    with pytest.raises(SensorConfigError):
        SensorConfig(**bad)


def test_a_scheduled_outage_blanks_its_sensor_exactly_and_nothing_else():
    """A scenario's ``sensor`` fault: the DVL (or the position fix) is NaN for from <= t <
    until; every other output, and every random stream after it, is the run without it."""
    n = 100
    _, clean = sample(SensorConfig(), n=n)
    for which, blank in (("dvl", ("u", "vn", "ve", "vd")), ("position", ("x", "y", "z"))):
        s = Sensors(SensorConfig(), 1, 0.1, outages=[(2.0, 3.5, which)])
        ms = [s.measure(0.1 * k, STATE, CUR) for k in range(n)]
        for k, (a, b) in enumerate(zip(clean, ms)):
            out = 2.0 <= 0.1 * k < 3.5
            for f in a._fields:
                va, vb = getattr(a, f), getattr(b, f)
                if out and f in blank:
                    assert math.isnan(vb), (which, k, f)
                else:
                    assert vb == va or (math.isnan(va) and math.isnan(vb)), (which, k, f)
    for bad in ((2.0, 1.0, "dvl"), (math.nan, 1.0, "dvl"), (1.0, 2.0, "gps")):
        with pytest.raises(SensorConfigError, match="sensor outage"):
            Sensors(SensorConfig(), 1, 0.1, outages=[bad])
