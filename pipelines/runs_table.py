"""The runs table: one row per analysed run (Parquet), trending the measured mode.

Each row holds the run's identity (``run_id``, ``stage_id``, ``tag``,
``tip_mass_kg``), the analysis outcome (``status`` ``ok``/``failed`` and
``reason``), the mode measured from its free response (``damped_freq_hz``,
``zeta``), a few move metrics, and the drift of that mode against a reference
for the same stage and tag: the earliest successful run of that (stage, tag)
with a measured mode, by ``run_id`` (stage id, then UTC start: chronological),
so the table comes out the same whatever order the runs are analysed in
(drift 0 for that run itself), or a configured reference.
A drift beyond the tolerance sets ``drift`` — the stage or its load has changed
and the shaper should be re-tuned.

Writes are atomic (temporary file + ``os.replace``) and keyed by ``run_id``:
writing a row for a run already in the table replaces it, so a retried commit
never duplicates a row.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from common.checks import positive

__all__ = ["COLUMNS", "DriftConfig", "drift_of", "read_table", "trend", "upsert_row"]

#: Columns and dtypes of the table, in order.
COLUMNS: dict[str, str] = {
    "run_id": "string",
    "stage_id": "string",
    "tag": "string",
    "status": "string",
    "reason": "string",
    "analysed_utc": "string",
    "tip_mass_kg": "float64",
    "n_samples": "Int64",
    "duration_s": "float64",
    "damped_freq_hz": "float64",
    "zeta": "float64",
    "mode_source": "string",
    "fit_damped_freq_hz": "float64",
    "fit_zeta": "float64",
    "residual_vibration_m": "float64",
    "residual_vibration_accel_m": "float64",
    "settling_time_s": "float64",
    "ref_damped_freq_hz": "float64",
    "ref_zeta": "float64",
    "drift_freq_pct": "float64",
    "drift_zeta_pct": "float64",
    "drift": "boolean",
    "report_dir": "string",
    "attempts": "Int64",
}


@dataclass(frozen=True)
class DriftConfig:
    """When a run's mode counts as drifted from its reference.

    Parameters
    ----------
    freq_tol_pct : float
        Allowed |f_d − f_ref| / f_ref [%]. A ZV shaper keeps residual vibration
        under 5 % only within about ±3 % of its frequency, hence the default.
    zeta_tol_pct : float
        Allowed |ζ − ζ_ref| / ζ_ref [%] (damping estimates scatter more).
    reference : dict, optional
        ``"<stage_id>/<tag>" -> (damped_freq_hz, zeta)``; otherwise the earliest
        (by ``run_id``) successful run of each (stage, tag) is the reference.
    """

    freq_tol_pct: float = 3.0
    zeta_tol_pct: float = 30.0
    reference: Mapping[str, tuple[float, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("freq_tol_pct", "zeta_tol_pct"):
            positive(name, getattr(self, name))


def _key(stage_id, tag) -> str:
    return f"{stage_id or ''}/{tag or ''}"


def _empty() -> pd.DataFrame:
    return pd.DataFrame({c: pd.Series(dtype=t) for c, t in COLUMNS.items()})


def _typed(df: pd.DataFrame) -> pd.DataFrame:
    for c, t in COLUMNS.items():
        if c not in df.columns:
            df[c] = pd.Series([None] * len(df), dtype=t)
        else:
            df[c] = df[c].astype(t)
    return df[list(COLUMNS)]


def read_table(path: str | Path) -> pd.DataFrame:
    """The runs table at ``path`` (an empty, typed table when it does not exist yet)."""
    p = Path(path)
    if not p.exists():
        return _empty()
    return _typed(pd.read_parquet(p))


def _finite(x) -> bool:
    return x is not None and not pd.isna(x) and math.isfinite(float(x))


def _same_group(table: pd.DataFrame, row: Mapping) -> pd.DataFrame:
    """The other successful rows of ``row``'s (stage, tag) with a measured mode."""
    return table[
        (table["stage_id"].fillna("") == (row.get("stage_id") or ""))
        & (table["tag"].fillna("") == (row.get("tag") or ""))
        & (table["status"] == "ok")
        & table["damped_freq_hz"].notna()
        & (table["run_id"] != row.get("run_id"))
    ]


