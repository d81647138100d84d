"""Discretisation and the per-tick stepper.

References: scipy.signal.lfilter of the same FIR (independent implementation of
the convolution sum); the first-moment property of linear splitting (Murphy &
Watanabe, "Digital shaping filters for reducing machine vibration", IEEE Trans.
Robot. Autom. 8(2), 1992: an impulse split between two samples acts at its mean time).
"""

from __future__ import annotations

import math
import time
import types

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose
from scipy.signal import lfilter

from common.errors import ValidationError
from common.shapers import (
    ImpulseSequence,
    ShaperStepper,
    Taps,
    convolve,
    discrete,
    discretize,
    ei,
    um_zvd,
    zv,
    zvd,
)
from common.shapers.discrete import _ON_SAMPLE


def _run(stepper: ShaperStepper, x: np.ndarray) -> np.ndarray:
    return np.array([stepper.step(float(v)) for v in x])


@pytest.mark.parametrize(
    "seq",
    [
        zv(2.5, 0.0178),
        convolve(zv(2.5, 0.0178), zvd(1.83, 0.0582)),
        um_zvd(3.1, 0.05),  # negative impulses
        ei(7.3, 0.2),
        ImpulseSequence([0.0], [1.0]),  # pass-through: one tap, delay line of 1
    ],
    ids=["zv", "zv*zvd", "um-zvd", "ei", "identity"],
)
@pytest.mark.parametrize("discretization", ["exact", "floor"])
def test_stepper_equals_lfilter(seq, discretization):
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, 2500)
    stepper = ShaperStepper(seq.times_s, seq.amplitudes, 1000.0, discretization)
    fir = discretize(seq, 1000.0, discretization).to_fir()
    assert_allclose(_run(stepper, x), lfilter(fir, [1.0], x), rtol=0, atol=1e-12)


@settings(max_examples=40, deadline=None)
@example(times=[1e-11, 0.0], amps=[1.0, 0.0, 0.0, 0.0, 0.0, 0.0], fs=100.0)
@given(
    times=st.lists(st.floats(0.0, 0.3), min_size=1, max_size=6),
    amps=st.lists(st.floats(-2.0, 2.0), min_size=6, max_size=6),
    fs=st.sampled_from([100.0, 500.0, 1000.0, 2000.0]),
)
def test_stepper_equals_lfilter_for_any_sequence(times, amps, fs):
    amps = amps[: len(times)]
    if sum(abs(a) for a in amps) < 1e-3:
        amps[0] = 1.0
    seq = ImpulseSequence(times, amps)
    taps = discretize(seq, fs)
    # Splitting keeps the amplitude sum and the first moment (the impulse's time).
    assert taps.amplitudes.sum() == pytest.approx(seq.amplitude_sum, abs=1e-12)
    moment = float((taps.amplitudes * taps.delays).sum() / fs)
    # An impulse within _ON_SAMPLE of a sample is put on it (float noise: 0.3 s * 1 kHz =
    # 299.99999999999994 samples), which moves its moment by up to |a| * _ON_SAMPLE / fs;
    # the rest is rounding (1e-12). Hypothesis found 1e-11 s at 100 Hz: moment 0, not 1e-11.
    snap_tol = float(np.abs(seq.amplitudes).sum()) * _ON_SAMPLE / fs
    assert moment == pytest.approx(
        float((seq.amplitudes * seq.times_s).sum()), abs=snap_tol + 1e-12
    )
    stepper = ShaperStepper.from_taps(taps)
    x = np.random.default_rng(2).uniform(-1, 1, 800)
    assert_allclose(_run(stepper, x), lfilter(taps.to_fir(), [1.0], x), rtol=0, atol=1e-12)


def test_floor_rounds_each_time_down():
    seq = ImpulseSequence([0.0, 0.0123, 0.3, 0.4999], [0.25, 0.25, 0.25, 0.25])
    taps = discretize(seq, 1000.0, "floor")
    # 0.3 s is 300 samples although 0.3 / 0.001 = 299.99999999999994 in floats.
    assert taps.delays.tolist() == [0, 12, 300, 499]


def test_exact_split_weights():
    # 1.25 samples -> 0.75 at sample 1 and 0.25 at sample 2 (first moment 1.25).
    taps = discretize(ImpulseSequence([0.0, 0.00125], [0.5, 0.5]), 1000.0, "exact")
    assert taps.delays.tolist() == [0, 1, 2]
    assert_allclose(taps.amplitudes, [0.5, 0.375, 0.125])


