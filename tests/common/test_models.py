"""Plant models, closed loop, modes and stability (common.models).

References: the seed's eq. (1), eq. (3), Tables 1–2, eq. (2) and its MATLAB appendix
(``linear_track``, ``feedback(Cz*Gz,1,1,1)``, ``eig(d2c(SYScl))``), recomputed
independently in each test with python-control or scipy.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import control
import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.signal import dlsim, lfilter, ss2tf

from common.controllers import ControllerStepper, DiscreteTF, pd_z, pid
from common.errors import UnstableError, ValidationError
from common.lab_defaults import seed_pd_tf
from common.models import (
    FlexibleParams,
    MassDamperParams,
    PlantStepper,
    StateSpaceModel,
    check_stability,
    closed_loop,
    closed_loop_modes,
    continuous_ss,
    discretize,
    from_control,
    modes,
    modes_from_poles,
    params_from_plant,
    plant_discrete,
    simulate_closed_loop,
    to_control_ss,
    to_control_tf,
)
from common.schemas import ControllerFile, PlantFile, load_document

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
T_S = 0.001
SEED_PD = seed_pd_tf()  # eq. (2)


def _load(name: str):
    return load_document((EXAMPLES / name).read_text())


def _linear_track(mb, mt, bb, bt, kt, km):
    """The appendix's ``linear_track`` (continuous part), written out independently."""
    A = [
        [0, 1, 0, 0],
        [-kt / mb, -(bt + bb) / mb, kt / mb, bt / mb],
        [0, 0, 0, 1],
        [kt / mt, bt / mt, -kt / mt, -bt / mt],
    ]
    B = [[0], [km / mb], [0], [0]]
    C = [[1, 0, 0, 0], [0, 0, 1, 0]]
    return control.ss(A, B, C, [[0], [0]])


def _control_closed_loop(mt: float = 1.5):
    """feedback(Cz*Gz,1,1,1) through python-control: feed output 1 (y_b) back to the input."""
    gz = control.c2d(_linear_track(12.8, mt, 45, 3.2, 333, 13), T_S, method="zoh")
    cz = control.tf([2750, -2612.5], [1, 0], T_S)
    return control.feedback(control.series(cz, gz), np.array([[1.0, 0.0]]))


def _modes_by_control(sys) -> list[tuple[float, float, float]]:
    s = np.log(control.poles(sys).astype(complex)) / T_S
    osc = sorted(
        (abs(x) / (2 * np.pi), x.imag / (2 * np.pi), -x.real / abs(x)) for x in s if x.imag > 1e-6
    )
    return osc


# --------------------------------------------------------------------------- parameters


def test_defaults_are_tables_1_and_2():
    # Table 2 (flexible) and Table 1 (mass-damper) of the seed
    assert FlexibleParams().as_dict() == {
        "m_b": 12.8, "m_t": 1.5, "b_b": 45.0, "b_t": 3.2, "k_t": 333.0, "k_m": 13.0,
    }  # fmt: skip
    assert MassDamperParams().as_dict() == {"m": 13.0, "b": 61.0, "k_m": 31.0}


def test_params_from_example_plant_files():
    assert params_from_plant(_load("table2.yaml")) == FlexibleParams()
    assert params_from_plant(_load("table1-mass-damper.yaml")) == MassDamperParams()


def test_bad_params_are_refused_with_the_field():
    with pytest.raises(ValidationError, match="m_t") as info:
        FlexibleParams(m_t=0.0)
    assert info.value.field == "m_t"
    with pytest.raises(ValidationError, match="b"):
        MassDamperParams(b=-1.0)


# --------------------------------------------------------------------------- state space


def test_continuous_flexible_model_matches_eq3():
    ours = continuous_ss(FlexibleParams())
    ref = _linear_track(12.8, 1.5, 45, 3.2, 333, 13)
    assert_allclose(ours.A, ref.A, rtol=1e-15)
    assert_allclose(ours.B, ref.B, rtol=1e-15)
    assert_allclose(ours.C, ref.C)
    assert ours.outputs == ("base_m", "tip_m")
    assert ours.states == ("base_m", "base_m_s", "tip_m", "tip_m_s")


