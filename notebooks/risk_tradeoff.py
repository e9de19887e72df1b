# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # The risk-aware controller's trade-off: TE and FR against the chance-constraint level
#
# The risk-aware rule closes once μ + z·σ ≥ goal + ε with z = Φ⁻¹(1 − risk), μ and σ the predicted
# resting angle from the fused estimate (`fusion.control.risk_aware`). A small `overshoot_risk`
# stops early and creeps up from below; a large one stops on the mean. If σ is honest, the share of
# trials that overshoot the goal by more than ε should not exceed the risk asked for — the last plot.
# Each level runs the fused estimator (network + EKF) on the same simulated Angle-Goal trials, with
# the fusion as fitted and with the network's σ̂ recalibrated (the model's own map, or an isotonic
# one fitted here on the calibration trials), beside the paper's rule with the same estimator.
#
# | variable | meaning | default |
# | --- | --- | --- |
# | `PIVOT_MODEL` | checkpoint with fusion parameters | the bundled model |
# | `PIVOT_CAL_DATA` | calibration trials, when the model carries no map | `sim-cal` |
# | `PIVOT_NB_TRIALS` | at most this many calibration trials | 40 |
# | `PIVOT_NB_RISKS` | comma-separated overshoot risks | `0.02,0.05,0.1,0.2,0.35,0.5` |
# | `PIVOT_NB_OBJECTS` | comma-separated objects | those the model was trained without, else `toothpaste` |
# | `PIVOT_NB_GOALS` | comma-separated goal angles, deg | `30,45,60` |
# | `PIVOT_NB_REPEATS` | trials per object and goal (approach 0°) | 2 |
# | `PIVOT_NB_SEED` | trial seeds | 0 |
# | `PIVOT_NB_OUT` | where the PNGs go (not committed) | `demo-output/notebooks` |

# %%
import dataclasses
import os
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from calibration import MapKind, Recalibration
from fusion.control.close_pipeline import ClosePipeline, default_pipeline_path
from fusion.control.estimators import EstimatorKind
from fusion.control.loop import PolicyKind
from fusion.control.risk_aware import RiskAwareParams
from fusion.data.sequences import load_sequences
from fusion.fused import FusionParams
from fusion.learned import default_model_path, load
from fusion.learned.threads import one_thread
from fusion.sim.objects import select_objects
from fusion.studies.calibration import fit
from fusion.studies.control import ControlSetup, control_specs, run_pair, score
from fusion.studies.results import format_table

one_thread()  # small models run fastest on one thread
MODEL = Path(os.environ.get("PIVOT_MODEL") or default_model_path())
CAL_DATA = Path(os.environ.get("PIVOT_CAL_DATA", "sim-cal"))
N_TRIALS = int(os.environ.get("PIVOT_NB_TRIALS", "40"))
RISKS = [float(r) for r in os.environ.get("PIVOT_NB_RISKS", "0.02,0.05,0.1,0.2,0.35,0.5").split(",")]
GOALS = [float(g) for g in os.environ.get("PIVOT_NB_GOALS", "30,45,60").split(",")]
REPEATS = int(os.environ.get("PIVOT_NB_REPEATS", "2"))
SEED = int(os.environ.get("PIVOT_NB_SEED", "0"))
OUT = Path(os.environ.get("PIVOT_NB_OUT", "demo-output/notebooks")) / "risk_tradeoff"
OUT.mkdir(parents=True, exist_ok=True)

# %%
model, info = load(MODEL)
params = FusionParams.from_json_dict(info.fusion)  # as fitted: no map
OBJECTS = os.environ.get("PIVOT_NB_OBJECTS") or ",".join(info.unseen_objects() or ("toothpaste",))
if info.recalibration is not None:
    recal = Recalibration.from_json_dict(info.recalibration)
else:
    # the controller reads the network's map only (the EKF's covariance drives the chance constraint as it is)
    recal, _ = fit(model, None, load_sequences(CAL_DATA)[:N_TRIALS], kind=MapKind.ISOTONIC)
