"""Which decay regime of a free response a shaper is designed for (``host.tune``,
``pipelines.free_response.design_regime``, ``lsctl analyze design-shaper``).

References: the seed's "Closed-Loop Natural Frequency and Damping Ratio" (free
response to an initial tip displacement with the PD running; Figure 8: a faster
decay while the base still moves, then only the spring's damping after about
three cycles), its Table 3 (unloaded 2.500 Hz / 0.0178, fully loaded 1.829 Hz /
0.0582) and its result: "the shaper removed at least 94% of vibration for all
loading conditions". The plant is the simulated stage in-process (``SimPlant``),
the analysis the pipeline's; the ZV and ZVD amplitudes are the closed forms
(Singhose), independent of common.shapers.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from common.errors import ValidationError
from common.lab_defaults import OUTPUT_LIMIT_V, SEED_LOADS_KG, SEED_PD_NUM, seed_controller_doc
from host.cli.main import app
from host.tune import TuneConfig
from pipelines.free_response import analyze_free_response, design_regime, modes_from_run
from target.sim_plant import SimPlant

UNLOADED_KG = SEED_LOADS_KG["unloaded"]
LOADED_KG = SEED_LOADS_KG["fully loaded"]


def _pd_run(plant: SimPlant, ref, n: int) -> dict[str, np.ndarray]:
    """The seed's C(z) = 2750 (z − 0.95)/z on the encoder, saturated at ±10 V."""
    out = {k: np.empty(n) for k in ("tip", "enc", "accel")}
    e_prev = 0.0
    for k in range(n):
        e = ref(k * plant.dt_s) - plant.base_m
        u = max(-OUTPUT_LIMIT_V, min(OUTPUT_LIMIT_V, SEED_PD_NUM[0] * e + SEED_PD_NUM[1] * e_prev))
        e_prev = e
        out["tip"][k] = plant.tip_m
        out["enc"][k] = plant.base_m
        out["accel"][k] = plant.accel_v
        plant.step(u)
    return out


def _free_response(tip_mass_kg: float, pluck_m: float) -> dict:
    plant = SimPlant()
    plant.set_tip_mass(tip_mass_kg)
    plant.displace_tip(pluck_m)
    r = _pd_run(plant, lambda t: 0.0, 8000)
    df = pd.DataFrame({"t_s": np.arange(8000) * 1e-3, "accel_v": r["accel"], "base_m": r["enc"]})
    return analyze_free_response(df)


def _zv(f_hz: float, zeta: float) -> list[tuple[float, float]]:
    k = math.exp(-zeta * math.pi / math.sqrt(1 - zeta * zeta))
    return [(0.0, 1 / (1 + k)), (0.5 / f_hz, k / (1 + k))]


def _zvd(f_hz: float, zeta: float) -> list[tuple[float, float]]:
    k = math.exp(-zeta * math.pi / math.sqrt(1 - zeta * zeta))
    d = (1 + k) ** 2
    return [(0.0, 1 / d), (0.5 / f_hz, 2 * k / d), (1 / f_hz, k * k / d)]


def _reduction(tip_mass_kg: float, zv: tuple[float, float], zvd: tuple[float, float]) -> float:
    """1 − shaped / unshaped residual vibration of the seed's 1 m in 1 s ramp (ground truth)."""
    imp = [(t1 + t2, a1 * a2) for t1, a1 in _zv(*zv) for t2, a2 in _zvd(*zvd)]

    def ramp(t_s: float) -> float:
        return min(max(t_s, 0.0), 1.0)

    vib = []
    for ref, t_end_s in (
        (lambda t: sum(a * ramp(t - ti) for ti, a in imp), 1.0 + imp[-1][0]),
        (ramp, 1.0),
    ):
        plant = SimPlant()
        plant.set_tip_mass(tip_mass_kg)
        r = _pd_run(plant, ref, 7000)
        vib.append(np.max(np.abs(r["tip"][round(t_end_s * 1000) :] - 1.0)))
    return 1.0 - vib[0] / vib[1]


@pytest.fixture(scope="module")
def plucked() -> dict[tuple[float, float], dict]:
    return {(m, p): _free_response(m, p) for m in (UNLOADED_KG, LOADED_KG) for p in (0.01, 0.05)}


