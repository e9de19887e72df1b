"""``pivot sim check``: does the simulator reproduce the paper's magnitudes and difficulty?

Measured on freshly simulated trials, each row with the paper's figure or our target beside it:

* the collected data set (sampled cells of the paper's grid, or the whole ``paper_grid``): valid
  trials, Rotate-To-Stop peak |ω| (paper: hundreds of °/s, the fastest near 750 °/s), close
  command → rest in its Angle-Goal trials (paper: ≈ 0.83 s), the share whose dynamic range (between
  the IS and SS sections) lasts under 1 s (paper: "commonly");
* controlled pivots: the paper's controller (Algorithm 1) with the true angle in the closed loop,
  on the paper's controller grid (approach −30 / 0 / 30°, goals 30 / 45 / 60°): their peak |ω|,
  dynamic range and close → rest, and the Oracle's target error and failures (paper: 3.95 ± 3.02°,
  no failures);
* observability: a ridge regression from one frame's 142 channels to α, on held-out trials of
  seen objects versus held-out objects. It must do clearly worse on unseen objects, or α can be
  read off a single frame and the network need not integrate.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np

from fusion.control.estimators import OracleEstimator
from fusion.control.loop import ControlLoop, PaperPolicy
from fusion.data.timing import IS_SAMPLES, SAMPLE_RATE_HZ, SS_SAMPLES
from fusion.data.trial import Protocol, Trial
from fusion.sim.closed_loop import ClosedLoopOutcome, simulate_closed_loop
from fusion.sim.collect import simulate_many
from fusion.sim.config import SimConfig
from fusion.sim.objects import ObjectSpec
from fusion.sim.protocols import (
    EXPERIMENT_APPROACH_DEG,
    EXPERIMENT_GOALS_DEG,
    TrialSpec,
    experiment_grid,
    paper_grid,
    sampled_trials,
)

PAPER_PEAK_OMEGA_DEG_S = 750.0
PAPER_CLOSE_DELAY_S = 0.83
PAPER_ORACLE_TE_DEG = (3.95, 3.02)
PAPER_VALID_TRIALS = {Protocol.ROTATE_TO_STOP: 595, Protocol.ANGLE_GOAL: 971}
FAST_DEG_S = 300.0
RIDGE_LAMBDA = 10.0
RIDGE_STRIDE = 3  # every 3rd frame: neighbouring frames add little and cost time
RIDGE_SPLIT_SEED = 0


def run_check(objects: Sequence[ObjectSpec], *, n_trials: int, seed: int, config: SimConfig = SimConfig(),
              workers: int = 1, progress: bool = True, whole_grid: bool = False,
              controlled_repeats: int = 1) -> list[dict[str, Any]]:
    """Simulate and measure; rows ``{metric, value, target}`` (plus ``object`` on per-object rows).

    ``whole_grid``: the data set is the paper's whole collection grid (``--paper-grid``) instead
    of ``n_trials`` sampled cells; ``controlled_repeats``: runs of the controller grid per object.
    """
    protocols = [Protocol.ROTATE_TO_STOP, Protocol.ANGLE_GOAL]
    specs = (paper_grid(list(objects), protocols, seed=seed) if whole_grid
             else sampled_trials(list(objects), protocols, n_trials=n_trials, seed=seed))
    outcomes = [o for _, o in simulate_many(specs, config=config, workers=workers, progress=progress, desc="data set")]
    trials = [o.trial for o in outcomes if o.valid]
    rows = [{"metric": "valid_share", "value": len(trials) / len(outcomes), "target": "paper: 1566 kept"}]
    if whole_grid:
        rows += [{"metric": f"valid_trials_{p.value}", "value": sum(t.meta.protocol is p for t in trials),
                  "target": f"paper: {n}"} for p, n in PAPER_VALID_TRIALS.items()]
    rows += [*peak_omega_rows(trials), *close_delay_rows(trials), *dynamic_range_rows(trials)]
    controlled = controlled_pivots(_controller_grid(objects, repeats=controlled_repeats, seed=seed + 1),
                                   config=config, workers=workers, progress=progress)
    rows += controlled_rows(controlled)
    rows += observability_rows(trials)
    return rows


def peak_omega_rows(trials: Sequence[Trial]) -> list[dict[str, Any]]:
    peaks = np.array([np.abs(t.omega_true_deg_s).max() for t in trials if t.meta.protocol is Protocol.ROTATE_TO_STOP])
    if not len(peaks):
        return []
    return [
        {"metric": "rts_peak_omega_deg_s_median", "value": float(np.median(peaks)), "target": "hundreds"},
        {"metric": "rts_peak_omega_deg_s_max", "value": float(peaks.max()), "target": f"≈ {PAPER_PEAK_OMEGA_DEG_S:g}"},
    ]


def close_delay_rows(trials: Sequence[Trial]) -> list[dict[str, Any]]:
    """Close command → rest, mean over Angle-Goal trials and per object."""
    per_object: dict[str, list[float]] = defaultdict(list)
    for t in trials:
        ev = t.meta.events
        if t.meta.protocol is Protocol.ANGLE_GOAL and "close_cmd_s" in ev and "rest_s" in ev:
            per_object[t.meta.object_name].append(ev["rest_s"] - ev["close_cmd_s"])
    if not per_object:
        return []
    every = [d for ds in per_object.values() for d in ds]
    means = {name: float(np.mean(ds)) for name, ds in sorted(per_object.items())}
    rows = [
        {"metric": "close_to_rest_s_mean", "value": float(np.mean(every)), "target": f"{PAPER_CLOSE_DELAY_S} ± 0.08"},
        {"metric": "close_to_rest_s_object_spread", "value": float(np.std(list(means.values()))), "target": "> 0 (per-object spread)"},
    ]
    rows += [{"metric": "close_to_rest_s", "object": name, "value": m, "target": ""} for name, m in means.items()]
    return rows


def _dr_s(trial: Trial) -> float:
    """The trial's dynamic range (the samples between the IS and SS sections), s."""
    return (trial.n_samples - IS_SAMPLES - SS_SAMPLES) / SAMPLE_RATE_HZ


