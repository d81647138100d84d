"""System identification of recorded run files (MCAP, CSV, Parquet).

Loads the run, picks the columns the model needs (``ref_m``/``base_m`` for the
flexible model's closed-loop ramp, ``u_v``/``base_m`` for the mass–damper's
open-loop step), finds the controller that was in the loop (the run's metadata,
else the given file, else the seed's PD) and the clamp (the run's deployed
limits' ``output_limit_v`` and the controller's), and calls :mod:`pipelines.sysid.linear`.

:func:`identify_runs` is the multi-run entry (``lsctl analyze sysid RUN [RUN ...]``):
the gray-box ``flexible-nl`` fit of :mod:`pipelines.sysid.nonlinear` jointly over runs,
each with its own known tip mass, and b_t from free responses when given.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Literal

import numpy as np

from common.controllers import DiscreteTF
from common.errors import ValidationError
from common.schemas import ControllerFile, load_document
from pipelines.sysid.linear import (
    SEED_CONTROLLER,
    SysIdResult,
    identify_flexible,
    identify_mass_damper,
)

__all__ = [
    "MODELS",
    "b_t_from_free_runs",
    "clamp_for_run",
    "controller_for_run",
    "identify_run",
    "identify_runs",
    "load_table",
    "parse_fix",
    "parse_tip_masses",
    "spring_decay",
]

ModelName = Literal["flexible", "mass-damper", "flexible-nl"]
#: The models ``lsctl analyze sysid --model`` takes.
MODELS = ("mass-damper", "flexible", "flexible-nl")


def load_table(path: str | Path):
    """A run as ``(DataFrame, metadata)``: ``pipelines.io.load_run`` when available.

    Falls back to reading CSV/Parquet with pandas (metadata empty), so the
    analysis works on plain tables too.

    Parameters
    ----------
    path : str or Path
        ``.mcap``, ``.csv`` or ``.parquet`` file.
    """
    import pandas as pd

    p = Path(path)
    if not p.exists():
        raise ValidationError(f"run file {str(p)!r} does not exist", field="path")
    try:
        from pipelines.io import load_run  # teammate's loader (MCAP and tables)
    except ImportError:
        load_run = None
    if load_run is not None:
        df, meta, _events = load_run(p)
        return df, dict(meta or {})
    suffix = p.suffix.lower()
    if suffix == ".csv":
        return pd.read_csv(p), {}
    if suffix in (".parquet", ".pq"):
        return pd.read_parquet(p), {}
    raise ValidationError(
        f"cannot read {p.name!r}: expected .csv or .parquet (MCAP needs pipelines.io)",
        field="path",
    )


def controller_for_run(meta: Mapping[str, str], controller_path: str | Path | None) -> tuple:
    """The controller in the loop: ``(DiscreteTF, source)``.

    The run's metadata (``controller`` YAML) wins, then ``controller_path``,
    then the seed's PD, eq. (2).
    """
    text = meta.get("controller") if meta else None
    if text:
        doc = load_document(text, expected_kind="controller")
        return DiscreteTF.from_file(doc), "run metadata"  # type: ignore[arg-type]
    if controller_path is not None:
        doc = load_document(Path(controller_path).read_text(), expected_kind="controller")
        assert isinstance(doc, ControllerFile)
        return DiscreteTF.from_file(doc), str(controller_path)
    return SEED_CONTROLLER, "seed PD, eq. (2)"


def parse_fix(items: list[str] | None) -> dict[str, float]:
    """``["m_t=1.481", ...]`` → ``{"m_t": 1.481}``."""
    out: dict[str, float] = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            out[name.strip()] = float(value)
        except ValueError:
            raise ValidationError(
                f"--fix {item!r} must be NAME=VALUE, e.g. m_t=1.481", field="fix"
            ) from None
    return out


def _column(df, name: str, model: str) -> np.ndarray:
    values = df[name].to_numpy(dtype=float) if name in df.columns else None
    if values is None or not np.any(np.isfinite(values)):
        have = [c for c in df.columns if df[c].notna().any()]
        raise ValidationError(
            f"model {model!r} needs column {name!r}; the run has data in {have}",
            field=name,
        )
    return values


def identify_run(
    path: str | Path,
    model: ModelName,
    *,
    fix: Mapping[str, float] | None = None,
    controller_path: str | Path | None = None,
    t_max_s: float | None = None,
    freq_constraint_hz: float | None = None,
    constraint_on: Literal["plant", "closed-loop"] = "plant",
    bounds: Mapping[str, tuple[float, float]] | None = None,
    bounds_preset: str = "default",
) -> tuple[SysIdResult, dict]:
    """Identify ``model`` from the run at ``path``.

    Parameters
    ----------
    path : str or Path
        Run file (MCAP, CSV, Parquet) with ``t_s`` and the model's columns.
    model : {"flexible", "mass-damper"}
    fix : dict, optional
        Known parameters (``{"m_t": 1.481}``).
    controller_path : str or Path, optional
        Controller YAML used when the run's metadata names none.
    t_max_s : float, optional
        Use only samples with t − t₀ ≤ ``t_max_s`` [s] (the appendix fits 3.5 s).
    freq_constraint_hz, constraint_on
        See :func:`pipelines.sysid.linear.identify_flexible`.
    bounds, bounds_preset
        ``name -> (low, high)`` over the preset (``"default"``: physical and
        wide; ``"appendix"``: the seed's box), flexible model only.

    Returns
    -------
    (SysIdResult, dict)
        The result and ``{"controller_source", "n_samples"}``.
    """
    df, meta = load_table(path)
    t = _column(df, "t_s", model)
    keep = np.ones(t.size, dtype=bool)
    if t_max_s is not None:
        keep = (t - t[0]) <= float(t_max_s) + 1e-9
    base = _column(df, "base_m", model)[keep]
    if model == "flexible":
        ctrl, source = controller_for_run(meta, controller_path)
        ref = _column(df, "ref_m", model)[keep]
        ctrl_lim, clamp, aw, clamp_source = clamp_for_run(meta, df)
        result = identify_flexible(
            t[keep], ref, base, controller=ctrl, fix=fix,
            freq_constraint_hz=freq_constraint_hz, constraint_on=constraint_on,
            bounds=bounds, bounds_preset=bounds_preset, x0=_x0_from_prior(meta, bounds_preset),
            clamp_v=clamp, controller_limit_v=ctrl_lim, anti_windup=aw,
        )  # fmt: skip
    elif model == "mass-damper":
        ctrl, source = controller_for_run(meta, controller_path)
        u = _column(df, "u_v", model)[keep]
        result = identify_mass_damper(t[keep], u, base, fix=fix, controller=ctrl)
    else:
        raise ValidationError(f"model {model!r} must be one of {', '.join(MODELS)}", field="model")
    info = {"controller_source": source, "n_samples": int(keep.sum())}
    if model == "flexible":
        info["clamp_v"] = clamp
        info["clamp_source"] = clamp_source
        result.notes.append(
            f"clamp {clamp:g} V ({clamp_source}) in the simulated loop"
            if clamp is not None
            else "no clamp known (no limits in the metadata, no u_v plateau): linear loop"
        )
    return result, info


# --------------------------------------------------------------------------- several runs


def parse_tip_masses(items: Sequence[str] | None) -> dict[str, float]:
    """``["RUN=1.481", ...]`` → ``{"RUN": 1.481}`` (``--tip-mass``; RUN is a file stem)."""
    out: dict[str, float] = {}
    for item in items or []:
        name, sep, value = item.rpartition("=")
        try:
            if not sep or not name:
                raise ValueError
            kg = float(value)
            if not (math.isfinite(kg) and kg > 0):
                raise ValueError
        except ValueError:
            raise ValidationError(
                f"--tip-mass {item!r} must be RUN=KG with KG > 0, e.g. stage1-ramp=1.481",
                field="tip_mass_kg",
            ) from None
        out[Path(name.strip()).stem] = kg
    return out


def clamp_for_run(meta: Mapping[str, str], df=None) -> tuple[float, float | None, bool, str]:
    """``(controller limit [V], amplifier clamp [V] or None, anti_windup, source)``.

    The clamp is the deployed limits' ``output_limit_v`` from the run's metadata
    (the target records it with every run). A run without it (a CSV, an older
    file) has its clamp inferred from the recorded command ``u_v`` when that
    sits at one magnitude for ≥ 5 ticks (``source = "u_v plateau"``); otherwise
    the clamp is unknown (None) and the fit's loop is linear. The controller's
    own ``output_limit_v`` and ``anti_windup`` come from its file in the
    metadata (10 V and on by default, the seed's).
    """
    ctrl_lim, aw = 10.0, True
    text = meta.get("controller") if meta else None
    if text:
        doc = load_document(text, expected_kind="controller")
        ctrl_lim = float(doc.output_limit_v)  # type: ignore[attr-defined]
        aw = bool(doc.anti_windup)  # type: ignore[attr-defined]
    text = meta.get("limits") if meta else None
    if text:
        with contextlib.suppress(ValidationError):
            lim = float(load_document(text, expected_kind="limits").output_limit_v)  # type: ignore[attr-defined]
            return ctrl_lim, lim, aw, "run metadata (limits)"
    if df is not None and "u_v" in df.columns:
        u = np.abs(df["u_v"].to_numpy(dtype=float))
        u = u[np.isfinite(u)]
        if u.size:
            top = float(np.max(u))
            if top > 0 and int(np.sum(u >= top * (1 - 1e-9))) >= 5:
                return ctrl_lim, top, aw, "u_v plateau"
    return ctrl_lim, None, aw, "unknown (linear loop)"


def _prior(meta: Mapping[str, str]) -> dict[str, float]:
    """The plant file's params the run was made with (the user's belief: a start)."""
    text = meta.get("plant") if meta else None
    if not text:
        return {}
    try:
        doc = load_document(text, expected_kind="plant")
    except ValidationError:
        return {}
    if doc.model != "flexible-two-mass":  # type: ignore[attr-defined]
        return {}
    return {k: float(v) for k, v in doc.params.items() if v > 0}  # type: ignore[attr-defined]


def _x0_from_prior(meta: Mapping[str, str], preset: str) -> dict[str, float] | None:
    """With the wide default bounds, start from the run's plant file (the user's belief)."""
    if preset != "default":
        return None
    prior = _prior(meta)
    return prior or None


def _tip_mass(path: Path, meta: Mapping[str, str], given: Mapping[str, float] | None) -> float:
    if given and path.stem in given:
        return float(given[path.stem])
    text = (meta or {}).get("tip_mass_kg", "")
    try:
        kg = float(text)
    except (TypeError, ValueError):
        kg = math.nan
    if not (math.isfinite(kg) and kg > 0):
        raise ValidationError(
            f"run {path.stem!r} has no tip_mass_kg in its metadata; give it with "
            f"--tip-mass {path.stem}=KG",
            field="tip_mass_kg",
        )
    return kg


def _regime_zeta(regime: Mapping | None) -> float | None:
    """A decay regime's ζ: its damped-sinusoid fit's, else its decrement's."""
    if not regime:
        return None
    fit = regime.get("fit") or {}
    zeta = fit.get("zeta") if fit.get("zeta") is not None else regime.get("zeta")
    return float(zeta) if zeta is not None else None