def test_a_large_pluck_shows_the_seeds_two_regimes(plucked):
    # Figure 8: faster decay while the base moves, then the spring's own damping
    for mass in (UNLOADED_KG, LOADED_KG):
        result = plucked[(mass, 0.05)]
        first, primary = design_regime(result, "first"), design_regime(result, "primary")
        assert (first["name"], primary["name"]) == ("base_moving", "base_stopped")
        assert first["zeta"] > 2.5 * primary["zeta"]
    # Table 3: the unloaded spring-only regime is the lab's 0.0178; the loaded first
    # regime is of the order of the lab's loaded 0.0582
    assert design_regime(plucked[(UNLOADED_KG, 0.05)], "primary")["zeta"] == pytest.approx(
        0.0178, rel=0.15
    )
    loaded = design_regime(plucked[(LOADED_KG, 0.05)], "first")
    assert 0.03 < loaded["zeta"] < 0.12
    assert loaded["damped_freq_hz"] == pytest.approx(1.829, rel=0.05)


def test_a_small_pluck_has_one_regime_and_both_choices_agree(plucked):
    result = plucked[(LOADED_KG, 0.01)]
    assert [r["name"] for r in result["regimes"]] == ["single"]
    assert design_regime(result, "first") == design_regime(result, "primary")


def test_the_first_regime_design_removes_94_percent_at_every_seed_load(plucked):
    # the seed: at least 94% for all loading conditions; the default procedure
    # (5 cm plucks, first regime) meets it at the unloaded and fully loaded tip
    zv, zvd = (
        (r["damped_freq_hz"], r["zeta"])
        for r in (design_regime(plucked[(m, 0.05)], "first") for m in (UNLOADED_KG, LOADED_KG))
    )
    for mass in (UNLOADED_KG, LOADED_KG):
        assert _reduction(mass, zv, zvd) >= 0.94, mass


def test_design_regime_refuses_an_unknown_choice(plucked):
    with pytest.raises(ValidationError, match="regime 'last' is not one of first, primary"):
        design_regime(plucked[(LOADED_KG, 0.05)], "last")
    with pytest.raises(ValidationError, match="no decay regime"):
        design_regime({"regimes": []}, "first")


def test_modes_from_run_reads_the_chosen_regime():
    plant = SimPlant()
    plant.set_tip_mass(LOADED_KG)
    plant.displace_tip(0.05)
    r = _pd_run(plant, lambda t: 0.0, 8000)
    df = pd.DataFrame({"t_s": np.arange(8000) * 1e-3, "accel_v": r["accel"], "base_m": r["enc"]})
    result = analyze_free_response(df)
    for which in ("first", "primary"):
        (mode,) = modes_from_run(df, "pluck", regime=which)
        chosen = design_regime(result, which)
        assert mode.damped_freq_hz == pytest.approx(chosen["damped_freq_hz"], rel=1e-12)
        assert mode.zeta == pytest.approx(chosen["zeta"], rel=1e-12)
    with pytest.raises(ValidationError, match="regime 'last'"):  # not the chirp fallback
        modes_from_run(df, "pluck", regime="last")


@pytest.mark.parametrize(
    ("fields", "field"),
    [
        ({"method": "best"}, "method"),
        ({"mode_regime": "last"}, "mode_regime"),
        ({"pluck_m": 0.0}, "pluck_m"),
        ({"pluck_m": 0.5}, "pluck_m"),
        ({"pluck_m": math.nan}, "pluck_m"),
        ({"mode_loads_kg": ()}, "mode_loads_kg"),
        ({"verify_loads_kg": (1.481, -1.0)}, "verify_loads_kg"),
        ({"step_voltage_v": 0.0}, "step_voltage_v"),
    ],
)
def test_config_names_the_bad_field(tmp_path, fields, field):
    with pytest.raises(ValidationError) as err:
        TuneConfig(out_dir=tmp_path, **fields)
    assert err.value.field == field
    assert field in err.value.message


