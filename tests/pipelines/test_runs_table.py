"""The runs table's drift reference does not depend on the order runs are analysed in.

The reference of a (stage, tag) is its earliest run by ``run_id`` (stage id, then
UTC start), so a scheduler whose workers finish out of order (a process pool, a
Dask cluster) writes the same table as one that analyses in order. Values: a
2.500 Hz reference (the seed's Table 3, unloaded) and runs 1 % and 5 % off it.
"""

from __future__ import annotations

import pytest

from pipelines.runs_table import DriftConfig, read_table, upsert_row

ROWS = [
    {"run_id": "stage1-20261213T000000-a", "damped_freq_hz": 2.500, "zeta": 0.0178},
    {"run_id": "stage1-20261213T000001-b", "damped_freq_hz": 2.525, "zeta": 0.0180},
    {"run_id": "stage1-20261213T000002-c", "damped_freq_hz": 2.375, "zeta": 0.0190},
]
DRIFT = ["ref_damped_freq_hz", "ref_zeta", "drift_freq_pct", "drift_zeta_pct", "drift"]


def _table(tmp_path, order, name):
    path = tmp_path / f"{name}.parquet"
    for i in order:
        upsert_row(path, {**ROWS[i], "stage_id": "stage1", "tag": "unloaded", "status": "ok"},
                   DriftConfig(freq_tol_pct=3.0))  # fmt: skip
    return read_table(path).sort_values("run_id").reset_index(drop=True)


@pytest.mark.parametrize("order", [(2, 1, 0), (1, 0, 2), (2, 0, 1)])
def test_out_of_order_analysis_gives_the_in_order_table(tmp_path, order):
    in_order = _table(tmp_path, (0, 1, 2), "in")
    shuffled = _table(tmp_path, order, "out")
    assert list(in_order["ref_damped_freq_hz"]) == [2.5, 2.5, 2.5]
    assert list(in_order["drift"]) == [False, False, True]  # -5 % > 3 %
    assert in_order["drift_freq_pct"].iloc[1] == pytest.approx(1.0)
    for col in DRIFT:
        assert list(shuffled[col]) == list(in_order[col]), col


def test_a_configured_reference_is_kept(tmp_path):
    path = tmp_path / "t.parquet"
    cfg = DriftConfig(reference={"stage1/unloaded": (2.4, 0.02)})
    for i in (2, 0):
        upsert_row(path, {**ROWS[i], "stage_id": "stage1", "tag": "unloaded", "status": "ok"},
                   cfg)  # fmt: skip
    table = read_table(path).sort_values("run_id")
    assert list(table["ref_damped_freq_hz"]) == [2.4, 2.4]
