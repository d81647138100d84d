"""Benchmark: per-tick cost of controller + shaper + plant steppers, against numpy.

One tick of the 1 kHz loop's math: the seed's ZV⊗ZVD shaper (``pickplace``,
``common.shapers.ShaperStepper``, exact discretisation) on the raw reference,
the seed's PD C(z) = 2750 (z − 0.95)/z with a 10 V limit
(``common.controllers.ControllerStepper``) on the shaped error, and the Table 2
plant at 1 kHz (``common.models.PlantStepper``). The baseline is a straightforward
numpy implementation of the same tick in the same run: a dense 747-sample
history and ``np.dot`` for the shaper, coefficient vectors and ``np.dot`` for the
controller, 4×4 matrices (``A @ x + B u``) for the plant. Both run the seed's ramp
(0 → 1 m in 1 s, then hold) from rest with the garbage collector off; they must
agree to 1e-9 m. The two alternate repeat by repeat (same load for both). Reported:
µs per tick, median over repeats, and the ratio numpy / ours.

Target (issue 2): ≤ 5 µs per tick for the three together, and faster than numpy.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from bench.measure import ratio, summarize, time_interleaved, time_repeats
from common.controllers import ControllerStepper
from common.lab_defaults import OUTPUT_LIMIT_V, seed_pd_tf
from common.models import FlexibleParams, PlantStepper, plant_discrete
from common.profiles import Ramp
from common.schemas import load_document
from common.shapers import ShaperStepper, discretize_shaper

__all__ = ["run"]

FS_HZ = 1000.0
TICKS = 10_000
REPEATS = 11
TARGET_US = 5.0
EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SEED_PD = seed_pd_tf()  # eq. (2) at FS_HZ, 1 kHz


def _reference() -> list[float]:
    ramp = Ramp(0.0, 1.0, 1.0)
    x = ramp.sample(FS_HZ)
    return np.r_[x, np.full(TICKS - x.size, 1.0)].tolist()


def _taps():
    shaper = load_document((EXAMPLES / "pickplace.yaml").read_text(), "shaper")
    return discretize_shaper(shaper, FS_HZ)


class _Ours:
    def __init__(self, taps) -> None:
        self.shaper = ShaperStepper.from_taps(taps)
        self.ctrl = ControllerStepper(SEED_PD, output_limit_v=OUTPUT_LIMIT_V)
        self.plant = PlantStepper(FlexibleParams(), FS_HZ)

    def reset(self) -> None:
        self.shaper.reset(0.0)
        self.ctrl.reset()
        self.plant.reset()

    def run(self, refs: list[float], out: list[float] | None = None) -> None:
        self.reset()
        shaper_step, ctrl_step, plant = self.shaper.step, self.ctrl.step, self.plant
        plant_step = plant.step
        if out is None:
            for r in refs:
                plant_step(ctrl_step(shaper_step(r) - plant.base_m))
        else:
            for r in refs:
                out.append(plant_step(ctrl_step(shaper_step(r) - plant.base_m)))


class _Numpy:
    """The same tick written the obvious numpy way."""

    def __init__(self, taps) -> None:
        model = plant_discrete(FlexibleParams(), FS_HZ)
        self.A, self.B, self.C = model.A, model.B, model.C
        self.fir_rev = taps.to_fir()[::-1].copy()  # newest sample last
        self.b = np.array(SEED_PD.num)
        self.a = np.array(SEED_PD.den[1:])
        self.limit_v = 10.0

    def run(self, refs: list[float], out: list[float] | None = None) -> None:
        A, B, C, fir, b, a = self.A, self.B, self.C, self.fir_rev, self.b, self.a
        hist = np.zeros(fir.size)
        e_hist = np.zeros(b.size)
        u_hist = np.zeros(max(a.size, 1))
        x = np.zeros((A.shape[0], 1))
        for r in refs:
            hist[:-1] = hist[1:]
            hist[-1] = r
            ref = np.dot(fir, hist)
            y = C @ x
            e_hist[1:] = e_hist[:-1]
            e_hist[0] = ref - y[0, 0]
            u = np.dot(b, e_hist) - np.dot(a, u_hist[: a.size])
            u = np.clip(u, -self.limit_v, self.limit_v)
            u_hist[1:] = u_hist[:-1]
            u_hist[0] = u
            x = A @ x + B * u
            if out is not None:
                out.append(float((C @ x)[0, 0]))


def _component_times(ours: _Ours, refs: list[float]) -> dict[str, float]:
    """µs per call of each stepper alone (median), and of the bare loop."""
    shaper, ctrl, plant = ours.shaper, ours.ctrl, ours.plant
    ramp = Ramp(0.0, 1.0, 1.0)
    times = [k / FS_HZ for k in range(len(refs))]

    def loop():
        for _ in refs:
            pass

    def shaper_only():
        s = shaper.step
        for r in refs:
            s(r)

    def ctrl_only():
        c = ctrl.step
        for r in refs:
            c(r * 1e-3)

    def plant_only():
        p = plant.step
        for r in refs:
            p(r)

    def profile_only():
        pos = ramp.position_at
        for t in times:
            pos(t)

    out = {}
    for name, fn in (
        ("loop_overhead", loop),
        ("shaper", shaper_only),
        ("controller", ctrl_only),
        ("plant", plant_only),
        ("profile_position_at", profile_only),
    ):
        ours.reset()
        out[name] = summarize(time_repeats(fn, REPEATS, len(refs)))["median"] * 1e6
    return out


def run() -> dict:
    """Time both implementations on the same ticks; return µs per tick and the ratio."""
    refs = _reference()
    taps = _taps()
    ours, base = _Ours(taps), _Numpy(taps)
    got: list[float] = []
    want: list[float] = []
    ours.run(refs[:3000], got)
    base.run(refs[:3000], want)
    diff = max(abs(g - w) for g, w in zip(got, want, strict=True))
    if not diff < 1e-9:
        raise AssertionError(f"implementations disagree by {diff} m")
    timed = time_interleaved(
        {"ours": lambda: ours.run(refs), "numpy": lambda: base.run(refs)}, REPEATS, len(refs)
    )
    ours_us = [t * 1e6 for t in timed["ours"]]
    base_us = [t * 1e6 for t in timed["numpy"]]
    ours_s, base_s = summarize(ours_us), summarize(base_us)
    speedup = ratio(base_s["median"], ours_s["median"])
    components = _component_times(ours, refs)
    result = {
        "ticks_per_repeat": len(refs),
        "repeats": REPEATS,
        "shaper_taps": taps.n_taps,
        "shaper_length": taps.length,
        "ours_us_per_tick": ours_s,
        "numpy_us_per_tick": base_s,
        "ratio_numpy_over_ours": speedup,
        "components_us_per_call": components,
        "max_abs_diff_base_m": diff,
        "target_us_per_tick": TARGET_US,
        "meets_target": ours_s["median"] <= TARGET_US,
        "faster_than_numpy": speedup > 1.0,
    }
    comp = ", ".join(f"{k} {v:.2f}" for k, v in components.items())
    result["summary"] = (
        f"tick (shaper {taps.n_taps} taps + PD + 4-state plant): ours "
        f"{ours_s['median']:.2f} µs (p90 {ours_s['p90']:.2f}), numpy "
        f"{base_s['median']:.2f} µs (p90 {base_s['p90']:.2f}), ratio {speedup:.1f}x; "
        f"target <= {TARGET_US:g} µs: {'met' if result['meets_target'] else 'MISSED'}\n"
        f"components µs/call: {comp}\n"
        f"agreement with numpy: {diff:.2g} m"
    )
    if not math.isfinite(speedup):
        raise AssertionError("timing failed")
    return result