def test_cli_refuses_a_bad_option_before_reaching_a_host(tmp_path):
    # no host runs at this URL: a refused option must come first, exit 2 (usage)
    try:
        runner = CliRunner(mix_stderr=False)
    except TypeError:  # click >= 8.2 keeps stderr apart already
        runner = CliRunner()
    res = runner.invoke(
        app,
        ["tune", "--host", "http://127.0.0.1:9", "--out", str(tmp_path / "t"),
         "--pluck", "0.5"],
    )  # fmt: skip
    assert res.exit_code == 2, res.output
    assert "pluck_m 0.5 m is outside (0, 0.2] m" in res.stderr
    assert not (tmp_path / "t").exists()
    res = runner.invoke(
        app,
        ["tune", "--host", "http://127.0.0.1:9", "--out", str(tmp_path / "t"),
         "--mode-load", "1.481", "--mode-load", "0"],
    )  # fmt: skip
    assert res.exit_code == 2, res.output
    assert "mode_loads_kg [1.481, 0.0] must be one or more finite tip masses > 0 kg" in res.stderr


def test_a_clipped_free_response_is_refused_with_the_pluck_named():
    # a 10 V range (the plant file's default accelerometer): a reading at it is clipped
    from common.schemas import dump_yaml
    from host.tune import check_not_clipped
    from target.sim_plant import default_plant

    meta = {"plant": dump_yaml(default_plant())}
    t = np.arange(2000) * 1e-3
    fine = pd.DataFrame({"t_s": t, "accel_v": 9.9 * np.cos(2 * np.pi * 2.5 * t)})
    check_not_clipped(fine, meta, 1.481, 0.05)
    clipped = fine.assign(accel_v=np.clip(2 * fine["accel_v"], -10.0, 10.0))
    with pytest.raises(ValidationError) as err:
        check_not_clipped(clipped, meta, 1.481, 0.05)
    assert err.value.field == "pluck_m"
    assert "reached the accelerometer's ±10 V range" in err.value.message
    check_not_clipped(clipped, {}, 1.481, 0.05)  # no plant file: nothing to check against
    # a plant file without a sim section: the sim driver's defaults, else unknown
    bare = dump_yaml(default_plant().model_copy(update={"sim": None}))
    with pytest.raises(ValidationError):
        check_not_clipped(clipped, {"plant": bare, "driver": "sim"}, 1.481, 0.05)
    check_not_clipped(clipped, {"plant": bare, "driver": "zenoh-io"}, 1.481, 0.05)


# ----------------------------------------------------------------- the rigid-body mode


def _v_closed_form(impulses: list[tuple[float, float]], f_d_hz: float, zeta: float) -> float:
    """Residual vibration of an impulse train on a mode (Singhose's V, normalised)."""
    wn = 2 * math.pi * f_d_hz / math.sqrt(1 - zeta * zeta)
    wd = 2 * math.pi * f_d_hz
    t_end = max(t for t, _ in impulses)
    c = sum(a * math.exp(-zeta * wn * (t_end - t)) * math.cos(wd * t) for t, a in impulses)
    s = sum(a * math.exp(-zeta * wn * (t_end - t)) * math.sin(wd * t) for t, a in impulses)
    return math.hypot(c, s)


def test_rigid_modes_of_the_step_model_with_the_seed_pd():
    # independent reference: eq. (1) ZOH-discretised by scipy at 1 kHz, closed with
    # eq. (2) C(z) = 2750 (z - 0.95)/z, the closed loop's poles mapped s = ln(z)/T
    import scipy.signal as sig

    from host.tune import rigid_modes

    m, b, k_m = 14.28, 73.84, 11.14
    numd, dend, _ = sig.cont2discrete(([k_m], [m, b, 0.0]), 1e-3, method="zoh")
    numd = np.trim_zeros(numd.ravel(), "f")
    open_num = np.polymul([2750.0, -2612.5], numd)
    open_den = np.polymul([1.0, 0.0], dend)
    char = np.polyadd(open_den, open_num)
    s = np.log(np.roots(char).astype(complex)) / 1e-3
    osc = [p for p in s if p.imag > 1e-6]
    assert len(osc) == 1
    (mode,) = rigid_modes({"m": m, "b": b, "k_m": k_m}, seed_controller_doc())
    assert mode["damped_freq_hz"] == pytest.approx(osc[0].imag / (2 * math.pi), rel=1e-6)
    assert mode["zeta"] == pytest.approx(-osc[0].real / abs(osc[0]), rel=1e-6)


