"""The model-based shaper choice (pipelines.shaper_choice, pipelines.shaper_prediction).

Reference for the predictions: an independent direct simulation of the same shaped
move, :func:`pipelines.prediction.simulate_run` (the plant and controller stepped
sample by sample in the target loop's order, the appendix's ``lsim``, with the
controller's clamp; its agreement with the target's linear simulated stage is tested
in tests/pipelines/test_prediction.py) fed by :class:`common.shapers.ShaperStepper`
(the target's delay line), and the appendix's residual ``max(yt(kc:end) - 1)``
computed here with numpy. Tolerances:

- ``simulate_linear`` against it unclamped: both exact linear recursions of the same
  model, so they agree to rounding: 1e-9 of the unshaped residual.
- the default gray-box loop (clamped, no friction terms) against it clamped: its
  base is the same exact ZOH recursion; its tip is the base through the tip's
  dynamics with a first-order hold, whose interpolation error is at most
  max|ÿ_b| T²/8, and the tip filter's peak gain is ∫|h(t)| dt: the bound is
  their product (max|ÿ_b| T² from the reference's second differences).

Stages: the seed's Table 2 with its PD (eq. 2), and stages drawn (seeded) from
issue 15's ranges (tip 0.8-2.4 kg, tip mode with the base held 1.6-4.2 Hz, ζ
0.004-0.04, m_b 9-18 kg, K_m 0.8-1.25 x the seed's K_m/m_b x m_b and enough to
follow 1 m/s, b_b 35-95 N·s/m; loads 1, 1.3, 1.7 x the tip), one of them with its
tip mode near the closed-loop rigid-body mode (~1.8 Hz with the seed's PD).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import impulse

from common.controllers import DiscreteTF
from common.errors import ValidationError
from common.lab_defaults import TABLE2_PARAMS, VERIFY_LOADS_KG
from common.models import FlexibleParams
from common.schemas import ShaperFile, load_document
from common.shapers import ShaperStepper
from pipelines.prediction import simulate_run
from pipelines.shaper_choice import choose_shaper, load_modes
from pipelines.shaper_prediction import move_reference, simulate_linear

ROOT = Path(__file__).resolve().parents[2]
SEED_PD = load_document((ROOT / "examples" / "seed-pd.yaml").read_text(), "controller")
#: Table 2 of the seed (eq. 3), without m_t (each load's is used).
TABLE2 = {k: v for k, v in TABLE2_PARAMS.items() if k != "m_t"}  # Table 2, tip per load
#: The seed's weighed tip and its two loads [kg] (appendix).
SEED_LOADS = VERIFY_LOADS_KG
#: The seed's Table 3: free-response modes unloaded and loaded.
SEED_MODES = ({"damped_freq_hz": 2.500, "zeta": 0.0178}, {"damped_freq_hz": 1.829, "zeta": 0.0582})
TARGET = 96.0
#: Headroom of a drawn stage's K_m over the force that holds 1 m/s against b_b at 10 V
#: (issue 15: K_m "at least enough to follow 1 m/s"; the rest of the 10 V is the
#: controller's to correct with).
FOLLOW_MARGIN = 1.2


def draw_stage(rng: np.random.Generator, f_held_hz: float | None = None):
    """A plausible stage from issue 15's ranges: (params, loads [kg], base-held modes)."""
    tip = rng.uniform(0.8, 2.4)
    f_hz = rng.uniform(1.6, 4.2) if f_held_hz is None else f_held_hz
    zeta = rng.uniform(0.004, 0.04)
    m_b = rng.uniform(9.0, 18.0)
    b_b = rng.uniform(35.0, 95.0)
    # "and at least enough to follow 1 m/s": b_b x 1 m/s within 10 V / FOLLOW_MARGIN
    k_m = max(rng.uniform(0.8, 1.25) * 13.0 / 12.8 * m_b, FOLLOW_MARGIN * b_b * 1.0 / 10.0)
    k_t = tip * (2 * math.pi * f_hz) ** 2
    params = {
        "m_b": m_b,
        "b_b": b_b,
        "b_t": 2 * zeta * math.sqrt(k_t * tip),
        "k_t": k_t,
        "k_m": k_m,
    }
    loads = (tip, 1.3 * tip, 1.7 * tip)
    held = []
    for m in (loads[0], loads[-1]):  # the free responses: first and last load
        wn = math.sqrt(k_t / m)
        z = params["b_t"] / (2 * math.sqrt(k_t * m))
        held.append({"damped_freq_hz": wn * math.sqrt(1 - z * z) / (2 * math.pi), "zeta": z})
    return params, loads, held


