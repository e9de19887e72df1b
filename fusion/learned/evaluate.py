"""The paper's evaluation: per trial (batch size 1), MAE per section, averaged over trials; plus
how honest the predicted variance is (1σ/2σ coverage, Gaussian NLL, σ–|error| rank correlation,
and a filter's NEES), measured against the noise-free truth where trials carry it (the simulator),
else against the labels. MAE stays against the labels, as the paper measured it.

An estimator whose model carries a recalibration map of its output (``pivot calibrate``) is scored
as calibrated (:func:`score`'s ``output_map``): coverage is read off the map's recalibrated CDF, the
other σ metrics off the Gaussian with the map's equivalent σ.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.stats import chi2, spearmanr

from calibration.metrics import SIGMA_LEVELS
from calibration.recalibrate import RecalibrationMap
from fusion.data.sequences import TrialSequence
from fusion.data.timing import Section, section_slices
from fusion.estimate import Estimate
from fusion.learned.models import Estimator
from fusion.learned.sensor import predict

ALL = "all"
NEES_BOUND_95 = float(chi2.ppf(0.95, 2))


def section_errors(pred: Estimate, seq: TrialSequence) -> dict[str, float]:
    """MAE of α (deg) and ω (deg/s) in each section of one trial."""
    errors = {}
    for section, sl in section_slices(len(seq.alpha_deg)).items():
        errors[f"alpha_mae_deg_{section.value}"] = float(np.mean(np.abs(pred.alpha_deg[sl] - seq.alpha_deg[sl])))
        errors[f"omega_mae_deg_s_{section.value}"] = float(np.mean(np.abs(pred.omega_deg_s[sl] - seq.omega_deg_s[sl])))
    return errors


def consistency_reference(seqs: Sequence[TrialSequence]) -> tuple[str, list[np.ndarray], list[np.ndarray]]:
    """What the variance is checked against: the noise-free truth when every trial has it (the
    simulator), else the labels (whose own noise then counts as estimator error)."""
    if all(s.alpha_true_deg is not None and s.omega_true_deg_s is not None for s in seqs):
        return "truth", [s.alpha_true_deg for s in seqs], [s.omega_true_deg_s for s in seqs]
    return "labels", [s.alpha_deg for s in seqs], [s.omega_deg_s for s in seqs]


_OUTPUTS = (("alpha", "alpha_deg", "alpha_std_deg"), ("omega", "omega_deg_s", "omega_std_deg_s"))  # map column order


def _uncertainty(preds: Sequence[Estimate], seqs: Sequence[TrialSequence],
                 output_map: RecalibrationMap | None = None) -> dict[str, Any]:
    reference, alpha_ref, omega_ref = consistency_reference(seqs)
    row: dict[str, Any] = {"consistency_reference": reference,
                           "recalibration": "none" if output_map is None else output_map.kind.value}
    gaussian = [p.mapped(output_map) for p in preds]  # σ' = the map's equivalent σ
    pits = None
    if output_map is not None:  # the calibrated forecast: the map's CDF of the unmapped estimate
        refs = [np.stack(r, axis=1) for r in zip(alpha_ref, omega_ref)]
        pits = np.concatenate([output_map.cdf(mean=np.stack([getattr(p, o[1]) for o in _OUTPUTS], axis=1),
                                              std=np.stack([getattr(p, o[2]) for o in _OUTPUTS], axis=1), x=r)
                               for p, r in zip(preds, refs)])
    nll = []
    for k, (name, mean_key, std_key) in enumerate(_OUTPUTS):
        ref = (alpha_ref, omega_ref)[k]
        err = np.concatenate([getattr(p, mean_key) - r for p, r in zip(gaussian, ref)])
        std = np.concatenate([getattr(p, std_key) for p in gaussian])
        if np.isnan(std).all():
            row.update({f"{name}_{key}": float("nan") for key in ("cov1", "cov2", "cov1_sigma", "cov2_sigma",
                                                                   "sigma_err_spearman")})
            continue
        z = np.abs(err) / std
        row[f"{name}_cov1_sigma"] = float(np.mean(z <= 1.0))
        row[f"{name}_cov2_sigma"] = float(np.mean(z <= 2.0))
        if pits is None:
            row[f"{name}_cov1"], row[f"{name}_cov2"] = row[f"{name}_cov1_sigma"], row[f"{name}_cov2_sigma"]
        else:  # inside the central interval of probability p: |2u − 1| ≤ p (p = that of the Gaussian ±1σ, ±2σ)
            central = np.abs(2 * pits[:, k] - 1)
            row[f"{name}_cov1"], row[f"{name}_cov2"] = (float(np.mean(central <= p)) for p in SIGMA_LEVELS)
        row[f"{name}_sigma_err_spearman"] = float(spearmanr(std, np.abs(err)).statistic)
        nll.append(np.mean(0.5 * np.log(2 * np.pi * std**2) + 0.5 * z**2))
    row["nll"] = float(np.sum(nll)) if nll else float("nan")
    if preds[0].joint:
        row["nees_in_bounds"] = _nees_in_bounds(gaussian, alpha_ref, omega_ref)
    return row


def _nees_in_bounds(preds: Sequence[Estimate], alpha_ref: Sequence[np.ndarray],
                    omega_ref: Sequence[np.ndarray]) -> float:
    """Share of steps whose NEES e'P⁻¹e (e = estimate − reference in α, ω) is inside the 95 % χ²(2) bound."""
    inside, total = 0, 0
    for p, ra, rw in zip(preds, alpha_ref, omega_ref):
        ea, ew = p.alpha_deg - ra, p.omega_deg_s - rw
        va, vw, c = p.alpha_std_deg**2, p.omega_std_deg_s**2, p.alpha_omega_cov
        det = va * vw - c**2
        nees = (vw * ea**2 - 2 * c * ea * ew + va * ew**2) / det
        inside += int(np.sum(nees <= NEES_BOUND_95))
        total += len(nees)
    return inside / total


