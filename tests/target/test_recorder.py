"""The recorder writes real MCAP files: read back bit-exact, schema-valid, failures reported.

Reference values are the recorded inputs themselves (round trip) and
hashlib's SHA-256 over the file on disk.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from common import runformat as rf
from common.errors import ValidationError
from common.wire import SAMPLE_FIELDS
from pipelines.io import load_mcap
from target.runfiles.recorder import Recorder
from target.runfiles.store import RunIndex
from tests._runfiles import METADATA, bits, make_samples, record_run, tmpfs

EVENTS = [
    {"t_s": 0.0105, "type": "move_start", "move_id": "m1"},
    {"t_s": 2.5, "type": "fault", "code": "following_error", "value_m": float("nan")},
]


def _complete(run_dir: Path) -> list[dict]:
    return [r for r in RunIndex(run_dir).list() if r["complete"]]


def test_round_trip_is_bit_exact_with_metadata_and_events(tmp_path):
    samples = make_samples(3217)  # not a multiple of the batch size
    status = record_run(tmp_path, "stage1-run1", samples, events=EVENTS)
    assert status["ok"] and status["error"] is None
    assert status["samples_written"] == len(samples)

    run = load_mcap(tmp_path / "stage1-run1.mcap")
    assert list(run.samples.columns) == list(SAMPLE_FIELDS)
    for name in SAMPLE_FIELDS:
        got = run.samples[name].to_numpy()
        assert got.dtype == samples.dtype.fields[name][0], name
        np.testing.assert_array_equal(bits(got), bits(samples[name]), err_msg=name)
    assert {k: run.metadata[k] for k in METADATA} == METADATA
    assert run.metadata["run_id"] == run.run_id == "stage1-run1"
    assert run.metadata["format_version"] == str(rf.FORMAT_VERSION)
    assert run.end == {"complete": "true", "reason": ""}
    assert list(run.events["type"]) == ["move_start", "fault"]
    assert run.events["value_m"].isna().iloc[1]  # NaN became null in the JSON


def test_index_entry_sha256_equals_hashlib_over_the_file(tmp_path):
    record_run(tmp_path, "r-sha", make_samples(2000))
    path = tmp_path / "r-sha.mcap"
    want = hashlib.sha256(path.read_bytes()).hexdigest()
    (entry,) = RunIndex(tmp_path).list()
    assert entry["sha256"] == want
    assert entry["size_bytes"] == path.stat().st_size
    assert entry["complete"] and not entry["recovered"] and not entry["truncated"]
    assert (entry["move_id"], entry["tag"], entry["samples"]) == ("m1", "unit-test", 2000)
    assert not (tmp_path / "r-sha.mcap.part").exists()


def _message_class_from_schema(schema):
    """The protobuf runtime's class for a Schema record, from the file's bytes alone."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def test_samples_decode_with_the_file_schema_and_match_batch_bit_exact(tmp_path):
    """What Foxglove does: /samples parsed by protobuf from the schema stored in the file;
    /events and /run validate against their JSON schemas."""
    samples = make_samples(700)
    record_run(tmp_path, "r-pb", samples, events=EVENTS)
    rows, by_topic, validators = [], {}, {}
    with open(tmp_path / "r-pb.mcap", "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            by_topic.setdefault(channel.topic, (schema, channel))
            if channel.topic == rf.TOPIC_SAMPLES:
                assert (schema.encoding, channel.message_encoding) == ("protobuf", "protobuf")
                msg = _message_class_from_schema(schema).FromString(message.data)
                rows.append(msg)
                assert message.log_time == 1_700_000_000_000_000_000 + round(msg.t_s * 1e9)
            elif channel.message_encoding == "json":
                assert schema.encoding == "jsonschema"
                validators.setdefault(
                    schema.id, jsonschema.Draft202012Validator(json.loads(schema.data))
                ).validate(json.loads(message.data))
    assert set(by_topic) == {rf.TOPIC_SAMPLES, rf.TOPIC_BATCH, rf.TOPIC_EVENTS, rf.TOPIC_RUN}
    assert by_topic[rf.TOPIC_SAMPLES][0].name == "lsctl.Sample"
    assert by_topic[rf.TOPIC_BATCH][1].message_encoding == rf.BATCH_MESSAGE_ENCODING
    assert len(validators) == 2  # /events and /run were checked
    assert len(rows) == len(samples)
    for name in SAMPLE_FIELDS:
        col = samples[name]
        got = np.array([getattr(r, name) for r in rows], dtype=col.dtype)
        assert got.tobytes() == col.tobytes(), name  # NaN and Inf included
    assert np.isnan(samples["tip_m"]).any() and np.isinf(samples["base_true_m"]).any()


def test_batch_and_samples_live_in_separate_chunks(tmp_path):
    """So the /batch loader never decompresses /samples (ARCHITECTURE: fast loading)."""
    record_run(tmp_path, "r-chunks", make_samples(5000))
    with open(tmp_path / "r-chunks.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    ids = {ch.topic: ch.id for ch in summary.channels.values()}
    mixed = [
        c
        for c in summary.chunk_indexes
        if ids[rf.TOPIC_SAMPLES] in c.message_index_offsets and len(c.message_index_offsets) > 1
    ]
    assert mixed == []
    assert summary.statistics.channel_message_counts[ids[rf.TOPIC_BATCH]] == 100


def test_finish_incomplete_marks_the_run_truncated(tmp_path):
    record_run(tmp_path, "r-fault", make_samples(300), complete=False, reason="fault: estop")
    (entry,) = RunIndex(tmp_path).list()
    assert entry["complete"] and entry["truncated"] and entry["reason"] == "fault: estop"
    assert load_mcap(tmp_path / "r-fault.mcap").end == {
        "complete": "false",
        "reason": "fault: estop",
    }


def test_on_run_end_is_called_once_the_run_is_listed(tmp_path):
    """The hook recorder_proc reports with: by then status no longer shows the run open."""
    seen = []
    rec = Recorder(tmp_path, fsync=False)
    rec._on_run_end = lambda: seen.append((rec.status()["writing"], sorted(tmp_path.iterdir())))
    with rec:
        rec.start_run("r-hook", METADATA)
        rec.write(make_samples(100))
        rec.finish_run()
        deadline = time.monotonic() + 5.0
        while not seen and time.monotonic() < deadline:
            time.sleep(0.01)
    assert len(seen) == 1
    writing, files = seen[0]
    assert writing is False
    assert {p.name for p in files} >= {"r-hook.mcap", "r-hook.json"}


def test_fsync_at_most_about_twice_a_second_when_flushes_come_fast(tmp_path, monkeypatch):
    """A virtual clock's flushes come every few ms: one fsync per 0.5 * flush_interval_s
    of wall time, not one per flush (real time: flushes are 0.8 s apart, each synced)."""
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd)))
    with Recorder(tmp_path, fsync=True, flush_interval_s=1.0, share_gil=False) as rec:
        rec.start_run("r-fast", METADATA)
        t0 = time.monotonic()
        for k in range(30):  # 30 s of samples, written in well under a second
            rec.write(make_samples(1000, start_seq=1000 * k))
        rec.finish_run()
    wall_s = time.monotonic() - t0
    status = rec.status()
    assert status["samples_written"] == 30_000
    # 37 flushes (one per 0.8 s of samples); at most one sync per 0.5 s of wall time
    # plus the first, plus the closing file, directory and index-entry syncs.
    assert len(synced) <= 1 + int(wall_s / 0.5) + 3 < 37


