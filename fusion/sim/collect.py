"""Simulate many trials into a data set folder: trial files plus a manifest, in parallel.

Each trial's randomness comes from its own seed (drawn from the run's seed), so the files are the
same whatever the number of workers. Files are written as trials finish, each atomically; the
manifest, written last (also when the run is interrupted, then with ``"complete": false``), lists
the invalid trials too (the paper filtered those) and why.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from tqdm import tqdm

from fusion.data.dataset import MANIFEST_NAME, ManifestEntry, read_manifest, write_manifest
from fusion.data.trialfile import write_trial
from fusion.sim.config import SimConfig
from fusion.sim.episode import simulate_trial
from fusion.sim.protocols import TrialSpec


@dataclasses.dataclass(frozen=True)
class CollectionReport:
    """What a run produced: the manifest entries of valid trials and the invalid ones' reasons."""

    entries: list[ManifestEntry]
    invalid: list[dict[str, Any]]

    def rows(self) -> list[dict[str, Any]]:
        """Counts per (object, protocol) for the results table."""
        counts: dict[tuple[str, str], list[int]] = {}
        for e in self.entries:
            counts.setdefault((e.object_name, e.protocol), [0, 0])[0] += 1
        for bad in self.invalid:
            counts.setdefault((bad["object"], bad["protocol"]), [0, 0])[1] += 1
        return [{"object": o, "protocol": p, "n_valid": v, "n_invalid": i} for (o, p), (v, i) in sorted(counts.items())]


def trial_file_name(index: int, spec: TrialSpec) -> str:
    return f"{index:05d}_{spec.obj.name}_{spec.protocol.value}.parquet"


def simulate_many(specs: Sequence[TrialSpec], *, config: SimConfig, workers: int = 1, progress: bool = True,
                  desc: str = "simulating", run: Callable[[TrialSpec, SimConfig], Any] = simulate_trial
                  ) -> Iterator[tuple[int, Any]]:
    """(index, ``run(spec, config)``) per spec, in spec order, using ``workers`` processes; ``run``
    (module level, so that it pickles) is data collection's trial by default."""
    bar = tqdm(total=len(specs), desc=desc, unit="trial", disable=not progress, leave=False)
    try:
        if workers <= 1:
            for i, spec in enumerate(specs):
                yield i, run(spec, config)
                bar.update()
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                chunk = max(1, len(specs) // (workers * 8))
                for i, outcome in enumerate(pool.map(run, specs, [config] * len(specs), chunksize=chunk)):
                    yield i, outcome
                    bar.update()
    finally:
        bar.close()


def collect(specs: Sequence[TrialSpec], out_dir: Path, *, config: SimConfig, workers: int = 1,
            progress: bool = True, run_config: dict[str, Any], overwrite: bool = False) -> CollectionReport:
    """Simulate ``specs`` and write the valid trials and a manifest into ``out_dir``."""
    out_dir = Path(out_dir)
    _prepare(out_dir, overwrite=overwrite)
    entries, invalid, complete = [], [], False
    try:
        for i, outcome in simulate_many(specs, config=config, workers=workers, progress=progress):
            spec = specs[i]
            if outcome.valid:
                name = trial_file_name(i, spec)
                write_trial(outcome.trial, out_dir / name)
                entries.append(ManifestEntry.from_trial(outcome.trial, name))
            else:
                invalid.append({"index": i, "object": spec.obj.name, "protocol": spec.protocol.value,
                                "seed": spec.seed, "reason": outcome.reason})
        complete = True
    finally:  # an interrupted run still lists what it wrote
        write_manifest(out_dir, entries, created_by="pivot simulate", config={
            **run_config, "complete": complete, "sim": config.to_json_dict(), "invalid": invalid})
    return CollectionReport(entries=entries, invalid=invalid)


def _prepare(out_dir: Path, *, overwrite: bool) -> None:
    """Make ``out_dir`` ready for a new data set; with ``overwrite``, delete the old one's listed trials
    and its manifest, and nothing else (a folder of ``*.parquet`` without a manifest is refused)."""
    manifest = out_dir / MANIFEST_NAME
    if manifest.exists() or any(out_dir.glob("*.parquet")):
        if not overwrite:
            raise FileExistsError(f"{out_dir} already holds a data set; choose another --out or pass --overwrite")
        if not manifest.exists():
            raise FileExistsError(f"{out_dir} holds *.parquet files but no {MANIFEST_NAME}: which of them are trials "
                                  "is unknown, so --overwrite deletes none; remove them yourself or choose another --out")
        for entry in read_manifest(out_dir)[1]:
            (out_dir / entry.file).unlink(missing_ok=True)
        manifest.unlink()
    out_dir.mkdir(parents=True, exist_ok=True)
