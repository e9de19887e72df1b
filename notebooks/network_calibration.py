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
# # RSE-LSTM variance: calibration before and after recalibration
#
# How honest is the network's predicted σ̂ for α and ω, per section (IS / DR / SS) and per object,
# and what does a recalibration map fitted on a separate calibration split do to it on a test split?
# The stages (`fusion.studies.calibration.Stage`): `raw` is σ̂ as predicted; `mapped-sigma` the Gaussian
# with the map's σ' (what the EKF is fed); `mapped-cdf` the map's recalibrated CDF (for the isotonic
# map not Gaussian; its coverage is that of its central intervals).
#
# The map is the model's own (`pivot calibrate`) when it carries one, else an isotonic map fitted
# here on the calibration trials. Settings come from the environment:
#
# | variable | meaning | default |
# | --- | --- | --- |
# | `PIVOT_MODEL` | checkpoint | the bundled model |
# | `PIVOT_CAL_DATA` | calibration trials (not the model's training data) | `sim-cal` |
# | `PIVOT_TEST_DATA` | test trials (the model's training data: its held-out part) | `sim-1000` |
# | `PIVOT_NB_TRIALS` | at most this many trials of each | 40 |
# | `PIVOT_NB_OUT` | where the PNGs go (not committed) | `demo-output/notebooks` |

# %%
import os
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from calibration import MapKind, Recalibration, pit_histogram
from calibration.plots import reliability_figure
from fusion.data.sequences import load_sequences
from fusion.learned import default_model_path, load
from fusion.learned.evaluate import consistency_reference
from fusion.learned.threads import one_thread
from fusion.studies.calibration import OUTPUTS, Stage, fit, pit_values, rows, run_split, variants
from fusion.studies.results import format_table

one_thread()  # small models run fastest on one thread
MODEL = Path(os.environ.get("PIVOT_MODEL") or default_model_path())
CAL_DATA = Path(os.environ.get("PIVOT_CAL_DATA", "sim-cal"))
TEST_DATA = Path(os.environ.get("PIVOT_TEST_DATA", "sim-1000"))
N_TRIALS = int(os.environ.get("PIVOT_NB_TRIALS", "40"))
OUT = Path(os.environ.get("PIVOT_NB_OUT", "demo-output/notebooks")) / "network_calibration"
OUT.mkdir(parents=True, exist_ok=True)

# %%
model, info = load(MODEL)
network = model.config.kind.value
test, test_split = info.test_part(TEST_DATA, load_sequences(TEST_DATA))
test = test[:N_TRIALS]
if info.recalibration is not None:
    recal = Recalibration.from_json_dict(info.recalibration)
    print(f"the model's own map ({recal.record.get('method')}, fitted on {recal.record.get('data_dir')})")
else:
    recal, _ = fit(model, None, load_sequences(CAL_DATA)[:N_TRIALS], kind=MapKind.ISOTONIC)
    print(f"isotonic map fitted here on {recal.record['n_trials']} trials of {CAL_DATA}")
print(f"test: {len(test)} trials of {TEST_DATA} ({test_split})")
print(f"network σ factors (α, ω): {recal.network.sigma_factors.round(3)}")
run = run_split(model, None, recal, test)  # the network only: the EKF is notebook filter_consistency's
table = rows(run, network_name=network, split="test", by_object=True)

# %% [markdown]
# ## Per section, all objects

# %%
COLUMNS = ["stage", "section", "alpha_cov1", "alpha_cov2", "alpha_miscal_area", "alpha_ence", "omega_cov1",
           "omega_cov2", "omega_miscal_area", "omega_ence"]
print(format_table([r for r in table if r["object"] == "all"], COLUMNS))

# %%
chosen = {v.stage: v for v in variants(run, network_name=network)}
pits = {stage: pit_values(run, v) for stage, v in chosen.items()}
panels = {f"{name} · {section}": {stage.value: pits[stage][section][:, k] for stage in chosen}
          for k, (name, *_) in enumerate(OUTPUTS) for section in pits[Stage.RAW]}
