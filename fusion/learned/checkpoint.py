"""Checkpoints: one ``.safetensors`` file, weights plus a JSON header that rebuilds the model.

The header (safetensors metadata key ``pivot_fusion``) holds the architecture, the input channel
layout, the label scales and how the model was trained (data hash, split, seed, git commit,
losses); once fitted, the fusion parameters (``fusion``) and the recalibration maps
(``recalibration``: ``calibration.Recalibration.to_json_dict``; absent in older checkpoints).
Loading never unpickles anything. ``import_paper`` turns a state_dict saved by the paper's code
(``RegressionLSTM``) into such a checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from fusion.data.channels import CHANNELS
from fusion.data.sequences import Split, TrialSequence, data_hash
from fusion.learned.config import ModelConfig, ModelKind
from fusion.learned.models import Estimator, build

FORMAT = "pivot-fusion-model"
VERSION = 1
META_KEY = "pivot_fusion"
DEFAULT_MODEL_NAME = "default_model.safetensors"
DEFAULT_MLP_NAME = "default_mlp.safetensors"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and the problem."""


@dataclasses.dataclass(frozen=True)
class CheckpointInfo:
    """The header: architecture, input layout, training record, and (once fitted) the fusion
    parameters (dynamics prior and filter settings) and the recalibration maps (``pivot calibrate``)
    that go with this network."""

    config: ModelConfig
    channels: tuple[str, ...]
    training: dict[str, Any]
    fusion: dict[str, Any] | None = None
    recalibration: dict[str, Any] | None = None

    def trained_on(self, directory: Path) -> bool:
        """Is ``directory`` the data set this model was trained on (same data hash)?"""
        return self.training.get("data_hash") == data_hash(directory)

    def own_parts(self, directory: Path, seqs: Sequence[TrialSequence],
                  split: str | None = None) -> tuple[list[TrialSequence], list[TrialSequence], str] | None:
        """(train, test, split spec) of ``seqs``, the trials of ``directory``: split by ``split`` when
        given, else by the model's own split when ``directory`` is its training data; None otherwise
        (the whole of ``directory`` is new to the model). The one place this rule lives."""
        spec = split if split is not None else self.training.get("split") if self.trained_on(directory) else None
        if spec is None:
            return None
        return (*Split(spec).parts(seqs, seed=self.training.get("seed", 0)), spec)

    def unseen_objects(self) -> tuple[str, ...] | None:
        """The objects held out of training (an ``object:`` split), or None for any other split."""
        split = Split(self.training["split"]) if self.training.get("split") else None
        return split.names if split is not None and split.kind == "object" else None

    def test_part(self, directory: Path, seqs: Sequence[TrialSequence],
                  split: str | None = None) -> tuple[list[TrialSequence], str]:
        """(trials to test on, split name): the held-out part of :meth:`own_parts`, else every trial (``all``)."""
        own = self.own_parts(directory, seqs, split)
        return (list(seqs), "all") if own is None else (own[1], own[2])


def default_model_path() -> Path:
    """The bundled model (a ``small`` RSE-LSTM trained on simulated trials of the paper's objects)."""
    return Path(str(resources.files("fusion.learned") / DEFAULT_MODEL_NAME))


def default_mlp_path() -> Path:
    """The bundled window MLP (trained like the bundled model), for the paper's MLP baseline."""
    return Path(str(resources.files("fusion.learned") / DEFAULT_MLP_NAME))


def git_commit() -> str:
    """The commit of the working tree the package runs from, or "unknown"."""
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).parent)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() or "unknown"


def save(model: Estimator, path: Path, *, training: dict[str, Any], fusion: dict[str, Any] | None = None,
         recalibration: dict[str, Any] | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {"format": FORMAT, "version": VERSION, "model": model.config.to_json_dict(),
              "channels": list(CHANNELS), "training": training, "fusion": fusion, "recalibration": recalibration}
    tensors = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata={META_KEY: json.dumps(header)})
    tmp.replace(path)
    return path


def read_info(path: Path) -> CheckpointInfo:
    """The header alone (``pivot model info``)."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such model file; train one with `pivot train` or omit --model for the bundled one")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except (SafetensorError, OSError) as err:
        raise CheckpointError(f"{path}: not a safetensors checkpoint ({err})") from None
    try:
        header = json.loads(meta[META_KEY])
    except (KeyError, ValueError):
        raise CheckpointError(f"{path}: no pivot-fusion header; was it written by `pivot train`?") from None
    if header.get("format") != FORMAT or header.get("version") != VERSION:
        raise CheckpointError(f"{path}: format {header.get('format')!r} version {header.get('version')!r} is not "
                              f"{FORMAT!r} version {VERSION}")
    try:
        config = ModelConfig.from_json_dict(header["model"])
    except (KeyError, TypeError, ValueError) as err:
        why = f"no {err.args[0]!r}" if isinstance(err, KeyError) else str(err)
        raise CheckpointError(f"{path}: the header's model description cannot rebuild the network ({why}); "
                              "write the checkpoint with `pivot train` or `pivot model import-paper`") from None
    channels = header.get("channels")
    if not isinstance(channels, list) or not all(isinstance(c, str) for c in channels):
        raise CheckpointError(f"{path}: the header names no input channels (a list of channel names under "
                              "'channels'); write the checkpoint with `pivot train` or `pivot model import-paper`")
    return CheckpointInfo(config=config, channels=tuple(channels),
                          training=header.get("training", {}), fusion=header.get("fusion"),
                          recalibration=header.get("recalibration"))


def load(path: Path) -> tuple[Estimator, CheckpointInfo]:
    """The model (eval mode) and its header; the one way a model is loaded, so every command refuses
    a model whose input layout is not the data's or whose weights are not finite."""
    info = read_info(path)
    _check_layout(path, info.channels)
    model = build(info.config)
    tensors = load_file(str(path))
    _check_finite(path, tensors)
    try:
        model.load_state_dict(tensors)
    except RuntimeError as err:
        raise CheckpointError(f"{path}: weights do not fit the stored architecture ({err})") from None
    return model.eval(), info


