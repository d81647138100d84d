"""Run files carry every CRC MCAP defines: chunk, data section and summary.

Real MCAP files written by the recorder (``tests/_runfiles.record_run``) and by
the recovery of a truncated one (``target.runfiles.recover``), read back with the mcap
library's CRC validation on (``StreamReader(validate_crcs=True)`` checks every
chunk and the Data End record's data-section CRC; ``make_reader(...,
validate_crcs=True)`` the chunks through the summary). The reference CRCs are
``zlib.crc32`` over the bytes the MCAP specification names: the data section
is every byte before the Data End record, the summary CRC covers the summary
section through the footer's offsets.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import DataEnd, Footer
from mcap.stream_reader import CRCValidationError, StreamReader

from target.runfiles.recover import recover_file
from tests._runfiles import make_samples, record_run

_CHUNK = 0x06
_MESSAGE_INDEX = 0x07
_DATA_END = 0x0F
_RECORD_HEAD = struct.Struct("<BQ")


def _records(path: Path) -> list:
    with open(path, "rb") as f:
        return list(StreamReader(f, validate_crcs=True).records)


def _walk(raw: bytes) -> list[tuple[int, int, int]]:
    """``(opcode, offset, body length)`` of each record of the data section, Data End
    included (walking the records from the magic, as the specification lays them)."""
    out, pos = [], 8
    while True:
        opcode, length = _RECORD_HEAD.unpack_from(raw, pos)
        out.append((opcode, pos, length))
        if opcode == _DATA_END:
            return out
        pos += _RECORD_HEAD.size + length


def _check_all_crcs(path: Path) -> None:
    raw = path.read_bytes()
    records = _records(path)  # raises CRCValidationError on any mismatch
    walked = _walk(raw)
    data_end = next(r for r in records if isinstance(r, DataEnd))
    assert data_end.data_section_crc != 0, "data-section CRC not written"
    assert data_end.data_section_crc == zlib.crc32(raw[: walked[-1][1]])
    chunk_crcs = [
        struct.unpack_from("<I", raw, pos + _RECORD_HEAD.size + 24)[0]
        for opcode, pos, _n in walked
        if opcode == _CHUNK
    ]
    assert chunk_crcs and all(chunk_crcs), "a chunk without its CRC"
    footer = next(r for r in records if isinstance(r, Footer))
    # summary CRC: summary section through the footer's opcode, length and offsets
    footer_at = len(raw) - 8 - (_RECORD_HEAD.size + 8 + 8 + 4)
    assert footer.summary_crc != 0
    assert footer.summary_crc == zlib.crc32(raw[footer.summary_start : footer_at + 9 + 16])
    with open(path, "rb") as f:
        assert sum(1 for _ in make_reader(f, validate_crcs=True).iter_messages()) > 0


def test_a_recorded_run_validates_every_crc(tmp_path):
    record_run(tmp_path, "s1-run1", make_samples(3217))
    _check_all_crcs(tmp_path / "s1-run1.mcap")


def test_a_recovered_run_validates_every_crc(tmp_path):
    record_run(tmp_path, "s1-run2", make_samples(5000))
    raw = (tmp_path / "s1-run2.mcap").read_bytes()
    part = tmp_path / "s1-run3.mcap.part"
    part.write_bytes(raw[: int(len(raw) * 0.7)])  # a crash left the file cut here
    result = recover_file(part, tmp_path / "s1-run3.mcap")
    assert not result.source_complete and result.samples_kept > 0
    _check_all_crcs(tmp_path / "s1-run3.mcap")


def test_a_flipped_byte_fails_the_crc_validation(tmp_path):
    """The validation is live: one flipped bit of a message index (outside every chunk,
    so only the data-section CRC covers it) is caught."""
    record_run(tmp_path, "s1-run4", make_samples(3000))
    path = tmp_path / "s1-run4.mcap"
    raw = bytearray(path.read_bytes())
    _op, pos, _n = next(r for r in _walk(bytes(raw)) if r[0] == _MESSAGE_INDEX)
    raw[pos + _RECORD_HEAD.size + 6] ^= 0x01  # the low byte of its first log time
    path.write_bytes(bytes(raw))
    with pytest.raises(CRCValidationError):
        _records(path)
