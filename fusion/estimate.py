"""One Gaussian estimate of the pivot state, from the network to the stop decision.

``mean`` is the state [α, ω(, κ, β)] in rad, rad/s (the gains in the prior's units) and ``cov`` its
covariance: one frame (mean (n,), cov (n, n)) or a whole trial with a leading time axis (mean
(T, n), cov (T, n, n)). SI inside; the degree views (``alpha_deg``, ``omega_std_deg_s``, ...) are
for files, tables and the paper's metrics. A NaN mean or variance is an output that is not
estimated (an α-only network has no ω variance).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

_DEG = math.degrees(1.0)


@dataclasses.dataclass(frozen=True)
class Estimate:
    """``nis``: a filter's normalised innovation squared (NaN where it made no update; None: not a
    filter). ``gated``: its update was rejected as inconsistent. ``joint``: ``cov`` carries the α–ω
    cross-covariance (a filter or smoother); False where α and ω are estimated apart (the network).
    ``network``: the network's own estimate that a fusion used this frame (plots), or None."""

    mean: np.ndarray
    cov: np.ndarray
    nis: float | np.ndarray | None = None
    gated: bool | np.ndarray = False
    joint: bool = False
    network: Estimate | None = None

    @classmethod
    def from_degrees(cls, *, alpha_deg, omega_deg_s, alpha_std_deg, omega_std_deg_s, alpha_omega_cov=None) -> Estimate:
        """[α, ω] from degrees (deg, deg/s, their σ, and the cross-covariance in deg·deg/s if joint),
        scalars for one frame or (T,) arrays for a trial."""
        mean = np.stack(np.broadcast_arrays(np.asarray(alpha_deg, float), np.asarray(omega_deg_s, float)), axis=-1) / _DEG
        var = np.stack(np.broadcast_arrays(np.square(alpha_std_deg, dtype=float), np.square(omega_std_deg_s, dtype=float)),
                       axis=-1) / _DEG**2
        cov = var[..., :, None] * np.eye(2)
        if alpha_omega_cov is not None:
            cov[..., 0, 1] = cov[..., 1, 0] = np.asarray(alpha_omega_cov, float) / _DEG**2
        return cls(mean=mean, cov=cov, joint=alpha_omega_cov is not None)

    @classmethod
    def stack(cls, steps: Sequence[Estimate]) -> Estimate:
        """Per-frame estimates of one trial as one trial estimate (their first n states, n the fewest)."""
        n = min(s.mean.shape[-1] for s in steps)
        nis = None if steps[0].nis is None else np.array([s.nis for s in steps], dtype=float)
        return cls(mean=np.array([s.mean[:n] for s in steps]), cov=np.array([s.cov[:n, :n] for s in steps]), nis=nis,
                   gated=np.array([s.gated for s in steps]), joint=steps[0].joint)

    def at(self, t: int) -> Estimate:
        """Frame ``t`` of a trial estimate."""
        pick = (lambda v: v if v is None or np.ndim(v) == 0 else v[t])
        return Estimate(mean=self.mean[t], cov=self.cov[t], nis=pick(self.nis), gated=bool(pick(self.gated)),
                        joint=self.joint)

    @property
    def alpha_deg(self):
        return self.mean[..., 0] * _DEG

    @property
    def omega_deg_s(self):
        return self.mean[..., 1] * _DEG

    @property
    def alpha_std_deg(self):
        return np.sqrt(self.cov[..., 0, 0]) * _DEG

    @property
    def omega_std_deg_s(self):
        return np.sqrt(self.cov[..., 1, 1]) * _DEG

    @property
    def alpha_omega_cov(self):
        """The α–ω cross-covariance (deg·deg/s)."""
        return self.cov[..., 0, 1] * _DEG**2

    def mapped(self, sigma_map) -> Estimate:
        """σ of α and ω times f, a recalibration map's ``sigma_factors`` (``sigma_map``: a
        :class:`calibration.RecalibrationMap`, or None for this estimate as it is): P' = D·P·D with
        D = diag(f_α, f_ω, 1, ...), so the cross-covariance scales by f_α·f_ω. The one place a σ-map
        is applied."""
        if sigma_map is None:
            return self
        d = np.ones(self.mean.shape[-1])
        d[:2] = np.asarray(sigma_map.sigma_factors, dtype=float)
        return dataclasses.replace(self, cov=self.cov * d[:, None] * d[None, :])
