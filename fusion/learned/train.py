"""Training as in the paper (Adam 5e-4, weight decay 1e-6, L1 + L2 on the scaled means, batches
cropped to their shortest sequence), plus a proper scoring rule for the variance head.

Variance loss: ``nll`` (default) is the Gaussian negative log-likelihood of the residual with the
means detached — the means learn exactly as in the paper, and the variance head learns the
residual's own spread (its optimum is σ² = E[residual²], i.e. calibrated). ``beta-nll`` is β-NLL
(Seitzer et al., 2022): the NLL weighted by σ^(2β), with gradients reaching the means too.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Sequence

import numpy as np
import torch
from tqdm import tqdm

from fusion.data.sequences import TrialSequence
from fusion.learned.config import ModelConfig, Outputs
from fusion.learned.data import crop_collate, input_statistics, targets
from fusion.learned.models import Estimator, build


class VarianceLoss(enum.Enum):
    NLL = "nll"
    BETA_NLL = "beta-nll"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    epochs: int = 30
    batch_size: int = 16
    lr: float = 5e-4
    weight_decay: float = 1e-6
    seed: int = 0
    variance_loss: VarianceLoss = VarianceLoss.NLL
    beta: float = 0.5
    bucket: bool = True  # batch trials of similar length, so cropping to the shortest loses little

    def to_json_dict(self) -> dict:
        return {**dataclasses.asdict(self), "variance_loss": self.variance_loss.value}


def _trained_columns(outputs: Outputs) -> list[int]:
    return {Outputs.BOTH: [0, 1], Outputs.ALPHA: [0], Outputs.OMEGA: [1]}[outputs]


def losses(out: torch.Tensor, tgt: torch.Tensor, *, outputs: Outputs, config: TrainConfig,
           variance_head: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean loss, variance loss) for outputs (B, T, 4) and scaled targets (B, T, 2)."""
    cols = _trained_columns(outputs)
    mean, y = out[..., cols], tgt[..., cols]
    err = mean - y
    mean_loss = err.abs().mean() + err.pow(2).mean()
    if not variance_head:
        return mean_loss, torch.zeros((), dtype=out.dtype)
    logvar = out[..., [c + 2 for c in cols]]
    if config.variance_loss is VarianceLoss.NLL:
        nll = 0.5 * (logvar + (mean.detach() - y).pow(2) * torch.exp(-logvar))
        return mean_loss, nll.mean()
    nll = 0.5 * (logvar + err.pow(2) * torch.exp(-logvar))
    return mean_loss, (nll * torch.exp(logvar.detach() * config.beta)).mean()


def _batches(lengths: np.ndarray, config: TrainConfig, rng: np.random.Generator) -> list[np.ndarray]:
    """Index batches for one epoch, in random order; with ``bucket``, of similar lengths."""
    if config.bucket:  # sort by length with a random jitter of about one batch's spread, then chunk
        order = np.argsort(lengths + rng.uniform(0, np.ptp(lengths) * config.batch_size / len(lengths) + 1, len(lengths)))
    else:
        order = rng.permutation(len(lengths))
    batches = [order[i:i + config.batch_size] for i in range(0, len(order), config.batch_size)]
    return [batches[i] for i in rng.permutation(len(batches))]


def train(model_config: ModelConfig, train_seqs: Sequence[TrialSequence], *, config: TrainConfig = TrainConfig(),
          progress: bool = True, init: Estimator | None = None) -> tuple[Estimator, list[dict]]:
    """Fit a model on ``train_seqs``; returns it (in eval mode) and the per-epoch losses.

    ``init``: fine-tune a copy of this trained model instead of a fresh one (``model_config`` must
    be its config); its input normalisation is kept, since the data it learnt from still defines
    what a normal frame looks like."""
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    model = build(model_config)
    if init is None:
        model.set_normalisation(*input_statistics(train_seqs))
    else:
        if init.config != model_config:
            raise ValueError("fine-tuning keeps the model's architecture; its config differs from the one given")
        model.load_state_dict(init.state_dict())
    pairs = [(s.frames, targets(s, alpha_scale=model_config.alpha_scale_deg, omega_scale=model_config.omega_scale_deg_s))
             for s in train_seqs]
    lengths = np.array([len(f) for f, _ in pairs])
    optimiser = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    history = []
    bar = tqdm(range(config.epochs), desc="training", unit="epoch", disable=not progress)
    for epoch in bar:
        model.train()
        sums = np.zeros(2)
        batches = _batches(lengths, config, rng)
        for idx in batches:
            frames, tgt = crop_collate([pairs[i] for i in idx])
            mean_loss, var_loss = losses(model(frames), tgt, outputs=model_config.outputs, config=config,
                                         variance_head=model_config.variance_head)
            optimiser.zero_grad()
            (mean_loss + var_loss).backward()
            optimiser.step()
            sums += (mean_loss.item(), var_loss.item())
        row = {"epoch": epoch + 1, "mean_loss": sums[0] / len(batches), "variance_loss": sums[1] / len(batches)}
        history.append(row)
        bar.set_postfix(mean=f"{row['mean_loss']:.4f}", var=f"{row['variance_loss']:.3f}")
    model.eval()
    return model, history
