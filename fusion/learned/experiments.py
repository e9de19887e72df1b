"""The paper's estimation experiments, one command each, as the paper's tables with its numbers beside.

An experiment is a list of jobs (one training and its held-out evaluation each), grouped into the
rows of one of the paper's tables. Jobs write their result to ``RESULTS/<job>.json`` as they
finish and a finished job is never rerun, so an interrupted experiment resumes where it stopped.
A row's figures are mean ± std over its jobs (repeated seeds, or the ten held-out objects).
"""

from __future__ import annotations

import dataclasses
import enum
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fusion.learned.config import ModelKind, Outputs, Preset, preset
from fusion.learned.data import Split, TrialSequence
from fusion.learned.evaluate import SECTION_COLUMNS, evaluate
from fusion.learned.train import TrainConfig, train


class Experiment(enum.Enum):
    RANDOM = "random"  # Table "unseen data": outputs both / ω-only / α-only, LSTM and MLP
    UNSEEN_OBJECTS = "unseen-objects"
    UNSEEN_CLASS = "unseen-class"
    WINDOW = "window"  # MLP window ablation
    RECURRENT = "recurrent"  # LSTM / GRU / RNN on unseen objects


# The paper's figures: α IS, DR, SS (deg), ω IS, DR, SS (deg/s), mean (± std where it gives one).
PAPER: dict[Experiment, dict[str, tuple[str, ...]]] = {
    Experiment.RANDOM: {
        "LSTM both": ("0.29±0.06", "4.39±0.18", "7.23±0.2", "0.64±0.22", "32.38±2.6", "1.47±0.42"),
        "MLP both": ("0.67±0.58", "10.58±0.57", "19.85±1.07", "0.76±0.27", "41.38±1.64", "1.37±0.3"),
        "LSTM ω-only": ("0.27±0.03", "7.4±2.1", "13.79±4.36", "0.71±0.20", "31.97±2.36", "0.81±0.26"),
        "MLP ω-only": ("0.39±0.11", "12±1.14", "22.21±2.35", "1.38±0.5", "36.93±2.01", "1.92±0.57"),
        "LSTM α-only": ("0.31±0.03", "4.52±0.21", "7.23±0.26", "1.74±0.32", "40.13±1.86", "4.8±0.25"),
        "MLP α-only": ("1.48±0.55", "10.41±0.67", "19.79±1.11", "3.52±1.28", "65.07±1.62", "8.31±0.81"),
    },
    Experiment.UNSEEN_OBJECTS: {
        "LSTM": ("0.37±0.17", "7.98±4.04", "10.87±4.58", "0.84±0.38", "42.27±14.29", "2.43±1.37"),
        "MLP": ("3.49±5.14", "13.1±4.73", "24.49±5.92", "5.05±3.45", "44.44±13.52", "5.03±1.49"),
    },
    Experiment.UNSEEN_CLASS: {
        "MLP box→box": ("1.94", "10.53", "20.42", "5.24", "36.36", "5.78"),
        "LSTM box→box": ("0.32", "4.02", "8.35", "1.54", "26.27", "0.95"),
        "MLP box→cylinder": ("3.98", "15.42", "35.06", "5.13", "46.61", "8.24"),
        "LSTM box→cylinder": ("3.38", "11.99", "18.83", "2.949", "44.46", "0.72"),
        "MLP cylinder→cylinder": ("1.27", "7.69", "14.86", "8.86", "41.31", "7.93"),
        "LSTM cylinder→cylinder": ("0.34", "3.29", "5.23", "1.86", "34.71", "3.12"),
        "MLP cylinder→box": ("18.65", "27.8", "54.55", "3.69", "63.2", "8.27"),
        "LSTM cylinder→box": ("10.17", "24.43", "26.59", "4.35", "73.17", "3.08"),
    },
    Experiment.WINDOW: {
        "window 5": ("1.03", "11.34", "19.89", "1.8", "49.59", "4.64"),
        "window 15": ("1.15", "10.47", "18.84", "1.75", "40.45", "4.23"),
        "window 30": ("0.94", "10.65", "20.77", "1.82", "43.78", "3.52"),
        "window 60": ("1.34", "11.65", "20.66", "1.83", "48.04", "6.72"),
        "window 90": ("0.7", "12.03", "18.59", "12.86", "52.13", "7.85"),
    },
    Experiment.RECURRENT: {
        "LSTM": ("0.37±0.17", "7.98±4.04", "10.87±4.58", "0.84±0.38", "42.27±14.29", "2.43±1.37"),
        "GRU": ("0.42±0.25", "7.38±3.21", "10.69±4.31", "1.32±0.56", "39.51±11.87", "3.94±1.10"),
        "RNN": ("1.80±1.87", "10.75±4.26", "15.47±4.30", "2.88±1.06", "46.24±11.69", "5.85±4.63"),
    },
}


@dataclasses.dataclass(frozen=True)
class Job:
    """One training: the table row it belongs to, what to train, on which part of the data."""

    row: str
    kind: ModelKind
    split: str
    seed: int
    outputs: Outputs = Outputs.BOTH
    window: int = 15
    subset: str | None = None  # train and test within one class only ("box" or "cylinder")

    @property
    def name(self) -> str:
        parts = [self.kind.value, self.outputs.value, f"w{self.window}", self.split.replace(":", "-"),
                 self.subset or "all", f"s{self.seed}"]
        return "_".join(parts)