def spring_decay(row: Mapping) -> bool:
    """Whether a free response's chosen decay (a :func:`b_t_from_free_runs` row) can be
    the spring's own, with the base held: a ``base_stopped`` regime damped less than the
    base-moving one before it. Track friction holding the base takes the loop's share
    of the damping away (the demo's stage: ζ 0.056 -> 0.005; family stages 3 and 10,
    whose tips are damped ζ 0.033 on their own: 0.040 -> 0.033, 0.055 -> 0.033).
    Without friction the base never stops: one regime, or a split where the base's
    share of the one closed-loop mode fades, at the same damping (family stage 7,
    Coulomb 0.03 N: 0.075 -> 0.080). A necessary condition, not a proof: a frictionless
    split whose noise lowers ζ passes it."""
    if row.get("regime") != "base_stopped":
        return False
    moving = row.get("base_moving_zeta")
    return moving is None or float(row["zeta"]) < float(moving)


def b_t_from_free_runs(
    paths: Sequence[str | Path], tip_mass_kg: Mapping[str, float] | None = None
) -> tuple[float, list[dict]]:
    """Spring damping b_t [N·s/m] from free responses' base-stopped decay.

    Each run's decay (:func:`pipelines.free_response.analyze_free_response`) gives,
    in its ``base_stopped`` regime (the last regime when no split was found),
    f_d and ζ from the damped-sinusoid fit (the decrement's where the fit
    failed); b_t = 2 ζ ω_n m_t (:func:`pipelines.sysid.nonlinear.b_t_from_free_response`).
    The runs' values are averaged.

    Returns
    -------
    (float, list of dict)
        b_t and one ``{"run_id", "m_t", "regime", "damped_freq_hz", "zeta", "b_t"}`` per run.
    """
    from pipelines.free_response import analyze_free_response
    from pipelines.sysid.nonlinear import b_t_from_free_response

    rows = []
    for p in paths:
        path = Path(p)
        df, meta = load_table(path)
        m_t = _tip_mass(path, meta, tip_mass_kg)
        out = analyze_free_response(df)
        regimes = out.get("regimes") or []
        if not regimes:
            raise ValidationError(f"free response {path.stem!r} has no decay", field="free")
        chosen = next((r for r in regimes if r.get("name") == "base_stopped"), regimes[-1])
        fit = chosen.get("fit") or {}
        fd = fit.get("damped_freq_hz") or chosen.get("damped_freq_hz")
        zeta = fit.get("zeta") if fit.get("zeta") is not None else chosen.get("zeta")
        if fd is None or zeta is None:
            raise ValidationError(
                f"free response {path.stem!r}: its {chosen.get('name')} regime gave no f_d and ζ",
                field="free",
            )
        b_t = b_t_from_free_response(float(fd), float(zeta), m_t)
        moving = next((r for r in regimes if r.get("name") == "base_moving"), None)
        rows.append(
            {
                "run_id": path.stem,
                "m_t": m_t,
                "regime": chosen.get("name"),
                "damped_freq_hz": float(fd),
                "zeta": float(zeta),
                "b_t": b_t,
                "base_moving_zeta": _regime_zeta(moving),
            }
        )
    if not rows:
        raise ValidationError("no free responses given", field="free")
    return float(sum(r["b_t"] for r in rows) / len(rows)), rows


