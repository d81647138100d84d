"""The target's run index serves only complete runs, in bounded chunks, by safe run id.

Reference: the bytes of the file on disk and hashlib's SHA-256 over them.
"""

from __future__ import annotations

import hashlib
import json

import pytest

from common.errors import NotFoundError, ValidationError
from target.runfiles.store import MAX_CHUNK_BYTES, RunIndex
from tests._runfiles import make_samples, record_run


@pytest.fixture
def index(tmp_path):
    record_run(tmp_path, "stage1-r1", make_samples(3000))
    return RunIndex(tmp_path)


def test_chunks_reassemble_the_file_and_match_the_listed_sha256(index, tmp_path):
    (entry,) = index.list()
    size, chunk = entry["size_bytes"], 64 * 1024
    data = b"".join(index.read_chunk("stage1-r1", off, chunk) for off in range(0, size, chunk))
    assert data == (tmp_path / "stage1-r1.mcap").read_bytes()
    assert hashlib.sha256(data).hexdigest() == entry["sha256"]
    assert index.read_chunk("stage1-r1", size, 10) == b""  # offset at the end: nothing
    assert len(index.read_chunk("stage1-r1", size - 5, MAX_CHUNK_BYTES)) == 5


@pytest.mark.parametrize(
    "run_id", ["../x", "..", "../../etc/passwd", "/etc/passwd", "a/b", "", "x" * 200, "a\x00b"]
)
def test_unsafe_run_ids_are_refused_before_the_filesystem(index, run_id):
    with pytest.raises(ValidationError, match="run id"):
        index.read_chunk(run_id, 0, 10)
    with pytest.raises(ValidationError, match="run id"):
        index.ack(run_id)


@pytest.mark.parametrize(
    ("offset", "length", "field"),
    [
        (-1, 10, "offset"),
        (10**9, 10, "offset"),
        (0, 0, "length"),
        (0, MAX_CHUNK_BYTES + 1, "length"),
        (0, True, "length"),
        (0.5, 10, "offset"),
    ],
)
def test_out_of_range_offsets_and_lengths_are_refused(index, offset, length, field):
    with pytest.raises(ValidationError) as err:
        index.read_chunk("stage1-r1", offset, length)
    assert err.value.field == field


def test_symlink_leading_out_of_the_run_dir_is_refused(tmp_path):
    outside = tmp_path / "secret"
    outside.write_bytes(b"secret")
    run_dir = tmp_path / "runs"
    run_dir.mkdir()
    (run_dir / "evil.mcap").symlink_to(outside)
    (run_dir / "evil.json").write_text(
        json.dumps({"run_id": "evil", "complete": True, "size_bytes": 6, "sha256": "0"})
    )
    with pytest.raises(ValidationError, match="outside"):
        RunIndex(run_dir).read_chunk("evil", 0, 6)


def test_incomplete_runs_are_listed_but_not_served_or_acked(tmp_path):
    (tmp_path / "r-part.mcap.part").write_bytes(b"\x89MCAP0\r\n")
    index = RunIndex(tmp_path)
    (entry,) = index.list()
    assert entry["run_id"] == "r-part" and not entry["complete"] and entry["sha256"] is None
    with pytest.raises(NotFoundError):
        index.read_chunk("r-part", 0, 8)
    with pytest.raises(NotFoundError):
        index.ack("r-part")
    assert (tmp_path / "r-part.mcap.part").exists()


def test_ack_deletes_the_targets_copy(index, tmp_path):
    index.ack("stage1-r1")
    assert index.list() == []
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    with pytest.raises(NotFoundError):
        index.ack("stage1-r1")
    with pytest.raises(NotFoundError):
        index.read_chunk("nope", 0, 1)