@pytest.mark.parametrize("fsync", [True, False])
def test_closing_a_run_syncs_only_with_fsync(tmp_path, monkeypatch, fsync):
    """fsync=False (the virtual clock's default) syncs nothing, not even at the end
    (the syncs cost ~5 ms of a 0.3 s virtual-clock move); fsync=True syncs the last
    flush, the closed file, the directory (the rename) and the index entry."""
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd)))
    with Recorder(tmp_path, fsync=fsync, flush_interval_s=30.0, share_gil=False) as rec:
        rec.start_run("r-sync", METADATA)
        rec.write(make_samples(100))
        rec.finish_run()
    assert rec.status()["runs_completed"] == 1
    assert (tmp_path / "r-sync.mcap").exists() and (tmp_path / "r-sync.json").exists()
    assert len(synced) == (4 if fsync else 0)


def test_flushes_within_the_interval_while_running(tmp_path):
    """Data reaches the .part file while the run is open, not only at the end."""
    with Recorder(tmp_path, flush_interval_s=0.2, fsync=False) as rec:
        rec.start_run("r-live", METADATA)
        part = tmp_path / "r-live.mcap.part"
        size0 = None
        for k in range(8):  # 0.4 s of samples
            rec.write(make_samples(50, start_seq=50 * k))
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and rec.status()["samples_written"] < 300:
            time.sleep(0.01)
        size0 = part.stat().st_size
        assert rec.status()["samples_written"] >= 300
        assert rec.status()["writing"] and rec.status()["run_id"] == "r-live"
        rec.finish_run()
    assert size0 > 1000
    assert len(load_mcap(tmp_path / "r-live.mcap").samples) == 400


