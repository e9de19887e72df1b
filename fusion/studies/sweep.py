"""Hyper-parameter sweeps with Ray Tune (``pivot sweep --config sweep.toml``): a search space over
model and training settings, each trial trained on the split's training part less a validation
share and scored on that validation part, so the test part is never seen.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fusion.data.sequences import Split, TrialSequence
from fusion.learned.config import ModelConfig, ModelKind, Preset, preset
from fusion.learned.evaluate import SECTION_COLUMNS, evaluate
from fusion.learned.threads import one_thread
from fusion.learned.train import TrainConfig, train
from fusion.studies.parallel import LOOPBACK, JobsFailed, ray_session


class Distribution(enum.Enum):
    """How a swept parameter takes its values (Ray Tune's search-space primitives)."""

    GRID = "grid"  # every value, for every sample of the other parameters
    CHOICE = "choice"  # one value drawn per sample
    UNIFORM = "uniform"  # [low, high]
    LOGUNIFORM = "loguniform"  # [low, high], uniform in log


MODEL_PARAMETERS = ("hidden", "layers", "dropout", "head")  # ModelConfig fields a sweep may set
TRAIN_PARAMETERS = ("lr", "batch_size", "weight_decay")  # TrainConfig fields a sweep may set


@dataclasses.dataclass(frozen=True)
class Parameter:
    """One swept hyper-parameter: a field of the network's or the training's config."""

    name: str
    distribution: Distribution
    values: tuple[Any, ...]

    def __post_init__(self) -> None:
        if self.name not in MODEL_PARAMETERS + TRAIN_PARAMETERS:
            raise ValueError(f"cannot sweep {self.name!r}; sweepable: {', '.join(MODEL_PARAMETERS + TRAIN_PARAMETERS)}")
        ranged = self.distribution in (Distribution.UNIFORM, Distribution.LOGUNIFORM)
        if (ranged and len(self.values) != 2) or not self.values:
            raise ValueError(f"{self.name}: {self.distribution.value} takes "
                             + ("[low, high]" if ranged else "a non-empty list of values"))

    def search_space(self):
        """This parameter as a Ray Tune search-space object."""
        from ray import tune

        values = [tuple(v) if isinstance(v, list) else v for v in self.values]  # head = [64, 64] → (64, 64)
        return {Distribution.GRID: tune.grid_search, Distribution.CHOICE: tune.choice,
                Distribution.UNIFORM: lambda v: tune.uniform(*v),
                Distribution.LOGUNIFORM: lambda v: tune.loguniform(*v)}[self.distribution](values)


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A sweep as ``examples/sweep.toml`` describes it: which network, trained how long, on what,
    scored by which held-out metric (lower is better), over which parameters. Trials train on
    the training part of ``split`` less a random ``validation_share`` of it, and are scored on
    that validation part: the split's test part is never seen, so the winner can still be tested."""

    name: str
    data: Path
    space: tuple[Parameter, ...]
    kind: ModelKind = ModelKind.RSE_LSTM
    preset: Preset = Preset.SMALL
    split: str = "random"
    epochs: int = 20
    samples: int = 1  # Tune's num_samples: draws of the random parameters (each over the whole grid)
    seed: int = 0
    metric: str = "alpha_mae_deg_DR"
    validation_share: float = 0.2

    def __post_init__(self) -> None:
        Split(self.split)  # refuses an unknown split here, not in the first trial
        if self.metric not in SECTION_COLUMNS:
            raise ValueError(f"metric {self.metric!r} is not one of {', '.join(SECTION_COLUMNS)}")
        if not 0 < self.validation_share < 1:
            raise ValueError(f"validation_share must lie in (0, 1), got {self.validation_share}")

    @classmethod
    def from_toml(cls, path: Path, *, data: Path | None = None) -> SweepConfig:
        """Read ``[sweep]`` and ``[space.NAME]`` tables (one key: grid, choice, uniform or
        loguniform); ``data`` overrides the file's ``data`` (relative paths: to the working folder)."""
        import tomllib

        doc = tomllib.loads(Path(path).read_text())
        head = dict(doc.get("sweep", {}))
        unknown = set(head) - {f.name for f in dataclasses.fields(cls)} | ({"space"} & set(head))
        if unknown:
            raise ValueError(f"{path}: unknown [sweep] keys {sorted(unknown)}")
        space = []
        for name, spec in doc.get("space", {}).items():
            if not isinstance(spec, dict) or len(spec) != 1:
                raise ValueError(f"{path}: [space.{name}] needs exactly one of grid, choice, uniform, loguniform")
            [(how, values)] = spec.items()
            space.append(Parameter(name=name, distribution=Distribution(how), values=tuple(values)))
        if not space:
            raise ValueError(f"{path}: no [space.NAME] table, nothing to sweep")
        if data is None and "data" not in head:
            raise ValueError(f"{path}: no data folder (set [sweep] data or pass --data)")
        head.update({"data": Path(data or head["data"]), "space": tuple(space)})
        head["kind"] = ModelKind(head.get("kind", ModelKind.RSE_LSTM.value))
        head["preset"] = Preset(head.get("preset", Preset.SMALL.value))
        return cls(name=head.pop("name", Path(path).stem), **head)

    def to_json_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.update(data=str(self.data), kind=self.kind.value, preset=self.preset.value,
                 space=[{"name": p.name, "distribution": p.distribution.value, "values": list(p.values)}
                        for p in self.space])
        return d

    def configs(self, params: dict[str, Any]) -> tuple[ModelConfig, TrainConfig]:
        """The network and the training of one trial's parameters."""
        model = preset(self.kind, self.preset)
        model = dataclasses.replace(model, **{k: v for k, v in params.items() if k in MODEL_PARAMETERS})
        train_config = TrainConfig(epochs=self.epochs, seed=self.seed,
                                   **{k: v for k, v in params.items() if k in TRAIN_PARAMETERS})
        return model, train_config

    def parts(self, seqs: Sequence[TrialSequence]) -> tuple[list[TrialSequence], list[TrialSequence]]:
        """(fit, validation): the split's training part, less a random share held out to score on."""
        train_part, _ = Split(self.split).parts(seqs, seed=self.seed)
        rng = np.random.default_rng(self.seed)
        held = set(rng.permutation(len(train_part))[: max(1, round(self.validation_share * len(train_part)))])
        return ([s for i, s in enumerate(train_part) if i not in held],
                [s for i, s in enumerate(train_part) if i in held])


def sweep_trial(params: dict[str, Any], *, seqs: Sequence[TrialSequence], config: SweepConfig) -> dict[str, Any]:
    """One sweep trial (a Ray Tune function trainable): train with ``params``, return the
    validation part's section MAE (the ``all`` row's, in the DESIGN's keys) and the last losses."""
    one_thread()
    fit, validation = config.parts(seqs)
    model_config, train_config = config.configs(params)
    model, history = train(model_config, fit, config=train_config, progress=False)
    row = evaluate(model, validation, estimator=config.kind.value, split="validation")[0]
    return {**{k: row[k] for k in SECTION_COLUMNS}, **{f"final_{k}": v for k, v in history[-1].items()},
            "n_fit": len(fit), "n_validation": len(validation)}


def sweep(config: SweepConfig, seqs: Sequence[TrialSequence], out_dir: Path, *, workers: int = 1,
          ray_address: str | None = None, ray_bind: str = LOOPBACK) -> list[dict[str, Any]]:
    """Run (or resume) a sweep with Ray Tune into ``out_dir/<name>`` (Tune's own experiment folder,
    restored when it exists: finished trials are kept, unfinished and errored ones rerun). On
    ``ray_address``, or on a Ray started here with ``workers`` CPUs, listening on ``ray_bind``
    (:func:`~fusion.studies.parallel.ray_session`); one CPU per trial. Returns one row per trial,
    best first: its parameters, then its validation figures."""
    with ray_session(ray_address, num_cpus=workers, bind=ray_bind):  # first: it decides how ray is imported
        try:
            from ray import tune
        except ImportError as err:
            raise ValueError("pivot sweep needs Ray Tune: pip install 'pivot-fusion[ray]'") from err
        trainable = tune.with_resources(tune.with_parameters(sweep_trial, seqs=seqs, config=config), {"cpu": 1})
        path = (Path(out_dir) / config.name).resolve()
        if tune.Tuner.can_restore(str(path)):
            tuner = tune.Tuner.restore(str(path), trainable, resume_errored=True)
        else:
            tuner = tune.Tuner(
                trainable, param_space={p.name: p.search_space() for p in config.space},
                tune_config=tune.TuneConfig(metric=config.metric, mode="min", num_samples=config.samples),
                run_config=tune.RunConfig(name=config.name, storage_path=str(path.parent), verbose=0))
        grid = tuner.fit()
        if grid.errors:
            raise JobsFailed([(r.path, r.error) for r in grid if r.error is not None])
    rows = [{**{k: list(v) if isinstance(v, tuple) else v for k, v in r.config.items()},
             **{k: r.metrics[k] for k in (*SECTION_COLUMNS, "n_fit", "n_validation")}} for r in grid]
    return sorted(rows, key=lambda r: r[config.metric])
