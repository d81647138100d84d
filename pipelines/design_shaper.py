"""Shaper design from identified modes of one or several runs (e.g. unloaded and loaded).

The seed's reasoning, made a rule. Modes measured in several runs (tip loads)
that lie close in frequency are one physical mode that moves with the load: a
*family*. Its measured members span a band (widened by each measurement's
uncertainty); the shaper must keep the residual vibration V ≤ ``v_tol`` over that
whole band. Within a family:

1. Every measured condition that is needed gets its own zero-vibration shaper
   (ZV-family: zero V at the measured frequency), convolved with the others;
   a condition already inside the others' V ≤ v_tol band is not needed.
2. The reference condition (the first run: "this frequency was well known and
   not expected to change") gets the cheapest method whose insensitivity covers
   its own measurement uncertainty — usually ZV.
3. The other conditions, farthest from the reference first, get the cheapest
   method (by duration) for which the convolved shaper covers the band — the
   seed's "ZVD at the loaded mode because it was desired that the system be
   robust to variable tip loads". When even the ladder's most robust method
   leaves V > v_tol between the conditions, ZVs are added where V peaks.

For the seed's Table 3 (2.500 Hz / ζ 0.0178 unloaded, 1.829 Hz / ζ 0.0582 loaded)
this yields ZV at 2.500 Hz ⊗ ZVD at 1.829 Hz, the seed's 747 ms shaper: ZV ⊗ ZV
leaves ~6 % between the two modes. A single robust shaper at the band centre
(EI) would be shorter but leaves V = v_tol, not zero, at both measured loads;
the explanation says so.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from common.errors import ValidationError
from common.schemas import ModeSpec, ShaperFile
from common.shapers import ImpulseSequence, convolve, design_mode, residual_vibration

__all__ = [
    "LADDER",
    "MeasuredMode",
    "ShaperDesign",
    "design_shaper_from_modes",
]

#: Zero-vibration methods in order of duration (0.5, 1, 1.5 damped periods).
LADDER = ("zv", "zvd", "zvdd")
#: Alternatives considered for one shaper at the centre of a family's band.
_SINGLE_ALTERNATIVES = ("zv", "zvd", "ei", "zvdd", "2hump-ei", "3hump-ei")
_GRID_POINTS = 201
_MAX_FILL = 4  # extra ZVs placed where V peaks when the ladder's best is not enough


@dataclass(frozen=True)
class MeasuredMode:
    """One identified mode of one run.

    Attributes
    ----------
    damped_freq_hz : float
        Damped frequency [Hz] (what a period measurement gives).
    zeta : float
        Damping ratio [-].
    freq_tol : float
        Relative uncertainty of the frequency [-] (0.02: ±2 %).
    source : str
        Where it came from (run id, "unloaded", ...), for the explanation.
    """

    damped_freq_hz: float
    zeta: float
    freq_tol: float = 0.02
    source: str = ""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.damped_freq_hz) and self.damped_freq_hz > 0):
            raise ValidationError(
                f"damped_freq_hz = {self.damped_freq_hz} must be > 0", field="damped_freq_hz"
            )
        if not (math.isfinite(self.zeta) and 0 <= self.zeta < 1):
            raise ValidationError(f"zeta = {self.zeta} must be in [0, 1)", field="zeta")
        if not (math.isfinite(self.freq_tol) and 0 <= self.freq_tol < 0.5):
            raise ValidationError(
                f"freq_tol = {self.freq_tol} must be in [0, 0.5)", field="freq_tol"
            )

    @property
    def freq_hz(self) -> float:
        """Undamped natural frequency [Hz]."""
        return ModeSpec.natural_from_damped(self.damped_freq_hz, self.zeta)


@dataclass(frozen=True)
class ShaperDesign:
    """Outcome of :func:`design_shaper_from_modes`.

    ``shaper`` is ready for ``lsctl deploy``; ``explanation`` says why each method
    was chosen; ``families`` holds per family the band [Hz], the worst V over it
    and the chosen modes.
    """

    shaper: ShaperFile
    explanation: str
    families: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        """JSON form: ``{"shaper": {...file...}, "duration_s", "families", "explanation"}``."""
        from common.shapers import design_shaper

        return {
            "shaper": self.shaper.model_dump(mode="json", exclude_defaults=True),
            "duration_s": design_shaper(self.shaper).duration_s,
            "families": self.families,
            "explanation": self.explanation,
        }


def _as_mode(m: MeasuredMode | Mapping, source: str, freq_tol: float) -> MeasuredMode:
    if isinstance(m, MeasuredMode):
        return m
    if "damped_freq_hz" in m and m["damped_freq_hz"] is not None:
        fd = float(m["damped_freq_hz"])
    elif "freq_hz" in m:
        fd = ModeSpec.damped_from_natural(float(m["freq_hz"]), float(m["zeta"]))
    else:
        raise ValidationError("a mode needs damped_freq_hz or freq_hz", field="damped_freq_hz")
    return MeasuredMode(
        fd, float(m["zeta"]), float(m.get("freq_tol", freq_tol)), str(m.get("source", source))
    )


def _families(runs: list[list[MeasuredMode]], group_ratio: float) -> list[list[MeasuredMode]]:
    """Group modes of different runs that lie within ``group_ratio`` of each other."""
    families: list[list[MeasuredMode]] = []
    for run_index, run in enumerate(runs):
        taken: set[int] = set()
        for mode in sorted(run, key=lambda m: m.freq_hz):
            best, best_dist = None, math.inf
            for k, fam in enumerate(families):
                if k in taken or any(getattr(m, "_run", None) == run_index for m in fam):
                    continue
                centre = math.exp(np.mean([math.log(m.freq_hz) for m in fam]))
                dist = abs(math.log(mode.freq_hz / centre))
                if dist <= math.log(group_ratio) and dist < best_dist:
                    best, best_dist = k, dist
            object.__setattr__(mode, "_run", run_index)
            if best is None:
                families.append([mode])
                taken.add(len(families) - 1)
            else:
                families[best].append(mode)
                taken.add(best)
    return families


def _band(members: list[MeasuredMode]) -> tuple[np.ndarray, np.ndarray]:
    """Grid of natural frequencies [Hz] spanning the family (with tolerances) and ζ on it
    (interpolated between members, constant beyond)."""
    lo = min(m.freq_hz * (1 - m.freq_tol) for m in members)
    hi = max(m.freq_hz * (1 + m.freq_tol) for m in members)
    f = np.linspace(lo, hi, _GRID_POINTS)
    ordered = sorted(members, key=lambda m: m.freq_hz)
    zeta = np.interp(f, [m.freq_hz for m in ordered], [m.zeta for m in ordered])
    return f, zeta


def _worst_v(seq: ImpulseSequence, f: np.ndarray, zeta: np.ndarray) -> float:
    """Largest V(ω, ζ) over paired grids of natural frequency [Hz] and ζ (the formula of
    common.shapers.sensitivity, vectorised over ζ as well)."""
    return float(np.max(_v_grid(seq, f, zeta)))


def _v_grid(seq: ImpulseSequence, f: np.ndarray, zeta: np.ndarray) -> np.ndarray:
    w = 2 * np.pi * np.asarray(f)[:, None]
    z = np.asarray(zeta)[:, None]
    t, a = seq.times_s[None, :], seq.amplitudes[None, :]
    decay = np.exp(z * w * (t - seq.duration_s))
    wd = w * np.sqrt(1 - z**2)
    c = np.sum(a * decay * np.cos(wd * t), axis=1)
    s = np.sum(a * decay * np.sin(wd * t), axis=1)
    return np.hypot(c, s)


def _spec(method: str, mode: MeasuredMode, v_tol: float) -> ModeSpec:
    extra = {"v_tol": v_tol} if method in ("ei", "2hump-ei", "3hump-ei") else {}
    fd, zeta = round(mode.damped_freq_hz, 6), round(mode.zeta, 6)
    return ModeSpec(method=method, damped_freq_hz=fd, zeta=zeta, **extra)


def _seq(specs: list[ModeSpec]) -> ImpulseSequence:
    return convolve(*(design_mode(s) for s in specs))


def _design_family(
    members: list[MeasuredMode], v_tol: float, ladder: Sequence[str]
) -> tuple[list[ModeSpec], list[str], dict]:
    ref = members[0]
    lines: list[str] = []
    f_ref, z_ref = _band([ref])
    specs: list[ModeSpec] = []
    for method in ladder:
        cand = [_spec(method, ref, v_tol)]
        if _worst_v(_seq(cand), f_ref, z_ref) <= v_tol:
            specs = cand
            break
    if not specs:
        specs = [_spec(ladder[-1], ref, v_tol)]
    lines.append(
        f"{specs[0].method.upper()} at {ref.damped_freq_hz:.4g} Hz (ζ {ref.zeta:.4g}"
        f"{', ' + ref.source if ref.source else ''}): the reference condition; the cheapest "
        f"method whose V ≤ {v_tol:g} covers its ±{100 * ref.freq_tol:.3g} % uncertainty."
    )
    f_all, z_all = _band(members)
    others = sorted(members[1:], key=lambda m: -abs(math.log(m.freq_hz / ref.freq_hz)))
    for mode in others:
        f_mode, z_mode = _band([mode])
        if _worst_v(_seq(specs), f_mode, z_mode) <= v_tol:
            lines.append(
                f"{mode.damped_freq_hz:.4g} Hz ({mode.source or 'measured'}) is already inside "
                f"the V ≤ {v_tol:g} band of the shaper so far: no shaper of its own."
            )
            continue
        tried = []
        chosen = None
        for method in ladder:
            cand = [*specs, _spec(method, mode, v_tol)]
            worst = _worst_v(_seq(cand), f_all, z_all)
            tried.append(f"{method.upper()} leaves {100 * worst:.2g} %")
            if worst <= v_tol:
                chosen = cand
                break
        specs = chosen or [*specs, _spec(ladder[-1], mode, v_tol)]
        lines.append(
            f"{specs[-1].method.upper()} at {mode.damped_freq_hz:.4g} Hz (ζ {mode.zeta:.4g}"
            f"{', ' + mode.source if mode.source else ''}): the band "
            f"{f_all[0]:.3g}–{f_all[-1]:.3g} Hz between the conditions must stay below "
            f"V = {v_tol:g}; " + "; ".join(tried) + "."
        )
    seq = _seq(specs)
    for _ in range(_MAX_FILL):
        v = _v_grid(seq, f_all, z_all)
        if np.max(v) <= v_tol:
            break
        k = int(np.argmax(v))
        fd = ModeSpec.damped_from_natural(float(f_all[k]), float(z_all[k]))
        fill = MeasuredMode(fd, float(z_all[k]), 0.0, "fill")
        specs = [*specs, _spec(ladder[0], fill, v_tol)]
        lines.append(
            f"{ladder[0].upper()} added at {fill.damped_freq_hz:.4g} Hz between the conditions, "
            f"where V still peaked at {100 * float(np.max(v)):.2g} %."
        )
        seq = _seq(specs)
    worst = _worst_v(seq, f_all, z_all)
    info = {
        "band_hz": [float(f_all[0]), float(f_all[-1])],
        "spread_pct": 100 * (f_all[-1] - f_all[0]) / math.sqrt(f_all[0] * f_all[-1]),
        "worst_v": worst,
        "members": [
            {"damped_freq_hz": m.damped_freq_hz, "zeta": m.zeta, "source": m.source}
            for m in members
        ],
        "modes": [s.model_dump(mode="json", exclude_none=True) for s in specs],
        "duration_s": seq.duration_s,
    }
    if len(members) > 1:
        alt = _single_alternative(f_all, z_all, v_tol)
        if alt is not None:
            method, centre, dur, v_meas = alt
            info["single_alternative"] = {"method": method, "freq_hz": centre, "duration_s": dur}
            if dur < seq.duration_s:
                lines.append(
                    f"One {method.upper()} at the band centre {centre:.3g} Hz would take "
                    f"{1000 * dur:.0f} ms instead of {1000 * seq.duration_s:.0f} ms, but leaves "
                    f"up to {100 * v_meas:.2g} % at the measured conditions instead of zero."
                )
    if worst > v_tol:
        lines.append(
            f"Warning: even {ladder[-1].upper()} leaves {100 * worst:.2g} % somewhere in the band."
        )
    return specs, lines, info


def _single_alternative(
    f: np.ndarray, zeta: np.ndarray, v_tol: float
) -> tuple[str, float, float, float] | None:
    centre = float(math.sqrt(f[0] * f[-1]))
    z_c = float(np.interp(centre, f, zeta))
    for method in _SINGLE_ALTERNATIVES:
        extra = {"v_tol": v_tol} if "ei" in method else {}
        try:
            seq = design_mode(ModeSpec(method=method, freq_hz=centre, zeta=z_c, **extra))
        except ValidationError:
            continue
        if _worst_v(seq, f, zeta) <= v_tol * (1 + 1e-6):
            v_ends = max(
                float(residual_vibration(seq, f[0], zeta[0])),
                float(residual_vibration(seq, f[-1], zeta[-1])),
            )
            return method, centre, seq.duration_s, v_ends
    return None


def design_shaper_from_modes(
    runs: Sequence[Sequence[MeasuredMode | Mapping]],
    *,
    name: str = "designed",
    v_tol: float = 0.05,
    freq_tol: float = 0.02,
    group_ratio: float = 2.0,
    ladder: Sequence[str] = LADDER,
    sources: Sequence[str] | None = None,
) -> ShaperDesign:
    """A multi-mode shaper for the modes identified in one or several runs.

    Parameters
    ----------
    runs : sequence of sequences of MeasuredMode or dict
        Per run (the first is the reference, e.g. unloaded), its modes; dicts take
        ``damped_freq_hz`` (or ``freq_hz``) [Hz], ``zeta``, optional ``freq_tol``.
    name : str
        Name of the shaper file.
    v_tol : float
        Tolerable residual vibration over each family's band [-] (0.05: 5 %).
    freq_tol : float
        Default relative uncertainty of a measured frequency [-].
    group_ratio : float
        Modes of different runs within this frequency ratio are one family.
    ladder : sequence of str
        Candidate methods, cheapest first (zero-vibration methods).
    sources : sequence of str, optional
        Labels of the runs ("unloaded", run ids) for the explanation.

    Returns
    -------
    ShaperDesign
        The shaper file, the explanation, per-family details.

    Raises
    ------
    ValidationError
        No modes, or a mode out of range.
    """
    if not 0 < v_tol < 1:
        raise ValidationError(f"v_tol = {v_tol} must be in (0, 1)", field="v_tol")
    labels = list(sources) if sources is not None else [f"run {i + 1}" for i in range(len(runs))]
    parsed = [
        [_as_mode(m, labels[i] if i < len(labels) else "", freq_tol) for m in run]
        for i, run in enumerate(runs)
    ]
    parsed = [
        [
            m if m.source else MeasuredMode(m.damped_freq_hz, m.zeta, m.freq_tol, labels[i])
            for m in run
        ]
        for i, run in enumerate(parsed)
    ]
    if not any(parsed):
        raise ValidationError("no modes to design a shaper for", field="runs")
    families = _families(parsed, group_ratio)
    all_specs: list[ModeSpec] = []
    lines: list[str] = []
    infos: list[dict] = []
    for k, fam in enumerate(families):
        specs, fam_lines, info = _design_family(fam, v_tol, ladder)
        all_specs += specs
        head = (
            f"Mode family {k + 1}: "
            + ", ".join(f"{m.damped_freq_hz:.4g} Hz ({m.source})" for m in fam)
            + (f", spread {info['spread_pct']:.3g} % with uncertainties" if len(fam) > 1 else "")
            + "."
        )
        lines += [head, *("  " + s for s in fam_lines)]
        infos.append(info)
    shaper = ShaperFile(
        name=name,
        modes=all_specs,
        description=f"designed by lsctl analyze design-shaper (v_tol {v_tol:g})",
    )
    duration = _seq(all_specs).duration_s
    lines.append(
        f"Shaper '{name}': "
        + " ⊗ ".join(f"{s.method.upper()}" for s in all_specs)
        + f", {len(_seq(all_specs).times_s)} impulses over {1000 * duration:.0f} ms."
    )
    return ShaperDesign(shaper, "\n".join(lines), infos)
