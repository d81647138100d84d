"""Closed-loop runs of the real simulated stage (target.sim_plant.SimPlant, in process),
recorded as MCAP by the real target Recorder, for the system-identification tests.

The loop is the target's tick (target/loop.py) without the service: read the
encoder, e = ref − base, u = ControllerStepper(e) (output limit and anti-windup of
the controller file), clamp to the limits' ±10 V, plant.step(u). Nothing is
mocked: the plant is the simulator the ``sim`` driver runs.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from common.controllers import ControllerStepper
from common.lab_defaults import (
    SEED_CONTROLLER_NAME,
    SEED_PD_DEN,
    SEED_PD_NUM,
    SEED_SAMPLE_RATE_HZ,
    UNLOADED_TIP_MASS_KG,
)
from common.profiles import Ramp
from common.schemas import ControllerFile, LimitsFile, PlantFile, dump_yaml
from common.wire import FLAG_BITS, SAMPLE_DTYPE
from target.sim_plant import SimPlant, default_plant
from tests._runfiles import record_run

__all__ = [
    "SEED_PD",
    "feasible_ramp",
    "free_response",
    "ramp_run",
    "random_stage",
    "record",
    "truth",
]

SEED_PD = ControllerFile(
    name=SEED_CONTROLLER_NAME,
    num=list(SEED_PD_NUM),
    den=list(SEED_PD_DEN),
    sample_rate_hz=SEED_SAMPLE_RATE_HZ,
)


def truth(plant: PlantFile) -> dict[str, float]:
    """The simulator's true values of the gray-box parameters for ``plant``."""
    sim = plant.sim
    true = {**plant.params, **sim.true_params}
    return {
        "m_b": true["m_b"],
        "b_b": true["b_b"],
        "b_t": true["b_t"],
        "k_t": true["k_t"],
        "k_m": true["k_m"],
        "coulomb_n": sim.friction.coulomb_n,
        "viscous_quadratic_n_s2_m2": sim.friction.viscous_quadratic_n_s2_m2,
        "no_load_speed_m_s": sim.amplifier.no_load_speed_m_s or math.inf,
        "stiction_n": max(sim.friction.stiction_n, sim.friction.coulomb_n),
    }


def random_stage(seed: int) -> tuple[PlantFile, float]:
    """A plausible stage drawn from issue 15's ranges, and its unloaded tip mass [kg].

    Tip 0.8–2.4 kg; the tip's mode with the base held 1.6–4.2 Hz, ζ 0.004–0.04;
    m_b 9–18 kg; K_m 0.8–1.25 × the seed's K_m/m_b (13/12.8 N/V/kg) times m_b, and at
    least 1.1× what 1 m/s needs against friction and the back-EMF line at 10 V;
    b_b 35–95 N·s/m; Coulomb 0–6 N, stiction 1.4× Coulomb. The rest (quadratic
    viscous, back-EMF line, frame mode, sensors) as the default stage. ``params``
    stay Table 2 (the user's belief); the truth is in ``sim:``.
    """
    rng = np.random.default_rng(seed)
    base = default_plant()
    m_t = rng.uniform(0.8, 2.4)
    f_hz = rng.uniform(1.6, 4.2)
    zeta = rng.uniform(0.004, 0.04)
    m_b = rng.uniform(9.0, 18.0)
    b_b = rng.uniform(35.0, 95.0)
    f_c = rng.uniform(0.0, 6.0)
    k_t = m_t * (2 * math.pi * f_hz) ** 2
    b_t = 2 * zeta * math.sqrt(k_t * m_t)
    sim = base.sim
    c_q, v_nl = sim.friction.viscous_quadratic_n_s2_m2, sim.amplifier.no_load_speed_m_s
    need = (b_b + f_c + c_q) / (10.0 * (1.0 - 1.0 / v_nl))
    k_m = max(rng.uniform(0.8, 1.25) * 13.0 / 12.8 * m_b, 1.1 * need)
    friction = sim.friction.model_copy(update={"coulomb_n": f_c, "stiction_n": 1.4 * f_c})
    new_sim = sim.model_copy(
        update={
            "friction": friction,
            "tip_mass_kg": m_t,
            "true_params": {"m_b": m_b, "b_b": b_b, "b_t": b_t, "k_t": k_t, "k_m": k_m},
            "noise_seed": seed,
        }
    )
    return base.model_copy(update={"sim": new_sim, "name": f"family-{seed}"}), m_t


