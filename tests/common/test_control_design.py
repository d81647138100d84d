"""common.design: root locus, pole placement, margins, peak voltage (reference: python-control).

Every reference value is computed here with python-control 0.10 on the same
ZOH-discretised plant (``control.ss`` of our matrices, ``control.feedback``,
``control.poles``, ``control.root_locus_map``, ``control.margin``,
``control.forced_response``), or is the seed's own number (Table 1, Table 2,
eq. (2)).
"""

from __future__ import annotations

import math
import warnings

import control
import numpy as np
import pytest
from numpy.testing import assert_allclose

from common.controllers import DiscreteTF, pd_z, pid
from common.design import (
    DesignRequest,
    design_controller,
    margins,
    place_poles,
    predict_move,
    root_locus,
    wn_zeta_to_z,
)
from common.errors import UnstableError, ValidationError
from common.lab_defaults import SEED_PD_GAIN_V_PER_M, SEED_PD_ZERO
from common.models import (
    FlexibleParams,
    MassDamperParams,
    closed_loop,
    from_control,
    plant_discrete,
    to_control_ss,
    to_control_tf,
)
from common.schemas import PlantFile

RATE = 1000.0
T = 1.0 / RATE
TABLE1 = MassDamperParams(m=13.0, b=61.0, k_m=31.0)  # seed Table 1
TABLE2 = FlexibleParams()  # seed Table 2 (m_b 12.8, m_t 1.5, b_b 45, k_t 333, b_t 3.2, K_m 13)
PLANT1 = PlantFile(name="table1", model="mass-damper", params=TABLE1.as_dict())
PLANT2 = PlantFile(name="table2", params=TABLE2.as_dict())
SEED = pd_z(SEED_PD_GAIN_V_PER_M, SEED_PD_ZERO, RATE)  # seed eq. (2)


def _ctl_plant(params):
    """python-control model of the base channel of our ZOH plant."""
    pd_ = plant_discrete(params, RATE)
    return control.ss(pd_.A, pd_.B, pd_.C[0:1], pd_.D[0:1], T)


def _ctl_loop(params, tf: DiscreteTF):
    return control.tf(list(tf.num), list(tf.den), T) * control.tf(_ctl_plant(params))


def _ctl_closed_poles(params, tf: DiscreteTF) -> np.ndarray:
    """Closed-loop poles from python-control (state space: accurate near z = 1)."""
    c = control.ss(control.tf(list(tf.num), list(tf.den), T))
    return np.asarray(control.poles(control.feedback(c * _ctl_plant(params), 1)), dtype=complex)


def _match(a: np.ndarray, b: np.ndarray) -> float:
    """Largest distance from each of ``a`` to its nearest in ``b``."""
    return float(max(np.min(np.abs(b - x)) for x in a))


# --------------------------------------------------------------------------- root locus


def test_seed_pd_poles_lie_on_the_locus_at_gain_2750():
    """Table 1 + eq. (2): the locus data at K = 2750 holds python-control's closed-loop poles."""
    plant_d = plant_discrete(TABLE1, RATE)
    locus = root_locus(plant_d, SEED)
    assert 2750.0 in locus.gains
    ours = locus.poles_at(2750.0)
    ref = _ctl_closed_poles(TABLE1, SEED)
    shape = control.tf([1.0, -0.95], [1.0, 0.0], T) * control.tf(_ctl_plant(TABLE1))
    ref_map = np.asarray(control.root_locus_map(shape, gains=[2750.0]).loci[0], dtype=complex)
    assert ours.size == 3
    assert _match(ours, ref) < 1e-9 and _match(ref, ours) < 1e-9
    assert _match(ours, ref_map) < 1e-6
    # the seed's description: a real pole near the origin and a slow pair near z = 1
    near_origin = ours[np.abs(ours) < 0.1]
    assert near_origin.size == 1 and abs(near_origin[0].imag) < 1e-12
    assert np.all(np.abs(ours[np.abs(ours) > 0.1] - 1.0) < 0.02)


@pytest.mark.parametrize("params", [TABLE1, TABLE2], ids=["table1", "table2"])
def test_locus_matches_python_control_over_the_sweep(params):
    """Every 40th gain of the sweep against control.root_locus_map at the same gains."""
    plant_d = plant_discrete(params, RATE)
    locus = root_locus(plant_d, SEED)
    shape = control.tf([1.0, -0.95], [1.0, 0.0], T) * control.tf(_ctl_plant(params))
    gains = locus.gains[1::40]
    ref = control.root_locus_map(shape, gains=gains).loci
    for g, row in zip(gains, ref, strict=True):
        ours = locus.poles_at(g)
        exact = _ctl_closed_poles(
            params, DiscreteTF(tuple(g * np.array(locus.shape.num)), locus.shape.den, RATE)
        )
        assert _match(ours, exact) < 1e-8 * max(1.0, g / 2750)
        # root_locus_map works on the expanded polynomial: good to ~1e-4 near z = 1
        assert _match(ours, np.asarray(row, dtype=complex)) < 2e-3


