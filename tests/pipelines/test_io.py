"""Loaders: real MCAP runs from the recorder, CSV and Parquet, and the errors on bad files.

Reference values: the samples written (round trip), and the columns of
docs/cli.md#csv-input.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from mcap.writer import Writer

from common.errors import ValidationError
from common.wire import SAMPLE_DTYPE, SAMPLE_FIELDS
from pipelines.io import load_any, load_csv, load_many, load_mcap, load_parquet, load_run
from tests._runfiles import bits, make_samples, record_run


@pytest.fixture(scope="module")
def run_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("runs")
    samples = make_samples(4321, seed=3)
    events = [{"t_s": 1.0, "type": "move_end", "state": "done"}]
    record_run(path, "stage1-io", samples, events=events)
    return path / "stage1-io.mcap", samples


def test_mcap_batch_channel_round_trip_is_bit_exact(run_file):
    path, samples = run_file
    run = load_any(path)
    assert run.source == path and run.run_id == "stage1-io"
    assert list(run.samples.columns) == list(SAMPLE_FIELDS)
    for name in SAMPLE_FIELDS:
        np.testing.assert_array_equal(bits(run.samples[name]), bits(samples[name]), err_msg=name)
    assert run.events.to_dict("records") == [{"t_s": 1.0, "type": "move_end", "state": "done"}]
    frame, meta, events = load_run(path)
    assert meta["move_id"] == "m1" and len(frame) == len(samples) and len(events) == 1


def test_samples_channel_agrees_with_batch_channel_bit_exact(run_file):
    """The viewable protobuf channel holds the same bits as /batch, NaN and Inf included."""
    path, _ = run_file
    fast = load_mcap(path).samples
    slow = load_mcap(path, channel="samples").samples
    assert list(slow.columns) == list(SAMPLE_FIELDS)
    for name in SAMPLE_FIELDS:
        want = fast[name].to_numpy()
        got = slow[name].to_numpy()
        assert got.dtype == want.dtype, name
        assert got.tobytes() == want.tobytes(), name
    part = load_mcap(path, channel="samples", max_duration_s=1.0).samples
    assert len(part) == 1000  # t_s 0 .. 0.999 at 1 kHz


def test_format_1_json_samples_still_load(tmp_path):
    """Runs written before format 2 carry /samples as JSON (null for non-finite)."""
    path = tmp_path / "old.mcap"
    rows = [
        {name: (k if name in ("seq", "flags") else 0.5 * k) for name in SAMPLE_FIELDS}
        for k in range(3)
    ]
    rows[1]["tip_m"] = None
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile="lsctl")
        writer.add_metadata("lsctl.run", {"run_id": "old", "format_version": "1"})
        schema = writer.register_schema("lsctl.Sample", "jsonschema", b"{}")
        channel = writer.register_channel("/samples", "json", schema)
        for k, row in enumerate(rows):
            data = json.dumps(row).encode()
            writer.add_message(channel, log_time=k * 1_000_000, data=data, publish_time=0)
        writer.finish()
    got = load_mcap(path).samples  # no /batch: falls back to /samples
    assert got["seq"].tolist() == [0, 1, 2] and got["seq"].dtype == np.uint64
    assert got["base_m"].tolist() == [0.0, 0.5, 1.0]
    assert np.isnan(got["tip_m"][1]) and got["tip_m"][2] == 1.0


def test_load_many_adds_run_id(run_file, tmp_path):
    path, samples = run_file
    csv = tmp_path / "free.csv"
    pd.DataFrame({"t_s": [0.0, 0.001], "accel_v": [0.1, -0.2]}).to_csv(csv, index=False)
    table = load_many([path, csv])
    assert list(table.columns) == ["run_id", *SAMPLE_FIELDS]
    assert list(table["run_id"].unique()) == ["stage1-io", "free"]
    assert len(table) == len(samples) + 2


def test_csv_with_the_documented_columns_loads(tmp_path):
    t_s = np.arange(5) / 1000.0
    accel = [0.1, -0.25, 1e-7, 3.5, -2.0]
    path = tmp_path / "decay.csv"
    path.write_text(
        "t_s,accel_v,tip_m\n"
        + "".join(f"{t!r},{a!r},{a / 2!r}\n" for t, a in zip(t_s.tolist(), accel, strict=True))
    )
    run = load_csv(path)
    frame = run.samples
    assert list(frame.columns) == list(SAMPLE_FIELDS)
    np.testing.assert_array_equal(frame["t_s"], t_s)
    np.testing.assert_array_equal(frame["accel_v"], accel)
    np.testing.assert_array_equal(frame["tip_m"], np.array(accel) / 2)
    assert frame["base_m"].isna().all() and frame["u_v"].isna().all()
    np.testing.assert_array_equal(frame["seq"], np.arange(5))
    assert (frame["flags"] == 0).all()
    for name in SAMPLE_FIELDS:
        assert frame[name].dtype == SAMPLE_DTYPE.fields[name][0], name
    assert run.metadata == {} and run.run_id == "decay" and run.events.empty


def test_csv_extra_columns_are_kept_after_the_sample_fields(tmp_path):
    path = tmp_path / "x.csv"
    path.write_text("t_s,base_m,ref_m,operator_note\n0,0,0,a\n0.001,1e-6,2e-6,b\n")
    frame = load_csv(path).samples
    assert list(frame.columns) == [*SAMPLE_FIELDS, "operator_note"]
    assert list(frame["operator_note"]) == ["a", "b"]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("time,accel_v\n0,1\n", "no 't_s' column"),
        ("t_s,flags\n0,1\n", "no signal column"),
        ("t_s,accel_v\n0,1\n0.001,abc\n", "column 'accel_v' is not numeric"),
        ("t_s,accel_v\n0,1\n0.002,1\n0.001,1\n", "t_s must increase; row 2"),
        ("t_s,accel_v,seq\n0,1,-1\n", "column 'seq' must hold non-negative integers"),
    ],
)
def test_bad_csv_names_the_file_and_the_problem(tmp_path, text, match):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValidationError, match=match) as err:
        load_any(path)
    assert str(path) in err.value.message


def test_parquet_round_trip(tmp_path):
    samples = make_samples(200, seed=5)
    frame = pd.DataFrame({name: samples[name] for name in SAMPLE_FIELDS})
    path = tmp_path / "run.parquet"
    frame.to_parquet(path)
    got = load_parquet(path).samples
    for name in SAMPLE_FIELDS:
        np.testing.assert_array_equal(bits(got[name]), bits(samples[name]), err_msg=name)
    (tmp_path / "junk.parquet").write_bytes(b"PAR1 not really")
    with pytest.raises(ValidationError, match=r"junk\.parquet.*not a readable Parquet"):
        load_any(tmp_path / "junk.parquet")


def test_truncated_mcap_gives_validation_error_naming_the_file(run_file, tmp_path):
    path, _ = run_file
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValidationError, match=r"truncated or corrupt.*runs recover") as err:
        load_mcap(cut)
    assert str(cut) in err.value.message


def test_corrupt_chunk_gives_validation_error_naming_the_file(run_file, tmp_path):
    path, _ = run_file
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[3]
    data = bytearray(path.read_bytes())
    at = chunk.chunk_start_offset + chunk.chunk_length - 100
    data[at : at + 32] = bytes(32)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(ValidationError, match="corrupt") as err:
        load_mcap(bad)
    assert str(bad) in err.value.message


def test_mcap_that_is_not_an_lsctl_run_is_refused(tmp_path):
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        schema = writer.register_schema("x", "jsonschema", b"{}")
        channel = writer.register_channel("/odom", "json", schema)
        writer.add_message(channel, log_time=1, data=b"{}", publish_time=1)
        writer.finish()
    with pytest.raises(ValidationError, match=r"not an lsctl run.*'/odom'"):
        load_mcap(path)
    (tmp_path / "text.mcap").write_text("hello")
    with pytest.raises(ValidationError, match=r"text\.mcap: not a readable MCAP"):
        load_any(tmp_path / "text.mcap")
    with pytest.raises(ValidationError, match="unknown file type"):
        load_any(tmp_path / "run.txt")
    with pytest.raises(ValidationError, match="cannot open"):
        load_any(tmp_path / "missing.mcap")


def test_fast_summary_reader_agrees_with_the_mcap_package(run_file):
    """pipelines.runfile_reader parses the summary itself; the mcap package is the reference."""
    from mcap.reader import make_reader

    from pipelines import runfile_reader

    path, _ = run_file
    with open(path, "rb") as f:
        ours = runfile_reader.read_summary(f)
        metadata = runfile_reader.read_metadata(f, ours)
        f.seek(0)
        reader = make_reader(f)
        ref = reader.get_summary()
        ref_metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    assert metadata == ref_metadata
    assert {i: (c.topic, c.message_encoding, c.schema_id) for i, c in ours.channels.items()} == {
        i: (c.topic, c.message_encoding, c.schema_id) for i, c in ref.channels.items()
    }
    assert {i: (s.name, s.encoding, s.data) for i, s in ours.schemas.items()} == {
        i: (s.name, s.encoding, s.data) for i, s in ref.schemas.items()
    }
    assert [
        (c.chunk_start_offset, c.chunk_length, c.message_start_time, c.uncompressed_size)
        for c in ours.chunk_indexes
    ] == [
        (c.chunk_start_offset, c.chunk_length, c.message_start_time, c.uncompressed_size)
        for c in ref.chunk_indexes
    ]
    assert [c.message_index_offsets for c in ours.chunk_indexes] == [
        dict(c.message_index_offsets) for c in ref.chunk_indexes
    ]