_KIND_LABEL = {ModelKind.RSE_LSTM: "LSTM", ModelKind.MLP: "MLP", ModelKind.GRU: "GRU", ModelKind.RNN: "RNN"}
_OUTPUT_LABEL = {Outputs.BOTH: "both", Outputs.OMEGA: "ω-only", Outputs.ALPHA: "α-only"}


def jobs(experiment: Experiment, *, objects: Sequence[str], repeats: int) -> list[Job]:
    """The trainings an experiment needs; ``objects`` are the data's object names."""
    seeds = range(repeats)
    lstm_mlp = (ModelKind.RSE_LSTM, ModelKind.MLP)
    if experiment is Experiment.RANDOM:
        return [Job(row=f"{_KIND_LABEL[k]} {_OUTPUT_LABEL[o]}", kind=k, outputs=o, split="random", seed=s)
                for o in (Outputs.BOTH, Outputs.OMEGA, Outputs.ALPHA) for k in lstm_mlp for s in seeds]
    if experiment in (Experiment.UNSEEN_OBJECTS, Experiment.RECURRENT):
        kinds = lstm_mlp if experiment is Experiment.UNSEEN_OBJECTS else (ModelKind.RSE_LSTM, ModelKind.GRU, ModelKind.RNN)
        return [Job(row=_KIND_LABEL[k], kind=k, split=f"object:{o}", seed=s) for k in kinds for o in objects for s in seeds]
    if experiment is Experiment.UNSEEN_CLASS:
        out = []
        for train_cls, test_cls in (("box", "box"), ("box", "cylinder"), ("cylinder", "cylinder"), ("cylinder", "box")):
            for k in (ModelKind.MLP, ModelKind.RSE_LSTM):
                row = f"{_KIND_LABEL[k]} {train_cls}→{test_cls}"
                if train_cls == test_cls:
                    out += [Job(row=row, kind=k, split="random", subset=train_cls, seed=s) for s in seeds]
                else:
                    out += [Job(row=row, kind=k, split=f"class:{test_cls}", seed=s) for s in seeds]
        return out
    return [Job(row=f"window {w}", kind=ModelKind.MLP, window=w, split="random", seed=s)
            for w in (5, 15, 30, 60, 90) for s in seeds]


def run_job(job: Job, seqs: Sequence[TrialSequence], *, which: Preset, epochs: int | None) -> dict[str, Any]:
    """Train and evaluate one job; its 'all' row plus what it was."""
    pool = [s for s in seqs if job.subset is None or s.shape == job.subset]
    train_seqs, test_seqs = Split(job.split).parts(pool, seed=job.seed)
    model_config = preset(job.kind, which, outputs=job.outputs, window=job.window)
    epochs = epochs or which.default_epochs
    model, history = train(model_config, train_seqs, config=TrainConfig(epochs=epochs, seed=job.seed), progress=False)
    row = evaluate(model, test_seqs, estimator=job.kind.value, split=job.split)[0]
    return {"job": job.name, "row": job.row, "seed": job.seed, "epochs": epochs, "preset": which.value,
            "n_train": len(train_seqs), "n_test": len(test_seqs), "final_losses": history[-1], "result": row}


def run(experiment: Experiment, seqs: Sequence[TrialSequence], out_dir: Path, *, which: Preset, repeats: int,
        epochs: int | None, data_hash: str, on_job: Callable[[Job, bool], None] = lambda job, cached: None,
        finished_only: bool = False) -> list[dict[str, Any]]:
    """Run (or resume) an experiment into ``out_dir``; returns every job's result. With
    ``finished_only``, train nothing: collect the jobs already done (a partial table)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = sorted({s.object_name for s in seqs})
    results = []
    for job in jobs(experiment, objects=names, repeats=repeats):
        path = out_dir / f"{experiment.value}_{job.name}.json"
        cached = path.exists() and json.loads(path.read_text()).get("data_hash") == data_hash
        if cached:
            results.append(json.loads(path.read_text()))
        elif finished_only:
            continue
        else:
            result = {**run_job(job, seqs, which=which, epochs=epochs), "data_hash": data_hash}
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(result, indent=2))
            tmp.replace(path)
            results.append(result)
        on_job(job, cached)
    return results


def table(experiment: Experiment, results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows of the paper's table: ours as mean ± std over the row's jobs, the paper's beside."""
    rows = []
    for label in dict.fromkeys(r["row"] for r in results):
        mine = [r["result"] for r in results if r["row"] == label]
        row: dict[str, Any] = {"row": label, "n_jobs": len(mine)}
        for key in SECTION_COLUMNS:
            values = np.array([m[key] for m in mine])
            row[key] = float(values.mean())
            row[f"{key}_std"] = float(values.std())
        paper = PAPER[experiment].get(label)
        for key, value in zip(SECTION_COLUMNS, paper or ()):
            row[f"paper_{key}"] = value
        rows.append(row)
    return rows


def markdown(experiment: Experiment, rows: Sequence[dict[str, Any]]) -> str:
    """The table in the paper's layout, each cell 'ours (paper)'."""
    head = "| | α IS | α DR | α SS | ω IS | ω DR | ω SS |\n|---|---|---|---|---|---|---|"
    lines = [f"**{experiment.value}** — ours: mean ± std (paper)", "", head]
    for r in rows:
        cells = [f"{r[k]:.2f}±{r[k + '_std']:.2f} ({r.get('paper_' + k, '–')})" for k in SECTION_COLUMNS]
        lines.append(f"| {r['row']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
