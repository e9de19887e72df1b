"""The network as a measurement: its raw outputs decoded once into an :class:`~fusion.estimate.Estimate`
of [α, ω] (rad, rad/s; diagonal covariance, the network estimates α and ω apart), over a whole
trial (``predict``) or one frame at a time (``StreamingSensor``), the two giving the same numbers.

An output the model was not trained on (the output ablation, ``cfg.outputs``) is derived from the
other, with no variance (NaN): an α-only model's ω is the finite difference of its α, an ω-only
model's α the integral of its ω from the trial's start — never the untrained head.
"""

from __future__ import annotations

import numpy as np
import torch

from fusion.data.channels import N_CHANNELS
from fusion.data.sequences import TrialSequence
from fusion.data.timing import DT_S
from fusion.estimate import Estimate
from fusion.learned.config import ModelConfig, Outputs
from fusion.learned.models import Estimator, State


def decode(out: np.ndarray, config: ModelConfig, previous: Estimate | None = None) -> Estimate:
    """Model outputs (T, 4) [α, ω, log σ²_α, log σ²_ω] in the model's scaled units → the estimate of
    those T frames; ``previous`` is the estimate of the frame before them (None at a trial's start),
    from which a derived output continues."""
    scale = np.radians([config.alpha_scale_deg, config.omega_scale_deg_s])
    mean = np.asarray(out[:, :2], dtype=float) * scale
    var = np.exp(np.asarray(out[:, 2:], dtype=float)) * scale**2
    if config.outputs is Outputs.ALPHA:
        before = mean[:1, 0] if previous is None else previous.mean[None, 0]
        mean[:, 1], var[:, 1] = np.diff(mean[:, 0], prepend=before) / DT_S, np.nan
    elif config.outputs is Outputs.OMEGA:
        start = 0.0 if previous is None else previous.mean[0]
        steps = mean[:, 1] * DT_S
        if previous is None:
            steps[0] = 0.0  # α is relative to the trial's first frame
        mean[:, 0], var[:, 0] = start + np.cumsum(steps), np.nan
    return Estimate(mean=mean, cov=var[:, :, None] * np.eye(2))


def predict(model: Estimator, seq: TrialSequence) -> Estimate:
    """The model over a whole trial (batch of one), as the paper evaluated."""
    with torch.inference_mode():
        out = model(torch.from_numpy(seq.frames)[None])[0].double().numpy()
    return decode(out, model.config)


class StreamingSensor:
    """The network at the sensor rate: one raw tactile frame in, that frame's estimate out. Carries the
    model's hidden state (and the last estimate, for a derived output); ``reset`` at a trial's start."""

    def __init__(self, model: Estimator) -> None:
        self.model = model.eval()
        self._state: State | None = None
        self._last: Estimate | None = None

    def reset(self) -> None:
        self._state, self._last = None, None

    def step(self, frame: np.ndarray) -> Estimate:
        frame = np.asarray(frame, dtype=np.float32)
        if frame.shape != (N_CHANNELS,):
            raise ValueError(f"a tactile frame has {N_CHANNELS} channels, got shape {frame.shape}")
        if not np.isfinite(frame).all():
            bad = int(np.flatnonzero(~np.isfinite(frame))[0])
            raise ValueError(f"non-finite value in tactile channel {bad}; the estimate was not updated")
        with torch.inference_mode():
            out, self._state = self.model.step(torch.from_numpy(frame)[None], self._state)
        decoded = decode(out.double().numpy(), self.model.config, self._last)
        self._last = decoded.at(0)
        return self._last
