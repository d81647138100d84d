"""Recovery of crashed and truncated runs, including a writer killed with SIGKILL.

Reference values: the samples the writer reported having handed to the recorder
(over a pipe), and the original samples of a file before it was cut.
"""

from __future__ import annotations

import json
import os
import select
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from common import runformat as rf
from common.errors import ValidationError
from common.wire import SAMPLE_FIELDS
from pipelines.io import load_mcap
from target.runfiles.recover import default_out_path, recover_file
from target.runfiles.store import RunIndex
from tests._modules import run_module
from tests._runfiles import bits, make_samples, record_run

ROOT = Path(__file__).resolve().parents[2]

_WRITER_CHILD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    sys.path.insert(0, sys.argv[2])
    from target.runfiles.recorder import Recorder
    from tests._runfiles import METADATA, make_samples
    rec = Recorder(Path(sys.argv[1]))           # defaults: 1 s flush, fsync on
    rec.start_run("stage1-crash", METADATA)
    batch, period_s = 20, 0.020                  # 1 kHz in 20 ms batches, as telemetry does
    t0 = time.monotonic()
    for k in range(100_000):
        deadline = t0 + (k + 1) * period_s
        time.sleep(max(0.0, deadline - time.monotonic()))
        rec.write(make_samples(batch, start_seq=k * batch, seed=k))
        print(k * batch + batch - 1, flush=True)   # last seq handed to the recorder
    """
)


def _kill_writer_after(run_dir: Path, seconds: float) -> int:
    """Run the writer child for ``seconds``, SIGKILL it; return the last seq it wrote."""
    child = subprocess.Popen(
        [sys.executable, "-c", _WRITER_CHILD, str(run_dir), str(ROOT)],
        stdout=subprocess.PIPE,
        text=True,
    )
    last = -1
    started = None
    try:
        while True:
            ready, _, _ = select.select([child.stdout], [], [], 5.0)
            assert ready, "writer child stopped reporting"
            line = child.stdout.readline()
            assert line, f"writer child exited with {child.poll()}"
            last = int(line)
            started = started or time.monotonic()
            if time.monotonic() - started >= seconds:
                break
        os.kill(child.pid, signal.SIGKILL)
        child.wait(10)
        for line in child.stdout:  # whatever it printed before dying
            last = int(line)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    return last


@pytest.mark.slow
def test_kill9_mid_run_loses_at_most_the_last_second(tmp_path):
    last_written = _kill_writer_after(tmp_path, 2.5)
    assert last_written >= 2000, last_written
    part = tmp_path / "stage1-crash.mcap.part"
    assert part.exists() and not (tmp_path / "stage1-crash.mcap").exists()
    with open(part, "rb") as f, pytest.raises(Exception):  # noqa: B017 - any mcap error
        list(make_reader(f).iter_messages())  # the normal reader cannot open it

    assert RunIndex(tmp_path).recover_incomplete() == ["stage1-crash"]
    path = tmp_path / "stage1-crash.mcap"
    with open(path, "rb") as f:  # the normal reader opens the recovered file
        n_batch = sum(1 for _ in make_reader(f).iter_messages(topics=[rf.TOPIC_BATCH]))
    run = load_mcap(path)
    seq = run.samples["seq"].to_numpy()
    assert n_batch * 20 == len(seq)
    np.testing.assert_array_equal(seq, np.arange(len(seq)))  # a gap-free prefix
    lost = last_written - int(seq[-1])
    assert 0 <= lost <= 1000, f"lost {lost} samples (> 1 s at 1 kHz)"
    assert run.recovery["samples_kept"] == str(len(seq))
    assert run.metadata["move_id"] == "m1"
    (entry,) = RunIndex(tmp_path).list()
    assert entry["complete"] and entry["recovered"] and entry["truncated"]
    assert entry["samples"] == len(seq)


def _cut(src: Path, dst: Path, fraction: float) -> None:
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * fraction)])


def test_truncated_file_recovers_a_bit_exact_prefix(tmp_path):
    samples = make_samples(6000)
    record_run(tmp_path, "r-full", samples)
    cut = tmp_path / "cut.mcap"
    _cut(tmp_path / "r-full.mcap", cut, 0.6)
    out = tmp_path / "out.mcap"
    result = recover_file(cut, out)
    assert not result.source_complete and "truncated record" in result.stopped
    run = load_mcap(out)
    n = len(run.samples)
    assert 1000 <= n < 6000 and n == result.samples_kept
    for name in SAMPLE_FIELDS:
        np.testing.assert_array_equal(bits(run.samples[name]), bits(samples[name][:n]))
    assert run.metadata["run_id"] == "r-full"
    assert run.recovery["source"] == "cut.mcap"
    assert result.messages_by_topic[rf.TOPIC_BATCH] == n // 50
    # The mcap package (the reference reader) agrees: CRCs, indexes, statistics.
    with open(out, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        stats = reader.get_summary().statistics
        by_topic = {}
        for _s, channel, _m in reader.iter_messages(topics=[rf.TOPIC_BATCH, rf.TOPIC_SAMPLES]):
            by_topic[channel.topic] = by_topic.get(channel.topic, 0) + 1
    assert stats.message_count == result.messages_kept
    assert by_topic == {k: v for k, v in result.messages_by_topic.items() if k != rf.TOPIC_RUN}


def test_complete_file_is_copied_whole(tmp_path):
    record_run(tmp_path, "r-ok", make_samples(1000))
    result = recover_file(tmp_path / "r-ok.mcap", tmp_path / "copy.mcap")
    assert result.source_complete and result.stopped == ""
    assert result.samples_kept == 1000
    assert result.messages_by_topic[rf.TOPIC_SAMPLES] == 1000
    assert load_mcap(tmp_path / "copy.mcap").recovery == {}


def test_corrupt_chunk_stops_the_scan_there(tmp_path):
    samples = make_samples(5000)
    record_run(tmp_path, "r-bad", samples)
    path = tmp_path / "r-bad.mcap"
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    batch_id = next(c.id for c in summary.channels.values() if c.topic == rf.TOPIC_BATCH)
    chunks = [c for c in summary.chunk_indexes if batch_id in c.message_index_offsets]
    middle = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    at = middle.chunk_start_offset + middle.chunk_length - 200  # inside its compressed data
    data[at : at + 64] = bytes(64)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    result = recover_file(bad, tmp_path / "fixed.mcap")
    assert not result.source_complete and result.stopped
    run = load_mcap(tmp_path / "fixed.mcap")
    n = len(run.samples)
    assert 0 < n < 5000 and "corrupt" in result.stopped
    np.testing.assert_array_equal(run.samples["seq"].to_numpy(), samples["seq"][:n])


def test_not_mcap_is_refused_with_the_file_name(tmp_path):
    junk = tmp_path / "junk.mcap.part"
    junk.write_bytes(b"definitely not mcap")
    with pytest.raises(ValidationError, match=r"junk\.mcap\.part.*not an MCAP file"):
        recover_file(junk, tmp_path / "x.mcap")


def test_default_out_path():
    assert default_out_path(Path("/r/a.mcap.part")) == Path("/r/a.mcap")
    assert default_out_path(Path("/r/a.mcap")) == Path("/r/a.recovered.mcap")


def test_cli_reports_messages_kept(tmp_path):
    record_run(tmp_path, "r-cli", make_samples(3000))
    cut = tmp_path / "r-cli.mcap.part"
    _cut(tmp_path / "r-cli.mcap", cut, 0.7)
    (tmp_path / "r-cli.mcap").unlink()
    done = run_module("target.runfiles.recover", str(cut), "--json")
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert report["ok"] and report["out"] == str(tmp_path / "r-cli.mcap")
    assert report["messages_kept"] == sum(report["messages_by_topic"].values()) > 0
    assert len(load_mcap(tmp_path / "r-cli.mcap").samples) == report["samples_kept"]

    (tmp_path / "junk.mcap").write_text("nope")
    done = run_module("target.runfiles.recover", str(tmp_path / "junk.mcap"))
    assert done.returncode == 1 and "not an MCAP file" in done.stderr


def test_recover_incomplete_handles_each_leftover(tmp_path):
    record_run(tmp_path, "r-done", make_samples(500))
    record_run(tmp_path, "r-crashed", make_samples(2000))
    _cut(tmp_path / "r-crashed.mcap", tmp_path / "r-crashed.mcap.part", 0.5)
    (tmp_path / "r-crashed.mcap").unlink()
    (tmp_path / "r-crashed.json").unlink()
    record_run(tmp_path, "r-noentry", make_samples(500))
    (tmp_path / "r-noentry.json").unlink()  # crash between rename and index entry
    (tmp_path / "r-junk.mcap.part").write_bytes(b"\x00" * 100)
    (tmp_path / "r-done.json.tmp").write_text("{")  # an interrupted atomic write

    index = RunIndex(tmp_path)
    assert sorted(index.recover_incomplete()) == ["r-crashed", "r-noentry"]
    runs = {r["run_id"]: r for r in index.list()}
    assert runs["r-done"]["complete"] and not runs["r-done"]["recovered"]
    assert runs["r-crashed"]["complete"] and runs["r-crashed"]["recovered"]
    assert runs["r-noentry"]["complete"] and runs["r-noentry"]["move_id"] == "m1"
    assert not runs["r-junk"]["complete"] and "unrecoverable" in runs["r-junk"]["reason"]
    assert not (tmp_path / "r-done.json.tmp").exists()
    for run_id in ("r-crashed", "r-noentry"):
        import hashlib

        data = (tmp_path / f"{run_id}.mcap").read_bytes()
        assert runs[run_id]["sha256"] == hashlib.sha256(data).hexdigest()
    # A second start-up finds nothing more to do.
    assert index.recover_incomplete() == []
    shutil.rmtree(tmp_path)
