"""A data set is a folder of trial files, optionally listed by a manifest; and the published CSVs' import.

Manifest (``manifest.json`` in the folder)::

    {"version": 1, "created_by": "...", "config": {...}, "trials": [ManifestEntry as JSON, ...]}

With a manifest, the folder's trials are exactly the files it lists, and selections by object or
protocol are made from it without opening the files; without one, they are the folder's
``*.parquet`` files. Lists are always sorted by file name.
"""

from __future__ import annotations

import csv
import dataclasses
import json
from collections.abc import Collection, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fusion.channels import CHANNELS, N_CHANNELS
from fusion.timing import SAMPLE_RATE_HZ
from fusion.trial import Protocol, Trial, TrialMeta
from fusion.trialfile import TrialFileError, atomic_write_bytes, read_trial, write_trial

MANIFEST_NAME = "manifest.json"
MANIFEST_VERSION = 1
TRIAL_SUFFIX = ".parquet"
ALL = "all"  # the object and protocol of the summary row over every trial

# The published data set: per row the 142 channels, then 7 undocumented label columns, of which
# the 5th from the end is the filtered angle (deg) and the last the filtered angular velocity (deg/s).
CSV_LABEL_COLUMNS = 7
CSV_COLUMNS = N_CHANNELS + CSV_LABEL_COLUMNS
CSV_ANGLE_COLUMN = -5
CSV_OMEGA_COLUMN = -1
CSV_LABEL_PREFIX = "label_"  # the other label columns become Trial.extra["label_<k>"], k = 0..6


class DatasetError(ValueError):
    """A folder, manifest or CSV that cannot be used; the message names it and the problem."""


@dataclasses.dataclass(frozen=True)
class ManifestEntry:
    """One trial as the manifest lists it; ``file`` is relative to the data set's folder."""

    file: str
    object_name: str
    protocol: str  # a Protocol value, e.g. "angle-goal"
    n_samples: int
    duration_s: float
    goal_deg: float | None = None
    taped: bool | None = None
    seed: int | None = None

    @classmethod
    def from_trial(cls, trial: Trial, file: str) -> ManifestEntry:
        """The entry for ``trial`` stored as ``file`` (a name relative to the folder)."""
        return cls(
            file=file,
            object_name=trial.meta.object_name,
            protocol=trial.meta.protocol.value,
            n_samples=trial.n_samples,
            duration_s=float(trial.duration_s),
            goal_deg=trial.meta.goal_deg,
            taped=trial.meta.taped,
            seed=trial.meta.seed,
        )


_NONE = type(None)
_ENTRY_TYPES: dict[str, tuple[type, ...]] = {
    "file": (str,),
    "object_name": (str,),
    "protocol": (str,),
    "n_samples": (int,),
    "duration_s": (int, float),
    "goal_deg": (int, float, _NONE),
    "taped": (bool, _NONE),
    "seed": (int, _NONE),
}


def write_manifest(
    directory: Path, entries: Sequence[ManifestEntry], *, config: dict[str, Any], created_by: str
) -> None:
    """Write ``directory/manifest.json`` atomically, entries sorted by file name."""
    path = Path(directory) / MANIFEST_NAME
    for entry in entries:
        _check_entry_file(path, entry.file)
    _check_unique(path, [e.file for e in entries])
    document = {
        "version": MANIFEST_VERSION,
        "created_by": created_by,
        "config": config,
        "trials": [dataclasses.asdict(e) for e in sorted(entries, key=lambda e: e.file)],
    }
    try:
        text = json.dumps(document, indent=2, allow_nan=False)
    except (TypeError, ValueError) as err:
        raise DatasetError(
            f"{path}: the manifest cannot be stored as JSON ({err}); config must hold plain numbers, strings, lists and dicts"
        ) from None
    atomic_write_bytes(path, (text + "\n").encode())


def read_manifest(directory: Path) -> tuple[dict[str, Any], list[ManifestEntry]]:
    """(config, entries) from ``directory/manifest.json``; :class:`DatasetError` if it is missing or broken."""
    path = Path(directory) / MANIFEST_NAME
    fix = "fix it, or delete it to use the folder's *.parquet files"
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DatasetError(f"{path}: no manifest in this folder") from None
    except (OSError, ValueError) as err:
        raise DatasetError(f"{path}: cannot read the manifest as JSON ({err}); {fix}") from None
    if not isinstance(document, dict):
        raise DatasetError(f"{path}: the manifest must be a JSON object, got {type(document).__name__}; {fix}")
    if document.get("version") != MANIFEST_VERSION:
        raise DatasetError(
            f"{path}: manifest version {document.get('version')!r} is not supported (this reader knows {MANIFEST_VERSION}); {fix}"
        )
    config, trials = document.get("config", {}), document.get("trials")
    if not isinstance(config, dict) or not isinstance(trials, list):
        raise DatasetError(f"{path}: the manifest needs a 'config' object and a 'trials' list; {fix}")
    entries = [_entry_from_json(path, i, d, fix) for i, d in enumerate(trials)]
    _check_unique(path, [e.file for e in entries])
    return config, sorted(entries, key=lambda e: e.file)