def _check_layout(path: Path, channels: tuple[str, ...]) -> None:
    """Refuse a model whose input channels (its header's) are not the data's (:data:`CHANNELS`), in
    number or in order: its weights read each column as the channel it was trained on."""
    if channels == CHANNELS:
        return
    fix = "retrain it with `pivot train` on trial files in this layout (fusion.data.channels.CHANNELS)"
    if len(channels) != len(CHANNELS):
        raise CheckpointError(f"{path}: the model expects {len(channels)} input channels, the data has "
                              f"{len(CHANNELS)}; {fix}")
    differ = [i for i, (a, b) in enumerate(zip(channels, CHANNELS)) if a != b]
    how = "the same channels in another order" if set(channels) == set(CHANNELS) else "other channels"
    raise CheckpointError(
        f"{path}: the model's input layout is not the data's ({how}): {len(differ)} of {len(CHANNELS)} columns differ, "
        f"first column {differ[0]}, which the model reads as {channels[differ[0]]!r} and the data holds as "
        f"{CHANNELS[differ[0]]!r}; {fix}")


def _check_finite(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    """Refuse NaN or infinite weights or normalisation buffers: the model would output NaN."""
    bad = [name for name, t in sorted(tensors.items()) if t.is_floating_point() and not torch.isfinite(t).all()]
    if bad:
        raise CheckpointError(f"{path}: {len(bad)} weight tensor(s) hold NaN or infinity, first {bad[0]!r}; the file is "
                              "damaged or its training diverged: restore it or retrain")


def import_paper(state_dict_path: Path, out: Path) -> Path:
    """Convert the paper's ``RegressionLSTM`` state_dict (outputs [ω/400, α/90], raw inputs).

    Layout: ``lstm.*`` (batch-first nn.LSTM, 142 inputs), ``output_linear`` then
    ``output_linear_final`` with no nonlinearity between them. Sizes are read from the tensors.
    """
    try:
        sd = torch.load(str(state_dict_path), map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{state_dict_path}: no such file") from None
    except Exception as err:  # weights_only refuses arbitrary pickles with various errors
        raise CheckpointError(f"{state_dict_path}: not a plain state_dict ({err})") from None
    if isinstance(sd, dict) and "state_dict" in sd:
        sd = sd["state_dict"]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise CheckpointError(f"{state_dict_path}: a {type(sd).__name__}, not a state_dict (names → tensors)")
    needed = ["lstm.weight_ih_l0", "lstm.weight_hh_l0", "output_linear.weight", "output_linear.bias",
              "output_linear_final.weight", "output_linear_final.bias"]
    missing = [k for k in needed if k not in sd]
    if missing:
        raise CheckpointError(f"{state_dict_path}: not the paper's RegressionLSTM layout (missing {missing})")
    shapes = {k: tuple(sd[k].shape) for k in needed}
    if any(len(shape) != (2 if "weight" in k else 1) for k, shape in shapes.items()):
        raise CheckpointError(f"{state_dict_path}: weights must be matrices and biases vectors, got {shapes}")
    hidden = shapes["lstm.weight_hh_l0"][1]
    layers = len([k for k in sd if k.startswith("lstm.weight_ih_l")])
    head = shapes["output_linear.weight"][0]
    if shapes["lstm.weight_ih_l0"][1] != len(CHANNELS) or shapes["output_linear_final.weight"][0] != 2:
        raise CheckpointError(f"{state_dict_path}: expected 142 inputs and 2 outputs")
    config = ModelConfig(kind=ModelKind.RSE_LSTM, hidden=hidden, layers=layers, dropout=0.0, head=(head,),
                         head_activation="identity", variance_head=False)
    model = build(config)
    ours = {f"rnn.{k[len('lstm.'):]}": v for k, v in sd.items() if k.startswith("lstm.")}
    ours["head.0.weight"], ours["head.0.bias"] = sd["output_linear.weight"], sd["output_linear.bias"]
    swap = torch.tensor([1, 0])  # the paper orders outputs [velocity, angle]; ours are [angle, velocity]
    ours["out.weight"], ours["out.bias"] = sd["output_linear_final.weight"][swap], sd["output_linear_final.bias"][swap]
    ours["input_mean"], ours["input_std"] = model.input_mean, model.input_std  # the paper fed raw frames
    try:
        model.load_state_dict(ours)
    except RuntimeError as err:  # the tensors' sizes disagree with one another
        raise CheckpointError(f"{state_dict_path}: the tensors do not fit one RegressionLSTM ({err})") from None
    return save(model, out, training={"source": f"imported from {Path(state_dict_path).name}",
                                      "note": "no variance head: σ is one label-scale unit (90°, 400 °/s)"})
