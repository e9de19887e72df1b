"""A data set is a folder of trial files, optionally listed by a manifest.

Manifest (``manifest.json`` in the folder)::

    {"version": 1, "created_by": "...", "config": {...}, "trials": [ManifestEntry as JSON, ...]}

With a manifest, the folder's trials are exactly the files it lists, and selections by object or
protocol are made from it without opening the files; without one, they are the folder's
``*.parquet`` files. Lists are always sorted by file name.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Collection, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fusion.data.trial import Protocol, Trial
from fusion.data.trialfile import atomic_write_bytes, read_trial

MANIFEST_NAME = "manifest.json"
MANIFEST_VERSION = 1
TRIAL_SUFFIX = ".parquet"
ALL = "all"  # the object and protocol of the summary row over every trial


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


