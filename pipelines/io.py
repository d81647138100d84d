"""Load recorded runs into pandas: MCAP run files, CSV and Parquet.

Every loader returns a :class:`RunData` whose ``samples`` DataFrame has one row
per tick and the columns :data:`common.wire.SAMPLE_FIELDS` (``t_s`` is a column,
seconds; dtypes as in :data:`common.wire.SAMPLE_DTYPE`), in that order.

- MCAP (``.mcap``): from the compact ``/batch`` channel (bit-exact; the chunks of
  the viewable ``/samples`` channel are never decompressed), plus the ``lsctl.run``
  metadata and the ``/events``. A file with only ``/samples`` loads from those.
- CSV (``.csv``) and Parquet (``.parquet``/``.pq``): a header row / columns named
  ``t_s`` and any sample fields (docs/cli.md#csv-input). ``t_s`` is required and
  must increase; missing float columns become NaN, a missing ``seq`` becomes
  0, 1, 2, ... and a missing ``flags`` 0. Other columns are kept after the sample fields.

A corrupt, truncated or non-lsctl file raises :class:`common.errors.ValidationError`
naming the file and what is wrong.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from common import runformat as rf
from common import sample_pb
from common.errors import ValidationError
from common.wire import SAMPLE_DTYPE, SAMPLE_FIELDS

__all__ = [
    "RunData",
    "load_any",
    "load_csv",
    "load_many",
    "load_mcap",
    "load_parquet",
    "load_run",
    "samples_frame",
]

_PARQUET_SUFFIXES = (".parquet", ".pq")
_RECOVER_HINT = "; a truncated run can be rewritten with `lsctl runs recover FILE`"


@dataclass(frozen=True)
class RunData:
    """One loaded run.

    Attributes
    ----------
    samples : pandas.DataFrame
        One row per tick, columns :data:`common.wire.SAMPLE_FIELDS` (SI units).
    metadata : dict of str
        The ``lsctl.run`` metadata (empty for CSV/Parquet).
    events : pandas.DataFrame
        ``/events`` messages, columns ``t_s``, ``type`` and any others.
    source : Path
        The file it came from.
    run_id : str
        From the metadata, else the file name without its suffix.
    end : dict of str
        The ``lsctl.run_end`` record (``complete``, ``reason``); empty if absent.
    recovery : dict of str
        The ``lsctl.recovery`` record of a recovered file; empty otherwise.
    """

    samples: pd.DataFrame
    metadata: dict[str, str]
    events: pd.DataFrame
    source: Path
    run_id: str
    end: dict[str, str] = field(default_factory=dict)
    recovery: dict[str, str] = field(default_factory=dict)


def samples_frame(samples: np.ndarray) -> pd.DataFrame:
    """DataFrame of an array of :data:`common.wire.SAMPLE_DTYPE` records (columns copied)."""
    return pd.DataFrame({name: samples[name] for name in SAMPLE_FIELDS}, copy=True)


def load_any(path: str | Path) -> RunData:
    """Load a run from ``.mcap``, ``.csv``, ``.parquet``/``.pq`` (by suffix)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".mcap":
        return load_mcap(path)
    if suffix == ".csv":
        return load_csv(path)
    if suffix in _PARQUET_SUFFIXES:
        return load_parquet(path)
    raise ValidationError(
        f"{path}: unknown file type {suffix or '(none)'!r}; expected .mcap, .csv, .parquet",
        field="path",
    )


def load_run(path: str | Path) -> tuple[pd.DataFrame, dict[str, str], pd.DataFrame]:
    """``(samples, metadata, events)`` of any run file: :func:`load_any` as a tuple."""
    run = load_any(path)
    return run.samples, run.metadata, run.events


def load_many(paths: Iterable[str | Path]) -> pd.DataFrame:
    """Samples of several runs in one table, with a ``run_id`` column first."""
    frames = []
    for path in paths:
        run = load_any(path)
        frame = run.samples
        frame.insert(0, "run_id", run.run_id)
        frames.append(frame)
    if not frames:
        return pd.DataFrame({"run_id": pd.Series(dtype=str), **_empty_columns()})
    return pd.concat(frames, ignore_index=True)


# --------------------------------------------------------------------------- MCAP


