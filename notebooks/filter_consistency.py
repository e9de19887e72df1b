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
# # Filter consistency: NEES and NIS over time, EKF and smoother, with and without recalibration
#
# A consistent estimator's NEES eᵀP⁻¹e (e = estimate − truth over (α, ω)) is χ²(2) distributed, and
# so is the EKF's NIS νᵀS⁻¹ν of the network's innovations. Averaged over M trials at one time step,
# M·NEES̄ is χ²(2M): the band drawn is its 95 % interval divided by M. The smoother has no innovation
# sequence, so NIS is the EKF's only. Variants:
#
# * `raw`: fed the network's σ̂ as predicted, with the estimator's own covariance;
# * `input-mapped`: fed the recalibrated σ̂ (`Recalibration.network`), own covariance;
# * `mapped-sigma`: input-mapped, its covariance scaled by its own output map's σ factors
#   (`Recalibration.ekf` / `.smoother`, P' = diag(f)·P·diag(f)) — the Gaussian reading of that map.
#   The isotonic maps calibrate the CDF, not the NEES: with heavy-tailed errors this Gaussian reading
#   can be over-confident at 2σ where the map's own intervals are not.
#
# The maps are the model's own (`pivot calibrate`) when it carries them, else isotonic ones fitted
# here on the calibration trials (the smoother on each of them, about a second a trial).
#
# | variable | meaning | default |
# | --- | --- | --- |
# | `PIVOT_MODEL` | checkpoint with fusion parameters | the bundled model |
# | `PIVOT_CAL_DATA` | calibration trials (not the model's training data) | `sim-cal` |
# | `PIVOT_TEST_DATA` | test trials (the model's training data: its held-out part) | `sim-1000` |
# | `PIVOT_NB_TRIALS` | at most this many trials of each, for the EKF | 40 |
# | `PIVOT_NB_SMOOTHER_TRIALS` | of those, how many to smooth (≈ 0.5–3 s each) | 5 |
# | `PIVOT_NB_OUT` | where the PNGs go (not committed) | `demo-output/notebooks` |

# %%
import os
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from calibration import EstimateSource, MapKind, Recalibration, by_section, chi2_bounds, nees, share_in_bounds
from fusion.data.sequences import load_sequences
from fusion.data.timing import DT_S
from fusion.estimate import Estimate
from fusion.fused import FusionParams
from fusion.learned import default_model_path, load
from fusion.learned.evaluate import consistency_reference
from fusion.learned.threads import one_thread
from fusion.studies.calibration import EKF, fit, run_split, smoother_fusion
from fusion.studies.results import format_table

one_thread()  # small models run fastest on one thread
MODEL = Path(os.environ.get("PIVOT_MODEL") or default_model_path())
CAL_DATA = Path(os.environ.get("PIVOT_CAL_DATA", "sim-cal"))
TEST_DATA = Path(os.environ.get("PIVOT_TEST_DATA", "sim-1000"))
N_TRIALS = int(os.environ.get("PIVOT_NB_TRIALS", "40"))
N_SMOOTHED = int(os.environ.get("PIVOT_NB_SMOOTHER_TRIALS", "5"))
OUT = Path(os.environ.get("PIVOT_NB_OUT", "demo-output/notebooks")) / "filter_consistency"
OUT.mkdir(parents=True, exist_ok=True)

# %%
model, info = load(MODEL)
params = FusionParams.from_json_dict(info.fusion)  # as fitted: no map; the variants below add them
test, test_split = info.test_part(TEST_DATA, load_sequences(TEST_DATA))
test = test[:N_TRIALS]
if info.recalibration is not None:
    recal = Recalibration.from_json_dict(info.recalibration)
    print(f"the model's own maps ({recal.record.get('method')}, fitted on {recal.record.get('data_dir')})")
else:
    recal, _ = fit(model, params, load_sequences(CAL_DATA)[:N_TRIALS], kind=MapKind.ISOTONIC)
    print(f"isotonic maps fitted here on {recal.record['n_trials']} trials of {CAL_DATA}")
ekf = run_split(model, params, recal, test, fusions=(EKF,)).fused[EstimateSource.EKF]
smoothed = test[:N_SMOOTHED]
smoother = run_split(model, params, recal, smoothed, fusions=(smoother_fusion(raw=True),)).fused[EstimateSource.SMOOTHER]
estimates: dict[str, tuple[list, list[Estimate]]] = {}
for name, seqs, outputs, estimate in (("EKF", test, ekf, EstimateSource.EKF),
                                      ("smoother", smoothed, smoother, EstimateSource.SMOOTHER)):
    estimates[f"{name} raw"] = (seqs, list(outputs.raw))
    estimates[f"{name} input-mapped"] = (seqs, list(outputs.input_mapped))
    if recal.output_map(estimate) is not None:
        estimates[f"{name} mapped-sigma"] = (seqs, [p.mapped(recal.output_map(estimate))
                                                    for p in outputs.input_mapped])
