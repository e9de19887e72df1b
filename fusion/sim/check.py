"""``pivot sim check``: does the simulator reproduce the paper's magnitudes and difficulty?

Measured on freshly simulated trials (or a given simulated data set):

* Rotate-To-Stop peak |ω| (paper: hundreds of °/s, the fastest near 750 °/s);
* close command → object at rest in Angle-Goal trials (paper: ≈ 0.83 s on average), per object;
* share of trials whose dynamic range (between the IS and SS sections) lasts under 1 s;
* the paper's controller on its experiment grid with the camera angle (the Oracle; paper:
  3.95 ± 3.02° target error, no failures);
* observability: a ridge regression from one frame's 142 channels to α, on held-out trials of
  seen objects versus held-out objects. It must do clearly worse on unseen objects, or α can be
  read off a single frame and the network need not integrate.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np

from fusion.sim.config import SimConfig
from fusion.sim.collect import simulate_many
from fusion.sim.objects import ObjectSpec
from fusion.sim.protocols import experiment_grid, sampled_trials
from fusion.timing import IS_SAMPLES, SAMPLE_RATE_HZ, SS_SAMPLES
from fusion.trial import Protocol, Trial

PAPER_PEAK_OMEGA_DEG_S = 750.0
PAPER_CLOSE_DELAY_S = 0.83
PAPER_ORACLE_TE_DEG = (3.95, 3.02)
RIDGE_LAMBDA = 10.0
RIDGE_STRIDE = 3  # every 3rd frame: neighbouring frames add little and cost time
RIDGE_SPLIT_SEED = 0


def run_check(objects: Sequence[ObjectSpec], *, n_trials: int, seed: int, config: SimConfig = SimConfig(),
              workers: int = 1, progress: bool = True) -> list[dict[str, Any]]:
    """Simulate and measure; rows ``{metric, value, target}`` (plus ``object`` on per-object rows)."""
    specs = sampled_trials(list(objects), [Protocol.ROTATE_TO_STOP, Protocol.ANGLE_GOAL], n_trials=n_trials, seed=seed)
    outcomes = [o for _, o in simulate_many(specs, config=config, workers=workers, progress=progress, desc="data set")]
    trials = [o.trial for o in outcomes if o.valid]
    rows = [
        {"metric": "valid_share", "value": len(trials) / len(outcomes), "target": "paper kept 1566 of ~1560 planned"},
        *peak_omega_rows(trials),
        *close_delay_rows(trials),
        *dynamic_range_rows(trials),
    ]
    exp_specs = experiment_grid(list(objects), seed=seed + 1)
    exp = [o for _, o in simulate_many(exp_specs, config=config, workers=workers, progress=progress, desc="oracle")]
    rows += oracle_rows(exp, exp_specs)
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
        {"metric": "close_to_rest_s_mean", "value": float(np.mean(every)), "target": f"≈ {PAPER_CLOSE_DELAY_S}"},
        {"metric": "close_to_rest_s_object_spread", "value": float(np.std(list(means.values()))), "target": "> 0 (per-object spread)"},
    ]
    rows += [{"metric": "close_to_rest_s", "object": name, "value": m, "target": ""} for name, m in means.items()]
    return rows


def dynamic_range_rows(trials: Sequence[Trial]) -> list[dict[str, Any]]:
    """Share of trials whose DR section lasts under 1 s, overall and per protocol."""
    rows = []
    for protocol in (None, Protocol.ROTATE_TO_STOP, Protocol.ANGLE_GOAL):
        chosen = [t for t in trials if protocol is None or t.meta.protocol is protocol]
        if chosen:
            dr_s = np.array([(t.n_samples - IS_SAMPLES - SS_SAMPLES) / SAMPLE_RATE_HZ for t in chosen])
            name = "dr_under_1s_share" + ("" if protocol is None else f"_{protocol.value}")
            rows.append({"metric": name, "value": float(np.mean(dr_s < 1.0)), "target": "most (paper: usually < 1 s)"})
    return rows


def oracle_rows(outcomes: Sequence, specs: Sequence) -> list[dict[str, Any]]:
    """The paper's controller on its experiment grid, with the camera angle as the estimate."""
    errors = [abs(o.trial.alpha_true_deg[-1] - s.goal_deg) for o, s in zip(outcomes, specs) if o.valid]
    failures = sum(not o.valid for o in outcomes)
    mean, std = PAPER_ORACLE_TE_DEG
    return [
        {"metric": "oracle_te_deg_mean", "value": float(np.mean(errors)) if errors else float("nan"), "target": f"≈ {mean}"},
        {"metric": "oracle_te_deg_std", "value": float(np.std(errors)) if errors else float("nan"), "target": f"≈ {std}"},
        {"metric": "oracle_fr", "value": failures / len(outcomes), "target": "0"},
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
        {"metric": "ridge_alpha_mae_deg_seen_objects", "value": seen, "target": "(held-out trials)"},
        {"metric": "ridge_alpha_mae_deg_unseen_objects", "value": float(unseen), "target": "(leave one object out)"},
        {"metric": "ridge_unseen_over_seen", "value": float(unseen / seen), "target": "clearly > 1"},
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