def direct_simulation(params, loads, shaper: ShaperFile | None, limit_v: float = math.inf):
    """The reference: per load, (residual [m], max |Δ²y_b| [m], ∫|h_tip| [-]), the
    residual from target-order stepping and the numpy metric."""
    tf = DiscreteTF.from_file(SEED_PD)
    rate, dwell_s = tf.sample_rate_hz, 3.0
    raw = move_reference(1.0, 1.0, "ramp").sample(rate)
    stepper = None if shaper is None else ShaperStepper.from_file(shaper, rate)
    tail = dwell_s + (0.0 if stepper is None else stepper.length / rate)
    raw = np.concatenate((raw, np.full(math.ceil(tail * rate), raw[-1])))
    ref = raw if stepper is None else np.array([stepper.step(float(x)) for x in raw])
    arrived = int(np.nonzero(np.abs(ref - raw[-1]) > 1e-9)[0][-1]) + 1
    out = []
    for m in loads:
        p = FlexibleParams(m_t=m, **params)
        sim = simulate_run(p, tf, ref, output_limit_v=limit_v)
        residual = max(0.0, float(np.max(sim["tip_m"][arrived:] - raw[-1])))
        t = np.arange(0.0, 60.0, 1e-3)
        _, h = impulse(([p.b_t, p.k_t], [p.m_t, p.b_t, p.k_t]), T=t)
        gain = float(np.sum(np.abs(h)) * 1e-3)
        out.append((residual, float(np.max(np.abs(np.diff(sim["base_true_m"], 2)))), gain))
    return out


def direct_residual_m(params, loads, shaper: ShaperFile | None):
    return [r for r, _, _ in direct_simulation(params, loads, shaper)]


def check_choice(choice, loads, metric="seed"):
    """Meets the target on the model and with its frequencies 2 % off; no shorter one does."""
    assert choice.meets_target
    assert choice.chosen.worst(metric) >= TARGET
    assert choice.chosen.robust_worst_pct >= TARGET
    assert len(choice.chosen.reduction_pct) == len(loads)
    shorter = [c for c in choice.candidates if c.duration_s < choice.chosen.duration_s - 1e-3]
    for c in shorter:
        assert c.worst(metric) < TARGET or c.robust_worst_pct < TARGET, c.name
    assert choice.shaper_file.modes == choice.chosen.shaper.modes


@pytest.fixture(scope="module")
def seed_choice():
    return choose_shaper(TABLE2, SEED_PD, SEED_LOADS, measured_modes=SEED_MODES)


def test_seed_stage_choice_removes_96_pct_at_every_load(seed_choice):
    check_choice(seed_choice, SEED_LOADS)
    assert all(r >= TARGET for r in seed_choice.chosen.reduction_pct)
    names = [c.name for c in seed_choice.candidates]
    assert "seed zv(unloaded) x zvd(loaded)" in names
    seed = next(c for c in seed_choice.candidates if c.name == "seed zv(unloaded) x zvd(loaded)")
    # the seed's 747 ms ZV (2.500 Hz) x ZVD (1.829 Hz), Table 3 and section 4 of the seed
    assert seed.duration_s == pytest.approx(0.747, abs=1e-3)
    assert seed_choice.chosen.duration_s <= seed.duration_s


def test_seed_stage_modes_are_the_appendix_closed_loop():
    # closed_loop_modes' docstring: Table 2 with eq. (2): 1.72 Hz ζ 0.205 and 2.60 Hz ζ 0.124
    lm = load_modes(TABLE2, DiscreteTF.from_file(SEED_PD), 1.5)
    assert lm.tip.freq_hz == pytest.approx(2.60, abs=0.01)
    assert lm.tip.zeta == pytest.approx(0.124, abs=0.002)
    (rigid,) = lm.rigid
    assert rigid.freq_hz == pytest.approx(1.72, abs=0.01)
    assert rigid.zeta == pytest.approx(0.205, abs=0.003)


def test_prediction_agrees_with_a_direct_simulation(seed_choice):
    # the default: the clamped loop (the controller file's 10 V)
    for shaper, predicted in (
        (None, seed_choice.unshaped_residual_m),
        (seed_choice.shaper_file, seed_choice.chosen.residual_m),
    ):
        ref = direct_simulation(TABLE2, SEED_LOADS, shaper, limit_v=SEED_PD.output_limit_v)
        for got, (want, d2_max_m, gain) in zip(predicted, ref, strict=True):
            assert abs(got - want) <= d2_max_m / 8 * gain, (got, want)
    # unclamped linear: exact to rounding
    choice = choose_shaper(TABLE2, SEED_PD, SEED_LOADS, simulate=simulate_linear)
    unshaped = direct_residual_m(TABLE2, SEED_LOADS, None)
    shaped = direct_residual_m(TABLE2, SEED_LOADS, choice.shaper_file)
    tol = 1e-9 * max(unshaped)
    np.testing.assert_allclose(choice.unshaped_residual_m, unshaped, rtol=0, atol=tol)
    np.testing.assert_allclose(choice.chosen.residual_m, shaped, rtol=0, atol=tol)
    assert all(r >= TARGET for r in choice.chosen.reduction_pct)


def test_as_dict_is_json_with_per_load_predictions(seed_choice):
    d = json.loads(json.dumps(seed_choice.as_dict()))
    assert d["chosen"] == seed_choice.chosen.name
    assert d["meets_target"] is True
    assert [x["tip_mass_kg"] for x in d["loads"]] == list(SEED_LOADS)
    for cand in d["candidates"]:
        assert [p["tip_mass_kg"] for p in cand["predicted"]] == list(SEED_LOADS)
    ShaperFile.model_validate(d["shaper"])


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_family_stage_choice_meets_the_target_and_is_the_shortest(seed):
    params, loads, held = draw_stage(np.random.default_rng(seed))
    choice = choose_shaper(params, SEED_PD, loads, measured_modes=held)
    check_choice(choice, loads)