def test_mass_damper_transfer_function_is_eq1():
    # eq. (1): K_m / (M s^2 + b s) with Table 1, via python-control's ss2tf
    tf = control.ss2tf(to_control_ss(continuous_ss(MassDamperParams())))
    num = np.trim_zeros(np.ravel(tf.num[0][0]), "f")
    den = np.ravel(tf.den[0][0])
    assert_allclose(num / den[0], [31 / 13], rtol=1e-12)
    assert_allclose(den / den[0], [1, 61 / 13, 0], atol=1e-12)


@pytest.mark.parametrize("rate_hz", [100.0, 1000.0, 5000.0])
def test_zoh_discretisation_matches_control_c2d(rate_hz):
    ours = plant_discrete(FlexibleParams(), rate_hz)
    ref = control.c2d(_linear_track(12.8, 1.5, 45, 3.2, 333, 13), 1 / rate_hz, method="zoh")
    assert ours.dt_s == pytest.approx(1 / rate_hz)
    assert_allclose(ours.A, ref.A, rtol=1e-10, atol=1e-13)
    assert_allclose(ours.B, ref.B, rtol=1e-10, atol=1e-16)


def test_discretize_refuses_bad_period_and_discrete_input():
    with pytest.raises(ValidationError, match="dt_s"):
        discretize(continuous_ss(FlexibleParams()), 0.0)
    with pytest.raises(ValidationError, match="already discrete"):
        discretize(plant_discrete(FlexibleParams(), 1000), 0.001)


# --------------------------------------------------------------------------- closed loop and modes


def test_seed_closed_loop_is_fifth_order_with_two_modes_as_python_control():
    # Seed: "the closed loop system was 5th order with two oscillatory modes ... and added
    # another pole near the origin". Reference: python-control c2d/series/feedback, ln(z)/T.
    cl = closed_loop(plant_discrete(FlexibleParams(), 1000), SEED_PD)
    assert cl.order == 5
    assert cl.outputs == ("base_m", "tip_m", "u_v")
    analysis = modes(cl)
    ref = _modes_by_control(_control_closed_loop())
    assert len(analysis.modes) == len(ref) == 2
    for mode, (fn, fd, zeta) in zip(analysis.modes, ref, strict=True):
        assert mode.freq_hz == pytest.approx(fn, rel=1e-9)
        assert mode.damped_freq_hz == pytest.approx(fd, rel=1e-9)
        assert mode.zeta == pytest.approx(zeta, rel=1e-8)
    # ascending, and the values themselves (recorded from the python-control computation
    # to 6 digits: half a unit of the last digit is 2.9e-6 and 4.0e-6 relative, so rel=1e-5)
    assert analysis.modes[0].freq_hz < analysis.modes[1].freq_hz
    assert analysis.modes[0].freq_hz == pytest.approx(1.71893, rel=1e-5)
    assert analysis.modes[1].zeta == pytest.approx(0.124404, rel=1e-5)
    # the fifth pole: real, near the origin of the z-plane
    assert len(analysis.real_poles_s) == 1
    near_origin = [p for p in analysis.poles if abs(p) < 0.01]
    assert len(near_origin) == 1
    assert closed_loop_modes(_load("table2.yaml"), _load("seed-pd.yaml")) == analysis


def test_closed_loop_poles_equal_python_control_poles():
    ours = np.sort_complex(closed_loop(plant_discrete(FlexibleParams(), 1000), SEED_PD).poles())
    ref = np.sort_complex(control.poles(_control_closed_loop()).astype(complex))
    assert_allclose(ours, ref, rtol=1e-10, atol=1e-12)


def test_second_order_controller_closed_loop_matches_python_control():
    # a PID (2 controller states): closed loop of order 6, poles per python-control
    tf = pid(150.0, 30.0, 2.5, 1000.0, tau_d_s=0.002)
    cl = closed_loop(plant_discrete(FlexibleParams(), 1000), tf)
    assert cl.order == 6
    gz = control.c2d(_linear_track(12.8, 1.5, 45, 3.2, 333, 13), T_S)
    cz = control.tf(list(tf.num), list(tf.den), T_S)
    ref = control.feedback(control.series(cz, gz), np.array([[1.0, 0.0]]))
    assert_allclose(
        np.sort_complex(cl.poles()),
        np.sort_complex(control.poles(ref).astype(complex)),
        rtol=1e-9,
        atol=1e-12,
    )