def test_bad_arguments_raise_but_io_never_does(tmp_path):
    with Recorder(tmp_path, fsync=False) as rec:
        with pytest.raises(ValidationError, match="run id"):
            rec.start_run("../escape", {})
        with pytest.raises(ValidationError, match="SAMPLE_DTYPE"):
            rec.write(np.zeros(3))
        with pytest.raises(ValidationError, match="t_s"):
            rec.event({"type": "x", "t_s": float("nan")})
        with pytest.raises(ValidationError, match="metadata"):
            rec.start_run("ok-id", {"plant": {"not": "a string"}})
    assert list(tmp_path.iterdir()) == []


def _read_only_dir(tmp_path: Path):
    """A directory even root cannot write: a read-only tmpfs (or chmod when not root)."""
    path = tmp_path / "ro"
    if os.geteuid() != 0:
        path.mkdir()
        path.chmod(0o555)
        return path, None
    ctx = tmpfs(path, "ro,size=1m")
    if not ctx.__enter__():
        pytest.skip("cannot mount a read-only tmpfs here")
    return path, ctx


def test_unwritable_run_dir_is_reported_and_calls_keep_working(tmp_path):
    path, ctx = _read_only_dir(tmp_path)
    try:
        with Recorder(path, fsync=False) as rec:
            rec.start_run("r-ro", METADATA)
            rec.write(make_samples(100))
            rec.event({"t_s": 0.0, "type": "move_start"})
            rec.finish_run()
            rec.start_run("r-ro2", METADATA)  # still accepted, fails the same way
            rec.write(make_samples(100))
            rec.finish_run()
        status = rec.status()
        assert not status["ok"]
        assert "r-ro2" in status["error"]
        assert any(s in status["error"] for s in ("Read-only", "Permission")), status
        assert status["runs_failed"] == 2 and status["runs_completed"] == 0
        assert _complete(path) == []
    finally:
        if ctx is not None:
            ctx.__exit__(None, None, None)


def test_disk_full_on_tiny_tmpfs_is_reported_and_yields_no_complete_run(tmp_path):
    path = tmp_path / "tiny"
    with tmpfs(path, "size=256k") as mounted:
        if not mounted:
            pytest.skip("cannot mount a tmpfs here (needs root)")
        with Recorder(path, flush_interval_s=0.5, fsync=False) as rec:
            rec.start_run("r-full", METADATA)
            samples = make_samples(20_000)  # ~1.8 MB of batches, far over 256 KiB
            for i in range(0, len(samples), 50):
                rec.write(samples[i : i + 50])
            rec.finish_run()
            rec.start_run("r-after", METADATA)  # calls are still accepted
            rec.finish_run()
        status = rec.status()
        assert not status["ok"] and "No space left" in status["error"], status
        assert status["runs_failed"] >= 1
        listed = {r["run_id"]: r for r in RunIndex(path).list()}
        assert not listed["r-full"]["complete"] and listed["r-full"]["sha256"] is None
        assert not (path / "r-full.mcap").exists()


_FSIZE_CHILD = textwrap.dedent(
    """
    import json, resource, signal, sys
    from pathlib import Path
    sys.path.insert(0, sys.argv[2])
    from target.runfiles.recorder import Recorder
    from tests._runfiles import METADATA, make_samples
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # get EFBIG instead of being killed
    resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))
    rec = Recorder(Path(sys.argv[1]), flush_interval_s=0.5, fsync=False)
    rec.start_run("r-fsize", METADATA)
    samples = make_samples(20_000)
    for i in range(0, len(samples), 50):
        rec.write(samples[i : i + 50])
    rec.finish_run()
    rec.close()
    print(json.dumps(rec.status()))
    """
)