def test_tip_mode_near_the_rigid_body_mode():
    # base-held tip mode 1.8 Hz at the seed's Table 2 masses: the closed loop's rigid-body
    # mode with the seed's PD is 1.6-2.0 Hz, so the two modes mix and swap across loads
    params, loads, held = draw_stage(np.random.default_rng(21), f_held_hz=1.8)
    choice = choose_shaper(params, SEED_PD, loads, measured_modes=held)
    check_choice(choice, loads)
    freqs = [m.freq_hz for lm in choice.modes for m in (lm.tip, *lm.rigid)]
    assert max(freqs) / min(freqs) < 1.8  # the case the issue describes: modes close
    # the two next-shorter candidates the model rules out, checked independently (the
    # clamped direct simulation; its residuals agree to micrometres, see above, so the
    # reductions to well under 0.1 point)
    limit = SEED_PD.output_limit_v
    shorter = [
        c
        for c in choice.candidates
        if c.duration_s < choice.chosen.duration_s - 1e-3 and c.worst_reduction_pct < TARGET
    ]
    assert shorter
    unshaped = [r for r, _, _ in direct_simulation(params, loads, None, limit)]
    for cand in shorter[-2:]:
        shaped = [r for r, _, _ in direct_simulation(params, loads, cand.shaper, limit)]
        worst = min(100 * (1 - s / u) for s, u in zip(shaped, unshaped, strict=True))
        assert worst == pytest.approx(cand.worst_reduction_pct, abs=0.1)
        assert worst < TARGET


def test_without_measured_modes_the_candidates_are_the_model_s():
    choice = choose_shaper(TABLE2, SEED_PD, SEED_LOADS[:1])
    assert {c.source for c in choice.candidates} == {"model"}
    check_choice(choice, SEED_LOADS[:1])


def test_other_profiles():
    choice = choose_shaper(TABLE2, SEED_PD, SEED_LOADS, profile="scurve", velocity_m_s=0.8)
    assert choice.move["profile"] == "scurve"
    check_choice(choice, SEED_LOADS)


def test_refusals():
    fast = SEED_PD.model_copy(update={"sample_rate_hz": 2000.0})
    with pytest.raises(ValidationError) as err:
        choose_shaper(TABLE2, fast, SEED_LOADS)
    assert err.value.field == "sample_rate_hz"
    with pytest.raises(ValidationError) as err:
        choose_shaper(TABLE2, SEED_PD, [])
    assert err.value.field == "loads_kg"
    with pytest.raises(ValidationError) as err:
        choose_shaper({**TABLE2, "k_x": 1.0}, SEED_PD, SEED_LOADS)
    assert err.value.field == "params"
    with pytest.raises(ValidationError) as err:
        choose_shaper(TABLE2, SEED_PD, SEED_LOADS, target_reduction_pct=100.0)
    assert err.value.field == "target_reduction_pct"
    with pytest.raises(ValidationError) as err:
        choose_shaper(TABLE2, SEED_PD, SEED_LOADS, model_tol=-0.1)
    assert err.value.field == "model_tol"


def _sim_stage_truth() -> dict[str, float]:
    """The default simulated stage's truth (examples/sim-stage.yaml's ``sim:``)."""
    plant = load_document((ROOT / "examples" / "sim-stage.yaml").read_text(), "plant")
    sim = plant.sim
    truth = {**{k: plant.params[k] for k in TABLE2}, **sim.true_params}
    truth.update(
        coulomb_n=sim.friction.coulomb_n,
        stiction_n=sim.friction.stiction_n,
        stribeck_velocity_m_s=sim.friction.stribeck_velocity_m_s,
        viscous_quadratic_n_s2_m2=sim.friction.viscous_quadratic_n_s2_m2,
        no_load_speed_m_s=sim.amplifier.no_load_speed_m_s,
    )
    return truth


@pytest.mark.parametrize("metric", ["seed", "both"])
def test_gray_box_stage_with_friction_and_back_emf(metric):
    truth = _sim_stage_truth()
    choice = choose_shaper(truth, SEED_PD, SEED_LOADS, measured_modes=SEED_MODES, metric=metric)
    assert any("with coulomb_n" in n for n in choice.notes)
    check_choice(choice, SEED_LOADS, metric)
    # the friction changes the prediction: not the frictionless loop's numbers
    plain = choose_shaper({k: truth[k] for k in TABLE2}, SEED_PD, SEED_LOADS)
    change = np.array(plain.unshaped_residual_m) / np.array(choice.unshaped_residual_m) - 1
    assert np.max(np.abs(change)) > 0.1


def test_unknown_metric_is_refused():
    with pytest.raises(ValidationError) as err:
        choose_shaper(TABLE2, SEED_PD, SEED_LOADS, metric="rms")
    assert err.value.field == "metric"
