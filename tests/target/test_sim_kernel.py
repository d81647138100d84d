"""The compiled per-tick kernel (target/sim_kernel.py) against its own uncompiled source.

Reference: ``advance.py_func``, the same function run by the Python interpreter
(IEEE double arithmetic term by term, libm's ``exp``). numba compiles without
fastmath, so LLVM neither reorders the sums nor contracts a·b + c into an FMA:
the two agree to the last bit on this machine (max relative difference 0.0); the
tests allow 1e-12 relative so that a platform whose ``exp`` differs in the last
ulp does not fail them. Also: the kernel's guards (buffer size, noise index) and
the fallback to compiling in-process when no cache directory is writable.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from common.lab_defaults import TABLE2_PARAMS
from common.schemas import (
    AccelerometerParams,
    AmplifierParams,
    FrictionParams,
    PlantFile,
    SimParams,
)
from target import sim_kernel as k
from target.sim_plant import SimPlant

TABLE2 = dict(TABLE2_PARAMS)  # the seed lab report, Table 2
REPO = Path(__file__).parents[2]


def _plant(**sim_updates) -> PlantFile:
    return PlantFile(name="t", params=TABLE2, sim=SimParams().model_copy(update=sim_updates))


def _inputs(n: int) -> np.ndarray:
    """Below break-away, a saturating push both ways, held random voltages, a sine [V]."""
    rng = np.random.default_rng(5)
    parts = [
        np.full(200, 0.3),  # 3.9 N < F_s = 6 N: stuck
        np.full(600, 14.0),  # saturates at 10 V, breaks away
        np.full(800, -14.0),
        np.repeat(rng.uniform(-12.0, 12.0, 40), 25),
        3.0 * np.sin(np.arange(n) / 40.0),
    ]
    return np.concatenate(parts)[:n]


PLANTS = {
    # the default stage: stiction, support mode, back-EMF cap, noise
    "default": _plant(),
    # substeps, AC-coupled accelerometer clipping at its range
    "highpass": _plant(substeps=3, accelerometer=AccelerometerParams(highpass_hz=2.0, range_v=0.4)),
    # ideal amplifier, no friction: fast enough to trip the encoder card (1.25 m/s)
    "over-speed": _plant(
        friction=FrictionParams(coulomb_n=0.0, stiction_n=0.0, viscous_quadratic_n_s2_m2=0.0),
        amplifier=AmplifierParams(no_load_speed_m_s=None),
    ),
}


@pytest.mark.parametrize("name", list(PLANTS))
def test_compiled_kernel_matches_py_func(name):
    plant = SimPlant(PLANTS[name], 1000.0)
    compiled, reference = plant._b, plant._b.copy()
    rng = np.random.default_rng(11)
    seen = {"unstuck": False, "saturated": False, "over-speed": False, "refill": False}
    assert plant.sim.support is not None  # the frame's mode is on in every case
    n = 5000  # more than one noise block
    for tick, u in enumerate(_inputs(n)):
        if tick == 3000:
            for b in (compiled, reference):
                b[k.GLITCH_COUNTS] += 40  # an injected encoder glitch mid-run
        got = k.advance(compiled, float(u), k.MODE_PERIOD)
        ref = k.advance.py_func(reference, float(u), k.MODE_PERIOD)
        assert got[-1] == ref[-1]  # the same events (over-speed, refill) on the same tick
        assert_allclose(got[:-1], ref[:-1], rtol=1e-12, atol=1e-300)
        assert compiled[k.STUCK] == reference[k.STUCK]
        assert compiled[k.LOST_COUNTS] == reference[k.LOST_COUNTS]
        flags = int(got[-1])
        if flags & k.FLAG_REFILL:  # one new block for both, as SimPlant draws it
            block = rng.standard_normal(k.NOISE_BLOCK) * 0.003
            for b in (compiled, reference):
                b[k.NOISE :] = block
                b[k.NOISE_I] = 0.0
            seen["refill"] = True
        seen["unstuck"] |= compiled[k.STUCK] == 0.0
        seen["saturated"] |= abs(got[6]) == 10.0
        seen["over-speed"] |= bool(flags & k.FLAG_FAULT)
    assert_allclose(compiled, reference, rtol=1e-12, atol=1e-300)  # the whole state
    assert seen["unstuck"] and seen["saturated"] and seen["refill"], seen
    assert seen["over-speed"] == (name == "over-speed"), seen
    if name == "over-speed":
        assert compiled[k.LOST_COUNTS] != 0.0  # the card did miss counts


def test_sampling_modes_match_py_func():
    # MODE_SAMPLE (reset / tip displaced) and MODE_RESAMPLE (fault injected) on a moving state
    plant = SimPlant(_plant(accelerometer=AccelerometerParams(highpass_hz=1.0)), 1000.0)
    for _ in range(700):
        plant.step(8.0)
    for mode in (k.MODE_SAMPLE, k.MODE_RESAMPLE):
        compiled, reference = plant._b.copy(), plant._b.copy()
        got = k.advance(compiled, 0.0, mode)
        ref = k.advance.py_func(reference, 0.0, mode)
        assert_allclose(got, ref, rtol=1e-12, atol=1e-300)
        assert_allclose(compiled, reference, rtol=1e-12, atol=1e-300)
        assert got[3] == plant.base_true_m  # no integration in either mode
    resampled = k.advance(plant._b.copy(), 0.0, k.MODE_RESAMPLE)
    assert resampled[1] == plant.accel_v  # the accelerometer keeps its reading


def test_plant_outputs_are_python_floats():
    # what the loop, the recorder and orjson see: plain floats and a bool, as before
    plant = SimPlant()
    plant.step(1)  # an int command is converted by the signature, not recompiled for
    for name in ("base_m", "accel_v", "tip_m", "base_true_m", "tip_accel_m_s2"):
        assert type(getattr(plant, name)) is float, name
    assert type(plant.u_applied_v) is float and plant.u_applied_v == 1.0
    assert plant.t_s == 1e-3 and plant.ok is True and plant.reason == ""
    assert len(k.advance.signatures) == 1


def test_kernel_refuses_a_wrong_buffer_and_never_reads_past_the_noise_block():
    with pytest.raises(ValueError, match="BUFFER_SIZE"):
        k.advance(np.zeros(10), 0.0, k.MODE_PERIOD)
    plant = SimPlant()
    b = plant._b.copy()
    b[k.NOISE_I] = k.NOISE_BLOCK + 5  # a caller that missed FLAG_REFILL
    out = k.advance(b, 0.0, k.MODE_PERIOD)
    assert math.isfinite(out[1]) and b[k.NOISE_I] == 1.0  # wrapped to the block's start


def test_plants_run_where_no_cache_directory_is_writable():
    # numba raises "no locator available" with cache=True when it cannot write a cache;
    # the kernel then compiles in the process (~1 s) and the plant behaves the same
    code = (
        "from target.sim_plant import SimPlant\n"
        "p = SimPlant()\n"
        "for i in range(500): p.step(10.0)\n"
        "print(repr(p.base_true_m), repr(p.accel_v))\n"
    )
    env = {**os.environ, "NUMBA_CACHE_LOCATOR_CLASSES": "IPythonCacheLocator"}
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=REPO, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    here = SimPlant()
    for _ in range(500):
        here.step(10.0)
    assert out.stdout.split() == [repr(here.base_true_m), repr(here.accel_v)]
