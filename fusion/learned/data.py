"""The network's training batches: scaled targets, the paper's crop-to-shortest batching, and the
input normalisation's statistics."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from fusion.data.sequences import TrialSequence


def targets(seq: TrialSequence, *, alpha_scale: float, omega_scale: float) -> np.ndarray:
    """(T, 2) scaled targets [α/scale, ω/scale]."""
    return np.stack([seq.alpha_deg / alpha_scale, seq.omega_deg_s / omega_scale], axis=1).astype(np.float32)


def crop_collate(batch: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[torch.Tensor, torch.Tensor]:
    """Stack (frames, targets) pairs, each cropped to the batch's shortest sequence (its first samples)."""
    n = min(len(f) for f, _ in batch)
    frames = torch.from_numpy(np.stack([f[:n] for f, _ in batch]))
    tgt = torch.from_numpy(np.stack([t[:n] for _, t in batch]))
    return frames, tgt


def input_statistics(seqs: Sequence[TrialSequence]) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel mean and std over every frame of ``seqs`` (the training split only)."""
    frames = np.concatenate([s.frames for s in seqs]).astype(np.float64)
    return torch.from_numpy(frames.mean(axis=0)).float(), torch.from_numpy(frames.std(axis=0)).float()
