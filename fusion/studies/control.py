"""Closed-loop experiments in the simulator: estimator × policy pairs over the paper's control grid
(approach {−30, 0, 30}°, goals {30, 45, 60}°), scored by target error and failure rate.

Every pair runs on the same trial seeds, so pairs are compared on the same grasps.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np

from fusion.control.close_pipeline import ClosePipeline
from fusion.control.estimators import EstimatorKind, make_estimator
from fusion.control.loop import ControlLoop, LoopFactory, PaperPolicy, PolicyKind, RiskAwarePolicy
from fusion.control.risk_aware import RiskAwareParams
from fusion.data.trial import Protocol
from fusion.fused import FusionParams
from fusion.learned.models import Estimator
from fusion.sim.closed_loop import ClosedLoopOutcome, simulate_closed_loop
from fusion.sim.objects import ObjectSpec
from fusion.sim.protocols import TrialSpec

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
    fusion parameters, the window MLP (for ``mlp``), and the close pipeline the risk-aware rule
    predicts through."""

    network: Estimator | None
    params: FusionParams | None
    mlp: Estimator | None
    pipeline: ClosePipeline
    risk: RiskAwareParams = RiskAwareParams()

    def factory(self, estimator: EstimatorKind, policy: PolicyKind) -> LoopFactory:
        network = self.mlp if estimator is EstimatorKind.MLP else self.network
        if policy is PolicyKind.RISK_AWARE and self.params is None:
            raise ValueError("the risk-aware policy predicts with the model's dynamics prior; the model has no fusion "
                             "parameters (run `pivot model fit-fusion`)")

        def make(phi0_rad: float, goal_deg: float, start_s: float) -> ControlLoop:
            est = make_estimator(estimator, network=network, params=self.params, phi0_rad=phi0_rad)
            if policy is PolicyKind.PAPER:
                return ControlLoop(est, PaperPolicy(goal_deg=goal_deg, start_s=start_s))
            return ControlLoop(est, RiskAwarePolicy(goal_deg=goal_deg, start_s=start_s, prior=self.params.prior,
                                                    pipeline=self.pipeline, phi0_rad=phi0_rad, params=self.risk))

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


def run_pair(setup: ControlSetup, specs: Iterable[TrialSpec], *, estimator: EstimatorKind, policy: PolicyKind,
             runner: Runner = simulate_closed_loop, progress: Callable[[Iterable], Iterable] = iter) -> list[ClosedLoopOutcome]:
    make = setup.factory(estimator, policy)
    return [runner(spec, make) for spec in progress(specs)]


def score(outcomes: Sequence[ClosedLoopOutcome], *, estimator: str, policy: str) -> list[dict[str, Any]]:
    """Rows {estimator, policy, object, goal_deg, n_trials, te_deg_mean, te_deg_std, fr}: all trials,
    then per object (goal_deg ``all``). TE over the trials that did not fail, as the paper reports it.
    The ``all`` row adds the controller's per-frame time (estimate + decision, p50/p99 ms)."""
    groups: dict[str, list[ClosedLoopOutcome]] = {ALL: list(outcomes)}
    for o in outcomes:
        groups.setdefault(o.outcome.trial.meta.object_name, []).append(o)
    rows = []
    for name in [ALL, *sorted(k for k in groups if k != ALL)]:
        group = groups[name]
        te = np.array([o.te_deg for o in group if not o.failed])
        rows.append({"estimator": estimator, "policy": policy, "object": name, "goal_deg": ALL, "n_trials": len(group),
                     "te_deg_mean": float(te.mean()) if len(te) else float("nan"),
                     "te_deg_std": float(te.std()) if len(te) else float("nan"),
                     "fr": float(np.mean([o.failed for o in group])),
                     "creeps_mean": float(np.mean([o.creeps for o in group]))})
    ticks_ms = 1000.0 * np.concatenate([o.tick_s for o in outcomes])
    if len(ticks_ms):
        rows[0].update(tick_ms_p50=float(np.percentile(ticks_ms, 50)), tick_ms_p99=float(np.percentile(ticks_ms, 99)),
                       missed_ticks=int(sum(o.missed_ticks for o in outcomes)))
    return rows


def with_paper(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows with the paper's figure beside each pair it reported (its rig, its unseen objects)."""
    out = []
    for row in rows:
        paper = PAPER_TE.get((row["estimator"], row["policy"]))
        extra = {"paper_te_deg": f"{paper[0]:.2f} ± {paper[1]:.2f}", "paper_fr": paper[2]} if paper else {
            "paper_te_deg": "-", "paper_fr": "-"}
        out.append({**row, **extra})
    return out