def drift_of(table: pd.DataFrame, row: Mapping, config: DriftConfig) -> dict:
    """Reference mode and drift of ``row`` against the other rows of ``table``.

    The reference is the configured one, else the earliest run (by ``run_id``) of
    the row's (stage, tag) with a measured mode, the row itself included.

    Returns
    -------
    dict
        ``ref_damped_freq_hz``, ``ref_zeta``, ``drift_freq_pct``,
        ``drift_zeta_pct`` [%] (None when not computable) and ``drift`` (bool or None).
    """
    out = {
        "ref_damped_freq_hz": None,
        "ref_zeta": None,
        "drift_freq_pct": None,
        "drift_zeta_pct": None,
        "drift": None,
    }
    key = _key(row.get("stage_id"), row.get("tag"))
    if key in config.reference:
        f_ref, z_ref = config.reference[key]
    else:
        same = _same_group(table, row)
        first = same.sort_values("run_id").iloc[0] if len(same) else None
        if first is None or (
            _finite(row.get("damped_freq_hz")) and str(row["run_id"]) < str(first["run_id"])
        ):  # the row is the earliest measurement of this stage and tag: the reference
            if not _finite(row.get("damped_freq_hz")):
                return out
            f_ref, z_ref = float(row["damped_freq_hz"]), row.get("zeta")
        else:
            f_ref, z_ref = float(first["damped_freq_hz"]), first["zeta"]
    out["ref_damped_freq_hz"] = f_ref
    out["ref_zeta"] = None if not _finite(z_ref) else float(z_ref)
    f = row.get("damped_freq_hz")
    if not (_finite(f) and f_ref > 0):
        return out
    out["drift_freq_pct"] = 100.0 * (float(f) - f_ref) / f_ref
    drifted = abs(out["drift_freq_pct"]) > config.freq_tol_pct
    z = row.get("zeta")
    if _finite(z) and out["ref_zeta"] not in (None, 0.0):
        out["drift_zeta_pct"] = 100.0 * (float(z) - out["ref_zeta"]) / out["ref_zeta"]
        drifted = drifted or abs(out["drift_zeta_pct"]) > config.zeta_tol_pct
    out["drift"] = bool(drifted)
    return out


def upsert_row(path: str | Path, row: Mapping, config: DriftConfig | None = None) -> pd.DataFrame:
    """Add (or replace, by ``run_id``) one run's row, with its drift; atomic write.

    Parameters
    ----------
    path : str or Path
        The Parquet file.
    row : dict
        Keys of :data:`COLUMNS` (missing ones become null; unknown ones are dropped).
    config : DriftConfig, optional

    Returns
    -------
    pandas.DataFrame
        The whole table after the write.
    """
    p = Path(path)
    config = config or DriftConfig()
    table = read_table(p)
    rest = table[table["run_id"] != row["run_id"]]
    full = {c: row.get(c) for c in COLUMNS}
    if full.get("status") == "ok":
        full.update(drift_of(rest, full, config))
    new = pd.DataFrame([full])
    out = _typed(pd.concat([rest, _typed(new)], ignore_index=True) if len(rest) else _typed(new))
    if full.get("status") == "ok" and _finite(full.get("damped_freq_hz")):
        out = _rebase_group(out, full, config)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    out.to_parquet(tmp, index=False)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, p)
    return out


def _rebase_group(table: pd.DataFrame, row: Mapping, config: DriftConfig) -> pd.DataFrame:
    """Recompute the drift of ``row``'s (stage, tag) when ``row`` became its reference
    (it was analysed after a later run of the group: out of order)."""
    if _key(row.get("stage_id"), row.get("tag")) in config.reference:
        return table
    group = _same_group(table, row)
    if group.empty or (group["run_id"].astype(str) < str(row["run_id"])).any():
        return table  # no other row, or an earlier one is the reference already
    table = table.copy()
    for i in group.index:
        other = table.loc[i].to_dict()
        for k, v in drift_of(table, other, config).items():
            table.at[i, k] = v
    return _typed(table)


def trend(table: pd.DataFrame, stage_id: str | None = None, tag: str | None = None):
    """The mode across successful runs, in analysis order (optionally one stage / tag).

    Returns
    -------
    pandas.DataFrame
        ``run_id, stage_id, tag, tip_mass_kg, damped_freq_hz, zeta,
        drift_freq_pct, drift_zeta_pct, drift``.
    """
    sel = table[table["status"] == "ok"]
    if stage_id is not None:
        sel = sel[sel["stage_id"] == stage_id]
    if tag is not None:
        sel = sel[sel["tag"] == tag]
    cols = ["run_id", "stage_id", "tag", "tip_mass_kg", "damped_freq_hz", "zeta"]
    cols += ["drift_freq_pct", "drift_zeta_pct", "drift"]
    return sel[cols].reset_index(drop=True)
