"""The network at the sensor rate: one raw tactile frame in, one (α, ω) estimate with variance out."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from fusion.data.channels import N_CHANNELS
from fusion.learned.models import Estimator, State


@dataclasses.dataclass(frozen=True)
class NetworkEstimate:
    """α (deg), ω (deg/s) and their predicted variances (deg², (deg/s)²)."""

    alpha_deg: float
    omega_deg_s: float
    alpha_var: float
    omega_var: float

    def scaled(self, sigma_factors) -> NetworkEstimate:
        """The same estimate with σ multiplied by ``sigma_factors`` (α, ω): a recalibration map's
        ``sigma_factors``, or None for none (the estimate itself)."""
        if sigma_factors is None:
            return self
        fa, fw = (float(f) for f in sigma_factors)
        return dataclasses.replace(self, alpha_var=self.alpha_var * fa * fa, omega_var=self.omega_var * fw * fw)


class StreamingEstimator:
    """Carries the model's hidden state from frame to frame; ``reset`` at the start of a trial."""

    def __init__(self, model: Estimator) -> None:
        self.model = model.eval()
        cfg = model.config
        self._scale = (cfg.alpha_scale_deg, cfg.omega_scale_deg_s)
        self._state: State | None = None

    def reset(self) -> None:
        self._state = None

    def step(self, frame: np.ndarray) -> NetworkEstimate:
        frame = np.asarray(frame, dtype=np.float32)
        if frame.shape != (N_CHANNELS,):
            raise ValueError(f"a tactile frame has {N_CHANNELS} channels, got shape {frame.shape}")
        if not np.isfinite(frame).all():
            bad = int(np.flatnonzero(~np.isfinite(frame))[0])
            raise ValueError(f"non-finite value in tactile channel {bad}; the estimate was not updated")
        with torch.inference_mode():
            out, self._state = self.model.step(torch.from_numpy(frame)[None], self._state)
        a, w, la, lw = out[0].tolist()
        sa, sw = self._scale
        return NetworkEstimate(alpha_deg=a * sa, omega_deg_s=w * sw, alpha_var=math.exp(la) * sa * sa,
                               omega_var=math.exp(lw) * sw * sw)