def test_file_size_limit_in_child_is_reported_and_yields_no_complete_run(tmp_path):
    root = Path(__file__).resolve().parents[2]
    done = subprocess.run(
        [sys.executable, "-c", _FSIZE_CHILD, str(tmp_path), str(root)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    status = json.loads(done.stdout.strip().splitlines()[-1])
    assert not status["ok"] and "File too large" in status["error"], status
    assert _complete(tmp_path) == []
    (entry,) = RunIndex(tmp_path).list()
    assert entry["run_id"] == "r-fsize" and not entry["complete"]


def test_same_input_and_time_origin_give_bit_identical_files(tmp_path):
    """What a virtual-clock run needs: chunking follows sample time, not wall time."""
    samples = make_samples(4000)
    digests = []
    for k in range(2):
        run_dir = tmp_path / f"d{k}"
        record_run(run_dir, "r-same", samples, events=EVENTS)
        digests.append(hashlib.sha256((run_dir / "r-same.mcap").read_bytes()).hexdigest())
    assert digests[0] == digests[1]
    record_run(tmp_path / "d2", "r-same", make_samples(4000, seed=1), events=EVENTS)
    other = hashlib.sha256((tmp_path / "d2" / "r-same.mcap").read_bytes()).hexdigest()
    assert other != digests[0]


def test_a_full_queue_drops_batches_and_counts_them_never_blocks(tmp_path):
    samples = make_samples(50 * 2000)
    with Recorder(tmp_path, max_queue=5, fsync=False) as rec:
        rec.start_run("r-drop", METADATA, time_origin_ns=0)
        t0 = time.perf_counter()
        for i in range(0, len(samples), 50):
            rec.write(samples[i : i + 50])
        enqueue_s = time.perf_counter() - t0
        rec.finish_run()
    status = rec.status()
    assert status["dropped_samples"] > 0 and status["ok"]
    assert status["dropped_samples"] + status["samples_written"] == len(samples)
    assert enqueue_s < 2.0  # 2000 calls; a blocking put would wait for the writer
    seq = load_mcap(tmp_path / "r-drop.mcap").samples["seq"].to_numpy()
    assert len(seq) == status["samples_written"] and (np.diff(seq.astype(np.int64)) > 0).all()


@pytest.mark.parametrize("report_thread", [False, True])
def test_recorder_process_round_trip_and_backlog(tmp_path, report_thread):
    """The child gets sample bytes as they are in memory (send_bytes, no pickling):
    the file holds them bit-exact, behind() sees the backlog drain to nothing, and
    the closed run is told once, with or without the report thread."""
    from target.runfiles.recorder_proc import RecorderProcess

    samples = make_samples(20_000)
    ended = []
    with RecorderProcess(tmp_path, fsync=False, report_thread=report_thread) as rp:
        rp.set_on_run_end(lambda: ended.append(rp.status()["writing"]))
        assert not rp.behind(10**6)  # far below: answered from the last report
        rp.start_run("r-child", METADATA, time_origin_ns=1_700_000_000_000_000_000)
        for i in range(0, len(samples), 1000):
            rp.write(samples[i : i + 1000])
        rp.write(samples[:0])  # nothing to send
        rp.finish_run()
        deadline = time.monotonic() + 20.0
        while rp.behind(0) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not rp.behind(0)
        # behind() reads the child's counters; the status its reports, which may follow
        while rp.status()["queue_depth"] and time.monotonic() < deadline:
            time.sleep(0.01)
        status = rp.status()
        assert status["ok"] and status["queue_depth"] == 0, status
        assert status["samples_written"] == len(samples)
        # The report thread updates the status before it calls the hook: the status
        # can show the run written while the hook is still to come.
        deadline = time.monotonic() + 5.0
        while not ended and time.monotonic() < deadline:
            rp.poll()
            time.sleep(0.01)
        rp.poll()
        assert ended == [False]
    run = load_mcap(tmp_path / "r-child.mcap")
    for name in SAMPLE_FIELDS:
        np.testing.assert_array_equal(
            bits(run.samples[name].to_numpy()), bits(samples[name]), err_msg=name
        )


def _log_times_by_slice(run, t_s: np.ndarray) -> np.ndarray:
    """The definition, one slice of 50 at a time (the recorder's code before it did all
    slices at once): a non-finite time takes its slice's first (or 0), a non-finite first
    the run's last good time."""
    from target.runfiles.recorder import _TIME_SLICE

    out = np.empty(len(t_s), dtype=np.int64)
    for start in range(0, len(t_s), _TIME_SLICE):
        part = t_s[start : start + _TIME_SLICE]
        first = run.log_time_ns(float(part[0]))
        t = np.where(np.isfinite(part), part, part[0] if np.isfinite(part[0]) else 0.0)
        times = np.round(t.astype(np.float64) * 1e9).astype(np.int64) + run.origin_ns
        times[0] = first
        out[start : start + len(part)] = np.maximum(times, 0)
    return out


def test_log_times_of_all_slices_at_once_equal_slice_by_slice():
    from target.runfiles.recorder import _log_times_ns, _Run

    rng = np.random.default_rng(3)
    for trial in range(200):
        n = int(rng.integers(1, 1200))
        t_s = rng.uniform(-1.0, 100.0, n)
        if trial % 3:
            bad = rng.random(n) < rng.choice([0.01, 0.2, 0.9])
            t_s[bad] = rng.choice([np.nan, np.inf, -np.inf], int(bad.sum()))
        origin = None if trial % 5 == 0 else int(rng.integers(0, 2**62))
        got_run = _Run("r", {}, Path("p"), Path("f"), 0.0, origin, last_t_s=float(trial))
        want_run = _Run("r", {}, Path("p"), Path("f"), 0.0, origin, last_t_s=float(trial))
        got = _log_times_ns(got_run, t_s)
        want_run.origin_ns = got_run.origin_ns  # anchored to the wall clock if None
        np.testing.assert_array_equal(got, _log_times_by_slice(want_run, t_s))


@pytest.mark.parametrize("level", [1, -1])
def test_faster_zstd_levels_write_the_same_run(tmp_path, level):
    """The virtual clock's level: the same messages as at level 3, read by the loader."""
    from target.runfiles.recorder import VIRTUAL_CLOCK_ZSTD_LEVEL

    assert VIRTUAL_CLOCK_ZSTD_LEVEL in (1, -1)
    samples = make_samples(2600)
    messages = {}
    for lvl in (3, level):
        with Recorder(tmp_path / str(lvl), fsync=False, zstd_level=lvl) as rec:
            rec.start_run("r-level", METADATA, time_origin_ns=1_700_000_000_000_000_000)
            rec.event(EVENTS[0])
            for i in range(0, len(samples), 1000):
                rec.write(samples[i : i + 1000])
            rec.finish_run()
        with open(tmp_path / str(lvl) / "r-level.mcap", "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            messages[lvl] = [(c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages()]
        run = load_mcap(tmp_path / str(lvl) / "r-level.mcap")
        for name in SAMPLE_FIELDS:
            np.testing.assert_array_equal(bits(run.samples[name].to_numpy()), bits(samples[name]))
    assert messages[level] == messages[3]
    files = [(tmp_path / str(lvl) / "r-level.mcap").read_bytes() for lvl in (3, level)]
    assert files[0] != files[1]


def test_recorder_process_counts_every_command_done_with_refused_ones_too(tmp_path):
    """behind() counts commands sent and not yet done with, from the child's counters:
    handled by its writer, or never queued (an event the recorder refuses). The
    reference is the count of commands sent here."""
    from target.runfiles.recorder_proc import RecorderProcess

    samples = make_samples(3000)
    with RecorderProcess(tmp_path, fsync=False) as rp:
        rp.start_run("r-count", METADATA)
        for i in range(0, len(samples), 500):
            rp.write(samples[i : i + 500])
        rp.event({"t_s": "late", "type": "bad"})  # refused in the child: never queued
        rp.event(EVENTS[0])
        rp.finish_run()
        sent = 1 + 6 + 2 + 1
        deadline = time.monotonic() + 20.0
        while rp.behind(0) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not rp.behind(0)
        assert rp._sent == sent
        assert (rp._done[0], rp._done[1]) == (1, sent - 1)
    assert len(load_mcap(tmp_path / "r-count.mcap").samples) == len(samples)
