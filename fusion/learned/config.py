"""Model architectures as data: which network, how big, which outputs it is trained on.

Presets: ``paper`` is the paper's sweep winner (LSTM 3 × 500, dropout 0.15, MLP head of 500 ×
2; window MLP 15 × 142 in, 4 tanh layers); ``small`` trains on a 2-core CPU in minutes.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Any

from fusion.data.channels import N_CHANNELS

ALPHA_SCALE_DEG = 90.0  # the paper normalises α by 90° and ω by 400 °/s
OMEGA_SCALE_DEG_S = 400.0


class ModelKind(enum.Enum):
    RSE_LSTM = "rse-lstm"
    GRU = "gru"
    RNN = "rnn"
    MLP = "mlp"

    @property
    def recurrent(self) -> bool:
        return self is not ModelKind.MLP


class Outputs(enum.Enum):
    """What the means are trained on; the other one is derived (paper's output ablation)."""

    BOTH = "both"
    ALPHA = "alpha"  # ω by differentiating α
    OMEGA = "omega"  # α by integrating ω


class Preset(enum.Enum):
    SMALL = "small"
    PAPER = "paper"

    @property
    def default_epochs(self) -> int:
        """The paper trained for 100 epochs; the small preset converges in fewer."""
        return 100 if self is Preset.PAPER else 60


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild a network (stored in every checkpoint)."""

    kind: ModelKind
    hidden: int
    layers: int
    dropout: float
    head: tuple[int, ...]
    window: int = 15  # window MLP only: frames per input
    head_activation: str = "relu"  # "identity" only for models imported from the paper's code
    outputs: Outputs = Outputs.BOTH
    variance_head: bool = True
    n_inputs: int = N_CHANNELS
    alpha_scale_deg: float = ALPHA_SCALE_DEG
    omega_scale_deg_s: float = OMEGA_SCALE_DEG_S

    def to_json_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["kind"], d["outputs"], d["head"] = self.kind.value, self.outputs.value, list(self.head)
        return d

    @classmethod
    def from_json_dict(cls, d: dict[str, Any]) -> ModelConfig:
        return cls(**{**d, "kind": ModelKind(d["kind"]), "outputs": Outputs(d["outputs"]), "head": tuple(d["head"])})


def preset(kind: ModelKind, which: Preset, *, outputs: Outputs = Outputs.BOTH, window: int = 15) -> ModelConfig:
    """The named preset of a model kind. RNN keeps the LSTM's sizes with dropout 0 (as the paper)."""
    if kind is ModelKind.MLP:
        size = 500 if which is Preset.PAPER else 128
        return ModelConfig(kind=kind, hidden=size, layers=4, dropout=0.15, head=(), window=window, outputs=outputs)
    if which is Preset.PAPER:
        cfg = ModelConfig(kind=kind, hidden=500, layers=3, dropout=0.15, head=(500, 500), outputs=outputs)
    else:
        cfg = ModelConfig(kind=kind, hidden=64, layers=2, dropout=0.1, head=(64,), outputs=outputs)
    return dataclasses.replace(cfg, dropout=0.0) if kind is ModelKind.RNN else cfg
