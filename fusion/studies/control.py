"""Closed-loop experiments in the simulator: estimator × policy pairs over the paper's control grid
(approach {−30, 0, 30}°, goals {30, 45, 60}°), scored by target error and failure rate.

Every pair runs on the same trial seeds, so pairs are compared on the same grasps.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from calibration import miscalibration_area, pit_coverage
from fusion.control.close_pipeline import ClosePipeline
from fusion.control.estimators import EstimatorKind, make_estimator
from fusion.control.loop import ControlLoop, LoopFactory, PaperPolicy, PolicyKind, RiskAwarePolicy
from fusion.control.rest_forecast import ForecastCalibration, RestForecast
from fusion.control.risk_aware import RiskAwareParams
from fusion.data.trial import Protocol
from fusion.fused import FusionParams
from fusion.learned.models import Estimator
from fusion.sim.closed_loop import ClosedLoopOutcome, simulate_closed_loop
from fusion.sim.objects import ObjectSpec
from fusion.sim.protocols import TrialSpec
from fusion.studies.parallel import Backend

FORECAST_LEVELS = (0.5, 0.8, 0.95)  # central intervals whose coverage of the realised rest is scored
FORECAST_QUANTILES = (0.05, 0.1, 0.2, 0.5, 0.8, 0.9, 0.95)  # a trial record's close-frame forecast quantiles
APPROACHES_DEG = (-30.0, 0.0, 30.0)
GOALS_DEG = (30.0, 45.0, 60.0)
ALL = "all"

# The paper's closed-loop results on the rig, unseen objects (TE deg mean ± std, FR).
PAPER_TE = {("oracle", "paper"): (3.95, 3.02, 0.0), ("lstm", "paper"): (15.2, 4.69, 0.033),
            ("mlp", "paper"): (23.08, 8.31, 0.067)}
PAPER_FINE_TUNED_LSTM = (12.67, 5.31)

# Pairs that make sense: every estimator with the paper's rule; the risk-aware rule needs a
# variance, which every estimator has, but the MLP's is the weakest and adds little here.
DEFAULT_PAIRS = ((EstimatorKind.ORACLE, PolicyKind.PAPER), (EstimatorKind.LSTM, PolicyKind.PAPER),
                 (EstimatorKind.MLP, PolicyKind.PAPER), (EstimatorKind.FUSED, PolicyKind.PAPER),
                 (EstimatorKind.ORACLE, PolicyKind.RISK_AWARE), (EstimatorKind.LSTM, PolicyKind.RISK_AWARE),
                 (EstimatorKind.FUSED, PolicyKind.RISK_AWARE))


@dataclasses.dataclass(frozen=True)
class ControlSetup:
    """What the loops are built from: the recurrent network (for ``lstm`` and ``fused``) with its
    fusion parameters, the window MLP (for ``mlp``), the close pipeline the risk-aware rule
    forecasts through, and that forecast's calibration (per estimator; none: Gaussian)."""

    network: Estimator | None
    params: FusionParams | None
    mlp: Estimator | None
    pipeline: ClosePipeline
    risk: RiskAwareParams = RiskAwareParams()
    forecasts: ForecastCalibration | None = None

    def factory(self, estimator: EstimatorKind, policy: PolicyKind) -> LoopFactory:
        network = self.mlp if estimator is EstimatorKind.MLP else self.network
        if policy is PolicyKind.RISK_AWARE and self.params is None:
            raise ValueError("the risk-aware policy predicts with the model's dynamics prior; the model has no fusion "
                             "parameters (run `pivot model fit-fusion`)")

        calibration = (None if self.forecasts is None
                       else self.forecasts.for_estimator(estimator.value, self.risk.overshoot_risk))

        def make(phi0_rad: float, goal_deg: float, start_s: float) -> ControlLoop:
            est = make_estimator(estimator, network=network, params=self.params, phi0_rad=phi0_rad)
            if policy is PolicyKind.PAPER:
                return ControlLoop(est, PaperPolicy(goal_deg=goal_deg, start_s=start_s))
            return ControlLoop(est, RiskAwarePolicy(goal_deg=goal_deg, start_s=start_s, prior=self.params.prior,
                                                    pipeline=self.pipeline, phi0_rad=phi0_rad, params=self.risk,
                                                    calibration=calibration))

        return make


def control_specs(objects: Sequence[ObjectSpec], *, goals: Sequence[float] = GOALS_DEG,
                  approaches: Sequence[float] = APPROACHES_DEG, repeats: int = 1, seed: int) -> list[TrialSpec]:
    """The Angle-Goal trials of the control grid, each with its own seed (fixed by ``seed``)."""
    cells = list(itertools.product(objects, approaches, goals, range(repeats)))
    seeds = np.random.default_rng(seed).integers(0, 2**31 - 1, len(cells))
    return [TrialSpec(obj=o, protocol=Protocol.ANGLE_GOAL, approach_deg=float(a), perturb_deg=0.0, taped=False,
                      seed=int(s), goal_deg=float(g)) for (o, a, g, _), s in zip(cells, seeds)]


