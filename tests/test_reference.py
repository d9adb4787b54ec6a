"""Tests for controller.reference (docs/controller.md, "Reference" and "Flyable paths")."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.reference import (
    DESIRED_FIELDS,
    Desired,
    FigureEight,
    Helix,
    InvalidPath,
    StraightLine,
    WaypointSpline,
    path_from_config,
)

SPLINE_WPS = [
    (0.0, 0.0, 5.0), (30.0, 10.0, 6.0), (60.0, -10.0, 8.0), (80.0, 20.0, 5.0),
    (50.0, 50.0, 4.0), (10.0, 30.0, 6.0), (0.0, 0.0, 5.0),
]

PATHS = {
    "figure8": FigureEight(),
    "figure8_2laps_offset": FigureEight(a=30.0, b=25.0, z0=10.0, dz=-3.0, speed=1.1, laps=2.0,
                                        x0=5.0, y0=-7.0),
    "line": StraightLine(start=(1.0, 2.0, 10.0), heading_deg=-120.0, pitch_deg=15.0,
                         length=100.0),
    "helix_cw": Helix(),
    "helix_ccw_descending": Helix(center=(3.0, -4.0, 2.0), radius=12.0, climb_per_turn=5.0,
                                  turns=1.5, clockwise=False, start_angle_deg=37.0, speed=1.5),
    "spline5": WaypointSpline(SPLINE_WPS),
    "spline7": WaypointSpline(SPLINE_WPS[:4], speed=1.0, degree=7),
}

H = 1e-4  # s, central-difference step
RTOL = 1e-5  # relative to the largest magnitude of the compared quantity on the path
ATOL = 1e-9


def _interior_times(p, n=101):
    return np.linspace(0.0, p.duration, n)[1:-1]


def _close(fd, an, scale):
    """|fd − an| ≤ RTOL·scale + ATOL (scale = max magnitude over the path)."""
    fd, an = np.asarray(fd), np.asarray(an)
    err = np.max(np.abs(fd - an))
    assert err <= RTOL * scale + ATOL, (err, scale)


@pytest.fixture(params=sorted(PATHS), ids=sorted(PATHS))
def path(request):
    return PATHS[request.param]


# ------------------------------------------------------------------------------------------
# kinematics
# ------------------------------------------------------------------------------------------
def test_derivatives_match_finite_differences(path):
    ts = _interior_times(path)
    for order in (1, 2, 3):  # η̇ vs Δη, η̈ vs Δη̇, η⃛ vs Δη̈
        an = np.array([path.sample(t)[order] for t in ts])
        lo = np.array([path.sample(t - H)[order - 1] for t in ts])
        hi = np.array([path.sample(t + H)[order - 1] for t in ts])
        fd = (hi - lo) / (2 * H)
        scale = max(np.max(np.abs(an)), 1e-3 * path.speed ** order)
        _close(fd, an, scale)


def test_constant_ground_speed(path):
    ts = np.linspace(-10.0, path.duration + 10.0, 777)
    v = np.array([path.sample(t)[1] for t in ts])
    assert np.max(np.abs(np.linalg.norm(v, axis=1) - path.speed)) <= 1e-9
    d = path.desired_array(ts)
    assert np.max(np.abs(d["u"] - path.speed)) <= 1e-9
    assert np.max(np.abs(d["udot"])) <= 1e-9


def test_desired_rates_match_finite_differences(path):
    ts = _interior_times(path)
    d0 = [path.desired(t) for t in ts]
    dm = [path.desired(t - H) for t in ts]
    dp = [path.desired(t + H) for t in ts]

    def fd(name):
        return np.array([(getattr(b, name) - getattr(a, name)) / (2 * H) for a, b in zip(dm, dp)])

    def an(name):
        return np.array([getattr(d, name) for d in d0])

    th = an("theta")
    pairs = [("q", fd("theta")), ("r", fd("psi") * np.cos(th)), ("udot", fd("u")),
             ("qdot", fd("q")), ("rdot", fd("r"))]
    for name, f in pairs:
        a = an(name)
        _close(f, a, max(np.max(np.abs(a)), 1e-6))


def test_desired_matches_spec_table(path):
    ts = np.linspace(0.0, path.duration, 301)
    prev = None
    for t in ts:
        (x, y, z), v, a, _ = path.sample(t)
        d = path.desired(t)
        vx, vy, vz = v
        ax, ay, az = a
        V = math.sqrt(vx * vx + vy * vy + vz * vz)
        Vh = math.hypot(vx, vy)
        Vd = (vx * ax + vy * ay + vz * az) / V
        assert (d.x, d.y, d.z) == (x, y, z)
        assert d.u == pytest.approx(V, abs=1e-12)
        assert d.udot == pytest.approx(Vd, abs=1e-12)
        assert d.theta == pytest.approx(-math.asin(vz / V), abs=1e-12)
        wrapped = math.remainder(d.psi - math.atan2(vy, vx), 2 * math.pi)
        assert abs(wrapped) <= 1e-12
        assert d.q == pytest.approx(-(az * V - vz * Vd) / (V * Vh), abs=1e-12)
        psidot = (vx * ay - vy * ax) / Vh**2
        assert d.r == pytest.approx(psidot * math.cos(d.theta), abs=1e-12)
        if prev is not None:
            assert abs(d.psi - prev) < 0.5
        prev = d.psi


def test_desired_is_pure_and_returns_python_floats(path):
    ts = [0.0, path.duration, 0.37 * path.duration, -3.0, path.duration + 3.0, 1.0]
    first = [path.desired(t) for t in ts]
    again = [path.desired(t) for t in reversed(ts)][::-1]
    assert first == again
    for d in first:
        assert isinstance(d, Desired)
        assert all(type(v) is float for v in d), d
    for vec in path.sample(12.3):
        assert all(type(v) is float for v in vec)


def test_desired_array_equals_desired(path):
    ts = np.concatenate([np.linspace(-5.0, path.duration + 5.0, 503), [0.0, path.duration]])
    arr = path.desired_array(ts)
    assert set(arr) == set(DESIRED_FIELDS)
    ref = np.array([list(path.desired(t)) for t in ts])
    for i, name in enumerate(DESIRED_FIELDS):
        assert arr[name].shape == ts.shape
        np.testing.assert_allclose(arr[name], ref[:, i], rtol=1e-12, atol=1e-12, err_msg=name)


def test_extension_beyond_the_ends(path):
    T = path.duration
    e1, v1, _, _ = path.sample(T)
    e, v, a, j = path.sample(T + 10.0)
    np.testing.assert_allclose(e, np.array(e1) + 10.0 * np.array(v1), atol=1e-9)
    np.testing.assert_allclose(v, v1, atol=1e-12)
    assert a == (0.0, 0.0, 0.0) and j == (0.0, 0.0, 0.0)
    e0, v0, _, _ = path.sample(0.0)
    e, v, _, _ = path.sample(-4.0)
    np.testing.assert_allclose(e, np.array(e0) - 4.0 * np.array(v0), atol=1e-9)
    assert path.desired(T + 10.0).psi == pytest.approx(path.desired(T).psi, abs=1e-12)
    assert path.desired(-4.0).psi == pytest.approx(path.desired(0.0).psi, abs=1e-12)


def test_end_points_and_length(path):
    assert path.duration == pytest.approx(path.length / path.speed, rel=1e-15)
    # independent arc length: polyline through a dense sample of the path
    ts = np.linspace(0.0, path.duration, 20001)
    arr = path.desired_array(ts)
    pts = np.stack([arr["x"], arr["y"], arr["z"]], axis=1)
    poly = np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1))
    assert poly == pytest.approx(path.length, rel=1e-6)
    # uniform timing: equal time steps cover equal arc lengths
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert np.max(np.abs(steps - path.speed * (ts[1] - ts[0]))) <= 1e-4 * path.speed * ts[1]


# ------------------------------------------------------------------------------------------
# figure-eight numbers (docs/controller.md, "Flyable paths")
# ------------------------------------------------------------------------------------------
def test_figure_eight_duration():
    p = FigureEight()
    phi = np.linspace(0.0, 2 * np.pi, 400_001)  # periodic integrand: trapezoid is spectral
    m = np.sqrt((40 * np.cos(phi)) ** 2 + (40 * np.cos(2 * phi)) ** 2 + (2 * np.cos(phi)) ** 2)
    L = np.trapezoid(m, phi) if hasattr(np, "trapezoid") else np.trapz(m, phi)
    assert p.length == pytest.approx(L, rel=1e-12)
    assert p.duration == pytest.approx(L / 1.3, rel=1e-12)
    assert p.duration == pytest.approx(187.726, abs=1e-3)
    assert FigureEight(laps=3.0).duration == pytest.approx(3 * p.duration, rel=1e-12)
    # start / end points
    e0 = p.sample(0.0)[0]
    e1 = p.sample(p.duration)[0]
    np.testing.assert_allclose(e0, (0.0, 0.0, 5.0), atol=1e-12)
    np.testing.assert_allclose(e1, (0.0, 0.0, 5.0), atol=1e-9)
    assert p.desired(0.0).psi == pytest.approx(math.pi / 4, abs=1e-12)


def test_figure_eight_turn_radius_and_yaw_rate():
    p = FigureEight()
    ts = np.linspace(0.0, p.duration, 20001)
    d = p.desired_array(ts)
    vs = np.array([p.sample(t)[1:3] for t in ts[::4]])  # (n, 2, 3)
    v, a = vs[:, 0], vs[:, 1]
    Vh = np.hypot(v[:, 0], v[:, 1])
    with np.errstate(divide="ignore"):  # straight at the inflection points
        R_h = Vh**3 / np.abs(v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0])
    assert R_h.min() == pytest.approx(8.35, abs=0.01)
    assert np.max(np.abs(d["r"])) <= 0.156
    assert np.max(np.abs(d["r"])) == pytest.approx(0.1553, abs=5e-4)


def test_figure_eight_psi_continuous():
    for p in (FigureEight(), FigureEight(laps=3.0)):
        ts = np.arange(0.0, p.duration + 1e-9, 0.1)
        psi = np.array([p.desired(t).psi for t in ts])
        assert np.max(np.abs(np.diff(psi))) < 0.1
        # a figure-eight has zero net winding per lap
        assert p.desired(p.duration).psi == pytest.approx(psi[0], abs=1e-9)
        np.testing.assert_allclose(p.desired_array(ts)["psi"], psi, atol=1e-12)


def test_helix_winding():
    for p, sign in ((PATHS["helix_cw"], 1.0), (PATHS["helix_ccw_descending"], -1.0)):
        ts = np.arange(0.0, p.duration, 0.1)
        psi = p.desired_array(ts)["psi"]
        assert np.all(sign * np.diff(psi) > 0)
        total = p.desired(p.duration).psi - p.desired(0.0).psi
        assert total == pytest.approx(sign * 2 * math.pi * p.turns, abs=1e-9)
    h = PATHS["helix_cw"]
    assert h.desired(0.0).theta > 0  # climb_per_turn < 0: ascending = nose up
    assert h.sample(h.duration)[0][2] == pytest.approx(5.0 - 2.0 * 2.0, abs=1e-9)
    np.testing.assert_allclose(h.sample(0.0)[0], (20.0, 0.0, 5.0), atol=1e-12)
    assert h.desired(0.0).psi == pytest.approx(math.pi / 2, abs=1e-12)  # cw: heading east


def test_line_geometry():
    p = StraightLine(start=(0, 0, 5), heading_deg=90.0, pitch_deg=30.0, length=50.0, speed=2.0)
    assert p.length == 50.0 and p.duration == 25.0
    e, v, a, j = p.sample(10.0)
    np.testing.assert_allclose(e, (0.0, 20 * math.cos(math.pi / 6), 5 - 10.0), atol=1e-12)
    d = p.desired(3.0)
    assert d.theta == pytest.approx(math.radians(30.0), abs=1e-14)
    assert d.psi == pytest.approx(math.pi / 2, abs=1e-14)
    assert (d.q, d.r, d.qdot, d.rdot) == (0.0, 0.0, 0.0, 0.0)


def test_spline_interpolates_waypoints():
    p = PATHS["spline5"]
    ts = np.linspace(0.0, p.duration, 40001)
    d = p.desired_array(ts)
    pts = np.stack([d["x"], d["y"], d["z"]], axis=1)
    for w in SPLINE_WPS:
        assert np.min(np.linalg.norm(pts - np.array(w), axis=1)) < 1e-2
    np.testing.assert_allclose(pts[0], SPLINE_WPS[0], atol=1e-9)
    np.testing.assert_allclose(pts[-1], SPLINE_WPS[-1], atol=1e-9)


# ------------------------------------------------------------------------------------------
# rejection
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("speed", [0.0, -1.0, math.nan, math.inf])
@pytest.mark.parametrize(
    "make",
    [
        lambda s: FigureEight(speed=s),
        lambda s: StraightLine(speed=s),
        lambda s: Helix(speed=s),
        lambda s: WaypointSpline(SPLINE_WPS, speed=s),
    ],
    ids=["figure8", "line", "helix", "spline"],
)
def test_rejects_bad_speed(make, speed):
    with pytest.raises(InvalidPath, match="speed"):
        make(speed)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: StraightLine(pitch_deg=90.0), "vertical"),
        (lambda: StraightLine(pitch_deg=-90.0), "vertical"),
        (lambda: StraightLine(pitch_deg=70.0), "max_pitch_deg"),
        (lambda: StraightLine(length=0.0), "length"),
        (lambda: StraightLine(start=(0.0, math.nan, 1.0)), "start"),
        (lambda: FigureEight(a=0.0), "a"),
        (lambda: FigureEight(b=-1.0), "b"),
        (lambda: FigureEight(laps=math.nan), "laps"),
        (lambda: FigureEight(a=2.0, b=1.0, dz=20.0), "max_pitch_deg"),
        (lambda: Helix(radius=0.0), "radius"),
        (lambda: Helix(turns=-1.0), "turns"),
        (lambda: Helix(radius=1.0, climb_per_turn=-50.0), "max_pitch_deg"),
        (lambda: Helix(clockwise="yes"), "clockwise"),
        (lambda: WaypointSpline([(0, 0, 0), (0, 0, 10), (0, 0, 20), (0, 0, 30)]), "vertical"),
        (lambda: WaypointSpline([(0, 0, 0), (10, 0, 0), (10, 0, 0), (20, 5, 0)]), "repeated"),
        (lambda: WaypointSpline([(0, 0, 0), (10, 0, 0)]), "at least 3"),
        (lambda: WaypointSpline([]), "at least 3"),
        (lambda: WaypointSpline([(0, 0, 0), (10, 0, 0), (11, 0, 30)]), "max_pitch_deg"),
        (lambda: WaypointSpline([(0, 0, 0), (10, 0, 0), (20, 0, 1)], degree=4), "degree"),
        (lambda: WaypointSpline([(0, 0, 0), (10, 0), (20, 0, 1)]), "waypoints\\[1\\]"),
        (lambda: FigureEight(max_pitch_deg=90.0), "max_pitch_deg"),
    ],
)
def test_rejects_invalid_paths(make, match):
    with pytest.raises(InvalidPath, match=match):
        make()


def test_invalid_path_is_value_error():
    assert issubclass(InvalidPath, ValueError)


# ------------------------------------------------------------------------------------------
# configuration
# ------------------------------------------------------------------------------------------
def test_path_from_config_builds_each_type():
    assert path_from_config({"type": "figure8"}) == FigureEight()
    assert path_from_config({"type": "figure8", "a": 30, "laps": 2}) == FigureEight(a=30, laps=2)
    assert path_from_config(
        {"type": "line", "start": [1, 2, 3], "heading_deg": 45, "length": 10}
    ) == StraightLine(start=(1, 2, 3), heading_deg=45, length=10)
    assert path_from_config(
        {"type": "helix", "radius": 15, "clockwise": False}
    ) == Helix(radius=15, clockwise=False)
    wps = [list(w) for w in SPLINE_WPS]
    sp = path_from_config({"type": "spline", "waypoints": wps, "speed": 1.2})
    assert sp == WaypointSpline(SPLINE_WPS, speed=1.2)
    assert sp.desired(10.0) == WaypointSpline(SPLINE_WPS, speed=1.2).desired(10.0)


@pytest.mark.parametrize(
    "cfg, match",
    [
        ({"type": "circle"}, "circle"),
        ({"a": 40}, "type"),
        ({"type": "figure8", "radius": 3}, "radius"),
        ({"type": "line", "heading": 3}, "heading"),
        ({"type": "spline", "waypoints": SPLINE_WPS, "order": 5}, "order"),
        ({"type": "figure8", "speed": 0}, "speed"),
        ({"type": "figure8", "a": "40"}, "a"),
        ("figure8", "mapping"),
    ],
)
def test_path_from_config_rejects(cfg, match):
    with pytest.raises(InvalidPath, match=match):
        path_from_config(cfg)


# ------------------------------------------------------------------------------------------
# property-based: random valid shapes keep constant speed and a consistent table
# ------------------------------------------------------------------------------------------
@settings(max_examples=15, deadline=None)
@given(
    a=st.floats(10.0, 80.0),
    b=st.floats(5.0, 40.0),
    dz=st.floats(-5.0, 5.0),
    speed=st.floats(0.5, 2.5),
    laps=st.floats(0.3, 2.0),
    frac=st.floats(0.0, 1.0),
)
def test_random_figure_eights(a, b, dz, speed, laps, frac):
    p = FigureEight(a=a, b=b, dz=dz, speed=speed, laps=laps)
    t = frac * p.duration
    d = p.desired(t)
    assert d.u == pytest.approx(speed, abs=1e-9)
    arr = p.desired_array(np.array([t]))
    for name in DESIRED_FIELDS:
        assert arr[name][0] == pytest.approx(getattr(d, name), rel=1e-12, abs=1e-12)
    tt = min(max(t, 2 * H), p.duration - 2 * H)
    e_m = np.array(p.sample(tt - H)[0])
    e_p = np.array(p.sample(tt + H)[0])
    np.testing.assert_allclose((e_p - e_m) / (2 * H), p.sample(tt)[1], atol=1e-6)


@settings(max_examples=15, deadline=None)
@given(
    heading=st.floats(-360.0, 360.0),
    pitch=st.floats(-59.0, 59.0),
    length=st.floats(1.0, 500.0),
    speed=st.floats(0.2, 3.0),
)
def test_random_lines(heading, pitch, length, speed):
    p = StraightLine(heading_deg=heading, pitch_deg=pitch, length=length, speed=speed)
    d = p.desired(0.5 * p.duration)
    assert d.u == pytest.approx(speed, abs=1e-12)
    assert d.theta == pytest.approx(math.radians(pitch), abs=1e-12)
    assert math.remainder(d.psi - math.radians(heading), 2 * math.pi) == pytest.approx(0.0,
                                                                                       abs=1e-12)


def test_the_reference_timing_laws():
    import math as _m

    from controller.timing import ReferenceClock, ReferenceTiming, TimingError, timing_from_config

    fixed, wait = ReferenceTiming(), ReferenceTiming("wait", wait_error=0.5, wait_span=1.5)
    for ex in (-3.0, 0.0, 0.4, 0.5, 1.0, 5.0, _m.nan):
        assert fixed.rate(ex) == 1.0
    assert [wait.rate(ex) for ex in (-3.0, 0.5, 0.8, 1.25, 2.0, 9.0)] == \
        pytest.approx([1.0, 1.0, 0.8, 0.5, 0.0, 0.0])
    assert wait.rate(_m.nan) == 1.0  # a held sample: no error known
    c = ReferenceClock(wait)
    assert c.at(3.0, _m.nan) == 3.0  # starts at the first step's time
    assert c.at(3.1, 1.25) == pytest.approx(3.05)  # 0.1 s at half rate
    assert c.at(3.4, 5.0) == pytest.approx(3.05)  # stopped: waits
    assert c.at(3.5, 0.0) == pytest.approx(3.15)  # caught up: the clock's pace, never faster
    f = ReferenceClock(fixed)
    assert [f.at(t, 9.0) for t in (0.0, 0.1, 0.3)] == [0.0, 0.1, 0.3]
    t, path = timing_from_config({"type": "line", "timing": "wait", "wait_error": 1.0})
    assert t == ReferenceTiming("wait", 1.0) and path == {"type": "line"}
    for bad in ({"timing": "slow"}, {"timing": "wait", "wait_span": 0.0},
                {"wait_error": _m.nan}, {"wait_error": True}):
        with pytest.raises(TimingError):
            timing_from_config(bad)