def _nl_run(path: Path, given_tips, controller_path, t_max_s):
    from pipelines.sysid.linear import _check_rate_and_series, _controller_at
    from pipelines.sysid.nonlinear import NlRun

    df, meta = load_table(path)
    t = _column(df, "t_s", "flexible-nl")
    keep = np.ones(t.size, dtype=bool)
    if t_max_s is not None:
        keep = (t - t[0]) <= float(t_max_s) + 1e-9
    ref = _column(df, "ref_m", "flexible-nl")[keep]
    base = _column(df, "base_m", "flexible-nl")[keep]
    rate, s, filled = _check_rate_and_series(t[keep], {"ref_m": ref, "base_m": base})
    ctrl, source = controller_for_run(meta, controller_path)
    ctrl = _controller_at(ctrl, rate)
    ctrl_lim, clamp, aw, clamp_source = clamp_for_run(meta, df)
    if clamp is None:
        clamp = float("inf")
    run = NlRun(
        run_id=path.stem,
        ref_m=s["ref_m"],
        base_m=s["base_m"],
        rate_hz=rate,
        m_t=_tip_mass(path, meta, given_tips),
        controller=ctrl,
        controller_limit_v=ctrl_lim,
        anti_windup=aw,
        clamp_v=clamp,
        prior=_prior(meta),
    )
    info = {
        "run_id": path.stem,
        "controller_source": source,
        "n_samples": int(s["base_m"].size),
        "filled_ticks": filled,
        "clamp_v": clamp if math.isfinite(clamp) else None,
        "clamp_source": clamp_source,
    }
    return run, info