fusions = {"as fitted": params, "recalibrated σ̂": dataclasses.replace(params, recalibration=recal)}
pipeline = ClosePipeline.load(default_pipeline_path())
specs = control_specs(select_objects(OBJECTS), goals=GOALS, approaches=(0.0,), repeats=REPEATS, seed=SEED)
epsilon = RiskAwareParams().epsilon_deg
print(f"{len(specs)} trials per point ({OBJECTS}; goals {GOALS}); risks {RISKS}; "
      f"network σ factors (α, ω) {recal.network.sigma_factors.round(3)}")


# %%
def measured(runs, **keys) -> dict:
    """The `all` score row plus the share of trials (not failed) that overshot the goal by more than ε."""
    row = score(runs, estimator="fused", policy=keys.get("policy", "risk-aware"))[0]
    done = [o for o in runs if not o.failed]
    row["overshoot_share"] = float(np.mean([o.rest_deg > o.goal_deg + epsilon for o in done])) if done else float("nan")
    return {**keys, **row}


results = []
for fusion_name, p in fusions.items():
    setup = ControlSetup(network=model, params=p, mlp=None, pipeline=pipeline)
    results.append(measured(run_pair(setup, specs, estimator=EstimatorKind.FUSED, policy=PolicyKind.PAPER),
                            fusion=fusion_name, policy="paper", risk=float("nan")))
    for risk in RISKS:
        setup = ControlSetup(network=model, params=p, mlp=None, pipeline=pipeline,
                             risk=RiskAwareParams(overshoot_risk=risk))
        runs = run_pair(setup, specs, estimator=EstimatorKind.FUSED, policy=PolicyKind.RISK_AWARE)
        results.append(measured(runs, fusion=fusion_name, policy="risk-aware", risk=risk))
print(format_table(results, ["fusion", "policy", "risk", "n_trials", "te_deg_mean", "te_deg_std", "fr",
                             "overshoot_share", "creeps_mean"]))

# %%
fig = Figure(figsize=(12, 3.8))
ax_te, ax_fr, ax_over = fig.subplots(1, 3)
for fusion_name in fusions:
    rows = [r for r in results if r["fusion"] == fusion_name and r["policy"] == "risk-aware"]
    risk = [r["risk"] for r in rows]
    line = ax_te.errorbar(risk, [r["te_deg_mean"] for r in rows], yerr=[r["te_deg_std"] for r in rows], marker="o",
                          capsize=3, label=f"risk-aware, {fusion_name}")
    colour = line[0].get_color()
    paper = next(r for r in results if r["fusion"] == fusion_name and r["policy"] == "paper")
    ax_te.axhline(paper["te_deg_mean"], color=colour, ls=":", label=f"paper rule, {fusion_name}")
    ax_fr.plot(risk, [r["fr"] for r in rows], "o-", color=colour, label=fusion_name)
    ax_fr.axhline(paper["fr"], color=colour, ls=":")
    ax_over.plot(risk, [r["overshoot_share"] for r in rows], "o-", color=colour, label=fusion_name)
ax_over.plot(sorted(RISKS), sorted(RISKS), color="0.5", ls="--", label="asked for")
for ax in (ax_te, ax_fr, ax_over):
    ax.set_xscale("log")
    ax.set_xlabel("overshoot risk asked for")
ax_te.set(ylabel="TE (deg), mean ± std", title="target error")
ax_fr.set(ylabel="failure rate", title="failures (dotted: paper rule)", ylim=(-0.05, 1.05))
ax_over.set(ylabel=f"share overshooting by > {epsilon:g}°", title="overshoot: realised vs asked")
for ax in (ax_te, ax_fr, ax_over):
    ax.legend(fontsize=7)
fig.tight_layout()
fig.savefig(OUT / "risk_tradeoff.png", dpi=110)
print(OUT / "risk_tradeoff.png")
