"""A family of plausible simulated stages, drawn from a seed (tests and ``bench_family``).

Each stage is what a new user of ``lsctl tune`` might bring: a flexible-load
stage like the seed's with its own masses, spring, friction and motor. Its
plant file keeps the seed's Table 2 as ``params`` (what the user believes
before identifying anything) and the stage's truth in ``sim:``, which only the
simulated target reads. The ranges (uniform):

- unloaded tip m_t 0.8–2.4 kg; the tip's mode with the base held at
  1.6–4.2 Hz (k_t = m_t (2π f)²) and damping ratio 0.004–0.04
  (b_t = 2 ζ √(k_t m_t));
- base m_b 9–18 kg; track viscous b_b 35–95 N·s/m; Coulomb friction 0–6 N,
  stiction 1.4 × Coulomb;
- K_m between 0.8 and 1.25 × the seed's K_m/m_b (13/12.8 N/V per kg) times m_b,
  raised where needed so that the amplifier can hold 1 m/s against the track
  (b_b + quadratic viscous + Coulomb at 1 m/s) with :data:`FOLLOW_MARGIN`
  to spare under its back-EMF line;
- verification loads at 1, 1.3 and 1.7 × the unloaded tip; free responses at
  the first and the last.

The rest of the simulated physics (quadratic viscous term, back-EMF line,
encoder, accelerometer, support mode) is the default simulated stage's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.lab_defaults import TABLE2_PARAMS
from common.schemas import FrictionParams, PlantFile, SimParams, dump_yaml

__all__ = [
    "FOLLOW_MARGIN",
    "LOAD_FACTORS",
    "RANGES",
    "Stage",
    "draw_stage",
    "draw_stages",
]


#: Uniform ranges of the drawn quantities (SI units in the names).
RANGES: dict[str, tuple[float, float]] = {
    "tip_mass_kg": (0.8, 2.4),
    "tip_freq_hz": (1.6, 4.2),
    "tip_zeta": (0.004, 0.04),
    "m_b": (9.0, 18.0),
    "k_m_ratio": (0.8, 1.25),  # × the seed's K_m / m_b
    "b_b": (35.0, 95.0),
    "coulomb_n": (0.0, 6.0),
}

#: The seed's K_m / m_b [N/V per kg] (Table 2: 13 N/V, 12.8 kg).
SEED_KM_PER_KG = TABLE2_PARAMS["k_m"] / TABLE2_PARAMS["m_b"]
#: Verification tip masses as multiples of the unloaded tip.
LOAD_FACTORS = (1.0, 1.3, 1.7)
#: Stiction as a multiple of Coulomb friction.
STICTION_RATIO = 1.4
#: Force the amplifier has at 1 m/s (under its back-EMF line, at full command) as a
#: multiple of the track's resistance at 1 m/s, at least (the seed's stage has 1.105).
FOLLOW_MARGIN = 1.1
#: The speed the stage must be able to follow [m/s] (the seed's ramp).
FOLLOW_SPEED_M_S = 1.0


@dataclass(frozen=True)
class Stage:
    """One drawn stage: its truth, its loads and its plant file.

    Attributes
    ----------
    seed : int
        What it was drawn from.
    truth : dict
        The simulator's values: ``m_b`` [kg], ``b_b`` [N·s/m], ``b_t`` [N·s/m],
        ``k_t`` [N/m], ``k_m`` [N/V], ``tip_mass_kg`` [kg] (unloaded),
        ``tip_freq_hz`` [Hz], ``tip_zeta``, ``coulomb_n``, ``stiction_n`` [N],
        ``k_m_raised`` (whether K_m was raised to follow 1 m/s).
    verify_loads_kg, mode_loads_kg : tuple of float
        Tip masses [kg] of the verification moves and of the free responses.
    """

    seed: int
    truth: dict[str, Any]
    verify_loads_kg: tuple[float, ...]
    mode_loads_kg: tuple[float, ...]
    name: str = field(default="")

    def plant_file(self) -> PlantFile:
        """The plant file: Table 2 as ``params``, the truth in ``sim``."""
        t = self.truth
        sim = SimParams(
            tip_mass_kg=t["tip_mass_kg"],
            true_params={k: t[k] for k in ("m_b", "b_b", "b_t", "k_t", "k_m")},
            friction=FrictionParams(
                coulomb_n=t["coulomb_n"],
                stiction_n=t["stiction_n"],
            ),
            noise_seed=self.seed,
        )
        return PlantFile(
            name=self.name,
            model="flexible-two-mass",
            params=dict(TABLE2_PARAMS),
            sim=sim,
            description=(
                f"stage family, seed {self.seed}: Table 2 as params, the stage's truth in sim"
            ),
        )

    def plant_yaml(self) -> str:
        """:meth:`plant_file` as YAML."""
        return dump_yaml(self.plant_file())

    def write(self, directory: str | Path) -> Path:
        """Write ``<name>.yaml`` and a ``target.yaml`` naming it into ``directory``.

        Returns
        -------
        Path
            The target config (``lsctl target --config`` / ``StackConfig.target_args``).
        """
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        plant = directory / f"{self.name}.yaml"
        plant.write_text(self.plant_yaml(), encoding="utf-8")
        target = directory / "target.yaml"
        target.write_text(f"plant: {plant}\n", encoding="utf-8")
        return target


def _min_k_m(b_b: float, coulomb_n: float, friction: FrictionParams, sim: SimParams) -> float:
    """Smallest K_m [N/V] that holds 1 m/s with :data:`FOLLOW_MARGIN` under the back-EMF line."""
    v = FOLLOW_SPEED_M_S
    resist_n = b_b * v + friction.viscous_quadratic_n_s2_m2 * v * v + coulomb_n
    v_nl = sim.amplifier.no_load_speed_m_s
    headroom = 1.0 - v / v_nl if v_nl else 1.0
    return FOLLOW_MARGIN * resist_n / (sim.amplifier.limit_v * headroom)


def draw_stage(seed: int) -> Stage:
    """Draw one stage of the family.

    Parameters
    ----------
    seed : int
        Seed of ``numpy.random.default_rng``; the same seed gives the same stage.

    Returns
    -------
    Stage
    """
    rng = np.random.default_rng(seed)

    def u(name: str) -> float:
        lo, hi = RANGES[name]
        return float(rng.uniform(lo, hi))

    m_t = u("tip_mass_kg")
    f_hz = u("tip_freq_hz")
    zeta = u("tip_zeta")
    m_b = u("m_b")
    ratio = u("k_m_ratio")
    b_b = u("b_b")
    coulomb = u("coulomb_n")
    k_t = m_t * (2.0 * math.pi * f_hz) ** 2
    b_t = 2.0 * zeta * math.sqrt(k_t * m_t)
    defaults = SimParams()
    k_m_drawn = ratio * SEED_KM_PER_KG * m_b
    k_m_min = _min_k_m(b_b, coulomb, defaults.friction, defaults)
    k_m = max(k_m_drawn, k_m_min)
    truth = {
        "m_b": m_b,
        "b_b": b_b,
        "b_t": b_t,
        "k_t": k_t,
        "k_m": k_m,
        "tip_mass_kg": m_t,
        "tip_freq_hz": f_hz,
        "tip_zeta": zeta,
        "coulomb_n": coulomb,
        "stiction_n": STICTION_RATIO * coulomb,
        "k_m_ratio": k_m / (SEED_KM_PER_KG * m_b),
        "k_m_raised": k_m > k_m_drawn,
    }
    loads = tuple(m_t * f for f in LOAD_FACTORS)
    return Stage(
        seed=seed,
        truth=truth,
        verify_loads_kg=loads,
        mode_loads_kg=(loads[0], loads[-1]),
        name=f"family-{seed}",
    )


def draw_stages(count: int, first_seed: int = 0) -> list[Stage]:
    """``count`` stages with seeds ``first_seed``, ``first_seed + 1``, ..."""
    return [draw_stage(first_seed + i) for i in range(count)]