def identify_runs(
    paths: Sequence[str | Path],
    model: str,
    *,
    tip_mass_kg: Mapping[str, float] | None = None,
    free: Sequence[str | Path] = (),
    fix: Mapping[str, float] | None = None,
    bounds: Mapping[str, tuple[float, float]] | str | None = None,
    controller_path: str | Path | None = None,
    t_max_s: float | None = None,
    bounds_preset: str | None = None,
) -> tuple[SysIdResult, dict]:
    """Identify ``model`` from one or more runs (the API behind ``lsctl analyze sysid``).

    Parameters
    ----------
    paths : sequence of path
        Run files. ``flexible-nl`` fits them jointly (shared parameters, each
        run's tip mass, each run's initial tip state); ``flexible`` and
        ``mass-damper`` take one run.
    model : {"flexible-nl", "flexible", "mass-damper"}
    tip_mass_kg : dict, optional
        ``run id (file stem) -> kg``, over the runs' ``tip_mass_kg`` metadata.
    free : sequence of path
        Free responses; their base-stopped decay gives b_t (``flexible-nl``),
        reported as ``fit.sources.b_t = "free response"``, and their mode
        (k_t = m_t ω_n²) one more start of the spring search (still fitted).
    fix : dict, optional
        Parameters held (source ``"fixed"``).
    bounds : dict or str, optional
        ``name -> (low, high)`` over the defaults, or a preset name
        (``"appendix"``: the seed's box; ``"default"``: physical and wide).
    controller_path : path, optional
        Controller YAML for runs whose metadata names none.
    t_max_s : float, optional
        Use only the first ``t_max_s`` seconds of each run.
    bounds_preset : {"default", "appendix"}, optional
        The preset the ``bounds`` mapping is laid over.

    Returns
    -------
    (SysIdResult, dict)
        ``result.as_dict()`` has ``params``, ``fit`` (``nrmse``, ``at_bounds``,
        ``sources``) and, for ``flexible-nl``, ``per_run``; the dict has
        ``controller_source``, ``n_samples``, ``runs`` and ``free``.
    """
    from pipelines.sysid.nonlinear import identify_flexible_nl

    paths = [Path(p) for p in paths]
    if isinstance(bounds, str):
        bounds_preset, bounds = bounds, None
    preset = bounds_preset or "default"
    if not paths:
        raise ValidationError("give at least one run", field="paths")
    if model != "flexible-nl":
        if len(paths) != 1:
            raise ValidationError(
                f"model {model!r} fits one run; {len(paths)} given (flexible-nl fits several)",
                field="paths",
            )
        if free:
            raise ValidationError("--free is for --model flexible-nl", field="free")
        return identify_run(
            paths[0], model, fix=fix, controller_path=controller_path, t_max_s=t_max_s,
            bounds=bounds, bounds_preset=preset,
        )  # type: ignore[arg-type]  # fmt: skip
    fix = dict(fix or {})
    sources: dict[str, str] = {}
    free_rows: list[dict] = []
    held = True
    if free:
        b_t, free_rows = b_t_from_free_runs(free, tip_mass_kg)
        # only a decay with the base held is the spring's own (spring_decay): on a
        # stage without track friction the base never stops and the decay is the
        # closed-loop mode's (family stage 7, Coulomb 0.03 N: b_t 8.5 and 17.5 N·s/m
        # from its two plucks against the truth's 2.84), so b_t is then fitted
        held = all(spring_decay(r) for r in free_rows)
        if "b_t" not in fix and held:
            fix["b_t"] = b_t
            sources["b_t"] = "free response"
    runs, infos = [], []
    for p in paths:
        run, info = _nl_run(p, tip_mass_kg, controller_path, t_max_s)
        runs.append(run)
        infos.append(info)
    # the free responses' base-held mode, m_t ω_n², starts the spring search too
    hints = [
        r["m_t"] * (2 * math.pi * r["damped_freq_hz"]) ** 2 / (1.0 - r["zeta"] ** 2)
        for r in free_rows
    ]
    result = identify_flexible_nl(
        runs, fix=fix, bounds=bounds, bounds_preset=preset, sources=sources, k_t_hints=hints
    )
    result.notes.extend(
        f"{i['run_id']}: {i['filled_ticks']} skipped tick(s) filled by linear interpolation"
        for i in infos
        if i["filled_ticks"]
    )
    if free_rows and held:
        result.notes.append(
            "b_t from the free responses' base-stopped decay: "
            + ", ".join(f"{r['run_id']} {r['b_t']:.4g} N·s/m" for r in free_rows)
        )
    elif free_rows:
        result.notes.append(
            "b_t fitted from the ramps: the base did not stop in free response(s) "
            + ", ".join(r["run_id"] for r in free_rows if not spring_decay(r))
            + " (its decay is the closed-loop mode's, damped as much as while the base "
            "moved, not the spring's)"
        )
    sources_ctrl = sorted({i["controller_source"] for i in infos})
    return result, {
        "controller_source": ", ".join(sources_ctrl),
        "n_samples": int(sum(i["n_samples"] for i in infos)),
        "runs": infos,
        "free": free_rows,
    }
