"""The paper's estimation experiments, as the paper's tables with its numbers beside.

An experiment is a list of jobs (one training and its held-out evaluation each), grouped into the
rows of one of the paper's tables. Jobs write their result to ``RESULTS/<job>.json`` as they
finish and a finished job is never rerun, so an interrupted experiment resumes where it stopped.
A job is named by what it trains, so experiments that need the same training share its file.
A row's figures are mean ± std over its jobs (repeated seeds, or the ten held-out objects).

Jobs are independent: :class:`fusion.studies.parallel.Backend` runs them in this process, in local
processes or as Ray tasks on a cluster; this module only writes each result as it arrives.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fusion.data.sequences import Split, TrialSequence
from fusion.learned.checkpoint import git_commit
from fusion.learned.config import ModelConfig, ModelKind, Outputs, Preset, preset
from fusion.learned.evaluate import SECTION_COLUMNS, evaluate
from fusion.learned.train import TrainConfig, train
from fusion.studies.parallel import Backend, JobsFailed


class Experiment(enum.Enum):
    RANDOM = "random"  # Table "unseen data": outputs both / ω-only / α-only, LSTM and MLP
    UNSEEN_OBJECTS = "unseen-objects"
    UNSEEN_CLASS = "unseen-class"
    WINDOW = "window"  # MLP window ablation
    RECURRENT = "recurrent"  # LSTM / GRU / RNN on unseen objects


TITLE = {
    Experiment.RANDOM: "Unseen data (random split), trained on both outputs, ω only or α only",
    Experiment.UNSEEN_OBJECTS: "Unseen objects (leave one object out)",
    Experiment.UNSEEN_CLASS: "Unseen class (train on one shape class, test on a class)",
    Experiment.WINDOW: "Window MLP: frames per input (random split)",
    Experiment.RECURRENT: "Recurrent networks on unseen objects (leave one object out)",
}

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
        """What is trained, not which table it serves: experiments that need the same training share
        it (the recurrent table's LSTM is the unseen-objects one, the window-15 MLP the random split's)."""
        parts = [self.kind.value, self.outputs.value, f"w{self.window}", self.split.replace(":", "-"),
                 self.subset or "all", f"s{self.seed}"]
        return "_".join(parts)

    def configs(self, *, which: Preset, epochs: int | None) -> tuple[ModelConfig, TrainConfig]:
        """The network and the training this job runs (``epochs`` None: the preset's default)."""
        model = preset(self.kind, which, outputs=self.outputs, window=self.window)
        return model, TrainConfig(epochs=epochs or which.default_epochs, seed=self.seed)

    def to_json_dict(self) -> dict[str, Any]:
        return {"kind": self.kind.value, "split": self.split, "seed": self.seed, "outputs": self.outputs.value,
                "window": self.window, "subset": self.subset}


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


def run_job(job: Job, *, seqs: Sequence[TrialSequence], which: Preset, epochs: int | None) -> dict[str, Any]:
    """Train and evaluate one job: its held-out 'all' row, and everything needed to redo it
    (seed, split, network and training configs; the caller adds the data hash)."""
    start = time.perf_counter()
    pool = [s for s in seqs if job.subset is None or s.shape == job.subset]
    train_seqs, test_seqs = Split(job.split).parts(pool, seed=job.seed)
    model_config, train_config = job.configs(which=which, epochs=epochs)
    model, history = train(model_config, train_seqs, config=train_config, progress=False)
    row = evaluate(model, test_seqs, estimator=job.kind.value, split=job.split)[0]
    return {"job": job.name, "seed": job.seed, "spec": job.to_json_dict(), "preset": which.value,
            "epochs": train_config.epochs, "model": model_config.to_json_dict(), "train": train_config.to_json_dict(),
            "n_train": len(train_seqs), "n_test": len(test_seqs), "final_losses": history[-1],
            "elapsed_s": time.perf_counter() - start, "result": row}


def _is_done(path: Path, *, data_hash: str, job: Job, which: Preset, epochs: int | None) -> bool:
    """The job's file holds a result of this training on this data."""
    if not path.exists():
        return False
    stored = json.loads(path.read_text())
    model_config, train_config = job.configs(which=which, epochs=epochs)
    return (stored.get("data_hash") == data_hash and stored.get("model") == model_config.to_json_dict()
            and stored.get("train") == train_config.to_json_dict())


def run(experiments: Sequence[Experiment], seqs: Sequence[TrialSequence], out_dir: Path, *, which: Preset,
        repeats: int, epochs: int | None, data_hash: str, backend: Backend = Backend(),
        on_job: Callable[[Job, bool], None] = lambda job, cached: None, finished_only: bool = False,
        run_one: Callable[..., dict[str, Any]] = run_job) -> dict[Experiment, list[dict[str, Any]]]:
    """Run (or resume) experiments into ``out_dir``; returns each experiment's job results, each
    with the ``row`` it fills. A job already done there (same data hash, network and training
    config) is read back, not rerun; a training two experiments share runs once. Every other job
    goes to ``backend`` together, and its ``RESULTS/<job>.json`` is written the moment it
    finishes, so a killed run loses only the jobs in flight. With ``finished_only``, train
    nothing: collect the jobs already done (a partial table). ``run_one`` trains one job (the
    default :func:`run_job`; tests give one that fails)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = sorted({s.object_name for s in seqs})
    grid = {e: jobs(e, objects=names, repeats=repeats) for e in experiments}
    unique = {job.name: job for e in experiments for job in grid[e]}
    done: dict[str, dict[str, Any]] = {}
    todo = []
    for name, job in unique.items():
        path = out_dir / f"{name}.json"
        if _is_done(path, data_hash=data_hash, job=job, which=which, epochs=epochs):
            done[name] = json.loads(path.read_text())
            on_job(job, True)
        else:
            todo.append(job)
    if todo and not finished_only:
        commit = git_commit()
        shared = {"seqs": seqs, "which": which, "epochs": epochs}
        try:
            for job, result in backend.map_unordered(run_one, todo, shared=shared):
                result = {**result, "data_hash": data_hash, "git_commit": commit}
                path = out_dir / f"{job.name}.json"
                tmp = path.with_suffix(".tmp")
                tmp.write_text(json.dumps(result, indent=2))
                tmp.replace(path)
                done[job.name] = result
                on_job(job, False)
        except JobsFailed as err:  # name the jobs as the user knows them, not as the executor held them
            raise JobsFailed([(job.name, e) for job, e in err.failures]) from err
    return {e: [{**done[job.name], "row": job.row} for job in grid[e] if job.name in done] for e in experiments}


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
    lines = [f"**{TITLE[experiment]}** (`{experiment.value}`) — ours: mean ± std over the row's jobs (paper)", "",
             head]
    for r in rows:
        cells = [f"{r[k]:.2f}±{r[k + '_std']:.2f} ({r.get('paper_' + k, '–')})" for k in SECTION_COLUMNS]
        lines.append(f"| {r['row']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# --- the hyper-parameter sweep (Ray Tune) ---------------------------------------------------