def _loop(plant: SimPlant, ctrl: ControllerStepper, ref: np.ndarray, clamp_v: float = 10.0):
    """The target's tick over ``ref``; raises OverflowError when the encoder over-speeds
    (the target would trip ``encoder_overspeed``: such a run does not exist)."""
    n = ref.size
    out = np.zeros(n, SAMPLE_DTYPE)
    base = np.empty(n)
    for k in range(n):
        b = plant.base_m
        base[k] = b
        out["accel_v"][k] = plant.accel_v
        out["tip_m"][k] = plant.tip_m
        out["base_true_m"][k] = plant.base_true_m
        e = ref[k] - b
        u = ctrl.step(e)
        u = max(-clamp_v, min(clamp_v, u))
        out["u_v"][k] = u
        out["err_m"][k] = e
        plant.step(u)
        if not plant.ok:
            raise OverflowError(f"encoder over-speed at tick {k}")
    out["seq"] = np.arange(n)
    out["t_s"] = np.arange(n) / plant.sample_rate_hz
    out["ref_raw_m"] = ref
    out["ref_m"] = ref
    out["base_m"] = base
    out["flags"] = FLAG_BITS["recording"]
    return out


def ramp_run(
    plant_file: PlantFile | None = None,
    tip_mass_kg: float = UNLOADED_TIP_MASS_KG,
    *,
    controller: ControllerFile = SEED_PD,
    distance_m: float = 1.0,
    velocity_m_s: float = 1.0,
    dwell_s: float = 3.0,
):
    """Samples of one unshaped ramp from rest (the seed's 1 m at 1 m/s, then the dwell)."""
    plant_file = plant_file or default_plant()
    plant = SimPlant(plant_file, controller.sample_rate_hz)
    plant.set_tip_mass(tip_mass_kg)
    plant.reset()
    prof = Ramp(0.0, distance_m, velocity_m_s)
    n = round((prof.duration_s + dwell_s) * controller.sample_rate_hz) + 1
    t = np.arange(n) / controller.sample_rate_hz
    ref = np.array([prof.position_at(x) for x in t])
    ctrl = ControllerStepper.from_file(controller)
    return _loop(plant, ctrl, ref)


def feasible_ramp(plant_file: PlantFile, tip_mass_kg: float, **kw):
    """``(samples, velocity)``: the fastest of 1.0, 0.85, 0.7, 0.55 m/s whose ramp does
    not over-speed the encoder (what tune's ``--velocity auto`` does)."""
    for v in (1.0, 0.85, 0.7, 0.55):
        try:
            return ramp_run(plant_file, tip_mass_kg, velocity_m_s=v, **kw), v
        except OverflowError:
            continue
    raise OverflowError("no feasible ramp velocity")


def free_response(
    plant_file: PlantFile | None = None,
    tip_mass_kg: float = UNLOADED_TIP_MASS_KG,
    *,
    pluck_m: float = 0.05,
    duration_s: float = 6.0,
    controller: ControllerFile = SEED_PD,
):
    """Samples of a free response: the tip released from ``pluck_m`` with the base held."""
    plant_file = plant_file or default_plant()
    plant = SimPlant(plant_file, controller.sample_rate_hz)
    plant.set_tip_mass(tip_mass_kg)
    plant.reset()
    plant.displace_tip(pluck_m)
    n = round(duration_s * controller.sample_rate_hz)
    ctrl = ControllerStepper.from_file(controller)
    return _loop(plant, ctrl, np.zeros(n))


def record(
    run_dir: Path,
    run_id: str,
    samples,
    *,
    tip_mass_kg: float,
    plant_file: PlantFile | None = None,
    controller: ControllerFile = SEED_PD,
    move: str = '{"position_m": 1.0, "profile": "ramp"}',
) -> Path:
    """Record ``samples`` with the target's Recorder and the target's metadata keys."""
    plant_file = plant_file or default_plant()
    meta = {
        "run_id": run_id,
        "stage_id": "stage1",
        "move_id": run_id.rsplit("-", 1)[-1],
        "tag": "sysid-test",
        "sample_rate_hz": repr(controller.sample_rate_hz),
        "software_version": "0.1.0",
        "tip_mass_kg": repr(float(tip_mass_kg)),
        "plant": dump_yaml(plant_file),
        "controller": dump_yaml(controller),
        "shaper": "",
        "limits": dump_yaml(LimitsFile(name="default")),
        "move": move,
    }
    run_dir.mkdir(parents=True, exist_ok=True)
    record_run(run_dir, run_id, samples, batch=500, metadata=meta)
    return run_dir / f"{run_id}.mcap"