def test_open_loop_mode_is_the_appendix_constraint():
    # Appendix nonlcon: ceq = fd - 2.5 on eig(d2c(Gz)): the identified open-loop model's
    # damped frequency is 2.5 Hz; Table 2's rounded values give it within 1%.
    open_c = modes(continuous_ss(FlexibleParams()))
    open_d = modes(plant_discrete(FlexibleParams(), 1000))
    assert len(open_c.modes) == 1
    assert open_c.modes[0].damped_freq_hz == pytest.approx(2.5, rel=0.01)
    # d2c inverts c2d exactly: the discrete model has the same mode
    assert open_d.modes[0].freq_hz == pytest.approx(open_c.modes[0].freq_hz, rel=1e-9)
    assert open_d.modes[0].zeta == pytest.approx(open_c.modes[0].zeta, rel=1e-7)
    # rigid-body integrator (s = 0) and the real pole, from numpy's eigenvalues
    eig = np.linalg.eigvals(_linear_track(12.8, 1.5, 45, 3.2, 333, 13).A)
    real_ref = sorted(e.real for e in eig if abs(e.imag) < 1e-9)
    assert_allclose(open_c.real_poles_s, real_ref, atol=1e-12)


def test_modes_from_poles_definitions():
    # s = -ζ ω_n ± j ω_n sqrt(1-ζ²), constructed here for f_n 3 Hz, ζ 0.1 (textbook definition)
    wn, zeta = 2 * np.pi * 3.0, 0.1
    s = complex(-zeta * wn, wn * math.sqrt(1 - zeta**2))
    z = np.exp(np.array([s, s.conjugate(), -5.0, 0.0]) * T_S)
    z[2] = -0.5  # a negative real z-pole: listed among the real poles as ln|z|/T
    z[3] = 0.0  # a pole at the origin: -inf
    analysis = modes_from_poles(z, T_S)
    (mode,) = analysis.modes
    assert mode.freq_hz == pytest.approx(3.0, rel=1e-12)
    assert mode.zeta == pytest.approx(0.1, rel=1e-10)
    assert mode.damped_freq_hz == pytest.approx(3.0 * math.sqrt(1 - 0.01), rel=1e-12)
    assert analysis.real_poles_s[0] == -math.inf
    assert analysis.real_poles_s[1] == pytest.approx(math.log(0.5) / T_S)
    assert analysis.as_dict() == {"modes": [mode.as_dict()]}


def test_closed_loop_refuses_a_controller_at_another_rate():
    with pytest.raises(ValidationError, match="sample_rate_hz 500"):
        closed_loop(plant_discrete(FlexibleParams(), 1000), DiscreteTF((1.0,), (1.0,), 500.0))


def test_mass_damper_closed_loop_matches_python_control():
    # Table 1 model with the seed's PD, the design model of the seed's root locus (Fig. 5)
    cl = closed_loop(plant_discrete(MassDamperParams(), 1000), SEED_PD)
    g = control.c2d(control.tf([31], [13, 61, 0]), T_S, method="zoh")
    ref = control.feedback(control.tf([2750, -2612.5], [1, 0], T_S) * g, 1)
    assert_allclose(
        np.sort_complex(cl.poles()), np.sort_complex(control.poles(ref).astype(complex)),
        rtol=1e-9, atol=1e-12,
    )  # fmt: skip


# --------------------------------------------------------------------------- simulation


def _seed_ramp(n: int = 3501) -> np.ndarray:
    """0 → 1 m in 1 s then hold, 3.5 s at 1 kHz (the appendix's Tf = 3.5, Ts = 0.001)."""
    return np.clip(np.arange(n) * T_S, 0.0, 1.0)


