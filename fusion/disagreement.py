"""The disagreement floor: what the sources' recent disagreement with the fused state adds to its
α variance (rad²), which both fusions take (the EKF frame by frame as it runs, the smoother frame
by frame along its solution), and the window over which both judge how their sources agree.
"""

from __future__ import annotations

import collections
from functools import lru_cache

import numpy as np
from scipy.stats import chi2

from fusion.data.timing import SAMPLE_RATE_HZ

# The window (s) over which both fusions judge how their sources agree with the state: the prior-fit
# test (:class:`fusion.ekf.PriorFallback`) and the disagreement floor. The IS hold; a third of a typical slide.
AGREEMENT_WINDOW_S = 0.5
AGREEMENT_PROBABILITY = 0.95  # the disagreement floor's test level: the level the fusions' NEES is judged at


class DisagreementFloor:
    """The variance the sources' recent disagreement adds to α's (rad²). For each source, over the
    frames of the last ``window_samples`` that it measured: where its squared gaps to the state,
    each over its expected variance (:meth:`fusion.state_space.StateSpace.disagreement`), sum beyond the χ² quantile
    of ``AGREEMENT_PROBABILITY`` (the gaps are larger than the variances explain), their mean excess
    over those variances; the largest, or 0. A Gaussian posterior's covariance does not depend on
    its innovations, so where the prior, the network and the torque ratio disagree (out of the
    training range: the prior's friction holding a heavy object that falls, the network barely
    moving, the ratio reading the fall) the filter's P says nothing of it. This is covariance
    matching on the state's residuals to each source (Mehra), averaged before it is clipped and
    only where the test says so: a source that agrees within the variances adds nothing (summed
    over a window, its chance excess would)."""

    def __init__(self, window_samples: int = round(AGREEMENT_WINDOW_S * SAMPLE_RATE_HZ)) -> None:
        self._window: collections.deque[np.ndarray] = collections.deque(maxlen=window_samples)
        self._sums = np.zeros((4, 2))  # over the window, per source: gap², variance, gap²/variance, frames

    def add(self, gap2: np.ndarray, variance: np.ndarray) -> float:
        """Add this frame's squared gap and its expected variance per source (NaN: not measured);
        the variance to add to α's."""
        measured = np.isfinite(gap2) & np.isfinite(variance)
        g, v = np.where(measured, gap2, 0.0), np.where(measured, variance, 0.0)
        frame = np.stack([g, v, np.divide(g, v, out=np.zeros_like(g), where=measured), measured.astype(float)])
        if len(self._window) == self._window.maxlen:
            self._sums -= self._window[0]
        self._window.append(frame)
        self._sums += frame
        gaps, variances, normalised, counts = self._sums
        floor = 0.0
        for source in range(len(counts)):
            frames = round(counts[source])
            if frames and normalised[source] > _agreement_bound(frames):
                floor = max(floor, (gaps[source] - variances[source]) / frames)
        return float(floor)


@lru_cache(maxsize=128)
def _agreement_bound(frames: int) -> float:
    return float(chi2.ppf(AGREEMENT_PROBABILITY, frames))
