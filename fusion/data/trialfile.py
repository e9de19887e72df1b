"""One Parquet file per trial: write it atomically and deterministically, read it back with checks.

Layout (DESIGN.md, "Data sets and files"): one row per 60 Hz sample; columns ``t_s``, the 142
tactile channels by name in :data:`fusion.data.channels.CHANNELS` order, then the series the trial has
(:meth:`fusion.data.trial.Trial.series`, ``extra_<name>`` for extra columns), all float64. The
:class:`~fusion.data.trial.TrialMeta` is JSON under the schema-metadata key :data:`META_KEY`, so the
file alone says where the trial came from. Every page carries a CRC32 that the reader verifies, so a
changed byte is refused rather than read as data (files written without them still read).
"""

from __future__ import annotations

import json
import os
import secrets
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fusion.data.channels import CHANNELS, N_CHANNELS
from fusion.data.trial import REQUIRED_SERIES, SCHEMA_VERSION, SERIES_COLUMNS, Trial, TrialMeta

META_KEY = b"pivot_fusion"
SUPPORTED_SCHEMA_VERSIONS = (SCHEMA_VERSION,)
EXTRA_PREFIX = "extra_"
TIME_COLUMN = "t_s"
_CHANNEL_SET = frozenset(CHANNELS)
_SERIES_SET = frozenset(SERIES_COLUMNS)
_REASON_CHARS = 200


class TrialFileError(ValueError):
    """A trial file that cannot be written or read; the message names the file and the problem."""