def _tf_route_tol_m(cl, output: int, peak_m: float) -> float:
    """Forward-error bound [m] of ``simulate_closed_loop``'s output ``output`` vs a state-space run.

    ``simulate_closed_loop`` runs each output as ``lfilter(num, den)`` of the closed
    loop. Its poles lie within 0.003 of z = 1 (1.7 and 2.6 Hz at 1 kHz), so
    den(1) = Σ a_k ≈ 3e-8 while Σ |a_k| ≈ 16: a relative eps in the coefficients (the
    eigenvalues behind ``np.poly``, each recursion sum) moves the low-frequency gain
    num(1)/den(1), which carries the ramp-and-hold, by eps·κ relatively, with
    κ = Σ|a_k|/|Σ a_k| + Σ|b_k|/|Σ b_k| ≈ 5e8 its condition number in the
    coefficients. An n-term sum has error γ_n ≈ n·eps (Higham, *Accuracy and
    Stability of Numerical Algorithms*, §3.1), n = the order (5). The state-space
    references (dlsim, python-control, the steppers) agree with each other to 1e-14 m.
    Measured on one Xeon: 1.6e-8 m (OpenBLAS SkylakeX), 4.2e-8 (Sandybridge),
    1.2e-7 (Haswell, Zen); this bound is 5.7e-7 m per metre of peak.
    """
    num, den = ss2tf(cl.A, cl.B, cl.C[output : output + 1], cl.D[output : output + 1])
    num, den = num.ravel(), den.ravel()
    kappa = np.abs(den).sum() / abs(den.sum()) + np.abs(num).sum() / abs(num.sum())
    return cl.order * np.finfo(float).eps * kappa * peak_m


def _controller_l1_v_per_m(tf: DiscreteTF, n: int = 64) -> float:
    """Σ |h_k| of the controller's impulse response [V/m]: the bound on |δu|/max|δe|.

    u = C(z) e is linear, so a difference δe in the error (here: −δ base, the
    simulations' base difference) gives |δu_k| ≤ Σ |h_k| · max |δe| per sample. For the
    seed's FIR PD that is 2750 + 2612.5 = 5362.5 V/m (its DC gain C(1) = 137.5 V/m is
    what a slow δe sees, and is what the issue measured: 1.63e-5 V on 1.2e-7 m).
    """
    impulse = np.zeros(n)
    impulse[0] = 1.0
    return float(np.abs(lfilter(tf.num, tf.den, impulse)).sum())


def test_simulation_matches_python_control_forced_response():
    ref = _seed_ramp()
    ours = simulate_closed_loop(FlexibleParams(), SEED_PD, ref)
    resp = control.forced_response(_control_closed_loop(), T=np.arange(ref.size) * T_S, U=ref)
    cl = closed_loop(plant_discrete(FlexibleParams(), 1000), SEED_PD)
    for i, name in enumerate(("base_m", "tip_m")):
        want = resp.outputs[i]
        tol_m = _tf_route_tol_m(cl, i, float(np.max(np.abs(want))))
        assert_allclose(getattr(ours, name), want, rtol=0, atol=tol_m, err_msg=name)
    assert_allclose(ours.t_s[-1], 3.5)


def test_simulated_controller_output_matches_dlsim():
    ref = _seed_ramp()
    ours = simulate_closed_loop(FlexibleParams(), SEED_PD, ref)
    cl = closed_loop(plant_discrete(FlexibleParams(), 1000), SEED_PD)
    _, y, _ = dlsim((cl.A, cl.B, cl.C, cl.D, cl.dt_s), ref)
    base_tol_m = _tf_route_tol_m(cl, 0, float(np.max(np.abs(y[:, 0]))))
    assert_allclose(ours.base_m, y[:, 0], rtol=0, atol=base_tol_m)
    # ours.u_v = C(z)(ref − ours.base_m), dlsim's = C(z)(ref − its base): u inherits the
    # base's difference through C, |δu| ≤ Σ|h_k| · base tolerance (3.4e-3 V; u peaks
    # near 11 V). The filter's own rounding, eps · Σ|h_k| · max|e|, is 1e-13 V.
    u_tol_v = _controller_l1_v_per_m(SEED_PD) * base_tol_m
    assert_allclose(ours.u_v, y[:, 2], rtol=0, atol=u_tol_v)
    # the seed's unshaped ramp overshoots the tip: 10.1 cm measured (Vib0); the linear
    # model's is the same order (appendix: Vib0 = max(yt(1001:end)-1))
    vib0 = float(np.max(ours.tip_m[1000:] - 1.0))
    assert 0.05 < vib0 < 0.2


