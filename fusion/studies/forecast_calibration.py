"""Calibrating the risk-aware controller's rest forecast on closed-loop trials of the training objects.

The forecast that matters is the one made at the frame the close goes out, and which frames those
are depends on the rule and its risk: a low risk closes early in the slide, where the forecast is
wider. So the forecasts are collected where the controller really closes — at several overshoot
risks, on the control grid, never on the objects it will be scored on — and an isotonic PIT map
(:class:`fusion.control.rest_forecast.ForecastCalibration`) is fitted on each risk's closes. Once
calibrated the controller closes elsewhere (a calibrated forecast moves its close frames), so each
further round runs the controller with the previous round's maps and refits on the closes of every
round so far. (Refitting on the last round's closes alone oscillates: fitted on the Gaussian
controller's closes the maps over-correct, and refitted on the corrected controller's closes they
under-correct again.)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np
from scipy.stats import binom

from fusion.control.estimators import EstimatorKind
from fusion.control.loop import PolicyKind
from fusion.control.rest_forecast import ForecastCalibration
from fusion.sim.objects import ObjectSpec
from fusion.sim.protocols import TrialSpec
from fusion.studies.control import (
    APPROACHES_DEG,
    GOALS_DEG,
    ControlSetup,
    control_specs,
    forecast_pairs,
    run_risk_aware,
    score,
    trial_records,
)
from fusion.studies.parallel import Backend

RISKS = (0.05, 0.1, 0.2, 0.3, 0.5)  # calibrated at, and scored at
RISK_TOLERANCE = 0.05  # issue 18's "within ±5 points of r" on one run


def calibrate_forecasts(setup: ControlSetup, objects: Sequence[ObjectSpec], *, estimators: Sequence[EstimatorKind],
                        risks: Sequence[float] = RISKS, repeats: int = 1, rounds: int = 2, seed: int,
                        backend: Backend = Backend(),
                        progress: Callable[[Iterable, str, int], Iterable] = lambda s, _d, _n: s,
                        fitted_on: dict[str, Any]) -> tuple[ForecastCalibration, list[dict[str, Any]]]:
    """The calibration after ``rounds`` rounds (the first on the Gaussian forecast), and one scored
    row per round × estimator × risk (risk-aware policy; ``round``, ``overshoot_risk`` added)."""
    if rounds < 1:
        raise ValueError(f"rounds must be at least 1, got {rounds}")
    calibration, rows = setup.forecasts, []
    pairs: dict[str, dict[float, list]] = {}  # every round's closes, pooled
    for k in range(rounds):
        specs = control_specs(objects, goals=GOALS_DEG, approaches=APPROACHES_DEG, repeats=repeats, seed=seed + k)
        for estimator in estimators:
            for risk in risks:
                name = f"round {k + 1}: {estimator.value} r={risk:g}"
                runs = run_risk_aware(dataclasses.replace(setup, forecasts=calibration), specs, estimator=estimator,
                                      backend=backend, overshoot_risk=risk,
                                      progress=lambda s, n=name: progress(s, n, len(specs)))
                pairs.setdefault(estimator.value, {}).setdefault(risk, []).extend(forecast_pairs(runs))
                row = score(runs, estimator=estimator.value, policy=PolicyKind.RISK_AWARE.value)[0]
                rows.append({"round": k + 1, "overshoot_risk": risk, **row})
        calibration = ForecastCalibration.fit(pairs, fitted_on={**fitted_on, "risks": list(risks), "rounds": rounds,
                                                                "repeats": repeats, "seed": seed,
                                                                "objects": [o.name for o in objects],
                                                                "n_forecasts": {e: {f"{r:g}": len(p) for r, p in by.items()}
                                                                                for e, by in pairs.items()}})
    return calibration, rows


def risk_sweep(setup: ControlSetup, specs: Sequence[TrialSpec], *, risks: Sequence[float],
               estimator: EstimatorKind = EstimatorKind.FUSED, backend: Backend = Backend(),
               progress: Callable[[Iterable, str, int], Iterable] = lambda s, _d, _n: s,
               ) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The risk-aware controller at each overshoot risk on the same trials: one scored ``all`` row
    per risk (``overshoot_risk`` added), the realised overshoot rate beside the one asked for; and
    every trial's record (:func:`~fusion.studies.control.trial_records`, with its ``overshoot_risk``)."""
    rows, trials, pair = [], [], f"{estimator.value}/{PolicyKind.RISK_AWARE.value}"
    for risk in risks:
        runs = run_risk_aware(setup, specs, estimator=estimator, backend=backend, overshoot_risk=risk,
                              progress=lambda s, n=f"risk {risk:g}": progress(s, n, len(specs)))
        rows.append({"overshoot_risk": risk, **score(runs, estimator=estimator.value,
                                                     policy=PolicyKind.RISK_AWARE.value)[0]})
        trials.extend({"overshoot_risk": risk, **r} for r in trial_records({pair: runs}))
    return rows, trials


def chance_within(n: int, risk: float, tolerance: float = RISK_TOLERANCE) -> float:
    """The chance that ``n`` closes of a controller that overshoots with probability exactly ``risk``
    overshoot at a rate within ``tolerance`` of it (binomial): how well one run of that size can
    tell a calibrated controller from one that is not (NaN for no trial)."""
    if n <= 0:
        return float("nan")
    k = np.arange(n + 1)
    return float(binom.pmf(k[np.abs(k / n - risk) <= tolerance + 1e-12], n, risk).sum())