def test_locus_open_loop_poles_and_zeros():
    """'x' and 'o' of Figure 5: control.poles / control.zeros of (z − 0.95)/z · G(z), Table 1."""
    plant_d = plant_discrete(TABLE1, RATE)
    locus = root_locus(plant_d, SEED)
    shape = control.tf([1.0, -0.95], [1.0, 0.0], T) * control.tf(_ctl_plant(TABLE1))
    assert _match(locus.open_loop_poles_z, np.asarray(control.poles(shape))) < 1e-9
    assert _match(locus.open_loop_zeros_z, np.asarray(control.zeros(shape))) < 1e-9
    # the gain-0 row is the open-loop poles; each row is conjugate-symmetric
    assert _match(locus.poles_z[0], locus.open_loop_poles_z) == 0.0
    for row in locus.poles_z:
        assert _match(row, row.conjugate()) < 1e-9


def test_locus_rejects_a_gain_not_in_the_sweep():
    locus = root_locus(plant_discrete(TABLE1, RATE), SEED, gains=[0.0, 100.0, 2750.0])
    with pytest.raises(ValidationError) as err:
        locus.poles_at(1234.0)
    assert err.value.field == "gain"


# --------------------------------------------------------------------------- pole placement


def _mode_of(pole_z: complex) -> tuple[float, float]:
    s = np.log(pole_z) / T
    return abs(s) / (2 * math.pi), -s.real / abs(s)


@pytest.mark.parametrize(
    ("params", "freq_hz", "zeta"),
    [
        (TABLE1, 2.8909, 0.29796),  # the seed's PD on Table 1 gives this pair
        (TABLE1, 5.0, 0.7),
        (TABLE2, 1.7189, 0.20543),  # the seed's PD on Table 2: rigid-body mode
        (TABLE2, 1.0, 0.7),
    ],
    ids=["table1-seed", "table1-fast", "table2-seed", "table2-slow"],
)
def test_pd_places_the_dominant_pair_within_one_percent(params, freq_hz, zeta):
    """PD for (f_n, ζ): python-control's closed loop has that pair (1 %), the rigid-body mode."""
    plant_d = plant_discrete(params, RATE)
    placed = place_poles(plant_d, [wn_zeta_to_z(freq_hz, zeta, RATE)], "pd")
    poles = _ctl_closed_poles(params, placed.controller)
    assert np.all(np.abs(poles) < 1.0)
    target = wn_zeta_to_z(freq_hz, zeta, RATE)
    got = poles[np.argmin(np.abs(poles - target))]
    f, z = _mode_of(got)
    assert f == pytest.approx(freq_hz, rel=0.01)
    assert z == pytest.approx(zeta, rel=0.01)
    # rigid-body: base and tip move in phase in this mode's eigenvector (flexible model);
    # the other oscillatory pair has them in anti-phase
    if isinstance(params, FlexibleParams):
        cl = closed_loop(plant_d, placed.controller)
        vals, vecs = np.linalg.eig(cl.A)
        i = int(np.argmin(np.abs(vals - got)))
        assert abs(np.angle(vecs[2, i] / vecs[0, i])) < math.pi / 2
        others = [k for k in range(vals.size) if vals[k].imag > 1e-9 and k != i]
        assert len(others) == 1
        k = others[0]
        assert abs(np.angle(vecs[2, k] / vecs[0, k])) > math.pi / 2


def test_placing_the_seed_pair_recovers_eq_2():
    """Table 1: placing the closed-loop pair of 2750 (z − 0.95)/z gives back K 2750, a 0.95."""
    plant_d = plant_discrete(TABLE1, RATE)
    pair = [p for p in _ctl_closed_poles(TABLE1, SEED) if p.imag > 0]
    placed = place_poles(plant_d, pair, "pd")
    k, kz = placed.controller.num
    assert k == pytest.approx(2750.0, rel=1e-9)
    assert -kz / k == pytest.approx(0.95, rel=1e-9)