def dynamic_range_rows(trials: Sequence[Trial]) -> list[dict[str, Any]]:
    """Share of trials whose DR section lasts under 1 s, overall and per protocol."""
    rows = []
    for protocol in (None, Protocol.ROTATE_TO_STOP, Protocol.ANGLE_GOAL):
        chosen = [t for t in trials if protocol is None or t.meta.protocol is protocol]
        if chosen:
            name = "dr_under_1s_share" + ("" if protocol is None else f"_{protocol.value}")
            target = "≥ 0.5 (paper: 'commonly')" if protocol is None else ""
            rows.append({"metric": name, "value": float(np.mean([_dr_s(t) < 1.0 for t in chosen])), "target": target})
    return rows


def _controller_grid(objects: Sequence[ObjectSpec], *, repeats: int, seed: int) -> list[TrialSpec]:
    specs = []
    for r in range(repeats):
        specs += experiment_grid(list(objects), seed=seed + 1000 * r)
    return specs


def _oracle_paper_loop(phi0_rad: float, goal_deg: float, start_s: float) -> ControlLoop:
    return ControlLoop(OracleEstimator(None), PaperPolicy(goal_deg=goal_deg, start_s=start_s))


def controlled_pivot(spec: TrialSpec, config: SimConfig) -> ClosedLoopOutcome:
    """One closed-loop pivot of the paper's controller with the true angle (module level: picklable)."""
    return simulate_closed_loop(spec, _oracle_paper_loop, config)


def controlled_pivots(specs: Sequence[TrialSpec], *, config: SimConfig, workers: int = 1,
                      progress: bool = True) -> list[ClosedLoopOutcome]:
    """The paper's controller with the truth on each spec, in spec order, in ``workers`` processes."""
    return [o for _, o in simulate_many(specs, config=config, workers=workers, progress=progress,
                                        desc="controlled pivots", run=controlled_pivot)]


