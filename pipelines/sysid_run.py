"""System identification of a recorded run file (MCAP, CSV, Parquet).

Loads the run, picks the columns the model needs (``ref_m``/``base_m`` for the
flexible model's closed-loop ramp, ``u_v``/``base_m`` for the mass–damper's
open-loop step), finds the controller that was in the loop (the run's metadata,
else the given file, else the seed's PD) and calls :mod:`pipelines.sysid`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Literal

import numpy as np

from common.controllers import DiscreteTF
from common.errors import ValidationError
from common.schemas import ControllerFile, load_document
from pipelines.sysid import SEED_CONTROLLER, SysIdResult, identify_flexible, identify_mass_damper

__all__ = ["controller_for_run", "identify_run", "load_table", "parse_fix"]

ModelName = Literal["flexible", "mass-damper"]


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


def _output_limit_v(meta: Mapping[str, str]) -> float:
    text = meta.get("controller") if meta else None
    if text:
        try:
            return float(load_document(text, expected_kind="controller").output_limit_v)  # type: ignore[attr-defined]
        except ValidationError:
            pass
    return 10.0  # the seed's amplifier range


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
        See :func:`pipelines.sysid.identify_flexible`.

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
        result = identify_flexible(
            t[keep], ref, base, controller=ctrl, fix=fix,
            freq_constraint_hz=freq_constraint_hz, constraint_on=constraint_on,
        )  # fmt: skip
    elif model == "mass-damper":
        ctrl, source = controller_for_run(meta, controller_path)
        u = _column(df, "u_v", model)[keep]
        result = identify_mass_damper(t[keep], u, base, fix=fix, controller=ctrl)
    else:
        raise ValidationError(f"model {model!r} must be 'flexible' or 'mass-damper'", field="model")
    return result, {"controller_source": source, "n_samples": int(keep.sum())}