@pytest.mark.parametrize("params", [TABLE1, TABLE2], ids=["table1", "table2"])
def test_lead_and_pid_place_every_requested_pole(params):
    """Pair + real pole: all requested poles among python-control's closed-loop poles."""
    plant_d = plant_discrete(params, RATE)
    pair = wn_zeta_to_z(2.0, 0.6, RATE)
    for form, real in (("lead", 0.9), ("pid", 0.97)):
        placed = place_poles(plant_d, [pair, real], form)
        poles = _ctl_closed_poles(params, placed.controller)
        assert _match(np.array([pair, pair.conjugate(), real]), poles) < 1e-7
    lead = place_poles(plant_d, [pair], "lead", lead_pole_z=0.8)
    assert lead.controller.den == (1.0, -0.8)
    assert _match(np.array([pair]), _ctl_closed_poles(params, lead.controller)) < 1e-7


def test_pid_gains_rebuild_the_designed_controller():
    """The reported kp, ki, kd given to common.controllers.pid give the same C(z)."""
    req = DesignRequest(form="pid", freq_hz=2.0, zeta=0.7)
    rep = design_controller(req, PLANT1)
    p = rep.summary()["controller"]["params"]
    again = pid(p["kp_v_m"], p["ki_v_m_s"], p["kd_v_s_m"], RATE)
    assert_allclose(again.num, rep.controller.num, rtol=1e-9)
    assert_allclose(again.den, rep.controller.den, atol=1e-15)


def test_placement_refuses_a_wrong_pole_count():
    plant_d = plant_discrete(TABLE1, RATE)
    pair = wn_zeta_to_z(2.0, 0.7, RATE)
    with pytest.raises(ValidationError) as err:
        place_poles(plant_d, [pair, 0.5], "pd")
    assert err.value.field == "poles"
    with pytest.raises(ValidationError) as err:
        place_poles(plant_d, [pair], "lead")
    assert err.value.field == "lead_pole_z"
    with pytest.raises(ValidationError) as err:
        wn_zeta_to_z(2.0, 1.2, RATE)
    assert err.value.field == "zeta"
    with pytest.raises(ValidationError) as err:
        wn_zeta_to_z(600.0, 0.1, RATE)  # above Nyquist
    assert err.value.field == "freq_hz"


def test_design_refuses_an_unstable_result():
    """Table 1, a fast PD pair at z = 0.263 ± 0.144j pushes the third pole outside |z| = 1."""
    pair = complex(0.2633, 0.1438)
    req = DesignRequest(poles=[f"{pair.real}+{pair.imag}j"])
    with pytest.raises(UnstableError) as err:
        design_controller(req, PLANT1)
    assert err.value.field == "poles"
    assert max(abs(p) for p in err.value.poles) >= 1.0
    # python-control agrees that this PD is unstable on Table 1
    pd_ctrl = place_poles(plant_discrete(TABLE1, RATE), [pair], "pd").controller
    assert np.max(np.abs(_ctl_closed_poles(TABLE1, pd_ctrl))) >= 1.0


def test_request_validation_names_the_field():
    with pytest.raises(ValueError, match="exactly one"):
        DesignRequest(poles=["0.99+0.01j"], freq_hz=2.0, zeta=0.5)
    with pytest.raises(ValueError, match="go together"):
        DesignRequest(freq_hz=2.0)
    with pytest.raises(ValidationError) as err:
        design_controller(DesignRequest(poles=["0.99+0.01j", "abc"], form="lead"), PLANT1)
    assert err.value.field == "poles.1"


def test_s_plane_poles_equal_their_z_plane_images():
    """--plane s: the pair s = −ζω_n ± jω_d is the same request as z = e^{sT}."""
    wn, zeta = 2 * math.pi * 3.0, 0.5
    s = complex(-zeta * wn, wn * math.sqrt(1 - zeta**2))
    a = design_controller(DesignRequest(poles=[[s.real, s.imag]], plane="s"), PLANT1)
    b = design_controller(DesignRequest(freq_hz=3.0, zeta=0.5), PLANT1)
    assert_allclose(a.controller.num, b.controller.num, rtol=1e-9)


# --------------------------------------------------------------------------- margins


