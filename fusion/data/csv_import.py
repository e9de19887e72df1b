"""The published data set's CSVs imported as trial files: a header row, then per row the 142 tactile
channels and the 7 label columns."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fusion.data.channels import CHANNELS, N_CHANNELS
from fusion.data.dataset import MANIFEST_NAME, TRIAL_SUFFIX, DatasetError, ManifestEntry, read_manifest, write_manifest
from fusion.data.timing import SAMPLE_RATE_HZ
from fusion.data.trial import Protocol, Trial, TrialMeta
from fusion.data.trialfile import TrialFileError, write_trial

# The published data set: per row the 142 channels, then 7 undocumented label columns, of which
# the 5th from the end is the filtered angle (deg) and the last the filtered angular velocity (deg/s).
CSV_LABEL_COLUMNS = 7
CSV_COLUMNS = N_CHANNELS + CSV_LABEL_COLUMNS
CSV_ANGLE_COLUMN = -5
CSV_OMEGA_COLUMN = -1
CSV_LABEL_PREFIX = "label_"  # the other label columns become Trial.extra["label_<k>"], k = 0..6
COLUMN_NUMBERS = [str(c) for c in range(CSV_COLUMNS)]  # the published files' header, as DataFrame.to_csv writes it


def import_csv(
    src: Path,
    out_dir: Path,
    *,
    angle_column: int | str = CSV_ANGLE_COLUMN,
    omega_column: int | str = CSV_OMEGA_COLUMN,
    object_name: str | None = None,
) -> list[Path]:
    """Import the published data set's CSVs (``src``: one file or a folder of ``*.csv``) into ``out_dir``.

    Writes ``<csv stem>.parquet`` per CSV and a manifest; returns the written paths, sorted.
    ``angle_column``/``omega_column`` pick α (deg) and ω (deg/s) among the 7 label columns, by
    index into the row (default -5 and -1) or by header name; the other 5 labels are kept as
    ``Trial.extra["label_<k>"]`` with k their position among the label columns (0..6). The first row
    is always the header, as the authors' loader (pandas' ``read_csv`` defaults) reads it: the column
    numbers 0..148 (what ``DataFrame.to_csv`` writes, as in the published files) or 149 column names;
    any other first row (a data row, a number among names) is refused, since taking it as the header
    would silently drop a sample. The object name is ``object_name`` if given, else the
    file stem up to its first ``_`` (``toothpaste_012.csv`` → ``toothpaste``). If some CSVs fail,
    the others are still written and listed, then :class:`DatasetError` names every failure.
    """
    src, out_dir = Path(src), Path(out_dir)
    # Indices can be checked once, before any file is read; header names only per file.
    by_index = [
        _label_index(src, spec, header=(), what=what)
        for spec, what in ((angle_column, "angle_column"), (omega_column, "omega_column"))
        if not isinstance(spec, str)
    ]
    if len(by_index) == 2 and by_index[0] == by_index[1]:
        raise DatasetError(f"{src}: angle_column and omega_column both name column {by_index[0]}; give two different columns")
    csv_files = _csv_files(src)
    _refuse_foreign_manifest(out_dir, {f.stem + TRIAL_SUFFIX for f in csv_files})
    written, entries, failures = [], [], []
    for csv_path in csv_files:
        out = out_dir / f"{csv_path.stem}{TRIAL_SUFFIX}"
        try:
            trial = _csv_trial(csv_path, angle_column=angle_column, omega_column=omega_column, object_name=object_name)
            write_trial(trial, out)
        except (DatasetError, TrialFileError) as err:  # each names its file
            failures.append(str(err))
            continue
        written.append(out)
        entries.append(ManifestEntry.from_trial(trial, out.name))
    if entries:
        config = {"source": str(src), "angle_column": angle_column, "omega_column": omega_column, "object_name": object_name}
        write_manifest(out_dir, entries, config=config, created_by="fusion.data.csv_import.import_csv")
    if failures:
        raise DatasetError(
            f"{src}: {len(failures)} of {len(csv_files)} CSVs could not be imported into {out_dir} "
            f"(the {len(written)} others were written and listed in its manifest):\n  " + "\n  ".join(failures)
        )
    return written


def _csv_files(src: Path) -> list[Path]:
    if src.is_dir():
        files = sorted(p for p in src.glob("*.csv") if p.is_file())
        if not files:
            raise DatasetError(f"{src}: no *.csv files in this folder; pass the folder holding the published trial CSVs")
        return files
    if src.is_file():
        return [src]
    raise DatasetError(f"{src}: no such file or folder; pass a trial CSV or a folder of them")


def _refuse_foreign_manifest(out_dir: Path, names: set[str]) -> None:
    """Refuse to overwrite a manifest that lists trials this import would not write."""
    if not (out_dir / MANIFEST_NAME).exists():
        return
    _, entries = read_manifest(out_dir)
    foreign = [e.file for e in entries if e.file not in names]
    if foreign:
        raise DatasetError(
            f"{out_dir}: already holds a data set whose manifest lists {len(foreign)} other trial(s), first {foreign[0]!r}; "
            "import into an empty folder"
        )


def _csv_trial(path: Path, *, angle_column: int | str, omega_column: int | str, object_name: str | None) -> Trial:
    """One published-data-set CSV as a Trial (not written anywhere)."""
    try:
        with path.open(newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            numbered = [(reader.line_num, row) for row in reader if row]  # blank lines carry nothing
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise DatasetError(f"{path}: cannot be read as a text CSV ({err})") from None
    if not numbered:
        raise DatasetError(f"{path}: the file is empty")
    if len(numbered[0][1]) != CSV_COLUMNS:
        raise DatasetError(
            f"{path}: expected {CSV_COLUMNS} = {N_CHANNELS} tactile + {CSV_LABEL_COLUMNS} label columns, found "
            f"{len(numbered[0][1])} on line {numbered[0][0]}; angle_column/omega_column only choose among the label "
            "columns, so remove any index or extra columns first"
        )
    header = _header(path, line=numbered[0][0], cells=numbered[0][1])
    numbered = numbered[1:]
    if not numbered:
        raise DatasetError(f"{path}: has a header row but no data rows")
    for line, row in numbered:
        if len(row) != CSV_COLUMNS:
            raise DatasetError(f"{path}: line {line} has {len(row)} cells, expected {CSV_COLUMNS} like the header")
    try:
        data = np.array([[float(cell) for cell in row] for _, row in numbered], dtype=np.float64)
    except ValueError:
        line, col, cell = next((ln, c, v) for ln, row in numbered for c, v in enumerate(row) if not _is_number(v))
        raise DatasetError(f"{path}: line {line}, column {col} ({_csv_column_name(col)}) holds {cell!r}, not a number") from None
    bad = np.flatnonzero(~np.isfinite(data))
    if bad.size:
        row, col = divmod(int(bad[0]), CSV_COLUMNS)
        raise DatasetError(
            f"{path}: line {numbered[row][0]}, column {col} ({_csv_column_name(col)}) holds {data[row, col]}, "
            "not a finite number; the file may be damaged"
        )
    angle = _label_index(path, angle_column, header=header, what="angle_column")
    omega = _label_index(path, omega_column, header=header, what="omega_column")
    if angle == omega:
        raise DatasetError(f"{path}: angle_column and omega_column both name column {angle}; give two different columns")
    meta = TrialMeta(
        object_name=object_name or path.stem.split("_", 1)[0] or path.stem,
        protocol=Protocol.IMPORTED,
        source=f"csv:{path.name}",
        config={"angle_column": angle, "omega_column": omega},
    )
    labels = range(N_CHANNELS, CSV_COLUMNS)
    return Trial(
        meta=meta,
        t_s=np.arange(len(data)) / SAMPLE_RATE_HZ,
        tactile=np.ascontiguousarray(data[:, :N_CHANNELS]),
        alpha_deg=data[:, angle].copy(),
        omega_deg_s=data[:, omega].copy(),
        extra={_csv_column_name(c): data[:, c].copy() for c in labels if c not in (angle, omega)},
    )


def _header(path: Path, *, line: int, cells: list[str]) -> list[str]:
    """The header row's names (stripped): the column numbers 0..148, or names none of which is a number."""
    names = [cell.strip() for cell in cells]
    numeric = [_is_number(name) for name in names]
    if names == COLUMN_NUMBERS or not any(numeric):
        return names
    what = (f"the header (line {line}, read as the authors' loader reads it) must be the column numbers "
            f"0..{CSV_COLUMNS - 1} or {CSV_COLUMNS} column names")
    if all(numeric):
        c = next(c for c, name in enumerate(names) if name != COLUMN_NUMBERS[c])
        raise DatasetError(
            f"{path}: {what}, but holds other numbers (column {c}: {names[c]!r}): a data row, so the file has lost "
            f"its header; add the header row back (0,1,...,{CSV_COLUMNS - 1})"
        )
    minority = sum(numeric) * 2 < len(names)  # report the odd one out: a number among names, or text among numbers
    c = next(c for c, is_number in enumerate(numeric) if is_number == minority)
    raise DatasetError(
        f"{path}: {what}, but mixes numbers and text (column {c}, {_csv_column_name(c)}: {names[c]!r}): a damaged "
        "header, or a damaged data row in its place; restore the header row"
    )


def _label_index(path: Path, spec: int | str, *, header: Sequence[str], what: str) -> int:
    """The 0-based column of a label chosen by index into the row or by header name."""
    if isinstance(spec, str):
        if spec not in header:
            raise DatasetError(f"{path}: {what}={spec!r}: no such column; the label columns are {header[N_CHANNELS:]}")
        index = header.index(spec)
    elif -CSV_COLUMNS <= spec < CSV_COLUMNS:
        index = spec % CSV_COLUMNS
    else:
        raise DatasetError(f"{path}: {what}={spec} is outside the {CSV_COLUMNS} columns")
    if index < N_CHANNELS:
        raise DatasetError(
            f"{path}: {what}={spec!r} names tactile channel {CHANNELS[index]!r}; it must be one of the "
            f"{CSV_LABEL_COLUMNS} label columns ({N_CHANNELS}..{CSV_COLUMNS - 1}, or -{CSV_LABEL_COLUMNS}..-1)"
        )
    return index


def _csv_column_name(col: int) -> str:
    return CHANNELS[col] if col < N_CHANNELS else f"{CSV_LABEL_PREFIX}{col - N_CHANNELS}"


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True
