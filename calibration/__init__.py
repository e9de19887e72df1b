"""Uncertainty calibration for any Gaussian estimate of (α, ω) — network output or fused: metrics
(NLL, CRPS, coverage, calibration curve, ENCE, sharpness, PIT, NEES/NIS with χ² bounds, per-section
splits, a results-row summary) and recalibration maps fitted on a calibration split (variance
scaling, Kuleshov isotonic), serialisable to JSON, and a model's set of them (``Recalibration``:
one per ``EstimateSource``, the network's σ̂ and each fusion's output). Pure numpy/scipy;
``fusion.studies.calibration`` (the network, EKF and smoother recalibration ``pivot calibrate`` runs)
and ``calibration.plots`` (matplotlib) are imported on their own.
"""

from calibration.metrics import (
    CalibrationSummary,
    by_section,
    calibration_curve,
    chi2_bounds,
    ence,
    gaussian_crps,
    gaussian_nll,
    interval_coverage,
    miscalibration_area,
    nees,
    nis,
    pit,
    pit_coverage,
    pit_histogram,
    share_in_bounds,
    sharpness,
    sigma_coverage,
    summarize,
    summarize_pit,
)
from calibration.recalibrate import (
    FUSIONS,
    EstimateSource,
    IsotonicRecalibration,
    MapKind,
    Recalibration,
    RecalibrationMap,
    VarianceScaling,
    fit_map,
    load_map,
)

__all__ = [
    "FUSIONS", "CalibrationSummary", "EstimateSource", "IsotonicRecalibration", "MapKind", "Recalibration",
    "RecalibrationMap", "VarianceScaling", "by_section", "calibration_curve", "chi2_bounds", "ence", "fit_map",
    "gaussian_crps", "gaussian_nll", "interval_coverage", "load_map", "miscalibration_area", "nees", "nis", "pit",
    "pit_coverage", "pit_histogram", "sharpness", "share_in_bounds", "sigma_coverage", "summarize", "summarize_pit",
]