def test_reset_fills_history_with_x0():
    seq = convolve(zv(2.5, 0.0178), zvd(1.83, 0.0582))
    stepper = ShaperStepper(seq.times_s, seq.amplitudes, 1000.0)
    stepper.reset(0.42)
    out = _run(stepper, np.full(1000, 0.42))
    assert_allclose(out, 0.42, atol=1e-14)  # at rest at x0: stays at x0
    # a move from x0 then equals lfilter with initial history x0
    x = 0.42 + np.linspace(0, 0.3, 1500)
    stepper.reset(0.42)
    fir = stepper.taps.to_fir()
    ref = lfilter(fir, [1.0], np.concatenate((np.full(fir.size, 0.42), x)))[fir.size :]
    assert_allclose(_run(stepper, x), ref, rtol=0, atol=1e-12)
    stepper.reset()
    assert stepper.step(0.0) == 0.0


def test_stepper_taps_and_length():
    seq = convolve(zv(2.5, 0.0178), zvd(1.83, 0.0582))
    exact = ShaperStepper(seq.times_s, seq.amplitudes, 1000.0, "exact")
    floor = ShaperStepper(seq.times_s, seq.amplitudes, 1000.0, "floor")
    assert floor.n_taps == 6
    assert 6 < exact.n_taps <= 12  # one or two taps per impulse
    assert exact.length == exact.taps.length


def test_step_cost_is_a_few_taps_not_the_delay_line():
    # Budget: the whole tick (controller + shaper + plant) <= 5 µs (issue 2); the
    # shaper alone with 10 taps must stay well under it on this machine.
    seq = convolve(zv(2.5, 0.0178), zvd(1.83, 0.0582))
    stepper = ShaperStepper(seq.times_s, seq.amplitudes, 1000.0)
    step = stepper.step
    n = 2000
    best = math.inf
    for _ in range(30):  # best of many short batches: robust to a busy shared core
        t0 = time.perf_counter()
        for _ in range(n):
            step(0.5)
        best = min(best, (time.perf_counter() - t0) / n)
    assert best < 3e-6, f"{best * 1e6:.2f} µs per step"


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"sample_rate_hz": 0.0}, "sample_rate_hz"),
        ({"sample_rate_hz": float("inf")}, "sample_rate_hz"),
        ({"discretization": "round"}, "discretization"),
    ],
)
def test_bad_discretization_inputs(kwargs, field):
    args = {"sample_rate_hz": 1000.0, "discretization": "exact", **kwargs}
    with pytest.raises(ValidationError) as info:
        ShaperStepper([0.0, 0.1], [0.5, 0.5], **args)
    assert info.value.field == field


def test_taps_to_fir_places_each_tap_at_its_delay():
    fir = np.array([0.25, 0.0, 0.0, 0.5, 0.0, 0.25])
    taps = Taps.from_pairs([0, 3, 5], [0.25, 0.5, 0.25], 1000.0)
    assert taps.length == 6
    assert_allclose(taps.to_fir(), fir)
    assert taps.duration_s == pytest.approx(0.005)


def test_unrolled_step_is_the_loop_to_the_bit():
    # The written-out sum must do the loop's operations in the loop's order.
    rng = np.random.default_rng(3)
    seq = convolve(zv(2.5, 0.0178), zvd(1.83, 0.0582))
    stepper = ShaperStepper(seq.times_s, seq.amplitudes, 1000.0)
    reference = ShaperStepper(seq.times_s, seq.amplitudes, 1000.0)
    reference.step = types.MethodType(discrete._step_loop, reference)
    assert stepper.step.__func__ is not discrete._step_loop
    x = np.concatenate((rng.standard_normal(3000), np.zeros(800), -np.zeros(800)))
    for s in (stepper, reference):
        s.reset(0.25)
    got = np.array([stepper.step(float(v)) for v in x])
    want = np.array([reference.step(float(v)) for v in x])
    assert got.tobytes() == want.tobytes()


def test_many_taps_use_the_loop():
    n = discrete.UNROLL_MAX_TAPS + 1
    times = np.arange(n) * 0.0105  # each impulse between two samples: up to 2 taps each
    stepper = ShaperStepper(times, np.full(n, 1.0 / n), 1000.0)
    assert stepper.n_taps > discrete.UNROLL_MAX_TAPS
    assert stepper.step.__func__ is discrete._step_loop
    fir = stepper.taps.to_fir()
    x = np.linspace(0.0, 1.0, 2000)
    stepper.reset(0.0)
    assert_allclose(_run(stepper, x), lfilter(fir, [1.0], x), rtol=0, atol=1e-12)