@pytest.mark.parametrize(
    ("params", "ctrl"),
    [
        (TABLE1, SEED),
        (TABLE2, SEED),
        (TABLE1, pid(150.0, 40.0, 3.0, RATE)),
        (TABLE2, pd_z(8000.0, 0.99, RATE)),
    ],
    ids=["table1-seed", "table2-seed", "table1-pid", "table2-stiff-pd"],
)
def test_margins_agree_with_control_margin(params, ctrl):
    """gm, pm, wpc, wgc of control.margin(C G) on the same discrete loop."""
    ours = margins(plant_discrete(params, RATE), ctrl)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # it falls back to its FRD method here (documented)
        gm, pm, wpc, wgc = control.margin(_ctl_loop(params, ctrl))
    assert ours.gain_margin == pytest.approx(gm, rel=1e-4)
    assert ours.phase_margin_deg == pytest.approx(pm, rel=1e-4)
    assert ours.phase_crossover_rad_s == pytest.approx(wpc, rel=1e-4)
    assert ours.gain_crossover_rad_s == pytest.approx(wgc, rel=1e-4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sm = control.stability_margins(_ctl_loop(params, ctrl))[2]
    assert ours.stability_margin == pytest.approx(sm, rel=1e-4)


def test_margins_seed_table1_values():
    """Seed eq. (2) on Table 1 at 1 kHz: PM ≈ 33.0° at 2.92 Hz, GM ≈ 305 (49.7 dB).

    Reference: control.margin of the same loop (python-control 0.10.2 gave
    gm 305.568, pm 32.985°, wpc 1547.73 rad/s, wgc 18.3693 rad/s).
    """
    m = margins(plant_discrete(TABLE1, RATE), SEED)
    assert m.phase_margin_deg == pytest.approx(32.985, abs=1e-3)
    assert m.gain_margin == pytest.approx(305.568, rel=1e-5)
    assert m.gain_crossover_rad_s == pytest.approx(18.3693, rel=1e-5)


# --------------------------------------------------------------------------- peak voltage


def test_peak_voltage_of_the_move_matches_control_forced_response():
    """Seed PD on Table 1, 1 m ramp at 1 m/s: max |u| from control.forced_response of ref → u."""
    move = predict_move(TABLE1, SEED, 1.0, 1.0)
    c = control.ss(control.tf(list(SEED.num), list(SEED.den), T))
    g = _ctl_plant(TABLE1)
    ref_to_u = control.feedback(c, g)  # u = C/(1 + C G) r
    t = np.arange(move.ref_m.size) * T
    u = np.asarray(control.forced_response(ref_to_u, t, move.ref_m).outputs).ravel()
    assert move.peak_u_v == pytest.approx(np.max(np.abs(u)), rel=1e-9)
    assert move.peak_u_v < 10.0  # the seed chose its poles to stay out of saturation


def test_fast_design_predicts_saturation():
    rep = design_controller(DesignRequest(freq_hz=6.0, zeta=0.7, move_m=1.0), PLANT1)
    s = rep.summary()
    assert s["move"]["saturates"] is True
    assert s["move"]["peak_u_v"] > s["move"]["output_limit_v"] == 10.0


def test_design_summary_is_json_and_controller_file_deploys():
    """The summary round-trips through json (no NaN/inf) and the file passes check_stability."""
    import json

    from common.models import check_stability

    rep = design_controller(DesignRequest(freq_hz=1.5, zeta=0.5, form="lead"), PLANT2)
    text = json.dumps(rep.summary(), allow_nan=False)
    back = json.loads(text)
    assert back["closed_loop"]["stable"] is True
    assert back["closed_loop"]["dominant"]["freq_hz"] == pytest.approx(1.5, rel=1e-9)
    poles = check_stability(rep.controller_file, PLANT2)
    assert _match(poles, np.array(rep.placement.closed_loop_z)) < 1e-12


# --------------------------------------------------------------------------- python-control


def test_designed_controller_round_trips_through_python_control():
    rep = design_controller(DesignRequest(freq_hz=2.0, zeta=0.7, form="pid"), PLANT1)
    tf = to_control_tf(rep.controller)
    assert isinstance(tf, control.TransferFunction) and tf.dt == T
    back = from_control(tf)
    assert isinstance(back, DiscreteTF)
    assert_allclose(back.num, rep.controller.num, rtol=1e-12)
    assert_allclose(back.den, rep.controller.den, rtol=1e-12)
    ss = to_control_ss(rep.controller)
    back_ss = from_control(ss)
    z = np.exp(1j * np.array([0.5, 5.0, 50.0]) * T)
    assert_allclose(
        [complex(control.evalfr(ss, x)) for x in z], [complex(tf(x)) for x in z], rtol=1e-9
    )
    assert back_ss.dt_s == T


def test_the_package_loads_its_parts_on_first_use():
    """``common.design`` re-exports every public name lazily (PEP 562): each name of
    ``__all__`` resolves to the object of its submodule, and the request model alone
    (what the host declares its route with) does not import scipy."""
    import subprocess
    import sys

    import common.design as design
    from common.design import design as design_mod
    from common.design import placement

    assert set(design.__all__) == set(design._HOME)
    assert design.design_controller is design_mod.design_controller
    assert design.FORMS is placement.FORMS
    assert all(getattr(design, name) is not None for name in design.__all__)
    code = (
        "import sys, common.design.request; print(any(m.startswith('scipy') for m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
