"""The side camera that gives ground truth: two coloured blobs on the object, their line's angle.

Measured angle = true angle + pixel noise (blob centroids jitter) + rare misdetections (a blob
confused with the background for a frame). Angles relative to the first frame, degrees.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Pixel noise σ (deg), misdetection probability per frame, and misdetection size range (deg)."""

    noise_deg: float = 0.25
    misdetect_prob: float = 0.003
    misdetect_deg: tuple[float, float] = (4.0, 15.0)


def observe(alpha_true_deg: np.ndarray, config: CameraConfig, rng: np.random.Generator) -> np.ndarray:
    """Raw camera angle per frame (deg), relative to the first frame as the camera saw it."""
    n = len(alpha_true_deg)
    measured = alpha_true_deg + config.noise_deg * rng.standard_normal(n)
    wrong = rng.random(n) < config.misdetect_prob
    lo, hi = config.misdetect_deg
    measured += wrong * rng.choice([-1.0, 1.0], n) * rng.uniform(lo, hi, n)
    return measured - measured[0]
