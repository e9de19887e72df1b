"""Out of the training range: how the network and its EKF do on objects unlike any it was trained on.

The bundled models were trained on random objects drawn from
:data:`~fusion.sim.random_objects.DEFAULT_RANGES` (and the paper's objects): up to 240 mm long and
170 g, grip to CoM 28–80 mm, rigid pads' stiffness 15–45 N/mm. :data:`OUT_OF_RANGE` draws heavier,
longer, softer objects held further from their centre of mass, so the prior identified on the
training objects (its gravity gain κ, its friction) is confidently wrong there. Per object: the
network's and the fused α MAE in the dynamic range (DR) and the steady state (SS), their ratio,
and the fused estimate's NEES-in-bound share. The filter must not be worse than its own measurement
(:mod:`fusion.ekf`'s prior-fit fallback; the network's input envelope, :mod:`fusion.learned.envelope`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from fusion.data.sequences import TrialSequence
from fusion.data.timing import IS_SAMPLES, SS_SAMPLES
from fusion.data.trial import Protocol
from fusion.fused import FusionParams, run_fused
from fusion.learned.evaluate import score
from fusion.learned.models import Estimator
from fusion.learned.sensor import predict
from fusion.sim.collect import simulate_many
from fusion.sim.config import ProtocolConfig, SimConfig
from fusion.sim.objects import ObjectSpec
from fusion.sim.protocols import sampled_trials
from fusion.sim.random_objects import RandomObjectRanges, random_objects_report

# Heavier (150–400 g against 20–170 g), longer (200–320 mm against 100–240 mm), gripped further from
# the CoM (up to 0.42 of the length, i.e. up to 134 mm, against 80 mm) and softer (rigid 6–20 N/mm
# against 15–45, deformable 1.5–5 against 2.5–8) than the training objects; sizes across the jaws
# and friction as in training (the gripper and the pads are the same).
OUT_OF_RANGE = RandomObjectRanges(length_mm=(200.0, 320.0), mass_g=(150.0, 400.0), grip_to_com_mm=(40.0, 134.4),
                                  rigid_stiffness_n_per_mm=(6.0, 20.0), deformable_stiffness_n_per_mm=(1.5, 5.0))
PROTOCOLS = (Protocol.ROTATE_TO_STOP, Protocol.ANGLE_GOAL)
# The experimenter raises the gripper's force setting where the 20 N setting cannot grip with the hold's
# margin (90 % of these trials, 1.5 % of the training range's), as a rig user would: else most trials
# (69 % at 20 N) would be of an object that falls out of its starting hold, which nobody pivots.
SIM_CONFIG = SimConfig(protocol=dataclasses.replace(ProtocolConfig(), force_per_object=True))
# An object that turned more than this (deg) by the end of the 0.5 s hold was not held by the hold
# width (one heavier than even the 235 N setting holds). Nothing the fusions see says how far it went
# before the torque's reference was taken (:class:`fusion.torque.TorqueReference`).
HOLD_SLIP_DEG = 5.0
FAST_FALL_DEG_S = 100.0  # a trial whose object turned faster than this (deg/s) at some frame is a fast fall
RATIO_LIMIT = 1.25  # the fused α MAE may exceed the network's by at most this factor on any object


def draw_objects(*, n: int, seed: int, ranges: RandomObjectRanges = OUT_OF_RANGE) -> list[ObjectSpec]:
    """``n`` seeded out-of-range objects, named ``oor{seed}_{i:04d}`` (no exclusions: none is near a training one)."""
    return random_objects_report(n=n, seed=seed, exclude=[], ranges=ranges, prefix="oor").objects


def simulate(objects: Sequence[ObjectSpec], *, trials_per_object: int, seed: int, workers: int = 1,
             progress: bool = True) -> tuple[list[TrialSequence], dict[str, int]]:
    """(the scored trials, counts): ``trials_per_object`` per object, alternating the protocols. Left
    out and counted: invalid trials (dropped, never came to rest) and trials too short for the three
    sections (a heavy object can fall and settle within the 1.5 s of IS + SS)."""
    specs = sampled_trials(list(objects), list(PROTOCOLS), n_trials=trials_per_object * len(objects), seed=seed)
    seqs, counts = [], {"n_simulated": len(specs), "n_invalid": 0, "n_too_short": 0}
    for i, outcome in simulate_many(specs, config=SIM_CONFIG, workers=workers, progress=progress,
                                    desc="simulating out-of-range trials"):
        if not outcome.valid:
            counts["n_invalid"] += 1
        elif outcome.trial.n_samples <= IS_SAMPLES + SS_SAMPLES:
            counts["n_too_short"] += 1
        else:
            seqs.append(TrialSequence.from_trial(outcome.trial, f"{i:05d}_{specs[i].obj.name}"))
    return seqs, counts


# the filters compared (run_fused's options): the EKF as it runs; measuring the network on every
# frame, its input envelope aside; without the disagreement floor (its estimate's α variance is the
# filter's own); without the prior-fit fallback either
VARIANTS = {"ekf": {}, "ekf_no_envelope": {"envelope": False}, "ekf_no_floor": {"floor": False},
            "ekf_no_fallback": {"floor": False, "fallback": None}}


def compare(network: Estimator, params: FusionParams, seqs: Sequence[TrialSequence], *,
            progress=lambda items, desc: items) -> list[dict[str, Any]]:
    """One row per object (then ``all``): network and fused α MAE DR/SS (deg), the fused/network ratios,
    and the fused NEES-in-bound share, for each of :data:`VARIANTS`; the ``all`` row also has the
    share of trials whose object slipped during the hold (:data:`HOLD_SLIP_DEG`) and the NEES share
    on those and on the rest, and the same for the fast falls (:data:`FAST_FALL_DEG_S`)."""
    nets = [predict(network, s) for s in progress(seqs, "network")]
    scored = {"lstm": {r["object"]: r for r in score(nets, seqs, estimator="lstm", split="out-of-range")}}
    fused_by: dict[str, list] = {}
    for name, options in VARIANTS.items():
        fused_by[name] = [run_fused(params, s, p, **options) for s, p in progress(list(zip(seqs, nets)), name)]
        scored[name] = {r["object"]: r for r in score(fused_by[name], seqs, estimator=name, split="out-of-range")}
    rows = []
    for obj, net_row in scored["lstm"].items():
        row: dict[str, Any] = {"object": obj, "n_trials": net_row["n_trials"]}
        for section in ("DR", "SS"):
            net_mae = net_row[f"alpha_mae_deg_{section}"]
            row[f"lstm_alpha_mae_deg_{section}"] = net_mae
            for name in VARIANTS:
                mae = scored[name][obj][f"alpha_mae_deg_{section}"]
                row[f"{name}_alpha_mae_deg_{section}"] = mae
                row[f"{name}_ratio_{section}"] = mae / net_mae
        for name in VARIANTS:
            row[f"{name}_nees_in_bounds"] = scored[name][obj]["nees_in_bounds"]
        rows.append(row)
    overall = next(r for r in rows if r["object"] == "all")
    slipped = np.array([s.alpha_true_deg[IS_SAMPLES - 1] > HOLD_SLIP_DEG for s in seqs])
    fast = np.array([np.nanmax(np.abs(s.omega_true_deg_s)) > FAST_FALL_DEG_S for s in seqs])
    overall["share_slipped_in_hold"], overall["share_fast_fall"] = float(slipped.mean()), float(fast.mean())
    for name in VARIANTS:
        for label, group in (("held", ~slipped), ("slipped", slipped), ("fast", fast), ("slower", ~fast)):
            picked = np.flatnonzero(group)
            overall[f"{name}_nees_in_bounds_{label}"] = _nees_share([fused_by[name][i] for i in picked],
                                                                    [seqs[i] for i in picked])
    return rows


def _nees_share(preds: Sequence, seqs: Sequence[TrialSequence]) -> float:
    """The NEES-in-bound share over these trials (NaN for none)."""
    if not seqs:
        return float("nan")
    return next(r for r in score(preds, seqs, estimator="fused", split="out-of-range") if r["object"] == "all")["nees_in_bounds"]


def summary(rows: Sequence[dict[str, Any]], estimator: str) -> dict[str, Any]:
    """Over the objects (not ``all``): the share whose fused α MAE is at most the network's in both
    DR and SS, the worst ratio, and the overall NEES-in-bound share (the ``all`` row's), also apart
    for the trials whose object slipped during the hold and the rest, and for the fast falls and the rest."""
    objects = [r for r in rows if r["object"] != "all"]
    ratios = np.array([[r[f"{estimator}_ratio_DR"], r[f"{estimator}_ratio_SS"]] for r in objects])
    overall = next(r for r in rows if r["object"] == "all")
    return {"estimator": estimator, "n_objects": len(objects),
            "share_not_worse": float(np.mean((ratios <= 1.0).all(axis=1))),
            "share_within_limit": float(np.mean((ratios <= RATIO_LIMIT).all(axis=1))),
            "worst_ratio": float(ratios.max()), "median_ratio_DR": float(np.median(ratios[:, 0])),
            "median_ratio_SS": float(np.median(ratios[:, 1])),
            "lstm_alpha_mae_deg_DR": overall["lstm_alpha_mae_deg_DR"],
            "lstm_alpha_mae_deg_SS": overall["lstm_alpha_mae_deg_SS"],
            "alpha_mae_deg_DR": overall[f"{estimator}_alpha_mae_deg_DR"],
            "alpha_mae_deg_SS": overall[f"{estimator}_alpha_mae_deg_SS"],
            "nees_in_bounds": overall[f"{estimator}_nees_in_bounds"],
            "share_slipped_in_hold": overall["share_slipped_in_hold"],
            "nees_in_bounds_held": overall[f"{estimator}_nees_in_bounds_held"],
            "nees_in_bounds_slipped": overall[f"{estimator}_nees_in_bounds_slipped"],
            "share_fast_fall": overall["share_fast_fall"],
            "nees_in_bounds_fast": overall[f"{estimator}_nees_in_bounds_fast"],
            "nees_in_bounds_slower": overall[f"{estimator}_nees_in_bounds_slower"]}