# runner(spec, make_loop) → one closed-loop trial: simulate_closed_loop, or the HIL path (fusion.hw.hil)
Runner = Callable[[TrialSpec, LoopFactory], ClosedLoopOutcome]


def _one_trial(spec: TrialSpec, *, setup: ControlSetup, estimator: EstimatorKind, policy: PolicyKind,
               runner: Runner) -> ClosedLoopOutcome:
    return runner(spec, setup.factory(estimator, policy))


def run_pair(setup: ControlSetup, specs: Sequence[TrialSpec], *, estimator: EstimatorKind, policy: PolicyKind,
             runner: Runner = simulate_closed_loop, progress: Callable[[Iterable], Iterable] = iter,
             backend: Backend = Backend(),
             on_trial: Callable[[int, ClosedLoopOutcome], None] | None = None) -> list[ClosedLoopOutcome]:
    """Every spec's trial, in the specs' order; in ``backend``'s processes if it has several (the
    simulator's closed loop only: the HIL runner is real time). ``on_trial`` sees each as it finishes,
    with its spec's index."""
    specs = list(specs)
    done: dict[int, ClosedLoopOutcome] = {}
    if backend.workers == 1 and backend.ray_address is None:
        results = ((i, _one_trial(s, setup=setup, estimator=estimator, policy=policy, runner=runner))
                   for i, s in enumerate(specs))
    else:
        jobs = backend.map_unordered(_indexed_trial, list(enumerate(specs)),
                                     shared={"setup": setup, "estimator": estimator, "policy": policy, "runner": runner})
        results = ((i, out) for (i, _), out in jobs)
    for i, out in progress(results):
        done[i] = out
        if on_trial is not None:
            on_trial(i, out)
    return [done[i] for i in range(len(specs))]


def run_risk_aware(setup: ControlSetup, specs: Sequence[TrialSpec], *, estimator: EstimatorKind, backend: Backend,
                   progress: Callable[[Iterable], Iterable], **changes: Any) -> list[ClosedLoopOutcome]:
    """:func:`run_pair` of ``estimator`` with the risk-aware policy, its parameters changed by
    ``changes`` (:class:`~fusion.control.risk_aware.RiskAwareParams` fields): the sweeps' runs."""
    run_setup = dataclasses.replace(setup, risk=dataclasses.replace(setup.risk, **changes))
    return run_pair(run_setup, specs, estimator=estimator, policy=PolicyKind.RISK_AWARE, backend=backend,
                    progress=progress)


def _indexed_trial(item: tuple[int, TrialSpec], **shared: Any) -> ClosedLoopOutcome:
    return _one_trial(item[1], **shared)


def forecast_pairs(outcomes: Iterable[ClosedLoopOutcome]) -> list[tuple[RestForecast, float]]:
    """(forecast at the last close, realised rest deg) of every trial that closed on a forecast and
    did not fail (a dropped or timed-out trial's rest is not the close's doing)."""
    return [(o.forecast, o.rest_deg) for o in outcomes if o.forecast is not None and not o.failed]


def _forecast_scores(outcomes: Sequence[ClosedLoopOutcome]) -> dict[str, float]:
    """The close-frame forecast scored against the realised rests: the PIT's distance from uniform
    (miscalibration area), the central intervals' coverage, and how many forecasts."""
    pits = np.array([f.pit(rest) for f, rest in forecast_pairs(outcomes)])
    if not len(pits):
        return {}
    coverage = pit_coverage(pits, levels=FORECAST_LEVELS)
    return {"n_forecasts": len(pits), "pit_area": float(miscalibration_area(pits)),
            **{f"cov{round(100 * p)}": float(c) for p, c in zip(FORECAST_LEVELS, coverage)}}


def score(outcomes: Sequence[ClosedLoopOutcome], *, estimator: str, policy: str) -> list[dict[str, Any]]:
    """Rows {estimator, policy, object, goal_deg, n_trials, te_deg_mean, te_deg_std, fr, overshoot,
    creeps_mean, brakes_mean}: all trials, then per object (goal_deg ``all``). TE over the trials that did not
    fail, as the paper reports it; ``overshoot``: the share of those that came to rest beyond
    goal + ε. The ``all`` row adds the controller's per-frame time (estimate + decision, p50/p99 ms)
    and, for a policy that forecasts the rest, that forecast scored at the close frame
    (:func:`_forecast_scores`)."""
    groups: dict[str, list[ClosedLoopOutcome]] = {ALL: list(outcomes)}
    for o in outcomes:
        groups.setdefault(o.outcome.trial.meta.object_name, []).append(o)
    rows = [{"estimator": estimator, "policy": policy, "object": name, "goal_deg": ALL, **_summary(groups[name])}
            for name in [ALL, *sorted(k for k in groups if k != ALL)]]
    rows[0].update(_forecast_scores(outcomes))
    ticks_ms = 1000.0 * np.concatenate([o.tick_s for o in outcomes])
    if len(ticks_ms):
        rows[0].update(tick_ms_p50=float(np.percentile(ticks_ms, 50)), tick_ms_p99=float(np.percentile(ticks_ms, 99)),
                       missed_ticks=int(sum(o.missed_ticks for o in outcomes)))
    return rows


