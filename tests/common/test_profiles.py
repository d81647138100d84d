"""Move profiles and their limit checks (common.profiles).

References: the seed's move (0 → 1 m ramp in 1 s, consistent with the appendix's
``yt(1001:end)-1``), the encoder card's 1.25 m/s limit, and the closed forms of the
trapezoid and 7-segment S-curve (kinematics: d = v t etc., computed in each test).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.errors import LimitError, ValidationError
from common.profiles import Chirp, Hold, Ramp, SCurve, Trapezoid, make_profile
from common.schemas import ChirpParams, LimitsFile, MoveRequest

LIMITS = LimitsFile(name="default")  # travel [-0.05, 1.45] m, 1.25 m/s, 20 m/s²
FS = 1000.0
#: Moves inside LIMITS (the property tests): ends [m], velocity [m/s], acceleration [m/s²].
MOVES = {
    "start": st.floats(-0.05, 1.45),
    "final": st.floats(-0.05, 1.45),
    "v": st.floats(0.01, 1.25),
    "a": st.floats(0.1, 20.0),
}


def _req(**kw) -> MoveRequest:
    kw.setdefault("position_m", 1.0)
    return MoveRequest(**kw)


def _max_jump(profile, f, t_end=None, n=200_001):
    """Largest change of ``f`` between neighbours on a fine grid (continuity probe)."""
    t = np.linspace(-0.01, (t_end or profile.duration_s) + 0.01, n)
    vals = np.array([f(float(x)) for x in t])
    return float(np.abs(np.diff(vals)).max()), float(t[1] - t[0])


def test_seed_ramp_default():
    # The seed: 0 -> 1 m in 1 s; 1001 samples at 1 kHz, the 1001st (t = 1 s) at 1 m.
    p = make_profile(_req(), 0.0, LIMITS)
    assert isinstance(p, Ramp)
    assert p.duration_s == pytest.approx(1.0)
    x = p.sample(FS)
    assert x.size == 1001
    assert x[0] == 0.0 and x[-1] == 1.0
    np.testing.assert_allclose(x, np.arange(1001) / 1000.0, atol=1e-15)
    assert p.velocity_at(0.5) == 1.0 and p.velocity_at(1.5) == 0.0
    assert p.position_at(-1.0) == 0.0 and p.position_at(9.0) == 1.0


def test_ramp_backwards_and_zero_length():
    p = Ramp(1.0, 0.25, 0.5)
    assert p.duration_s == pytest.approx(1.5)
    assert p.position_at(0.75) == pytest.approx(0.625)
    assert p.velocity_at(0.1) == -0.5
    z = Ramp(0.3, 0.3)
    assert z.duration_s == 0.0 and z.sample(FS).tolist() == [0.3]


@pytest.mark.parametrize(
    ("dist", "v", "a", "t_expected"),
    [
        (1.0, 1.0, 10.0, 1.0 / 1.0 + 1.0 / 10.0),  # trapezoid: d/v + v/a
        (0.05, 1.0, 10.0, 2 * math.sqrt(0.05 / 10.0)),  # triangle: 2 sqrt(d/a)
    ],
)
def test_trapezoid_duration_and_endpoints(dist, v, a, t_expected):
    p = Trapezoid(0.2, 0.2 + dist, v, a)
    assert p.duration_s == pytest.approx(t_expected, rel=1e-12)
    assert p.position_at(0.0) == 0.2 and p.position_at(p.duration_s) == 0.2 + dist
    assert p.position_at(p.duration_s / 2) == pytest.approx(0.2 + dist / 2, rel=1e-12)
    assert p.peak_velocity_m_s <= v + 1e-12
    # velocity continuous (bounded change per grid step: a * dt), acceleration bounded
    jump, dt = _max_jump(p, p.velocity_at)
    assert jump <= a * dt * 1.0001
    t = np.linspace(0, p.duration_s, 5001)
    assert max(abs(p.acceleration_at(float(x))) for x in t) == pytest.approx(a)


@pytest.mark.parametrize(
    ("dist", "v", "a", "j"),
    [
        (1.0, 1.0, 10.0, 200.0),  # all seven segments
        (0.3, 1.2, 20.0, 50.0),  # accel limit not reached
        (0.05, 1.0, 10.0, 2000.0),  # cruise not reached, accel reached
        (1e-4, 1.0, 10.0, 200.0),  # tiny move
    ],
)
def test_scurve_limits_and_continuity(dist, v, a, j):
    p = SCurve(0.0, dist, v, a, j)
    assert p.position_at(p.duration_s) == dist
    assert p.position_at(p.duration_s - 1e-9) == pytest.approx(dist, abs=1e-12)
    t = np.linspace(0, p.duration_s, 20001)
    vel = np.array([p.velocity_at(float(x)) for x in t])
    acc = np.array([p.acceleration_at(float(x)) for x in t])
    assert vel.max() <= v * (1 + 1e-9) and acc.max() <= a * (1 + 1e-9)
    assert vel.min() >= -1e-12  # never backs up
    # symmetric: half the distance at half time
    assert p.position_at(p.duration_s / 2) == pytest.approx(dist / 2, rel=1e-9, abs=1e-15)
    # velocity and acceleration continuous: change per step bounded by a dt and j dt
    vjump, dt = _max_jump(p, p.velocity_at)
    ajump, _ = _max_jump(p, p.acceleration_at)
    assert vjump <= a * dt * 1.001
    assert ajump <= j * dt * 1.001
    # position integrates velocity (trapezoidal rule on the fine grid)
    assert np.trapezoid(vel, t) == pytest.approx(dist, rel=1e-6)


def test_scurve_full_profile_duration_closed_form():
    # v*j >= a^2: t_j = a/j, t_a = v/a - a/j, cruise (d - v (v/a + a/j))/v;
    # T = 4 t_j + 2 t_a + t_v = v/a + a/j + d/v
    d, v, a, j = 1.0, 1.0, 10.0, 200.0
    p = SCurve(0.0, d, v, a, j)
    assert p.duration_s == pytest.approx(d / v + v / a + a / j, rel=1e-12)
    assert p.peak_accel_m_s2 == pytest.approx(a)


@settings(max_examples=60, deadline=None)
@given(**MOVES, j=st.floats(1.0, 5000.0))
def test_scurve_properties(start, final, v, a, j):
    p = SCurve(start, final, v, a, j)
    assert p.position_at(p.duration_s) == final
    if p.duration_s > 0:
        mid = p.position_at(p.duration_s / 2)
        assert mid == pytest.approx((start + final) / 2, abs=1e-9)
        assert p.peak_velocity_m_s <= v * (1 + 1e-9)
        assert p.peak_accel_m_s2 <= a * (1 + 1e-9)
        # end of the last segment meets the final position (no jump at t = T)
        assert p.position_at(p.duration_s * (1 - 1e-12)) == pytest.approx(final, abs=1e-9)


def test_hold_and_chirp():
    h = make_profile(_req(profile="hold"), 0.4, LIMITS)
    assert isinstance(h, Hold)
    assert h.duration_s == 0.0 and h.final_m == 0.4 and h.position_at(1.0) == 0.4
    assert Hold(0.1, 2.0).sample(FS).size == 2001
    c = make_profile(_req(profile="chirp"), 0.5, LIMITS)
    assert isinstance(c, Chirp)
    params = ChirpParams()
    assert c.duration_s == params.duration_s
    x = c.sample(FS)
    assert x[0] == 0.5 and x[-1] == 0.5
    assert np.abs(x - 0.5).max() <= params.amplitude_m + 1e-15
    assert np.abs(x - 0.5).max() > 0.99 * params.amplitude_m
    # faded in: starts at rest, no velocity step (|v| small near 0 and T)
    assert abs(c.velocity_at(1e-4)) < 1e-3 and abs(c.velocity_at(c.duration_s - 1e-4)) < 1e-3
    # mid-sweep the velocity is A * dphi/dt at most: 2 pi f A
    assert c.peak_velocity_m_s <= 2 * math.pi * params.f1_hz * params.amplitude_m * 1.01
    # scalar and vectorised evaluations agree; velocity is the derivative of position
    t = np.linspace(0, c.duration_s, 3001)
    np.testing.assert_allclose([c.position_at(float(x)) for x in t], c._positions(t), atol=1e-15)
    h_s = 1e-6
    for tk in (0.3, 1.5, 7.3, 19.5):
        num = (c.position_at(tk + h_s) - c.position_at(tk - h_s)) / (2 * h_s)
        assert c.velocity_at(tk) == pytest.approx(num, rel=1e-5, abs=1e-8)
        numa = (c.velocity_at(tk + h_s) - c.velocity_at(tk - h_s)) / (2 * h_s)
        assert c.acceleration_at(tk) == pytest.approx(numa, rel=1e-4, abs=1e-5)


def test_profile_defaults_come_from_make_profile():
    t = make_profile(_req(profile="trapezoid"), 0.0, LIMITS)
    assert isinstance(t, Trapezoid) and t.velocity_m_s == 1.0 and t.accel_m_s2 == 10.0
    s = make_profile(_req(profile="scurve", velocity_m_s=0.5, accel_m_s2=5), 0.0, LIMITS)
    assert isinstance(s, SCurve) and (s.velocity_m_s, s.accel_m_s2) == (0.5, 5.0)
    slow = LimitsFile(name="slow", velocity_max_m_s=0.2, accel_max_m_s2=1.0)
    capped = make_profile(_req(profile="trapezoid"), 0.0, slow)
    assert capped.velocity_m_s == 0.2 and capped.accel_m_s2 == 1.0


# --------------------------------------------------------------------------- limit errors


@pytest.mark.parametrize(
    ("request_kw", "start_m", "field", "text"),
    [
        (
            {"velocity_m_s": 1.5},
            0.0,
            "velocity_m_s",
            "velocity_m_s 1.5 exceeds the limit velocity_max_m_s 1.25",
        ),
        (
            {"profile": "scurve", "velocity_m_s": 1.3},
            0.0,
            "velocity_m_s",
            "velocity_m_s 1.3 exceeds the limit velocity_max_m_s 1.25",
        ),
        (
            {"position_m": 1.6},
            0.0,
            "position_m",
            "position_m 1.6 exceeds the limit travel_max_m 1.45",
        ),
        (
            {"position_m": -0.2, "profile": "trapezoid"},
            0.5,
            "position_m",
            "position_m -0.2 is below the limit travel_min_m -0.05",
        ),
        (
            {"profile": "trapezoid", "accel_m_s2": 25},
            0.0,
            "accel_m_s2",
            "accel_m_s2 25 exceeds the limit accel_max_m_s2 20",
        ),
        (
            {"profile": "scurve", "accel_m_s2": 30},
            0.0,
            "accel_m_s2",
            "accel_m_s2 30 exceeds the limit accel_max_m_s2 20",
        ),
        (
            {"profile": "chirp", "chirp": {"amplitude_m": 0.1}},
            1.4,
            "chirp.amplitude_m",
            "exceeds the limit travel_max_m 1.45",
        ),
        (
            {"profile": "chirp", "chirp": {"amplitude_m": 0.05, "f1_hz": 10.0}},
            0.5,
            "chirp",
            "exceeds the limit velocity_max_m_s 1.25",
        ),
    ],
)
def test_every_limit_error_names_its_limit(request_kw, start_m, field, text):
    with pytest.raises(LimitError) as info:
        make_profile(_req(**request_kw), start_m, LIMITS)
    assert text in info.value.message
    assert info.value.field == field


def test_ramp_is_not_held_to_the_accel_limit():
    # documented: the seed's ramp has a velocity step; only trapezoid/scurve plan an accel
    strict = LimitsFile(name="strict", accel_max_m_s2=0.1)
    assert make_profile(_req(), 0.0, strict).peak_accel_m_s2 == math.inf


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"accel_m_s2": 5.0}, "accel_m_s2"),
        ({"jerk_m_s3": 50.0, "profile": "trapezoid"}, "jerk_m_s3"),
        ({"velocity_m_s": 0.5, "profile": "hold"}, "velocity_m_s"),
        ({"chirp": {"amplitude_m": 0.01}}, "chirp"),
    ],
)
def test_fields_a_profile_does_not_use_are_refused(kw, field):
    with pytest.raises(ValidationError) as info:
        make_profile(_req(**kw), 0.0, LIMITS)
    assert info.value.field == field
    assert not isinstance(info.value, LimitError)


def test_sample_rate_must_be_positive():
    with pytest.raises(ValidationError, match="sample_rate_hz"):
        Ramp(0.0, 1.0).sample(0.0)


@settings(max_examples=60, deadline=None)
@given(**MOVES)
def test_trapezoid_properties(start, final, v, a):
    # kinematics: d = v^2/a + v t_c when cruising, else d = a t_a^2 (triangle)
    p = Trapezoid(start, final, v, a)
    d = abs(final - start)
    expected = d / v + v / a if d >= v * v / a else 2 * math.sqrt(d / a)
    assert p.duration_s == pytest.approx(expected, rel=1e-9, abs=1e-12)
    assert p.position_at(p.duration_s) == final
    if d > 0:
        assert p.position_at(p.duration_s / 2) == pytest.approx((start + final) / 2, abs=1e-9)
        assert p.peak_velocity_m_s <= v * (1 + 1e-12)
        assert p.position_at(p.duration_s * (1 - 1e-12)) == pytest.approx(final, abs=1e-9)