@pytest.mark.parametrize(
    ("tip_modes", "added"),
    [
        # the seed's stage as the demo measures it: the loaded tip's ZVD covers the
        # rigid-body mode 16 % below it
        (((2.558, 0.0614), (1.839, 0.0799)), False),
        # a tip twice as stiff: its modes are far above the rigid-body one
        (((3.834, 0.0497), (2.946, 0.0801)), True),
    ],
)
def test_a_rigid_body_mode_the_shaper_leaves_gets_its_own_zv(tip_modes, added):
    from common.schemas import ModeSpec, ShaperFile
    from host.tune import cover_rigid_modes

    rigid = {"freq_hz": 1.548 / math.sqrt(1 - 0.346**2), "damped_freq_hz": 1.548, "zeta": 0.346}
    (f1, z1), (f2, z2) = tip_modes
    shaper = ShaperFile(
        name="t",
        modes=[
            ModeSpec(method="zv", damped_freq_hz=f1, zeta=z1),
            ModeSpec(method="zvd", damped_freq_hz=f2, zeta=z2),
        ],
    )
    tip_train = [(t1 + t2, a1 * a2) for t1, a1 in _zv(f1, z1) for t2, a2 in _zvd(f2, z2)]
    v = _v_closed_form(tip_train, rigid["damped_freq_hz"], rigid["zeta"])
    assert (v > 0.05) is added  # the closed form agrees with the case's premise
    out, why = cover_rigid_modes(shaper, [rigid], 0.05)
    if not added:
        assert out is shaper and "covered" in why
        return
    assert [m.method for m in out.modes] == ["zv", "zvd", "zv"]
    assert out.modes[2].damped_freq_hz == 1.548 and out.modes[2].zeta == 0.346
    assert f"where the rest left {100 * v:.0f} %" in why
    full = [(t + t3, a * a3) for t, a in tip_train for t3, a3 in _zv(1.548, 0.346)]
    assert _v_closed_form(full, 1.548, 0.346) < 1e-9  # a ZV cancels its own mode exactly


def test_the_table_points_at_what_was_written(tmp_path, capsys):
    # lsctl tune writes tune.json (no index.html, no elapsed time); the demo both
    from host.cli.demo_cmd import _print_table

    table = {
        "loads": [{"tip_mass_kg": 1.481, "unshaped_vibration_m": 0.1,
                   "shaped_vibration_m": 0.003, "reduction_pct": 97.0}],
        "shaper": {"name": "tuned", "impulses": [{}] * 6, "duration_s": 0.739},
        "modes_source": "measured by free response",
        "report_dir": str(tmp_path),
    }  # fmt: skip
    _print_table(table)
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last == f"results: {tmp_path / 'tune.json'}"
    (tmp_path / "index.html").write_text("<html></html>")
    _print_table({**table, "elapsed_s": 6.1})
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last == f"report: {tmp_path / 'index.html'}  (6.1 s)"


def test_a_friction_term_at_zero_does_not_make_the_fit_unusable():
    # family stage 7 has Coulomb 0.03 N in truth: the fit puts Coulomb and stiction at
    # their lower bound 0, the term absent, not a fit that failed (host.tune_steps)
    from host.tune_steps import _blocking_bounds

    bounds = {"coulomb_n": [0.0, 100.0], "stiction_n": [0.0, 100.0], "b_b": [0.0, 2000.0],
              "k_t": [7.2, 72000.0]}  # fmt: skip
    hits = {"coulomb_n": "lower", "stiction_n": "lower"}
    assert _blocking_bounds({"bounds_hit": hits, "bounds": bounds}) == []
    # any other parameter at a bound, or a friction term at a bound above 0, still counts
    hits = {**hits, "k_t": "upper", "b_b": "lower"}
    assert _blocking_bounds({"bounds_hit": hits, "bounds": bounds}) == ["k_t", "b_b"]
    raised = {**bounds, "coulomb_n": [1.0, 100.0]}
    assert _blocking_bounds({"bounds_hit": {"coulomb_n": "lower"}, "bounds": raised}) == [
        "coulomb_n"
    ]
    # a result without the map: every listed bound counts
    assert _blocking_bounds({"at_bounds": ["m_b at its upper bound 406"]}) == [
        "m_b at its upper bound 406"
    ]