print(f"{len(test)} test trials of {TEST_DATA} ({test_split}), {len(smoothed)} of them smoothed")


# %%
def per_step_nees(seqs, preds) -> list[np.ndarray]:
    """NEES per step of each trial, over (α, ω) against the consistency reference (deg, deg/s)."""
    _, alpha_ref, omega_ref = consistency_reference(seqs)
    out = []
    for p, a, w in zip(preds, alpha_ref, omega_ref):
        cov = np.empty((len(a), 2, 2))
        cov[:, 0, 0], cov[:, 1, 1] = p.alpha_std_deg ** 2, p.omega_std_deg_s ** 2
        cov[:, 0, 1] = cov[:, 1, 0] = p.alpha_omega_cov
        out.append(nees(error=np.stack([p.alpha_deg - a, p.omega_deg_s - w], axis=1), cov=cov))
    return out


def over_time(values: list[np.ndarray], min_share: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t s, mean over the trials that reach each step, trial count), where at least ``min_share`` of them do."""
    n = max(len(v) for v in values)
    stack = np.full((len(values), n), np.nan)
    for i, v in enumerate(values):
        stack[i, : len(v)] = v
    count = np.isfinite(stack).sum(axis=0)
    keep = count >= max(1, min_share * len(values))
    return np.flatnonzero(keep) * DT_S, np.nanmean(stack[:, keep], axis=0), count[keep]


nees_by = {name: per_step_nees(seqs, preds) for name, (seqs, preds) in estimates.items()}
summary = []
for name, values in nees_by.items():
    row = {"estimator": name, "n_trials": len(values), "nees_mean": float(np.mean(np.concatenate(values))),
           "nees_in_95": share_in_bounds(np.concatenate(values), dof=2)}
    sections = by_section(lambda values: share_in_bounds(values, dof=2), values=values)
    row.update({f"nees_in_95_{sec.value}": share for sec, share in sections.items()})
    summary.append(row)
print("NEES per step: mean (2 when consistent) and share inside the single-run 95 % χ²(2) interval (0.95)")
print(format_table(summary))

# %%
fig = Figure(figsize=(10, 4.5))
ax = fig.subplots()
for name, values in nees_by.items():
    t, mean, count = over_time(values)
    ax.plot(t, mean, lw=1.1, label=f"{name} ({len(values)} trials)")
for m, style in ((len(test), "--"), (len(smoothed), ":")):
    lo, hi = chi2_bounds(dof=2 * m)
    ax.axhspan(lo / m, hi / m, color="0.85" if style == "--" else "0.92", zorder=0,
               label=f"95 % band of the mean of {m}")
ax.axhline(2.0, color="k", lw=0.8)
ax.set(yscale="log", xlabel="time from trial start (s)", ylabel="mean NEES over trials",
       title="NEES over time (consistent: inside the band around 2)")
ax.set_ylim(bottom=max(ax.get_ylim()[0], 1e-4))  # the first steps start from an exact initial state
ax.legend(fontsize=7, ncol=2)
fig.tight_layout()
fig.savefig(OUT / "nees_over_time.png", dpi=110)
print(OUT / "nees_over_time.png")

# %% [markdown]
# ## NIS of the EKF's network updates
#
# NaN steps (no update: a dropped frame) are left out; gated updates still count (they are what the
# gate judged).

# %%
fig = Figure(figsize=(10, 4))
ax = fig.subplots()
for name, preds in (("EKF raw", ekf.raw), ("EKF input-mapped", ekf.input_mapped)):
    values = [p.nis for p in preds]
    t, mean, _ = over_time(values)
    pooled = np.concatenate(values)
    pooled = pooled[np.isfinite(pooled)]
    ax.plot(t, mean, lw=1.1, label=f"{name}: in 95 % {share_in_bounds(pooled, dof=2):.2f}, mean {pooled.mean():.2f}")
lo, hi = chi2_bounds(dof=2 * len(test))
ax.axhspan(lo / len(test), hi / len(test), color="0.85", zorder=0, label=f"95 % band of the mean of {len(test)}")
ax.axhline(2.0, color="k", lw=0.8)
ax.set(yscale="log", xlabel="time from trial start (s)", ylabel="mean NIS over trials", title="EKF NIS over time")
ax.legend(fontsize=7)
fig.tight_layout()
fig.savefig(OUT / "nis_over_time.png", dpi=110)
print(OUT / "nis_over_time.png")
