"""The fitting engine of :mod:`pipelines.sysid.linear`: bounded least squares, fit quality,
confidence intervals and the identifiable combinations (see that module's docstring).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from threadpoolctl import threadpool_limits

from common.errors import ValidationError
from common.lab_defaults import UNLOADED_TIP_MASS_KG
from common.models import FlexibleParams, MassDamperParams, PlantParams
from common.schemas import PlantFile
from pipelines.sysid.bounds import bounds_hit, describe_hits

__all__ = [
    "FLEXIBLE_KEYS",
    "MASS_DAMPER_KEYS",
    "FitProblem",
    "SysIdResult",
    "check_keys",
    "finish_result",
    "make_params",
    "merge_bounds",
    "solve",
]

FLEXIBLE_KEYS = ("m_b", "m_t", "b_b", "b_t", "k_t", "k_m")
MASS_DAMPER_KEYS = ("m", "b", "k_m")

_Z95 = 1.959963984540054
_FIX_EXAMPLE = {"flexible-two-mass": "m_t=1.481", "mass-damper": "m=13"}
_SCALED = {
    "flexible-two-mass": "all masses, dampings, the stiffness and k_m",
    "mass-damper": "m, b and k_m",
}


@dataclass(frozen=True)
class SysIdResult:
    """Outcome of an identification.

    Attributes
    ----------
    model : str
        ``"flexible-two-mass"`` or ``"mass-damper"`` (as in a plant file), or
        ``"flexible-nl"`` (the gray-box model of :mod:`pipelines.sysid.nonlinear`).
    params : dict
        Physical parameters (SI, plant-file keys); without a fixed parameter
        their common scale is not identified (see ``scale_source``).
    scale_source : str
        ``"fixed m_t"`` (etc.) when a parameter was fixed, ``"bounds"`` when the
        physical values are the optimiser's point on the unidentified scale,
        inside the bounds.
    fixed : dict
        Parameters held fixed by the user.
    identifiable : dict
        The combinations the data determine: each parameter divided by ``k_m``.
    confidence_95 : dict
        ``name -> [low, high]`` for the identifiable combinations and, when a
        parameter is fixed, for the other physical parameters.
    fit : dict
        ``cost`` (sum of squared residuals [m²], the appendix's ``F``),
        ``nrmse`` (‖r‖/‖y − ȳ‖), ``r2`` (1 − nrmse²), ``rmse_m``, ``n_samples``,
        ``nfev``, ``success``, ``message``, and ``constraint_residual_hz`` when
        a frequency constraint was given.
    modes : list of dict
        Closed-loop modes of the identified model with the controller,
        ``{"freq_hz", "damped_freq_hz", "zeta"}`` ascending (scale-free).
    notes : list of str
        Human-readable remarks (which combinations were identified, bounds hit).
    scale_interval_k_m : tuple, optional
        Without a fixed parameter, the k_m range [N/V] the bounds allow.
    per_run : list of dict, optional
        A joint fit over runs (``flexible-nl``): per run ``run_id``, ``m_t``,
        ``nrmse``, the initial tip state and the closed-loop modes.
    """

    model: str
    params: dict[str, float]
    scale_source: str
    fixed: dict[str, float]
    identifiable: dict[str, float]
    confidence_95: dict[str, list[float]]
    fit: dict
    modes: list[dict]
    notes: list[str] = field(default_factory=list)
    scale_interval_k_m: tuple[float, float] | None = None
    per_run: list[dict] | None = None

    def as_dict(self) -> dict:
        """The ``--json`` shape: ``{"model", "params", "fit", "identifiable", ...}``.

        JSON-safe: a non-finite number (an unbounded interval's end, the no-load
        speed of an amplifier with no back-EMF line) is None.
        """
        out = {
            "model": self.model,
            "params": self.params,
            "scale_source": self.scale_source,
            "fixed": self.fixed,
            "fit": self.fit,
            "identifiable": self.identifiable,
            "confidence_95": self.confidence_95,
            "modes": self.modes,
            "notes": self.notes,
        }
        if self.scale_interval_k_m is not None:
            out["scale_interval_k_m"] = list(self.scale_interval_k_m)
        if self.per_run is not None:
            out["per_run"] = self.per_run
        return _json_safe(out)

    def plant_file(self, name: str = "identified", description: str = "") -> PlantFile:
        """The identified model as a ``kind: plant`` document.

        Without a fixed parameter the file's scale is the optimiser's point: it
        simulates the same closed loop, but its masses are not measured ones.
        """
        text = description or f"identified by lsctl sysid (scale: {self.scale_source})"
        if self.model == "flexible-nl":
            # eq. (3)'s parameters at the first run's tip mass; the friction and the
            # back-EMF line are in the description (a plant file's model is linear)
            lin = {k: self.params[k] for k in ("m_b", "b_b", "b_t", "k_t", "k_m")}
            lin["m_t"] = float((self.per_run or [{}])[0].get("m_t", UNLOADED_TIP_MASS_KG))
            extra = ", ".join(
                f"{k} {self.params[k]:.6g}"
                for k in ("coulomb_n", "viscous_quadratic_n_s2_m2", "no_load_speed_m_s")
            )
            text = description or f"identified by lsctl sysid --model flexible-nl ({extra})"
            return PlantFile(name=name, model="flexible-two-mass", params=lin, description=text)
        return PlantFile(name=name, model=self.model, params=self.params, description=text)


def _json_safe(obj):
    """Non-finite floats (an unbounded end, an ideal amplifier's no-load speed) → None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def make_params(model: str, values: Mapping[str, float]) -> PlantParams:
    """The parameter set of ``model`` (``"flexible-two-mass"``/``"mass-damper"``), SI."""
    if model == "flexible-two-mass":
        return FlexibleParams(**{k: float(values[k]) for k in FLEXIBLE_KEYS})
    return MassDamperParams(**{k: float(values[k]) for k in MASS_DAMPER_KEYS})


def check_keys(keys: tuple[str, ...], given: Mapping[str, object], what: str) -> None:
    """Raise ``ValidationError`` naming any key of ``given`` not in ``keys``."""
    unknown = [k for k in given if k not in keys]
    if unknown:
        raise ValidationError(
            f"unknown {what} parameter(s) {unknown}; the model takes {list(keys)}", field=what
        )


# --------------------------------------------------------------------------- the fit engine


@dataclass(frozen=True)
class FitProblem:
    """One identification: model, simulator, data [m], fixed values, bounds, start.

    ``penalty(params)`` returns a relative constraint violation (dimensionless);
    its residual row is ``penalty_weight · √SS_tot · penalty``.
    """

    model: str
    keys: tuple[str, ...]
    simulate: Callable[[PlantParams], np.ndarray]
    y_m: np.ndarray
    fix: dict[str, float]
    bounds: dict[str, tuple[float, float]]
    x0: dict[str, float]
    penalty: Callable[[PlantParams], float] | None = None  # relative violation
    penalty_weight: float = 100.0


def solve(prob: FitProblem, max_nfev: int) -> tuple[dict, dict, list[str], np.ndarray, float]:
    """Bounded least squares on the non-fixed parameters.

    Returns (full parameter dict, fit dict, free names, Jacobian, residual variance).
    Without a fixed parameter the problem has one flat direction (the common
    scale); the trust-region solver (SVD-based steps) copes with it, and the
    bounds pick the point on it, exactly as in the appendix's ``fmincon`` call.
    """
    held = dict(prob.fix)
    free = [k for k in prob.keys if k not in held]
    if not free:
        raise ValidationError("every parameter is fixed; nothing to identify", field="fix")
    lo = np.array([prob.bounds[k][0] for k in free])
    hi = np.array([prob.bounds[k][1] for k in free])
    x0 = np.array([prob.x0[k] for k in free])
    if np.any(lo > hi):
        raise ValidationError(f"bounds are empty for {free}", field="bounds")
    # keep the start strictly inside so the trust region can move both ways
    span = hi - lo
    x0 = np.where(np.isfinite(span), np.clip(x0, lo + 1e-6 * span, hi - 1e-6 * span), x0)

    y = prob.y_m
    ss_tot = float(np.sum((y - y.mean()) ** 2)) or 1.0

    def full_of(x: np.ndarray) -> dict[str, float]:
        d = dict(held)
        d.update(zip(free, (float(v) for v in x), strict=True))
        return d

    weight = [0.0]

    def residual(x: np.ndarray) -> np.ndarray:
        p = make_params(prob.model, full_of(x))
        r = prob.simulate(p) - y
        if prob.penalty is None:
            return r
        return np.append(r, weight[0] * math.sqrt(ss_tot) * prob.penalty(p))

    # a stiff penalty from the start costs ~2.5x the simulations: continue from w = 1
    schedule = [0.0]
    if prob.penalty is not None:
        schedule = [min(1.0, prob.penalty_weight)]
        if prob.penalty_weight > 1.0:
            schedule.append(prob.penalty_weight)
    nfev = 0
    # thousands of 5x5 products: OpenBLAS threads only add wake-up latency (ms on a busy box)
    with threadpool_limits(1, user_api="blas"):
        for w in schedule:
            weight[0] = w
            res = least_squares(
                residual, x0, bounds=(lo, hi), method="trf", x_scale="jac",
                max_nfev=max_nfev, ftol=1e-12, xtol=1e-12, gtol=1e-12,
            )  # fmt: skip
            x0 = res.x
            nfev += res.nfev
    full = full_of(res.x)
    r_data = res.fun[: y.size]
    sse = float(r_data @ r_data)
    n = y.size
    n_identifiable = len(free) if held else len(free) - 1
    s2 = sse / max(n - n_identifiable, 1)
    nrmse = math.sqrt(sse / ss_tot)
    hit = bounds_hit(full, prob.bounds, free, rel_tol=1e-9)
    fit = {
        "cost": sse,
        "nrmse": nrmse,
        "r2": 1.0 - nrmse**2,
        "rmse_m": math.sqrt(sse / n),
        "n_samples": int(n),
        "nfev": int(nfev),
        "success": bool(res.success),
        "message": str(res.message),
        "at_bounds": describe_hits(hit, prob.bounds),
        "bounds_hit": hit,
        "bounds": {k: list(prob.bounds[k]) for k in free},
    }
    return full, fit, free, np.asarray(res.jac), s2


def finish_result(
    prob: FitProblem,
    full: dict[str, float],
    fit: dict,
    free: list[str],
    J: np.ndarray,
    s2: float,
    modes_fn: Callable[[PlantParams], list[dict]],
) -> SysIdResult:
    """Identifiable ratios, 95 % intervals, scale notes and modes of a solved problem."""
    combo_keys = [k for k in prob.keys if k != "k_m"]
    identifiable = {f"{k}/k_m": full[k] / full["k_m"] for k in combo_keys}
    conf: dict[str, list[float]] = {}
    notes: list[str] = []
    scale_interval = None

    def interval(value: float, var: float) -> list[float]:
        half = _Z95 * math.sqrt(max(var, 0.0))
        return [value - half, value + half]

    if prob.fix:
        cov = s2 * np.linalg.pinv(J.T @ J)
        held = dict(prob.fix)

        def combos_of(x: np.ndarray) -> np.ndarray:
            d = dict(held)
            d.update(zip(free, x, strict=True))
            return np.array([d[k] / d["k_m"] for k in combo_keys])

        x = np.array([full[k] for k in free])
        G = np.empty((len(combo_keys), len(free)))
        for j in range(len(free)):
            h = 1e-6 * max(abs(x[j]), 1e-9)
            xp, xm = x.copy(), x.copy()
            xp[j] += h
            xm[j] -= h
            G[:, j] = (combos_of(xp) - combos_of(xm)) / (2 * h)
        cov_c = G @ cov @ G.T
        for j, k in enumerate(free):
            conf[k] = interval(full[k], cov[j, j])
        names = ", ".join(f"{k}={v:g}" for k, v in prob.fix.items())
        scale_source = "fixed " + ", ".join(prob.fix)
        notes.append(f"physical parameters from the identified ratios with {names} fixed")
    else:
        # the response depends on the ratios only: with k_m held, dp = k_m dr
        idx = [free.index(k) for k in combo_keys]
        Jr = J[:, idx] * full["k_m"]
        cov_c = s2 * np.linalg.pinv(Jr.T @ Jr)
        lo_s, hi_s = 0.0, math.inf
        for k in prob.keys:
            ratio = full[k] / full["k_m"]
            if ratio > 0:
                lo_s = max(lo_s, prob.bounds[k][0] / ratio)
                hi_s = min(hi_s, prob.bounds[k][1] / ratio)
        scale_source = "bounds"
        scale_interval = (lo_s, hi_s)
        notes.append(
            "no parameter fixed: the data determine only the ratios "
            + ", ".join(identifiable)
            + f" (a common scale of {_SCALED[prob.model]} is "
            f"unobservable); fix one (e.g. --fix {_FIX_EXAMPLE[prob.model]}) for physical values"
        )
        notes.append(
            f"params are the optimiser's point on that scale, k_m = {full['k_m']:.6g} N/V, "
            f"one of k_m in [{lo_s:.6g}, {hi_s:.6g}] the bounds allow; not identified"
        )
    for i, k in enumerate(combo_keys):
        name = f"{k}/k_m"
        conf[name] = interval(identifiable[name], cov_c[i, i])
    if fit["at_bounds"]:
        notes.append(
            "at a bound: " + "; ".join(fit["at_bounds"]) + " (confidence intervals there are "
            "rough; widen it with --bound NAME=LO:HI)"
        )
    return SysIdResult(
        model=prob.model,
        params={k: float(full[k]) for k in prob.keys},
        scale_source=scale_source,
        fixed=dict(prob.fix),
        identifiable=identifiable,
        confidence_95=conf,
        fit=fit,
        modes=modes_fn(make_params(prob.model, full)),
        notes=notes,
        scale_interval_k_m=scale_interval,
    )


def merge_bounds(keys, defaults, bounds) -> dict[str, tuple[float, float]]:
    """``defaults`` with the user's ``bounds`` (``name -> (low, high)``) laid over them."""
    merged = dict(defaults)
    if bounds:
        check_keys(keys, bounds, "bounds")
        for k, (a, b) in bounds.items():
            if not a <= b:
                raise ValidationError(f"bounds.{k} = [{a}, {b}] must have low <= high", field=k)
            merged[k] = (float(a), float(b))
    return merged