def load_mcap(
    path: str | Path, *, channel: str = "batch", max_duration_s: float | None = None
) -> RunData:
    """Load an lsctl MCAP run.

    Parameters
    ----------
    path : str or Path
        A complete run file (``.mcap`` with a footer).
    channel : {"batch", "samples"}
        Where the samples come from: ``/batch`` (fast, bit-exact) or the per-tick
        ``/samples`` messages through the ``mcap`` package's reader (slower;
        protobuf, bit-exact; in format-1 files JSON, NaN where it has null). A
        file without ``/batch`` falls back to ``/samples``.
    max_duration_s : float, optional
        Only ``/samples`` messages logged in the first ``max_duration_s`` [s] of the
        run (``channel="samples"`` only).

    Raises
    ------
    ValidationError
        Not an MCAP file, truncated or corrupt, or not an lsctl run.
    """
    from pipelines import runfile_reader

    path = Path(path)
    if channel not in ("batch", "samples"):
        raise ValidationError(f"channel {channel!r} must be 'batch' or 'samples'", field="channel")
    try:
        f = open(path, "rb")  # noqa: SIM115 - closed below
    except OSError as err:
        raise ValidationError(f"{path}: cannot open: {err.strerror}", field="path") from err
    with f:
        try:
            summary = runfile_reader.read_summary(f)
            metadata = runfile_reader.read_metadata(f, summary)
        except Exception as err:  # any struct/decoding error means a bad file
            text = (
                err.message if isinstance(err, ValidationError) else f"{type(err).__name__}: {err}"
            )
            raise ValidationError(
                f"{path}: not a readable MCAP run file (truncated or corrupt: {text})"
                f"{_RECOVER_HINT}",
                field="path",
            ) from err
        run_meta = metadata.get(rf.RUN_METADATA_NAME)
        topics = {ch.topic: ch for ch in summary.channels.values()}
        if run_meta is None:
            raise ValidationError(
                f"{path}: not an lsctl run: no {rf.RUN_METADATA_NAME!r} metadata "
                f"(topics: {sorted(topics) or 'none'})",
                field="path",
            )
        _check_format(path, run_meta, topics, summary)
        use_batch = channel == "batch" and rf.TOPIC_BATCH in topics
        if not use_batch and rf.TOPIC_SAMPLES not in topics:
            raise ValidationError(
                f"{path}: lsctl run has neither {rf.TOPIC_BATCH} nor {rf.TOPIC_SAMPLES}",
                field="path",
            )
        try:
            if use_batch:
                samples, events = runfile_reader.read_batches(f, summary)
            else:
                samples, events = _read_viewable_samples(f, summary, max_duration_s)
        except ValidationError as err:
            raise ValidationError(f"{path}: {err.message}", field="path") from err
        except Exception as err:
            raise ValidationError(
                f"{path}: corrupt data ({type(err).__name__}: {err}){_RECOVER_HINT}",
                field="path",
            ) from err
    return RunData(
        samples=samples,
        metadata=run_meta,
        events=_events_frame(events),
        source=path,
        run_id=run_meta.get("run_id") or _stem(path),
        end=metadata.get(rf.RUN_END_METADATA_NAME, {}),
        recovery=metadata.get(rf.RECOVERY_METADATA_NAME, {}),
    )


def _check_format(path: Path, run_meta: dict, topics: dict, summary) -> None:
    version = run_meta.get("format_version", "1")
    if not version.isdigit() or int(version) > rf.FORMAT_VERSION:
        raise ValidationError(
            f"{path}: run format_version {version!r} is newer than this reader's "
            f"{rf.FORMAT_VERSION}; upgrade lsctl",
            field="format_version",
        )
    batch = topics.get(rf.TOPIC_BATCH)
    if batch is None:
        return
    if batch.message_encoding != rf.BATCH_MESSAGE_ENCODING:
        raise ValidationError(
            f"{path}: {rf.TOPIC_BATCH} has encoding {batch.message_encoding!r}, "
            f"this reader knows {rf.BATCH_MESSAGE_ENCODING!r}",
            field="path",
        )
    schema = summary.schemas.get(batch.schema_id)
    if schema is not None and schema.data:
        try:
            layout = json.loads(schema.data)["dtype"]
        except (ValueError, KeyError, TypeError) as err:
            raise ValidationError(f"{path}: unreadable {rf.BATCH_SCHEMA_NAME} schema") from err
        if [tuple(x) for x in layout] != [tuple(x) for x in rf.BATCH_SCHEMA["dtype"]]:
            raise ValidationError(
                f"{path}: {rf.BATCH_SCHEMA_NAME} layout {layout} differs from this reader's",
                field="path",
            )


def _read_viewable_samples(f, summary, max_duration_s) -> tuple[pd.DataFrame, list[dict]]:
    """The per-tick ``/samples`` channel, through the ``mcap`` package's reader (the slow
    path): protobuf (:mod:`common.sample_pb`), or JSON in format-1 files."""
    from mcap.reader import make_reader

    f.seek(0)
    reader = make_reader(f)
    end_ns = None
    if max_duration_s is not None:
        sample_ids = {c.id for c in summary.channels.values() if c.topic == rf.TOPIC_SAMPLES}
        starts = [
            c.message_start_time
            for c in summary.chunk_indexes
            if sample_ids & set(c.message_index_offsets)
        ]
        if starts:
            end_ns = min(starts) + round(max_duration_s * 1e9)
    payloads: list[bytes] = []
    encodings: set[str] = set()
    for _schema, channel, message in reader.iter_messages(
        topics=[rf.TOPIC_SAMPLES], ending_before=end_ns, log_time_order=False
    ):
        encodings.add(channel.message_encoding)
        payloads.append(message.data)
    events = [
        json.loads(m.data)
        for _s, _c, m in reader.iter_messages(topics=[rf.TOPIC_EVENTS], log_time_order=False)
    ]
    if encodings <= {rf.PROTOBUF_ENCODING}:
        try:
            decoded = sample_pb.decode_payloads(payloads)
        except ValueError as err:
            raise ValidationError(str(err), field="path") from err
        return pd.DataFrame({name: decoded[name] for name in SAMPLE_FIELDS}), events
    if encodings != {rf.JSON_ENCODING}:
        raise ValidationError(
            f"{rf.TOPIC_SAMPLES} has encoding {sorted(encodings)}; this reader knows "
            f"{rf.PROTOBUF_ENCODING!r} and {rf.JSON_ENCODING!r}",
            field="path",
        )
    rows = [json.loads(data) for data in payloads]
    frame = pd.DataFrame.from_records(rows, columns=list(SAMPLE_FIELDS))
    return _typed(frame, "/samples"), events