def evaluate(model: Estimator, seqs: Sequence[TrialSequence], *, estimator: str, split: str) -> list[dict[str, Any]]:
    """Rows per object and an ``all`` row, with the DESIGN's results keys."""
    return score([predict(model, s) for s in seqs], seqs, estimator=estimator, split=split)


def score(preds: Sequence[Estimate], seqs: Sequence[TrialSequence], *, estimator: str, split: str,
          output_map: RecalibrationMap | None = None) -> list[dict[str, Any]]:
    """The results rows for any estimator's predictions of ``seqs``.

    With ``output_map`` (the model's map of this estimator's output; ``preds`` as the estimator
    gives them, before that map) the estimator is scored as calibrated: ``*_cov1``/``*_cov2`` are
    the shares of steps inside the map's recalibrated central intervals of the probability of a
    Gaussian's ±1σ/±2σ (its CDF, as ``pivot calibrate``'s stage ``mapped-cdf``), while the NLL, the
    σ–error rank correlation, ``nees_in_bounds`` and ``*_cov1_sigma``/``*_cov2_sigma`` (the shares
    inside ±1σ'/±2σ') take the Gaussian with the map's equivalent σ' (P' = diag(f)·P·diag(f), stage
    ``mapped-sigma``). Without a map the two coverages are the same. ``recalibration`` names the
    map's kind (``none``). MAE does not depend on the map."""
    groups = {ALL: list(range(len(seqs)))}
    for i, s in enumerate(seqs):
        groups.setdefault(s.object_name, []).append(i)
    rows = []
    for name in [ALL, *sorted(k for k in groups if k != ALL)]:
        idx = groups[name]
        errs = [section_errors(preds[i], seqs[i]) for i in idx]
        row: dict[str, Any] = {"estimator": estimator, "object": name, "split": split, "n_trials": len(idx)}
        row.update({k: float(np.mean([e[k] for e in errs])) for k in errs[0]})
        row.update(_uncertainty([preds[i] for i in idx], [seqs[i] for i in idx], output_map))
        rows.append(row)
    return rows


SECTION_COLUMNS = [f"{q}_{s.value}" for q in ("alpha_mae_deg", "omega_mae_deg_s") for s in Section]
