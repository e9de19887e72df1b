"""The error models the fusions are given, measured on training trials rather than guessed: how
long the network's errors stay correlated (an R inflation, at every speed and while the object
turns fast, or an AR(1) error state's ρ and share),
and the gravity-torque ratio's noise σ(ω) = √(σ₀² + (σ₁·ω)²) with its offset's ρ and share."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from fusion.state_space import FAST_SPEED_DEG_S
from fusion.torque import TorqueNoise

MAX_INFLATION_LAG = 120
MIN_FAST_FRAMES = 3  # a fast run shorter than this carries no lag worth measuring
BIAS_FIT_LAG = 10
MAX_BIAS_RHO = 0.999
MAX_BIAS_SHARE = 0.95
MAD_TO_STD = 1.4826  # a normal's std per median absolute deviation
OUTLIER_MADS = 5.0  # torque residuals further out than this many (scaled) MADs are left out of the fit


def _autocorrelation(errors: Sequence[np.ndarray], sigmas: Sequence[np.ndarray]):
    """r(lag) of the normalised errors e/σ, pooled over trials; None where no trial is long enough."""
    z = [np.asarray(e) / np.asarray(s) for e, s in zip(errors, sigmas)]
    var = float(np.mean(np.concatenate(z) ** 2))

    def r(lag: int) -> float | None:
        pairs = [a[:-lag] * a[lag:] for a in z if len(a) > lag]
        return float(np.mean(np.concatenate(pairs))) / var if pairs else None

    return r


def measure_bias(errors: Sequence[np.ndarray], sigmas: Sequence[np.ndarray]) -> tuple[float, float]:
    """(ρ, share) of an AR(1)-plus-white model of the normalised errors e/σ: with a share s of
    AR(1) with coefficient ρ, the autocorrelation is s·ρ^k for k ≥ 1, so ρ = (r₁₀/r₁)^(1/9), s = r₁/ρ."""
    r = _autocorrelation(errors, sigmas)
    r1, r10 = r(1), r(BIAS_FIT_LAG)
    if r1 is None or r10 is None or r1 <= 0 or r10 <= 0:
        return 0.0, 0.0  # no usable correlation: white errors
    rho = min((r10 / r1) ** (1.0 / (BIAS_FIT_LAG - 1)), MAX_BIAS_RHO)
    return rho, min(r1 / rho, MAX_BIAS_SHARE)


def measure_inflation(errors: Sequence[np.ndarray], sigmas: Sequence[np.ndarray]) -> float:
    """Integrated autocorrelation 1 + 2·Σρ_k of the normalised network errors e/σ (pooled over
    trials, lags while ρ stays positive): how many frames one independent error spans."""
    r = _autocorrelation(errors, sigmas)
    total = 1.0
    for lag in range(1, MAX_INFLATION_LAG):
        rho = r(lag)
        if rho is None or rho <= 0:
            break
        total += 2.0 * rho
    return total


def measure_fast_inflation(errors: Sequence[np.ndarray], sigmas: Sequence[np.ndarray],
                           omegas_deg_s: Sequence[np.ndarray], speed_deg_s: float = FAST_SPEED_DEG_S) -> float | None:
    """:func:`measure_inflation` over the runs of consecutive frames where the labelled |ω| (deg/s)
    exceeds ``speed_deg_s``, each run its own series; None where no run is long enough. Still,
    the network's error is one slowly drifting offset; in a fall it follows the sliding contact,
    and a fall's frames are nearer to independent (on the bundled model's training trials, an
    inflation of about an eighth of the overall one; ``pivot model fit-fusion`` prints both): one
    inflation for every frame would leave a fast fall to the prior."""
    runs_e, runs_s = [], []
    for e, s, w in zip(errors, sigmas, omegas_deg_s):
        edges = np.flatnonzero(np.diff(np.r_[0, (np.abs(np.asarray(w)) > speed_deg_s).astype(int), 0]))
        for a, b in zip(edges[::2], edges[1::2]):
            if b - a >= MIN_FAST_FRAMES:
                runs_e.append(np.asarray(e)[a:b])
                runs_s.append(np.asarray(s)[a:b])
    return measure_inflation(runs_e, runs_s) if runs_e else None


def fit_ratio_noise(ratios: Sequence[np.ndarray], alphas_rad: Sequence[np.ndarray], omegas_rad_s: Sequence[np.ndarray],
              phi0s_rad: Sequence[float]) -> TorqueNoise:
    """σ₀, σ₁ by least squares of the squared residual on [1, ω²] (gross outliers left out: a taped
    object or a struck stop carries torque the model has not got, which the filter's gate rejects
    too), then the offset's ρ and share from the residuals normalised by σ(ω), as the network's
    (:func:`measure_bias`)."""
    res, om = [], []
    for ratio, alpha, omega, phi0 in zip(ratios, alphas_rad, omegas_rad_s, phi0s_rad):
        keep = np.isfinite(ratio)
        res.append(ratio[keep] - np.cos(phi0 + alpha[keep]) / math.cos(phi0))
        om.append(np.asarray(omega)[keep])
    pooled = np.concatenate(res)
    if len(pooled) < 10:
        raise ValueError("fitting the torque ratio's noise needs labelled frames after the reference hold; "
                         f"got {len(pooled)}")
    mad = MAD_TO_STD * float(np.median(np.abs(pooled - np.median(pooled))))
    inlier = [np.abs(r) <= OUTLIER_MADS * mad for r in res]
    r2 = np.concatenate([r[k] ** 2 for r, k in zip(res, inlier)])
    w2 = np.concatenate([o[k] ** 2 for o, k in zip(om, inlier)])
    coef, *_ = np.linalg.lstsq(np.stack([np.ones_like(w2), w2], axis=1), r2, rcond=None)
    s0, s1 = math.sqrt(max(coef[0], 1e-8)), math.sqrt(max(coef[1], 0.0))
    sigmas = [np.sqrt(s0**2 + (s1 * o[k]) ** 2) for o, k in zip(om, inlier)]
    rho, share = measure_bias([r[k] for r, k in zip(res, inlier)], sigmas)
    return TorqueNoise(sigma_rest=s0, sigma_per_rad_s=s1, rho=rho, share=share)
