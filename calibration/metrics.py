"""Calibration metrics for a Gaussian estimate N(mean, std²) of one scalar output per step.

Inputs are 1-D arrays over steps in the output's unit (deg, deg/s); z = (truth − mean)/std.
Non-finite values: every metric function raises ValueError on a non-finite mean, std or truth
(and on std ≤ 0), saying how many entries; :func:`summarize` is the one place that excludes such
steps (an output the model does not predict has NaN σ) and reports how many in ``n_excluded``.
Filter consistency: :func:`nees` / :func:`nis` per step, with the single-run two-sided χ² bounds.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import TypeVar

import numpy as np
from numpy.typing import ArrayLike
from scipy.special import ndtr
from scipy.stats import chi2

from calibration._checks import gaussian_arrays, unit_interval
from fusion.data.timing import Section, section_slices

N_LEVELS = 100  # calibration-curve grid, as uncertainty-toolbox's default
N_BINS_ENCE = 10
N_BINS_PIT = 10
SIGMA_LEVELS = (float(2 * ndtr(1.0) - 1), float(2 * ndtr(2.0) - 1))  # probability of the Gaussian ±1σ, ±2σ

R = TypeVar("R")


def _z(mean: ArrayLike, std: ArrayLike, truth: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    m, s, t = gaussian_arrays(mean=mean, std=std, truth=truth, ndims=(1,))
    return (t - m) / s, s


def pit(*, mean: ArrayLike, std: ArrayLike, truth: ArrayLike) -> np.ndarray:
    """Probability integral transform Φ(z) per step, (N,) in [0, 1]; uniform when calibrated."""
    z, _ = _z(mean, std, truth)
    return ndtr(z)


def gaussian_nll(*, mean: ArrayLike, std: ArrayLike, truth: ArrayLike) -> float:
    """Gaussian negative log-likelihood ½·log(2πσ²) + ½·z², nats per step (mean over steps); the
    density is per unit of the output, so the value depends on the unit (deg vs rad)."""
    z, s = _z(mean, std, truth)
    return float(np.mean(0.5 * np.log(2 * np.pi * s**2) + 0.5 * z**2))


def gaussian_crps(*, mean: ArrayLike, std: ArrayLike, truth: ArrayLike) -> float:
    """Continuous ranked probability score, mean over steps, in the output's unit. Closed form for a
    Gaussian (Gneiting & Raftery 2007): CRPS = σ·[z·(2Φ(z) − 1) + 2φ(z) − 1/√π]."""
    z, s = _z(mean, std, truth)
    phi = np.exp(-0.5 * z**2) / math.sqrt(2 * math.pi)
    return float(np.mean(s * (z * (2 * ndtr(z) - 1) + 2 * phi - 1 / math.sqrt(math.pi))))


def sigma_coverage(*, mean: ArrayLike, std: ArrayLike, truth: ArrayLike, n_sigma: float) -> float:
    """Share of steps with |truth − mean| ≤ n_sigma·σ (0.6827 at 1σ, 0.9545 at 2σ when calibrated)."""
    z, _ = _z(mean, std, truth)
    return float(np.mean(np.abs(z) <= n_sigma))


def interval_coverage(*, mean: ArrayLike, std: ArrayLike, truth: ArrayLike, levels: ArrayLike) -> np.ndarray:
    """Share of steps inside the central interval of probability p, for each p in ``levels``
    (any shape, values in [0, 1]); same shape as ``levels``, ≈ ``levels`` when calibrated."""
    z, _ = _z(mean, std, truth)
    return pit_coverage(ndtr(z), levels=levels)


def pit_coverage(pit_values: ArrayLike, *, levels: ArrayLike) -> np.ndarray:
    """Share of steps inside the central interval of probability p of any forecast CDF F, from its
    PIT values u = F(truth): |2u − 1| ≤ p, for each p in ``levels`` (any shape, in [0, 1]).
    For a non-Gaussian forecast (an isotonic map's recalibrated CDF) this is its coverage."""
    v = unit_interval(pit_values, name="pit_values")
    p = np.asarray(levels, dtype=np.float64)
    if not ((p >= 0) & (p <= 1)).all():
        raise ValueError("levels must lie in [0, 1]")
    central = np.sort(np.abs(2 * v - 1))
    return np.searchsorted(central, p, side="right") / central.size


def calibration_curve(pit_values: ArrayLike, *, n_levels: int = N_LEVELS) -> tuple[np.ndarray, np.ndarray]:
    """(expected, observed), each (n_levels,): quantile levels τ on an even grid over [0, 1] and the
    share of PIT values ≤ τ; the diagonal when calibrated."""
    v = np.sort(unit_interval(pit_values, name="pit_values"))
    if n_levels < 2:
        raise ValueError(f"n_levels must be ≥ 2, got {n_levels}")
    expected = np.linspace(0.0, 1.0, n_levels)
    return expected, np.searchsorted(v, expected, side="right") / v.size


def miscalibration_area(pit_values: ArrayLike, *, n_levels: int = N_LEVELS) -> float:
    """Mean |observed − expected| over the calibration curve's grid (uncertainty-toolbox's mean
    absolute calibration error, to which its traced miscalibration area converges); 0 = calibrated,
    at most 0.5."""
    expected, observed = calibration_curve(pit_values, n_levels=n_levels)
    return float(np.mean(np.abs(observed - expected)))


def ence(*, mean: ArrayLike, std: ArrayLike, truth: ArrayLike, n_bins: int = N_BINS_ENCE) -> float:
    """Expected normalised calibration error (Levi et al. 2019): steps sorted by σ into ``n_bins``
    equal-count bins, mean over bins of |RMV − RMSE| / RMV, RMV = √mean σ², RMSE = √mean error².
    0 when calibrated; |c − 1| when the errors' true σ is c times the predicted one."""
    z, s = _z(mean, std, truth)
    if not 1 <= n_bins <= s.size:
        raise ValueError(f"n_bins must be in [1, {s.size}] (the number of steps), got {n_bins}")
    err2 = (z * s) ** 2
    gaps = []
    for idx in np.array_split(np.argsort(s, kind="stable"), n_bins):
        rmv, rmse = math.sqrt(np.mean(s[idx] ** 2)), math.sqrt(np.mean(err2[idx]))
        gaps.append(abs(rmv - rmse) / rmv)
    return float(np.mean(gaps))


def sharpness(std: ArrayLike) -> float:
    """Root mean square of σ over steps, in the output's unit (smaller = sharper)."""
    s = np.asarray(std, dtype=np.float64)
    if s.ndim != 1 or s.size == 0 or not (np.isfinite(s) & (s > 0)).all():
        raise ValueError("std must be a non-empty 1-D array of finite values > 0")
    return float(np.sqrt(np.mean(s**2)))


def pit_histogram(pit_values: ArrayLike, *, n_bins: int = N_BINS_PIT) -> tuple[np.ndarray, np.ndarray]:
    """(edges (n_bins + 1,), density (n_bins,)) of the PIT values over [0, 1]; density 1 = uniform."""
    density, edges = np.histogram(unit_interval(pit_values, name="pit_values"), bins=n_bins, range=(0.0, 1.0),
                                  density=True)
    return edges, density


def _normalised_squared(v: ArrayLike, cov: ArrayLike) -> np.ndarray:
    v, cov = np.asarray(v, dtype=np.float64), np.asarray(cov, dtype=np.float64)
    if v.ndim != 2 or cov.shape != (*v.shape, v.shape[1]):
        raise ValueError(f"expected vectors (N, d) and covariances (N, d, d), got {v.shape} and {cov.shape}")
    if not (np.isfinite(v).all() and np.isfinite(cov).all()):
        raise ValueError("non-finite vectors or covariances; drop those steps first")
    return np.einsum("nd,nd->n", v, np.linalg.solve(cov, v[..., None])[..., 0])


def nees(*, error: ArrayLike, cov: ArrayLike) -> np.ndarray:
    """Normalised estimation error squared eᵀP⁻¹e per step, (N,), from errors e = estimate − truth
    (N, d) and the estimator's covariances P (N, d, d), e.g. d = 2 for (α, ω); χ²(d) when consistent."""
    return _normalised_squared(error, cov)


def nis(*, innovation: ArrayLike, cov: ArrayLike) -> np.ndarray:
    """Normalised innovation squared νᵀS⁻¹ν per step, (N,), from innovations (N, m) and their
    covariances S (N, m, m); χ²(m) when consistent. Drop steps without an update first."""
    return _normalised_squared(innovation, cov)


def chi2_bounds(*, dof: int, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds (lower, upper) holding a single run's per-step χ²(dof) value with
    ``probability``: the (1 − p)/2 and (1 + p)/2 quantiles."""
    if dof < 1 or not 0 < probability < 1:
        raise ValueError(f"need dof ≥ 1 and 0 < probability < 1, got {dof}, {probability}")
    return float(chi2.ppf((1 - probability) / 2, dof)), float(chi2.ppf((1 + probability) / 2, dof))


def share_in_bounds(values: ArrayLike, *, dof: int, probability: float = 0.95) -> float:
    """Share of per-step NEES or NIS values inside :func:`chi2_bounds`; ≈ ``probability`` when consistent."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1 or v.size == 0 or not np.isfinite(v).all():
        raise ValueError("values must be a non-empty 1-D array of finite values")
    lo, hi = chi2_bounds(dof=dof, probability=probability)
    return float(np.mean((v >= lo) & (v <= hi)))


def by_section(metric: Callable[..., R], /, **trials: Sequence[np.ndarray]) -> dict[Section, R]:
    """``metric(**arrays)`` within each of the paper's sections IS/DR/SS (:func:`fusion.data.timing.section_slices`).

    Each keyword is a sequence of per-trial arrays, steps along axis 0 (one trial: ``[array]``); the
    sections are cut per trial and a section's steps pooled over trials, then ``metric`` is called with
    the same keywords, e.g. ``by_section(gaussian_nll, mean=[m], std=[s], truth=[y])``.
    """
    if not trials:
        raise ValueError("by_section needs at least one keyword array")
    if any(isinstance(v, np.ndarray) for v in trials.values()):
        raise TypeError("pass each keyword as a sequence of per-trial arrays, e.g. mean=[array]")
    n_trials = {len(v) for v in trials.values()}
    if len(n_trials) != 1 or 0 in n_trials:
        raise ValueError(f"every keyword needs the same, non-zero number of trials, got {sorted(n_trials)}")
    arrays = {k: [np.asarray(a) for a in v] for k, v in trials.items()}
    slices = []
    for i in range(n_trials.pop()):
        lengths = {k: len(v[i]) for k, v in arrays.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"trial {i}: arrays differ in length: {lengths}")
        slices.append(section_slices(next(iter(lengths.values()))))
    return {sec: metric(**{k: np.concatenate([a[sl[sec]] for a, sl in zip(v, slices)]) for k, v in arrays.items()})
            for sec in Section}


@dataclasses.dataclass(frozen=True)
class CalibrationSummary:
    """Calibration of one output's Gaussian estimate (:func:`summarize`). ``name`` prefixes the row
    keys (``alpha``), ``unit`` suffixes those with a unit (``deg``, ``deg_s``); ``nll`` in nats per
    step, ``crps`` and ``sharpness`` in the unit, the rest dimensionless. NaN when no step was usable."""

    name: str
    unit: str
    n_steps: int  # steps used
    n_excluded: int  # steps dropped for a non-finite mean, std or truth
    nll: float
    crps: float
    cov1: float
    cov2: float
    miscalibration_area: float
    ence: float
    sharpness: float

    def to_row(self) -> dict[str, float | int]:
        """Flat results-JSON keys, e.g. ``alpha_cov1``, ``alpha_crps_deg``."""
        n, u = self.name, self.unit
        return {f"{n}_n_steps": self.n_steps, f"{n}_n_excluded": self.n_excluded, f"{n}_nll": self.nll,
                f"{n}_crps_{u}": self.crps, f"{n}_cov1": self.cov1, f"{n}_cov2": self.cov2,
                f"{n}_miscal_area": self.miscalibration_area, f"{n}_ence": self.ence,
                f"{n}_sharpness_{u}": self.sharpness}


def summarize(*, mean: ArrayLike, std: ArrayLike, truth: ArrayLike, name: str, unit: str,
              n_bins: int = N_BINS_ENCE, n_levels: int = N_LEVELS) -> CalibrationSummary:
    """All scalar metrics of one output over its steps (N,); steps with a non-finite mean, std or
    truth are excluded and counted (all excluded: every metric NaN). σ ≤ 0 is still a ValueError."""
    m, s, t = (np.asarray(a, dtype=np.float64) for a in (mean, std, truth))
    if m.ndim != 1 or not m.shape == s.shape == t.shape:
        raise ValueError(f"mean, std and truth must be 1-D of one shape, got {m.shape}, {s.shape}, {t.shape}")
    keep = np.isfinite(m) & np.isfinite(s) & np.isfinite(t)
    m, s, t = m[keep], s[keep], t[keep]
    counts = {"name": name, "unit": unit, "n_steps": int(keep.sum()), "n_excluded": int((~keep).sum())}
    if not keep.any():
        nan = float("nan")
        return CalibrationSummary(**counts, nll=nan, crps=nan, cov1=nan, cov2=nan, miscalibration_area=nan,
                                  ence=nan, sharpness=nan)
    g = {"mean": m, "std": s, "truth": t}
    return CalibrationSummary(
        **counts, nll=gaussian_nll(**g), crps=gaussian_crps(**g),
        cov1=sigma_coverage(**g, n_sigma=1.0), cov2=sigma_coverage(**g, n_sigma=2.0),
        miscalibration_area=miscalibration_area(pit(**g), n_levels=n_levels),
        ence=ence(**g, n_bins=n_bins), sharpness=sharpness(s),
    )


def summarize_pit(pit_values: ArrayLike, *, name: str, unit: str, n_levels: int = N_LEVELS) -> CalibrationSummary:
    """The metrics that need only the PIT values u = F(truth) (N,) of any forecast CDF F: ``cov1``
    and ``cov2`` are the shares inside F's central 68.27 % and 95.45 % intervals (the Gaussian ±1σ,
    ±2σ), and the miscalibration area; NLL, CRPS, ENCE and sharpness, which need F's density or a σ,
    are NaN. Non-finite values are excluded and counted, as in :func:`summarize`."""
    v = np.asarray(pit_values, dtype=np.float64)
    if v.ndim != 1:
        raise ValueError(f"pit_values must be 1-D, got shape {v.shape}")
    keep = np.isfinite(v)
    nan = float("nan")
    counts = {"name": name, "unit": unit, "n_steps": int(keep.sum()), "n_excluded": int((~keep).sum()),
              "nll": nan, "crps": nan, "ence": nan, "sharpness": nan}
    if not keep.any():
        return CalibrationSummary(**counts, cov1=nan, cov2=nan, miscalibration_area=nan)
    cov1, cov2 = pit_coverage(v[keep], levels=SIGMA_LEVELS)
    return CalibrationSummary(**counts, cov1=float(cov1), cov2=float(cov2),
                              miscalibration_area=miscalibration_area(v[keep], n_levels=n_levels))
