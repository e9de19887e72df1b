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
# # The risk-aware controller's trade-off: TE, FR and overshoot against the risk asked for
#
# The risk-aware rule closes once the rest forecast says P(rest > goal + ε) has reached the
# overshoot risk (`fusion.control.risk_aware`). The forecast (`fusion.control.rest_forecast`) is a
# Gaussian from sigma points of the fused state, the object's gains and the close pipeline's dead
# time and force rate; `pivot calibrate-forecast` maps its PIT isotonically, per risk, on closed-loop
# trials of the training objects. If the forecast is calibrated where the closes happen, the share
# of trials that come to rest past goal + ε is the risk asked for — the last plot's diagonal. Each
# risk runs the fused estimator on the same simulated Angle-Goal trials, with the Gaussian forecast
# and with the bundled calibration, beside the paper's rule with the same estimator.
#
# | variable | meaning | default |
# | --- | --- | --- |
# | `PIVOT_MODEL` | checkpoint with fusion parameters | the bundled model |
# | `PIVOT_NB_RISKS` | comma-separated overshoot risks | `0.05,0.1,0.2,0.3,0.5` |
# | `PIVOT_NB_OBJECTS` | comma-separated objects | those the model was trained without, else `toothpaste` |
# | `PIVOT_NB_GOALS` | comma-separated goal angles, deg | `30,45,60` |
# | `PIVOT_NB_REPEATS` | trials per object and goal (approach 0°) | 2 |
# | `PIVOT_NB_SEED` | trial seeds | 0 |
# | `PIVOT_NB_OUT` | where the PNGs go (not committed) | `demo-output/notebooks` |

# %%
import os
from pathlib import Path

from matplotlib.figure import Figure

from fusion.control.close_pipeline import ClosePipeline, default_pipeline_path
from fusion.control.estimators import EstimatorKind
from fusion.control.loop import PolicyKind
from fusion.control.rest_forecast import ForecastCalibration, default_forecast_calibration_path
from fusion.control.risk_aware import RiskAwareParams
from fusion.fused import FusionParams
from fusion.learned import default_model_path, load
from fusion.learned.threads import one_thread
from fusion.sim.objects import select_objects
from fusion.studies.control import ControlSetup, control_specs, run_pair, score
from fusion.studies.forecast_calibration import RISKS as DEFAULT_RISKS
from fusion.studies.forecast_calibration import risk_sweep
from fusion.studies.results import format_table

one_thread()  # small models run fastest on one thread
MODEL = Path(os.environ.get("PIVOT_MODEL") or default_model_path())
RISKS = [float(r) for r in os.environ.get("PIVOT_NB_RISKS", ",".join(map(str, DEFAULT_RISKS))).split(",")]
GOALS = [float(g) for g in os.environ.get("PIVOT_NB_GOALS", "30,45,60").split(",")]
REPEATS = int(os.environ.get("PIVOT_NB_REPEATS", "2"))
SEED = int(os.environ.get("PIVOT_NB_SEED", "0"))
OUT = Path(os.environ.get("PIVOT_NB_OUT", "demo-output/notebooks")) / "risk_tradeoff"
OUT.mkdir(parents=True, exist_ok=True)

# %%
model, info = load(MODEL)
params = FusionParams.from_checkpoint(info)
OBJECTS = os.environ.get("PIVOT_NB_OBJECTS") or ",".join(info.unseen_objects() or ("toothpaste",))
pipeline = ClosePipeline.load(default_pipeline_path())
forecasts = {"Gaussian": None, "calibrated": ForecastCalibration.load(default_forecast_calibration_path())}
specs = control_specs(select_objects(OBJECTS), goals=GOALS, approaches=(0.0,), repeats=REPEATS, seed=SEED)
epsilon = RiskAwareParams().epsilon_deg
print(f"{len(specs)} trials per point ({OBJECTS}; goals {GOALS}); risks {RISKS}")

# %%
base = ControlSetup(network=model, params=params, mlp=None, pipeline=pipeline)
paper = score(run_pair(base, specs, estimator=EstimatorKind.FUSED, policy=PolicyKind.PAPER), estimator="fused",
              policy="paper")[0]
results = {name: risk_sweep(ControlSetup(network=model, params=params, mlp=None, pipeline=pipeline, forecasts=f),
                            specs, risks=RISKS)[0]
           for name, f in forecasts.items()}
print(f"paper rule: TE {paper['te_deg_mean']:.2f}°, FR {paper['fr']:.1%}, overshoot {paper['overshoot']:.1%}")
for name, rows in results.items():
    print(name)
    print(format_table(rows, ["overshoot_risk", "n_trials", "te_deg_mean", "te_deg_std", "fr", "overshoot",
                              "creeps_mean", "cov80", "cov95"]))

# %%
fig = Figure(figsize=(12, 3.8))
ax_te, ax_fr, ax_over = fig.subplots(1, 3)
for name, rows in results.items():
    risk = [r["overshoot_risk"] for r in rows]
    line = ax_te.errorbar(risk, [r["te_deg_mean"] for r in rows], yerr=[r["te_deg_std"] for r in rows], marker="o",
                          capsize=3, label=f"risk-aware, {name} forecast")
    colour = line[0].get_color()
    ax_fr.plot(risk, [r["fr"] for r in rows], "o-", color=colour, label=name)
    ax_over.plot(risk, [r["overshoot"] for r in rows], "o-", color=colour, label=name)
ax_te.axhline(paper["te_deg_mean"], color="0.3", ls=":", label="paper rule")
ax_fr.axhline(paper["fr"], color="0.3", ls=":", label="paper rule")
ax_over.plot(sorted(RISKS), sorted(RISKS), color="0.5", ls="--", label="asked for")
for ax in (ax_te, ax_fr, ax_over):
    ax.set_xlabel("overshoot risk asked for")
    ax.legend(fontsize=7)
ax_te.set(ylabel="TE (deg), mean ± std", title="target error")
ax_fr.set(ylabel="failure rate", title="failures", ylim=(-0.05, 1.05))
ax_over.set(ylabel=f"share at rest past goal + {epsilon:g}°", title="overshoot: realised vs asked")
fig.tight_layout()
fig.savefig(OUT / "risk_tradeoff.png", dpi=110)
print(OUT / "risk_tradeoff.png")
