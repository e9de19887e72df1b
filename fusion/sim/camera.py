"""The side camera that gives ground truth: two coloured blobs on the object, their line's angle.

Measured angle = true angle + pixel noise (blob centroids jitter) + rare misdetections (a blob
confused with the background for a frame). Degrees. The same measurements feed the Angle-Goal
controller online and, relative to the first frame, the trial's ``alpha_cam_deg`` column.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Pixel noise σ (deg), misdetection probability per frame, and misdetection size range (deg)."""

    noise_deg: float = 0.18  # the paper's label filter assumes R = 1e-5 rad², σ ≈ 0.18°
    misdetect_prob: float = 3e-4
    misdetect_deg: tuple[float, float] = (2.0, 8.0)


class SideCamera:
    """One trial's camera; ``measure`` is called once per 60 Hz frame."""

    def __init__(self, config: CameraConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rng = rng

    def measure(self, alpha_true_deg: float) -> float:
        cfg = self.config
        z = alpha_true_deg + cfg.noise_deg * self.rng.standard_normal()
        if self.rng.random() < cfg.misdetect_prob:
            z += self.rng.choice((-1.0, 1.0)) * self.rng.uniform(*cfg.misdetect_deg)
        return z