def _events_frame(events: list[dict]) -> pd.DataFrame:
    if not events:
        return pd.DataFrame({"t_s": pd.Series(dtype=float), "type": pd.Series(dtype=str)})
    frame = pd.DataFrame.from_records(events)
    return frame.sort_values("t_s", kind="stable", ignore_index=True)


# --------------------------------------------------------------------------- CSV / Parquet


def load_csv(path: str | Path) -> RunData:
    """Load a CSV file with a header row: ``t_s`` and any sample field names."""
    path = Path(path)
    try:
        frame = pd.read_csv(path)
    except (OSError, ValueError, pd.errors.ParserError) as err:
        raise ValidationError(f"{path}: not a readable CSV file: {err}", field="path") from err
    return _table_run(path, frame)


def load_parquet(path: str | Path) -> RunData:
    """Load a Parquet file with columns ``t_s`` and any sample field names."""
    path = Path(path)
    try:
        frame = pd.read_parquet(path)
    except Exception as err:  # pyarrow raises its own error types
        raise ValidationError(
            f"{path}: not a readable Parquet file: {type(err).__name__}: {err}", field="path"
        ) from err
    return _table_run(path, frame)


def _table_run(path: Path, frame: pd.DataFrame) -> RunData:
    frame.columns = [str(c).strip() for c in frame.columns]
    if "t_s" not in frame.columns:
        raise ValidationError(
            f"{path}: no 't_s' column; columns are {list(frame.columns)} "
            f"(expected t_s and any of {', '.join(SAMPLE_FIELDS[2:])})",
            field="t_s",
        )
    if not set(frame.columns) & (set(SAMPLE_FIELDS) - {"seq", "t_s", "flags"}):
        raise ValidationError(
            f"{path}: no signal column besides t_s; expected any of {', '.join(SAMPLE_FIELDS[2:])}",
            field="path",
        )
    try:
        samples = _typed(frame, str(path))
    except ValidationError as err:
        raise ValidationError(f"{path}: {err.message}", field=err.field) from err
    t_s = samples["t_s"].to_numpy()
    if len(t_s) and not np.isfinite(t_s).all():
        raise ValidationError(f"{path}: t_s has non-finite values", field="t_s")
    steps = np.diff(t_s)
    if len(steps) and not (steps > 0).all():
        row = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise ValidationError(
            f"{path}: t_s must increase; row {row} has t_s = {t_s[row]} after {t_s[row - 1]}",
            field="t_s",
        )
    return RunData(
        samples=samples,
        metadata={},
        events=_events_frame([]),
        source=path,
        run_id=_stem(path),
    )


def _typed(frame: pd.DataFrame, where: str) -> pd.DataFrame:
    """Columns of SAMPLE_FIELDS in order and dtype (missing ones filled), then extras."""
    n = len(frame)
    out: dict[str, np.ndarray] = {}
    for name in SAMPLE_FIELDS:
        dtype = SAMPLE_DTYPE.fields[name][0]
        if name not in frame.columns:
            if name == "seq":
                out[name] = np.arange(n, dtype=dtype)
            elif dtype.kind == "u":
                out[name] = np.zeros(n, dtype=dtype)
            else:
                out[name] = np.full(n, np.nan, dtype=dtype)
            continue
        try:
            values = pd.to_numeric(frame[name], errors="raise").to_numpy(dtype=np.float64)
        except (ValueError, TypeError) as err:
            raise ValidationError(f"column {name!r} is not numeric: {err}", field=name) from err
        if dtype.kind == "u":
            bad = ~np.isfinite(values) | (values < 0) | (values != np.round(values))
            if bad.any():
                row = int(np.flatnonzero(bad)[0])
                raise ValidationError(
                    f"column {name!r} must hold non-negative integers; row {row} is {values[row]}",
                    field=name,
                )
        out[name] = values.astype(dtype)
    samples = pd.DataFrame(out)
    for extra in frame.columns:
        if extra not in out:
            samples[extra] = frame[extra].to_numpy()
    return samples


def _empty_columns() -> dict[str, pd.Series]:
    return {name: pd.Series(dtype=SAMPLE_DTYPE.fields[name][0]) for name in SAMPLE_FIELDS}


def _stem(path: Path) -> str:
    name = path.name
    for suffix in (rf.RUN_SUFFIX, ".csv", *_PARQUET_SUFFIXES):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return path.stem