def test_simulation_accepts_the_files():
    ref = _seed_ramp(500)
    from_files = simulate_closed_loop(_load("table2.yaml"), _load("seed-pd.yaml"), ref)
    direct = simulate_closed_loop(FlexibleParams(), SEED_PD, ref)
    assert_allclose(from_files.tip_m, direct.tip_m, atol=0)


def test_mass_damper_simulation_tip_is_base():
    ours = simulate_closed_loop(MassDamperParams(), SEED_PD, _seed_ramp())
    assert ours.tip_m is ours.base_m
    assert ours.base_m[-1] == pytest.approx(1.0, abs=1e-3)


def test_simulation_is_fast_enough_for_an_optimiser():
    ref = _seed_ramp()
    params = FlexibleParams()
    simulate_closed_loop(params, SEED_PD, ref)
    times = []
    for _ in range(20):
        t0 = time.perf_counter()
        simulate_closed_loop(params, SEED_PD, ref)
        times.append(time.perf_counter() - t0)
    # brief: well under 10 ms (measured ~0.3 ms). The best run, not the median: on a
    # loaded 2-core machine OpenBLAS's thread wake-ups can stretch single calls 10x.
    assert min(times) < 0.010


def test_steppers_in_a_loop_reproduce_the_simulation():
    # An independent path: per-tick ControllerStepper + PlantStepper (read, update, write)
    ref = _seed_ramp()
    plant = PlantStepper(FlexibleParams(), 1000.0)
    ctrl = ControllerStepper(SEED_PD)
    base = np.empty(ref.size)
    tip = np.empty(ref.size)
    u = np.empty(ref.size)
    for k, r in enumerate(ref):
        base[k], tip[k] = plant.base_m, plant.tip_m
        u[k] = ctrl.step(r - plant.base_m)
        plant.step(u[k])
    sim = simulate_closed_loop(FlexibleParams(), SEED_PD, ref)
    # the steppers are a state-space recursion like dlsim (they agree to 1e-14 m): the
    # difference is simulate_closed_loop's transfer-function error, bounded as there
    cl = closed_loop(plant_discrete(FlexibleParams(), 1000), SEED_PD)
    base_tol_m = _tf_route_tol_m(cl, 0, float(np.max(np.abs(base))))
    assert_allclose(base, sim.base_m, rtol=0, atol=base_tol_m)
    assert_allclose(tip, sim.tip_m, rtol=0, atol=_tf_route_tol_m(cl, 1, float(np.max(tip))))
    # u from C(z) on each side's base: |δu| ≤ Σ|h_k| · the base's tolerance
    u_tol_v = _controller_l1_v_per_m(SEED_PD) * base_tol_m
    assert_allclose(u, sim.u_v, rtol=0, atol=u_tol_v)


def test_plant_stepper_equals_dlsim_on_random_input():
    rng = np.random.default_rng(1)
    u = rng.normal(size=500)
    for params in (FlexibleParams(), MassDamperParams()):
        model = plant_discrete(params, 1000)
        stepper = PlantStepper(model)
        out = []
        for uk in u:
            out.append((stepper.base_m, stepper.tip_m))
            stepper.step(float(uk))
        _, y, _ = dlsim((model.A, model.B, model.C, model.D, model.dt_s), u)
        got = np.array(out)
        assert_allclose(got[:, 0], y[:, 0], rtol=1e-10, atol=1e-14)
        assert_allclose(got[:, 1], y[:, -1], rtol=1e-10, atol=1e-14)