def write_trial(trial: Trial, path: Path) -> None:
    """Write ``trial`` to the Parquet file ``path`` (parent folders are created).

    The file appears complete or not at all (temporary file in the same folder, then rename), and
    the same trial always gives the same bytes. Refuses what :func:`read_trial` would refuse.
    """
    path = Path(path)
    if trial.meta.schema_version not in SUPPORTED_SCHEMA_VERSIONS:
        raise TrialFileError(
            f"{path}: trial metadata has schema_version {trial.meta.schema_version}, but this writer "
            f"writes version {SCHEMA_VERSION}; build the TrialMeta with the default schema_version"
        )
    columns = {TIME_COLUMN: trial.t_s}
    columns.update({name: trial.tactile[:, i] for i, name in enumerate(CHANNELS)})
    columns.update({name: col for name, col in trial.series().items() if name != TIME_COLUMN})
    arrays = {name: np.asarray(col, dtype=np.float64) for name, col in columns.items()}
    _check_values(path, arrays)
    try:
        meta_json = json.dumps(trial.meta.to_json_dict(), sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as err:
        raise TrialFileError(
            f"{path}: trial metadata cannot be stored as JSON ({err}); use plain Python numbers, "
            "strings, lists and dicts, and no NaN or infinity"
        ) from None
    table = pa.table(
        {name: pa.array(col, type=pa.float64()) for name, col in arrays.items()},
        metadata={META_KEY: meta_json.encode()},
    )
    sink = pa.BufferOutputStream()
    # Plain encoding: sensor noise defeats dictionaries, and trying them only costs time. A CRC per
    # page lets read_trial tell bit rot from data.
    pq.write_table(table, sink, compression="snappy", use_dictionary=False, write_page_checksum=True)
    atomic_write_bytes(path, sink.getvalue().to_pybytes())


def read_trial(path: Path) -> Trial:
    """Read and check a trial file written by :func:`write_trial`; raise :class:`TrialFileError` if it is bad."""
    path = Path(path)
    if not path.exists():
        raise TrialFileError(f"{path}: no such trial file; check the path (trial files end in .parquet)")
    if not path.is_file():
        raise TrialFileError(f"{path}: is not a file; pass one .parquet trial file (use fusion.data.dataset for folders)")
    try:  # pages written with a checksum are verified; older files, without, are read as before
        with pq.ParquetFile(path, page_checksum_verification=True) as parquet:
            table = parquet.read()
    except (pa.ArrowException, OSError) as err:
        raise _unreadable(path, err) from None
    meta = _read_meta(path, table.schema.metadata or {})
    names = _check_columns(path, table.column_names)
    arrays = {name: _column_values(path, table, name) for name in names}
    _check_values(path, arrays)
    return Trial(
        meta=meta,
        t_s=arrays[TIME_COLUMN],
        tactile=np.column_stack([arrays[name] for name in CHANNELS]),
        **{name: arrays.get(name) for name in SERIES_COLUMNS if name != TIME_COLUMN},
        extra={name.removeprefix(EXTRA_PREFIX): col for name, col in arrays.items() if name.startswith(EXTRA_PREFIX)},
    )


def sample_count(path: Path) -> int:
    """The number of 60 Hz samples in the trial file ``path``, from its footer (no data is read)."""
    try:
        return pq.read_metadata(path).num_rows
    except (pa.ArrowException, OSError) as err:
        raise _unreadable(Path(path), err) from None


def _unreadable(path: Path, err: Exception) -> TrialFileError:
    """The error for a file that Parquet cannot read: a failed page checksum, or not Parquet at all."""
    reason = str(err).splitlines()[0][:_REASON_CHARS]  # arrow may append a whole schema dump
    if "checksum" in reason.lower():
        return TrialFileError(f"{path}: is damaged: a page's checksum does not match its contents ({reason}); the "
                              "file changed on disk or in a copy, so restore it from a backup or write it again")
    return TrialFileError(f"{path}: not a readable Parquet file, it may be truncated or of another format ({reason}); "
                          "write it again with write_trial")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a crash leaves the old file or the new one, never a part.

    The file gets the mode any new file gets (0o666 less the umask): the temporary file is created
    with ``os.open``, not ``tempfile.mkstemp``, whose files are private (0o600) whatever the umask.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _read_meta(path: Path, metadata: dict[bytes, bytes]) -> TrialMeta:
    raw = metadata.get(META_KEY)
    if raw is None:
        raise TrialFileError(
            f"{path}: has no {META_KEY.decode()!r} metadata, so it was not written by write_trial; "
            "published-dataset CSVs are imported with fusion.data.csv_import.import_csv"
        )
    try:
        d = json.loads(raw)
    except ValueError as err:
        raise TrialFileError(f"{path}: its {META_KEY.decode()!r} metadata is not valid JSON ({err})") from None
    if not isinstance(d, dict):
        raise TrialFileError(f"{path}: its {META_KEY.decode()!r} metadata must be a JSON object, got {type(d).__name__}")
    version = d.get("schema_version")
    if version not in SUPPORTED_SCHEMA_VERSIONS:
        supported = ", ".join(str(v) for v in SUPPORTED_SCHEMA_VERSIONS)
        raise TrialFileError(
            f"{path}: unknown schema_version {version!r}; this reader supports {supported}; "
            "read it with the fusion version that wrote it, or write it again"
        )
    try:
        return TrialMeta.from_json_dict(d)
    except (KeyError, TypeError, ValueError) as err:
        raise TrialFileError(f"{path}: its {META_KEY.decode()!r} metadata does not describe a TrialMeta ({err!r})") from None


def _check_columns(path: Path, names: list[str]) -> list[str]:
    """The file's column names, once the set is known to be complete and free of strangers."""
    duplicates = sorted(name for name, count in Counter(names).items() if count > 1)
    if duplicates:
        raise TrialFileError(f"{path}: duplicate columns {duplicates}; each column name must appear once")
    present = set(names)
    unknown = [n for n in names if n not in _CHANNEL_SET and n not in _SERIES_SET and not n.startswith(EXTRA_PREFIX)]
    missing = [c for c in CHANNELS if c not in present]
    if missing:
        found = N_CHANNELS - len(missing)
        hint = f"; unrecognised columns: {unknown[:5]}" if unknown else ""
        raise TrialFileError(
            f"{path}: found {found} of the {N_CHANNELS} tactile channels, first missing {missing[0]!r}{hint}; "
            "channel names and order are in fusion.data.channels.CHANNELS"
        )
    if unknown:
        raise TrialFileError(
            f"{path}: unknown columns {unknown[:5]}; allowed are t_s, the tactile channels, {list(SERIES_COLUMNS[1:])} "
            f"and extra columns named '{EXTRA_PREFIX}<name>'"
        )
    absent = [s for s in REQUIRED_SERIES if s not in present]
    if absent:
        raise TrialFileError(f"{path}: missing required columns {absent}; every trial file needs {list(REQUIRED_SERIES)}")
    return names


def _column_values(path: Path, table: pa.Table, name: str) -> np.ndarray:
    column = table.column(name)
    if not (pa.types.is_floating(column.type) or pa.types.is_integer(column.type)):
        raise TrialFileError(f"{path}: column {name!r} has type {column.type}, expected float64")
    if column.null_count:
        row = int(np.argmax(column.is_null().to_numpy(zero_copy_only=False)))
        raise TrialFileError(f"{path}: column {name!r} has a missing (null) value at row {row}")
    return column.to_numpy().astype(np.float64, copy=False)


def _check_values(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Refuse an empty trial, non-finite values and time that does not strictly increase."""
    t = arrays[TIME_COLUMN]
    if len(t) == 0:
        raise TrialFileError(f"{path}: the trial has no samples; a trial file needs at least one row")
    for name, col in arrays.items():
        finite = np.isfinite(col)
        if not finite.all():
            row = int(np.argmin(finite))
            raise TrialFileError(f"{path}: column {name!r} has a non-finite value ({col[row]}) at row {row}")
    steps = np.diff(t)
    if (steps <= 0).any():
        row = int(np.argmax(steps <= 0)) + 1
        raise TrialFileError(
            f"{path}: t_s is not strictly increasing at row {row} ({t[row - 1]} s then {t[row]} s); "
            "samples must be in time order without repeats"
        )