def score_by_approach(outcomes: Sequence[ClosedLoopOutcome], *, estimator: str,
                      policy: str) -> list[dict[str, Any]]:
    """Rows {estimator, policy, approach_deg, n_trials, te_deg_mean, …} as :func:`score`'s, one per
    approach the trials started from (deg, ascending): from below the horizontal the torque ratio
    passes its fold, so the approach is where a fused controller's error differs most."""
    groups: dict[float, list[ClosedLoopOutcome]] = {}
    for o in outcomes:
        groups.setdefault(o.outcome.trial.meta.approach_deg, []).append(o)
    return [{"estimator": estimator, "policy": policy, "approach_deg": a, **_summary(groups[a])} for a in sorted(groups)]


def trial_records(outcomes: Mapping[str, Sequence[ClosedLoopOutcome]]) -> list[dict[str, Any]]:
    """One flat record per closed-loop trial, pair by pair (``outcomes`` keyed "estimator/policy"):
    pair, object, seed, approach_deg, phi0_deg, goal_deg, rest_deg (the truth), te_deg, failed,
    reason, overshot, creeps, brakes; where the policy forecast the rest, that forecast at its last
    close — forecast_mean_deg, forecast_std_deg, forecast_qNN_deg (the calibrated quantiles at
    :data:`FORECAST_QUANTILES`) and the realised rest's pit — so a forecast can be rescored or
    recalibrated from the JSON alone."""
    records = []
    for name, runs in outcomes.items():
        for o in runs:
            meta = o.outcome.trial.meta
            record = {"pair": name, "object": meta.object_name, "seed": meta.seed, "approach_deg": meta.approach_deg,
                      "phi0_deg": meta.phi0_deg, "goal_deg": o.goal_deg, "rest_deg": o.rest_deg, "te_deg": o.te_deg,
                      "failed": o.failed, "reason": o.reason or "-", "overshot": o.overshot, "creeps": o.creeps,
                      "brakes": o.brakes}
            if o.forecast is not None:
                record.update(forecast_mean_deg=o.forecast.mean_deg, forecast_std_deg=o.forecast.std_deg,
                              **{f"forecast_q{round(100 * q):02d}_deg": o.forecast.quantile(q)
                                 for q in FORECAST_QUANTILES},
                              pit=o.forecast.pit(o.rest_deg))
            records.append(record)
    return records


def _summary(group: Sequence[ClosedLoopOutcome]) -> dict[str, Any]:
    """A group's n_trials, TE mean / std over the trials that did not fail (deg), FR, overshoot
    share of those, creeps and brakes a trial."""
    kept = [o for o in group if not o.failed]
    te = np.array([o.te_deg for o in kept])
    return {"n_trials": len(group), "te_deg_mean": float(te.mean()) if len(te) else float("nan"),
            "te_deg_std": float(te.std()) if len(te) else float("nan"),
            "fr": float(np.mean([o.failed for o in group])),
            "overshoot": float(np.mean([o.overshot for o in kept])) if kept else float("nan"),
            "creeps_mean": float(np.mean([o.creeps for o in group])),
            "brakes_mean": float(np.mean([o.brakes for o in group]))}


def with_paper(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows with the paper's figure beside each pair it reported (its rig, its unseen objects)."""
    out = []
    for row in rows:
        paper = PAPER_TE.get((row["estimator"], row["policy"]))
        extra = {"paper_te_deg": f"{paper[0]:.2f} ± {paper[1]:.2f}", "paper_fr": paper[2]} if paper else {
            "paper_te_deg": "-", "paper_fr": "-"}
        out.append({**row, **extra})
    return out


def brake_sweep(setup: ControlSetup, specs: Sequence[TrialSpec], *, thresholds: Sequence[float | None],
                estimators: Sequence[EstimatorKind], backend: Backend = Backend(),
                progress: Callable[[Iterable, str, int], Iterable] = lambda s, _d, _n: s) -> list[dict[str, Any]]:
    """The risk-aware controller braking slides faster than each threshold (°/s; None: never) on the
    same trials, per estimator: :func:`score`'s rows (all, then per object) with ``brake_above_deg_s``
    (None for never) and ``te_vs_unbraked`` (TE over the unbraked controller's, same estimator and
    object; the first threshold should be None) added."""
    rows = []
    for estimator, threshold in itertools.product(estimators, thresholds):
        name = f"{estimator.value}, brake {'never' if threshold is None else f'> {threshold:g} °/s'}"
        runs = run_risk_aware(setup, specs, estimator=estimator, backend=backend, brake_above_deg_s=threshold,
                              progress=lambda s, n=name: progress(s, n, len(specs)))
        rows += [{"brake_above_deg_s": threshold, **r}
                 for r in score(runs, estimator=estimator.value, policy=PolicyKind.RISK_AWARE.value)]
    unbraked = {(r["estimator"], r["object"]): r["te_deg_mean"] for r in rows if r["brake_above_deg_s"] is None}
    for r in rows:
        r["te_vs_unbraked"] = r["te_deg_mean"] / unbraked.get((r["estimator"], r["object"]), float("nan"))
    return rows