def controlled_rows(outcomes: Sequence[ClosedLoopOutcome]) -> list[dict[str, Any]]:
    """Speed, duration and close delay of the paper's controller's pivots, and its target error
    (the Oracle: over trials that did not fail, as the paper reports it)."""
    if not outcomes:
        return []
    trials = [o.outcome.trial for o in outcomes]
    peaks = np.array([np.abs(t.omega_true_deg_s).max() for t in trials])
    close = [t.meta.events["rest_s"] - t.meta.events["close_cmd_s"] for t in trials
             if {"rest_s", "close_cmd_s"} <= t.meta.events.keys()]
    errors = np.array([o.te_deg for o in outcomes if not o.failed])
    mean, std = PAPER_ORACLE_TE_DEG
    grid = f"approach {'/'.join(f'{a:g}' for a in EXPERIMENT_APPROACH_DEG)}°, goals {'/'.join(f'{g:g}' for g in EXPERIMENT_GOALS_DEG)}°"
    nan = math.nan
    return [
        {"metric": "controlled_n_trials", "value": len(outcomes), "target": f"paper's controller, true angle; {grid}"},
        {"metric": "controlled_peak_omega_deg_s_median", "value": float(np.median(peaks)), "target": "≥ 100 (derived)"},
        {"metric": "controlled_share_above_300_deg_s", "value": float(np.mean(peaks > FAST_DEG_S)), "target": "≥ 0.1 (derived)"},
        {"metric": "controlled_peak_omega_deg_s_max", "value": float(peaks.max()), "target": "400–900 (paper: 'can still rotate in the magnitude of 500°/s')"},
        {"metric": "controlled_dr_under_1s_share", "value": float(np.mean([_dr_s(t) < 1.0 for t in trials])), "target": "≥ 0.3 (derived)"},
        {"metric": "controlled_close_to_rest_s_mean", "value": float(np.mean(close)) if close else nan, "target": f"{PAPER_CLOSE_DELAY_S} ± 0.08"},
        {"metric": "oracle_te_deg_mean", "value": float(errors.mean()) if len(errors) else nan, "target": f"3–6 (paper {mean})"},
        {"metric": "oracle_te_deg_std", "value": float(errors.std()) if len(errors) else nan, "target": f"paper {std}"},
        {"metric": "oracle_fr", "value": float(np.mean([o.failed for o in outcomes])), "target": "≤ 0.02 (paper 0)"},
    ]


def observability_rows(trials: Sequence[Trial]) -> list[dict[str, Any]]:
    """Single-frame ridge regression to α: held-out trials (seen objects) vs held-out objects."""
    names = sorted({t.meta.object_name for t in trials})
    if len(names) < 2:
        return []
    frames = [(t.tactile[::RIDGE_STRIDE], t.relative_labels()[0][::RIDGE_STRIDE], t.meta.object_name) for t in trials]
    rng = np.random.default_rng(RIDGE_SPLIT_SEED)
    test = rng.random(len(frames)) < 0.2
    seen = _ridge_mae([f for f, te in zip(frames, test) if not te], [f for f, te in zip(frames, test) if te])
    unseen = np.mean([
        _ridge_mae([f for f in frames if f[2] != name], [f for f in frames if f[2] == name]) for name in names
    ])
    alpha = np.concatenate([f[1] for f in frames])
    baseline = float(np.mean(np.abs(alpha - alpha.mean())))
    return [
        {"metric": "ridge_alpha_mae_deg_seen_objects", "value": seen, "target": "> 5 (held-out trials)"},
        {"metric": "ridge_alpha_mae_deg_unseen_objects", "value": float(unseen), "target": "(leave one object out)"},
        {"metric": "ridge_unseen_over_seen", "value": float(unseen / seen), "target": "≥ 1.3"},
        {"metric": "constant_alpha_mae_deg", "value": baseline, "target": "(predict the mean)"},
    ]


def _ridge_mae(train: list, test: list) -> float:
    x = np.concatenate([f[0] for f in train])
    y = np.concatenate([f[1] for f in train])
    mu, sd = x.mean(axis=0), x.std(axis=0) + 1e-9
    xs = (x - mu) / sd
    w = np.linalg.solve(xs.T @ xs + RIDGE_LAMBDA * np.eye(xs.shape[1]), xs.T @ (y - y.mean()))
    xt = (np.concatenate([f[0] for f in test]) - mu) / sd
    yt = np.concatenate([f[1] for f in test])
    return float(np.mean(np.abs(xt @ w + y.mean() - yt)))
