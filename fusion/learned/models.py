"""The networks: tactile frames in, (α, ω) means and log-variances out, batch or one frame at a time.

Every model takes raw 142-channel frames (it normalises them itself with the per-channel mean and
std of its training split, stored as buffers) and returns, per step, 4 numbers in label units
scaled by the config (α/90°, ω/400 °/s): mean α, mean ω, log σ²_α, log σ²_ω. ``step`` is the
streaming form used at the sensor rate; on the same sequence it gives what ``forward`` gives.
"""

from __future__ import annotations

import torch
from torch import nn

from fusion.learned.config import ModelConfig, ModelKind

State = object  # a model's streaming state: an RNN's hidden state, or the MLP's frame window
N_OUTPUTS = 4


class Estimator(nn.Module):
    """Common base: input normalisation and the streaming interface."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.register_buffer("input_mean", torch.zeros(config.n_inputs))
        self.register_buffer("input_std", torch.ones(config.n_inputs))

    def set_normalisation(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        self.input_mean.copy_(mean)
        self.input_std.copy_(torch.clamp(std, min=1e-6))

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.input_mean) / self.input_std

    def _finish(self, y: torch.Tensor) -> torch.Tensor:
        """Pad a 2-output head with log-variance 0 (σ = one scale unit) when there is no variance head."""
        if self.config.variance_head:
            return y
        return torch.cat([y, torch.zeros_like(y)], dim=-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, T, 142) → (B, T, 4)
        raise NotImplementedError

    def step(self, x: torch.Tensor, state: State | None) -> tuple[torch.Tensor, State]:  # (B, 142) → (B, 4)
        raise NotImplementedError


def _mlp(sizes: list[int], activation: str, dropout: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers.append(nn.Linear(a, b))
        if activation == "relu":
            layers.append(nn.ReLU())
        elif activation == "tanh":
            layers.append(nn.Tanh())
        if dropout > 0:
            layers.append(nn.Dropout(dropout))
    return nn.Sequential(*layers)


_RNN = {ModelKind.RSE_LSTM: nn.LSTM, ModelKind.GRU: nn.GRU, ModelKind.RNN: nn.RNN}


class RecurrentEstimator(Estimator):
    """RSE-LSTM (or GRU / plain RNN) → MLP head → outputs."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        self.rnn = _RNN[config.kind](config.n_inputs, config.hidden, num_layers=config.layers, batch_first=True,
                                     dropout=config.dropout if config.layers > 1 else 0.0)
        self.head = _mlp([config.hidden, *config.head], config.head_activation, config.dropout)
        self.out = nn.Linear(config.head[-1] if config.head else config.hidden, N_OUTPUTS if config.variance_head else 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, _ = self.rnn(self.normalise(x))
        return self._finish(self.out(self.head(h)))

    def step(self, x: torch.Tensor, state: State | None) -> tuple[torch.Tensor, State]:
        h, state = self.rnn(self.normalise(x)[:, None, :], state)
        return self._finish(self.out(self.head(h[:, 0]))), state


class WindowMlp(Estimator):
    """The paper's baseline: the last ``window`` frames, flattened, through 4 tanh layers.

    The first frame stands in for the frames before the trial began.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        sizes = [config.window * config.n_inputs] + [config.hidden] * config.layers
        self.body = _mlp(sizes, "tanh", config.dropout)
        self.out = nn.Linear(config.hidden, N_OUTPUTS if config.variance_head else 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = self.config.window
        x = self.normalise(x)
        padded = torch.cat([x[:, :1].expand(-1, w - 1, -1), x], dim=1)
        windows = padded.unfold(1, w, 1).transpose(2, 3).flatten(2)  # (B, T, w·142), oldest frame first
        return self._finish(self.out(self.body(windows)))

    def step(self, x: torch.Tensor, state: State | None) -> tuple[torch.Tensor, State]:
        x = self.normalise(x)
        if state is None:
            state = x[:, None, :].expand(-1, self.config.window, -1)
        state = torch.cat([state[:, 1:], x[:, None, :]], dim=1)
        return self._finish(self.out(self.body(state.flatten(1)))), state


def build(config: ModelConfig) -> Estimator:
    """A freshly initialised network for ``config``."""
    return WindowMlp(config) if config.kind is ModelKind.MLP else RecurrentEstimator(config)