print(reliability_figure(panels, OUT / "reliability_by_section.png",
                         title=f"{network}: calibration curves on {len(test)} test trials"))

# %% [markdown]
# ## PIT histograms (flat = calibrated)

# %%
fig = Figure(figsize=(9, 3.2))
axes = fig.subplots(1, 2)
for k, (name, *_) in enumerate(OUTPUTS):
    for stage in (Stage.RAW, Stage.MAPPED_CDF):
        edges, density = pit_histogram(pits[stage]["all"][:, k])
        axes[k].stairs(density, edges, label=stage.value)
    axes[k].axhline(1.0, color="0.5", ls=":")
    axes[k].set(title=f"{name}: PIT", xlabel="PIT", ylabel="density")
    axes[k].legend(fontsize=7)
fig.tight_layout()
fig.savefig(OUT / "pit_histograms.png", dpi=110)
print(OUT / "pit_histograms.png")

# %% [markdown]
# ## Per object: coverage and miscalibration area before and after

# %%
per_object = [r for r in table if r["object"] != "all" and r["section"] == "all"]
print(format_table(per_object, ["object", "stage", "n_trials", *COLUMNS[2:]]))

# %%
objects = sorted({r["object"] for r in per_object})
by = {(r["object"], r["stage"]): r for r in per_object}
fig = Figure(figsize=(10, 6))
axes = fig.subplots(2, 3)
x = np.arange(len(objects))
for k, (name, *_) in enumerate(OUTPUTS):
    for j, (metric, nominal) in enumerate((("cov1", 0.6827), ("cov2", 0.9545), ("miscal_area", 0.0))):
        ax = axes[k, j]
        for i, stage in enumerate((Stage.RAW, Stage.MAPPED_SIGMA, Stage.MAPPED_CDF)):
            ax.bar(x + (i - 1) * 0.27, [by[(o, stage.value)][f"{name}_{metric}"] for o in objects], 0.27,
                   label=stage.value)
        ax.axhline(nominal, color="k", lw=0.8, ls=":")
        ax.set_xticks(x, objects, rotation=30, fontsize=7)
        ax.set_title(f"{name} {metric}", fontsize=9)
axes[0, 0].legend(fontsize=7)
fig.tight_layout()
fig.savefig(OUT / "per_object.png", dpi=110)
print(OUT / "per_object.png")

# %% [markdown]
# ## σ̂ against the error it should predict (what ENCE summarises)
#
# Steps binned by predicted σ; in each bin the root mean predicted variance (RMV) against the root
# mean squared error (RMSE). On the diagonal the σ is right in size, not just on average.

# %%
fig = Figure(figsize=(9, 4))
axes = fig.subplots(1, 2)
_, alpha_ref, omega_ref = consistency_reference(test)
truth = np.stack([np.concatenate(alpha_ref), np.concatenate(omega_ref)], axis=1)
for k, (name, unit, mean_key, std_key) in enumerate(OUTPUTS):
    for stage in (Stage.RAW, Stage.MAPPED_SIGMA):
        v = chosen[stage]
        mean = np.concatenate([getattr(p, mean_key) for p in v.preds])
        std = np.concatenate([getattr(p, std_key) for p in v.preds])
        order = np.argsort(std)
        bins = np.array_split(order, 10)
        rmv = [np.sqrt(np.mean(std[b] ** 2)) for b in bins]
        rmse = [np.sqrt(np.mean((mean[b] - truth[b, k]) ** 2)) for b in bins]
        axes[k].plot(rmv, rmse, "o-", label=stage.value)
    lim = axes[k].get_xlim()[1], axes[k].get_ylim()[1]
    axes[k].plot([0, max(lim)], [0, max(lim)], color="0.5", ls=":")
    axes[k].set(title=f"{name}", xlabel=f"RMV ({unit})", ylabel=f"RMSE ({unit})")
    axes[k].legend(fontsize=7)
fig.tight_layout()
fig.savefig(OUT / "sigma_vs_error.png", dpi=110)
print(OUT / "sigma_vs_error.png")