def trial_paths(directory: Path) -> list[Path]:
    """The data set's trial files, sorted: those the manifest lists (all must exist), else ``*.parquet``."""
    return [path for path, _ in _listing(Path(directory))]


def iter_trials(
    directory: Path,
    *,
    objects: Collection[str] | None = None,
    protocols: Collection[Protocol] | None = None,
) -> Iterator[Trial]:
    """The data set's trials in file-name order, only those of ``objects`` and ``protocols`` if given.

    With a manifest, the selection is made from it and only the selected files are opened.
    """
    if isinstance(objects, str):
        raise TypeError(f"objects must be a collection of names, e.g. [{objects!r}], not one string")
    if protocols is not None:
        wrong = [p for p in protocols if not isinstance(p, Protocol)]
        if wrong:
            raise TypeError(f"protocols must be Protocol members, got {wrong!r}; resolve strings with Protocol(value)")
    listing = _listing(Path(directory))
    return _iter_selected(listing, objects=objects, protocols=protocols)


def summarize(directory: Path) -> list[dict[str, Any]]:
    """One row per (object, protocol), sorted, then an ``all`` row; α relative to each trial's first sample.

    Keys: object, protocol, n_trials, duration_s_mean/min/max, alpha_deg_min/max, omega_deg_s_min/max.
    """
    groups: dict[tuple[str, str], list[tuple[float, float, float, float, float]]] = {}
    for trial in iter_trials(directory):
        alpha, omega = trial.relative_labels()
        stats = (trial.duration_s, alpha.min(), alpha.max(), omega.min(), omega.max())
        groups.setdefault((trial.meta.object_name, trial.meta.protocol.value), []).append(stats)
    rows = [_summary_row(obj, protocol, groups[obj, protocol]) for obj, protocol in sorted(groups)]
    rows.append(_summary_row(ALL, ALL, [s for stats in groups.values() for s in stats]))
    return rows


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
    ``Trial.extra["label_<k>"]`` with k their position among the label columns (0..6). A first row
    with any non-numeric cell is a header. The object name is ``object_name`` if given, else the
    file stem up to its first ``_`` (``toothpaste_012.csv`` → ``toothpaste``). If some CSVs fail,
    the others are still written and listed, then :class:`DatasetError` names every failure.
    """
    src, out_dir = Path(src), Path(out_dir)
    # Indices can be checked once, before any file is read; header names only per file.
    by_index = [
        _label_index(src, spec, header=None, what=what)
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
        write_manifest(out_dir, entries, config=config, created_by="fusion.dataset.import_csv")
    if failures:
        raise DatasetError(
            f"{src}: {len(failures)} of {len(csv_files)} CSVs could not be imported into {out_dir} "
            f"(the {len(written)} others were written and listed in its manifest):\n  " + "\n  ".join(failures)
        )
    return written


def _entry_from_json(path: Path, i: int, d: Any, fix: str) -> ManifestEntry:
    where = f"{path}: trials[{i}]"
    if not isinstance(d, dict):
        raise DatasetError(f"{where} must be a JSON object, got {type(d).__name__}; {fix}")
    for name, types in _ENTRY_TYPES.items():
        if name not in d:
            raise DatasetError(f"{where} has no {name!r}; {fix}")
        if not isinstance(d[name], types):
            raise DatasetError(f"{where}: {name!r} is {d[name]!r}, expected {' or '.join(t.__name__ for t in types)}; {fix}")
    try:
        Protocol(d["protocol"])
    except ValueError:
        known = [p.value for p in Protocol]
        raise DatasetError(f"{where}: unknown protocol {d['protocol']!r}, known are {known}; {fix}") from None
    _check_entry_file(path, d["file"])
    values = {name: d[name] for name in _ENTRY_TYPES}
    values["duration_s"] = float(values["duration_s"])
    if values["goal_deg"] is not None:
        values["goal_deg"] = float(values["goal_deg"])
    return ManifestEntry(**values)


def _check_entry_file(path: Path, file: str) -> None:
    rel = Path(file)
    if not file or rel.is_absolute() or ".." in rel.parts:
        raise DatasetError(f"{path}: trial file {file!r} must be a name relative to the manifest's folder, without '..'")


def _check_unique(path: Path, files: list[str]) -> None:
    seen: set[str] = set()
    for file in files:
        if file in seen:
            raise DatasetError(f"{path}: trial file {file!r} is listed twice; list each trial once")
        seen.add(file)


def _listing(directory: Path) -> list[tuple[Path, ManifestEntry | None]]:
    """(path, manifest entry or None) per trial, sorted by path; refuses a folder without trials."""
    if not directory.is_dir():
        raise DatasetError(f"{directory}: not a folder; a data set is a folder of .parquet trial files")
    if (directory / MANIFEST_NAME).exists():
        _, entries = read_manifest(directory)
        listing = [(directory / e.file, e) for e in entries]
        missing = [p for p, _ in listing if not p.is_file()]
        if missing:
            raise DatasetError(
                f"{directory / MANIFEST_NAME}: lists {len(missing)} trial file(s) that do not exist, first {missing[0].name!r}; "
                "restore them or remove their entries (or delete the manifest to use the folder's *.parquet files)"
            )
    else:
        listing = [(p, None) for p in directory.glob(f"*{TRIAL_SUFFIX}") if p.is_file()]
    if not listing:
        raise DatasetError(
            f"{directory}: holds no trials (no {TRIAL_SUFFIX} files, or an empty manifest); "
            "simulate some or import the published CSVs with import_csv"
        )
    return sorted(listing, key=lambda item: item[0])


def _iter_selected(
    listing: list[tuple[Path, ManifestEntry | None]],
    *,
    objects: Collection[str] | None,
    protocols: Collection[Protocol] | None,
) -> Iterator[Trial]:
    def wanted(object_name: str, protocol: Protocol) -> bool:
        return (objects is None or object_name in objects) and (protocols is None or protocol in protocols)

    for path, entry in listing:
        if entry is not None and not wanted(entry.object_name, Protocol(entry.protocol)):
            continue
        trial = read_trial(path)
        if entry is not None and (entry.object_name, entry.protocol) != (trial.meta.object_name, trial.meta.protocol.value):
            raise DatasetError(
                f"{path}: the manifest says object {entry.object_name!r}, protocol {entry.protocol!r}, but the file says "
                f"{trial.meta.object_name!r}, {trial.meta.protocol.value!r}; the manifest is stale, write it again"
            )
        if entry is None and not wanted(trial.meta.object_name, trial.meta.protocol):
            continue
        yield trial


def _summary_row(obj: str, protocol: str, stats: list[tuple[float, float, float, float, float]]) -> dict[str, Any]:
    duration, alpha_min, alpha_max, omega_min, omega_max = (np.asarray(c, dtype=np.float64) for c in zip(*stats))
    return {
        "object": obj,
        "protocol": protocol,
        "n_trials": len(stats),
        "duration_s_mean": float(duration.mean()),
        "duration_s_min": float(duration.min()),
        "duration_s_max": float(duration.max()),
        "alpha_deg_min": float(alpha_min.min()),
        "alpha_deg_max": float(alpha_max.max()),
        "omega_deg_s_min": float(omega_min.min()),
        "omega_deg_s_max": float(omega_max.max()),
    }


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
    header = None
    if not all(_is_number(cell) for cell in numbered[0][1]):
        header = [cell.strip() for cell in numbered[0][1]]
    if len(numbered[0][1]) != CSV_COLUMNS:
        raise DatasetError(
            f"{path}: expected {CSV_COLUMNS} = {N_CHANNELS} tactile + {CSV_LABEL_COLUMNS} label columns, found "
            f"{len(numbered[0][1])} on line {numbered[0][0]}; angle_column/omega_column only choose among the label "
            "columns, so remove any index or extra columns first"
        )
    if header is not None:
        numbered = numbered[1:]
    if not numbered:
        raise DatasetError(f"{path}: has a header row but no data rows")
    for line, row in numbered:
        if len(row) != CSV_COLUMNS:
            raise DatasetError(f"{path}: line {line} has {len(row)} cells, expected {CSV_COLUMNS} like the first row")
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
        config={"angle_column": angle, "omega_column": omega, "header": header is not None},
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


def _label_index(path: Path, spec: int | str, *, header: list[str] | None, what: str) -> int:
    """The 0-based column of a label chosen by index into the row or by header name."""
    if isinstance(spec, str):
        if header is None:
            raise DatasetError(f"{path}: {what}={spec!r} is a column name, but the file has no header row; give an index")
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