def test_plant_stepper_with_general_output_rows():
    # a 4-state model whose outputs mix states (not the unit selectors of eq. 3)
    base = plant_discrete(FlexibleParams(), 1000)
    C = np.array([[1.0, 0.01, 0.0, 0.0], [0.5, 0.0, 0.5, 0.0]])
    model = StateSpaceModel(base.A, base.B, C, np.zeros((2, 1)), base.dt_s)
    u = np.random.default_rng(5).normal(size=300)
    stepper = PlantStepper(model)
    got = []
    for uk in u:
        got.append((stepper.base_m, stepper.tip_m))
        stepper.step(float(uk))
    _, y, _ = dlsim((model.A, model.B, model.C, model.D, model.dt_s), u)
    assert_allclose(np.array(got), y, rtol=1e-10, atol=1e-14)


def test_plant_stepper_reset():
    stepper = PlantStepper(FlexibleParams(), 1000.0)
    stepper.reset((0.1, 0.0, 0.2, 0.0))
    assert (stepper.base_m, stepper.tip_m) == (0.1, 0.2)
    with pytest.raises(ValidationError, match="x0"):
        stepper.reset((1.0,))
    with pytest.raises(ValidationError, match="sample_rate_hz"):
        PlantStepper(FlexibleParams())


# --------------------------------------------------------------------------- conversions


def test_conversion_to_and_from_python_control():
    model = plant_discrete(FlexibleParams(), 1000)
    sys = to_control_ss(model)
    assert sys.dt == pytest.approx(0.001)
    assert_allclose(np.sort_complex(control.poles(sys)), np.sort_complex(model.poles()))
    back = from_control(sys)
    assert_allclose(back.A, model.A)
    tf = to_control_tf(SEED_PD)
    assert_allclose(np.ravel(tf.num[0][0]), [2750, -2612.5])
    assert from_control(tf) == SEED_PD
    assert to_control_tf(continuous_ss(MassDamperParams())).dt == 0


# --------------------------------------------------------------------------- stability


def test_seed_controller_is_stable_with_table2():
    poles = check_stability(_load("seed-pd.yaml"), _load("table2.yaml"))
    assert poles.size == 5
    assert np.all(np.abs(poles) < 1)
    # same poles as python-control's closed loop
    ref = np.sort_complex(control.poles(_control_closed_loop()).astype(complex))
    assert_allclose(np.sort_complex(poles), ref, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize(
    ("gain", "why"),
    [(2750.0e3, "gain x1000"), (-2750.0, "negative gain")],
)
def test_unstable_controller_is_refused_with_its_poles(gain, why):
    # (x100 is still stable, max |z| 0.99893: the loci end at the open-loop zeros;
    # at x1000 the controller's fast pole leaves the unit circle on the negative axis)
    doc = pd_z(gain, 0.95, 1000).to_file(f"bad-{why.replace(' ', '-')}")
    with pytest.raises(UnstableError) as info:
        check_stability(doc, _load("table2.yaml"))
    err = info.value
    # the error's poles are the closed loop's, per python-control (independent)
    gz = control.c2d(_linear_track(12.8, 1.5, 45, 3.2, 333, 13), T_S)
    cz = control.tf([gain, -0.95 * gain], [1, 0], T_S)
    ref = control.poles(control.feedback(control.series(cz, gz), np.array([[1.0, 0.0]])))
    assert_allclose(np.sort_complex(err.poles), np.sort_complex(ref), rtol=1e-8, atol=1e-12)
    assert max(abs(p) for p in err.poles) >= 1
    assert "|z|" in err.message and "unstable" in err.message
    assert len(err.to_dict()["poles"]) == 5


def test_stability_check_refuses_mismatched_sample_rate():
    with pytest.raises(ValidationError, match=r"sample_rate_hz 1000.*500 Hz"):
        check_stability(_load("seed-pd.yaml"), _load("table2.yaml"), sample_rate_hz=500)


def test_seed_pd_with_the_mass_damper_model_is_stable():
    # The seed designed eq. (2) on the Table 1 model (Fig. 5); it must pass the check too
    plant = PlantFile(name="t1", model="mass-damper", params={"m": 13, "b": 61, "k_m": 31})
    ctrl = ControllerFile(name="pd", num=[2750, -2612.5], den=[1, 0])
    assert np.all(np.abs(check_stability(ctrl, plant)) < 1)
