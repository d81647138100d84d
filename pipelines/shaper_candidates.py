"""Shaper candidates from a model's closed-loop modes at every load (the model-based
choice of ``lsctl tune``, :mod:`pipelines.shaper_choice`).

The closed loop at every load gives its oscillatory modes (the appendix's
``eig(d2c(feedback(Cz*Gz, 1, 1, 1)))``). The mode whose eigenvector deflects the tip
most against the base is the *tip* mode; the others are *rigid-body* modes (the base
swinging on the controller's stiffness, the tip following). The candidates cover the
spread of those modes over the loads (see :func:`candidate_shapers`), and the seed's
ZV ⊗ ZVD at measured free-response modes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from common.controllers import DiscreteTF
from common.errors import LsctlError
from common.models import Mode, closed_loop, modes_from_poles, plant_discrete
from common.schemas import ModeSpec, ShaperFile
from common.shapers import METHODS, validate_shaper
from pipelines.shaper_prediction import linear_params

__all__ = [
    "BAND_MARGIN",
    "CHOICE_METRICS",
    "MAX_JOINT_BAND_RATIO",
    "MAX_SHAPED_ZETA",
    "SI_V_TOL",
    "Candidate",
    "LoadModes",
    "candidate_shapers",
    "load_modes",
]

#: Oscillatory closed-loop modes damped more than this are not shaped for [-].
MAX_SHAPED_ZETA = 0.9
#: Tolerance of the SI candidates [-] (a 96 % target leaves 4 %). Tighter ones were
#: never the shortest to meet it on the stages tried, and cost up to 20 s of SLSQP.
SI_V_TOL = 0.04
#: An SI over every mode (tip and rigid-body together) only when they lie this close
#: (high/low); farther apart, a convolution of one shaper per mode is shorter.
MAX_JOINT_BAND_RATIO = 1.8
#: Relative widening of a mode band on each side (the model's own uncertainty) [-].
BAND_MARGIN = 0.03
#: What the target reduction is checked on (see :func:`pipelines.shaper_choice.choose_shaper`).
CHOICE_METRICS = ("seed", "two-sided", "both")

# --------------------------------------------------------------------------- modes


@dataclass(frozen=True)
class LoadModes:
    """Closed-loop modes at one tip mass.

    Attributes
    ----------
    tip_mass_kg : float
    tip : Mode or None
        The mode with the largest tip-against-base participation [Hz, -].
    rigid : tuple of Mode
        The other oscillatory modes (rigid-body: base and tip together).
    tip_participation : tuple of float
        Per oscillatory mode (ascending frequency): |tip − base| / |base| of its
        eigenvector [-].
    """

    tip_mass_kg: float
    tip: Mode | None
    rigid: tuple[Mode, ...]
    tip_participation: tuple[float, ...]

    def as_dict(self) -> dict:
        """JSON form."""
        return {
            "tip_mass_kg": self.tip_mass_kg,
            "tip": None if self.tip is None else self.tip.as_dict(),
            "rigid": [m.as_dict() for m in self.rigid],
            "tip_participation": list(self.tip_participation),
        }


def load_modes(
    params: Mapping[str, float], controller: DiscreteTF, tip_mass_kg: float
) -> LoadModes:
    """Closed-loop modes at one tip mass, split into the tip mode and rigid-body modes.

    Parameters
    ----------
    params : mapping
        ``m_b`` [kg], ``b_b`` [N·s/m], ``b_t`` [N·s/m], ``k_t`` [N/m], ``k_m`` [N/V].
    controller : DiscreteTF
        The deployed controller (its rate is the loop's) [V/m].
    tip_mass_kg : float
        Tip mass [kg].

    Returns
    -------
    LoadModes
    """
    p = linear_params(params, tip_mass_kg)
    cl = closed_loop(plant_discrete(p, controller.sample_rate_hz), controller)
    lam, vec = np.linalg.eig(cl.A)
    found = []
    for i, z in enumerate(lam):
        if z.imag <= 1e-9 * max(1.0, abs(z)):
            continue
        (mode,) = modes_from_poles(np.array([z, z.conjugate()]), cl.dt_s).modes
        base, tip = cl.C[0] @ vec[:, i], cl.C[1] @ vec[:, i]
        found.append((mode, float(abs(tip - base) / max(abs(base), 1e-300))))
    found.sort(key=lambda pair: pair[0].freq_hz)
    shaped = [(m, r) for m, r in found if 0.0 < m.zeta < MAX_SHAPED_ZETA]
    tip = max(shaped, key=lambda pair: pair[1])[0] if shaped else None
    rigid = tuple(m for m, _ in shaped if m is not tip)
    return LoadModes(float(tip_mass_kg), tip, rigid, tuple(r for _, r in found))


# --------------------------------------------------------------------------- candidates


@dataclass(frozen=True)
class Candidate:
    """One shaper considered, and its prediction at every load.

    Attributes
    ----------
    name : str
        What it is (``"si(tip, 4 %) x zv(rigid)"``).
    source : str
        ``"measured"`` (free responses) or ``"model"`` (closed-loop modes).
    shaper : ShaperFile
    duration_s : float
        Its duration [s] (the delay it adds to every move).
    residual_m : tuple of float
        Predicted residual vibration at each load, the seed's metric [m].
    reduction_pct : tuple of float
        Predicted reduction against the unshaped move at each load, the seed's
        metric [%].
    two_sided_residual_m, two_sided_reduction_pct : tuple of float
        The same with the largest |tip − final| after arrival [m], [%].
    robust_worst_pct : float or None
        Its worst reduction over the loads and the models ``model_tol`` away [%]
        (None: not evaluated; only candidates meeting the target on the model are).
    """

    name: str
    source: str
    shaper: ShaperFile
    duration_s: float
    residual_m: tuple[float, ...] = ()
    reduction_pct: tuple[float, ...] = ()
    two_sided_residual_m: tuple[float, ...] = ()
    two_sided_reduction_pct: tuple[float, ...] = ()
    robust_worst_pct: float | None = None

    @property
    def worst_reduction_pct(self) -> float:
        """The smallest reduction over the loads, the seed's metric [%]."""
        return min(self.reduction_pct) if self.reduction_pct else math.nan

    def worst(self, metric: str = "seed") -> float:
        """The smallest reduction over the loads by ``metric`` (:data:`CHOICE_METRICS`) [%]."""
        seed = self.worst_reduction_pct
        if metric == "seed":
            return seed
        two = min(self.two_sided_reduction_pct) if self.two_sided_reduction_pct else math.nan
        return two if metric == "two-sided" else min(seed, two)

    def as_dict(self, loads_kg: Sequence[float]) -> dict:
        """JSON form with per-load predictions."""
        return {
            "name": self.name,
            "source": self.source,
            "duration_s": self.duration_s,
            "modes": [m.model_dump(mode="json", exclude_none=True) for m in self.shaper.modes],
            "predicted": [
                {
                    "tip_mass_kg": float(m),
                    "residual_m": r,
                    "reduction_pct": p,
                    "two_sided_residual_m": r2,
                    "two_sided_reduction_pct": p2,
                }
                for m, r, p, r2, p2 in zip(
                    loads_kg,
                    self.residual_m,
                    self.reduction_pct,
                    self.two_sided_residual_m,
                    self.two_sided_reduction_pct,
                    strict=True,
                )
            ],
            "worst_reduction_pct": self.worst_reduction_pct,
            "robust_worst_pct": self.robust_worst_pct,
        }


def _band(modes: Sequence[Mode]) -> tuple[float, float, float]:
    """(low, high) undamped frequencies widened by BAND_MARGIN [Hz], and the mean ζ."""
    lo = min(m.freq_hz for m in modes) * (1 - BAND_MARGIN)
    hi = max(m.freq_hz for m in modes) * (1 + BAND_MARGIN)
    return lo, hi, float(np.mean([m.zeta for m in modes]))


def _spec(method: str, freq_hz: float, zeta: float, **kw) -> ModeSpec:
    return ModeSpec(method=method, freq_hz=freq_hz, zeta=zeta, **kw)


def _si(lo: float, hi: float, zeta: float, v_tol: float) -> ModeSpec | None:
    if hi / lo > 3.0 or zeta > METHODS["si"].zeta_max:
        return None
    return ModeSpec(method="si", band_hz=(lo, hi), zeta=zeta, v_tol=v_tol)


def _tip_parts(tips: Sequence[Mode]) -> list[tuple[str, list[ModeSpec]]]:
    lo, hi, zeta = _band(tips)
    centre = math.sqrt(lo * hi)
    parts = [
        ("zv(tip centre)", [_spec("zv", centre, zeta)]),
        ("zvd(tip centre)", [_spec("zvd", centre, zeta)]),
        ("ei(tip centre, 4 %)", [_spec("ei", centre, zeta, v_tol=0.04)]),
    ]
    if len(tips) > 1:
        parts.append(("zv per load's tip mode", [_spec("zv", m.freq_hz, m.zeta) for m in tips]))
    spec = _si(lo, hi, zeta, SI_V_TOL)
    if spec is not None:
        parts.append((f"si(tip band, {100 * SI_V_TOL:.0f} %)", [spec]))
    return parts


def candidate_shapers(
    modes: Sequence[LoadModes],
    measured_modes: Sequence[Mapping] | None = None,
    *,
    sample_rate_hz: float = 1000.0,
    shaper_name: str = "tuned",
) -> tuple[list[Candidate], list[str]]:
    """The shapers to compare (not yet predicted), and why any was dropped.

    Parameters
    ----------
    modes : sequence of LoadModes
        Closed-loop modes at every verification load.
    measured_modes : sequence of mapping, optional
        Free-response modes (``damped_freq_hz`` [Hz], ``zeta``), unloaded first and
        most loaded last, as ``lsctl tune`` measures them.
    sample_rate_hz : float
        Loop rate [Hz] (a candidate at or above Nyquist is dropped).
    shaper_name : str
        ``name`` of every candidate's file.

    Returns
    -------
    (list of Candidate, list of str)
        Candidates with their durations; one note per candidate refused by
        :func:`validate_shaper`.
    """
    tips = [m.tip for m in modes if m.tip is not None]
    rigid = [r for m in modes for r in m.rigid]
    every = [*tips, *rigid]
    raw: list[tuple[str, str, list[ModeSpec]]] = []
    rigid_parts: list[tuple[str, list[ModeSpec]]] = [("", [])]
    if rigid:
        lo, hi, zeta = _band(rigid)
        centre = math.sqrt(lo * hi)
        rigid_parts.append((" x zv(rigid)", [_spec("zv", centre, zeta)]))
        spec = _si(lo, hi, zeta, SI_V_TOL)
        if spec is not None:
            rigid_parts.append((f" x si(rigid band, {100 * SI_V_TOL:.0f} %)", [spec]))
    if measured_modes:
        first, last = measured_modes[0], measured_modes[-1]
        seed = [ModeSpec(method="zv", damped_freq_hz=first["damped_freq_hz"], zeta=first["zeta"])]
        name = "seed zv(unloaded)"
        if len(measured_modes) > 1:
            seed.append(
                ModeSpec(method="zvd", damped_freq_hz=last["damped_freq_hz"], zeta=last["zeta"])
            )
            name += " x zvd(loaded)"
        for suffix, extra in rigid_parts[:2]:
            raw.append(("measured", name + suffix, seed + extra))
    if tips:
        for tip_name, tip_specs in _tip_parts(tips):
            for suffix, extra in rigid_parts:
                raw.append(("model", tip_name + suffix, tip_specs + extra))
    if len(every) > len(tips):
        lo, hi, zeta = _band(every)
        spec = _si(lo, hi, zeta, SI_V_TOL) if hi / lo <= MAX_JOINT_BAND_RATIO else None
        if spec is not None:
            raw.append(("model", f"si(every mode, {100 * SI_V_TOL:.0f} %)", [spec]))
    out, dropped = [], []
    for source, name, specs in raw:
        try:
            shaper = ShaperFile(name=shaper_name, modes=specs, description=name)
            seq = validate_shaper(shaper, sample_rate_hz)
        except (LsctlError, ValueError) as err:
            dropped.append(f"{name}: {err}")
            continue
        out.append(Candidate(name, source, shaper, seq.duration_s))
    return out, dropped
