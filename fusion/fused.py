"""The network fused with the dynamics prior: fitting the fusion's constants for a network, and
running network + EKF, streaming (one frame at a time, for the controller) or over a logged trial.

The constants live in the network's checkpoint (header key ``fusion``): the prior identified on
the network's training trials, and the filter's R inflation measured from the network's own
residuals there — so a network and its fusion travel together. A recalibration of the network's
σ̂ (header key ``recalibration``, ``pivot calibrate``) rides along in :class:`FusionParams` and
maps σ̂ before the filter builds R from it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np

from calibration.recalibrate import Recalibration, RecalibrationMap
from fusion.data.channels import N_CHANNELS
from fusion.data.sequences import TrialSequence
from fusion.dynamics import PivotModel, PivotRecord, PriorParams, grip_force, identify, pad_friction_estimate
from fusion.ekf import PivotEkf, PriorFallback
from fusion.estimate import Estimate
from fusion.grip_monitor import still_hold_torque_spread
from fusion.learned.checkpoint import CheckpointInfo
from fusion.learned.envelope import InputEnvelope
from fusion.learned.evaluate import score, section_errors
from fusion.learned.models import Estimator
from fusion.learned.sensor import StreamingSensor, predict
from fusion.noise import fit_ratio_noise, measure_bias, measure_fast_inflation, measure_inflation
from fusion.state_space import Correlation, EkfConfig
from fusion.torque import TorqueNoise, measured_ratios, pad_torque


@dataclasses.dataclass(frozen=True)
class FusionParams:
    """The prior and filter settings (``to_json_dict``: the header's ``fusion``), and the model's
    recalibration when it has one (stored under its own header key; see :meth:`from_checkpoint`)."""

    prior: PriorParams
    ekf: EkfConfig
    augmented: bool = True
    recalibration: Recalibration | None = None
    input_envelope: InputEnvelope | None = None  # the network's training inputs; None: every frame is measured

    @classmethod
    def from_checkpoint(cls, info: CheckpointInfo) -> FusionParams:
        """The fusion parameters of a loaded checkpoint, with its recalibration if it carries one."""
        if info.fusion is None:
            raise ValueError("the model has no fusion parameters yet; run `pivot model fit-fusion MODEL --data DIR` "
                             "on its training data")
        recal = None if info.recalibration is None else Recalibration.from_json_dict(info.recalibration)
        return dataclasses.replace(cls.from_json_dict(info.fusion), recalibration=recal)

    @property
    def network_map(self) -> RecalibrationMap | None:
        """The map applied to the network's σ̂ before the filter uses it (None: σ̂ as predicted)."""
        return None if self.recalibration is None else self.recalibration.network

    def withheld(self, net: Estimate, frames: np.ndarray) -> Estimate:
        """The network's estimate (a frame's or a trial's) as both fusions measure it: not where its
        frame is beyond the network's training inputs (:class:`~fusion.learned.envelope.InputEnvelope`)."""
        return net if self.input_envelope is None else self.input_envelope.withheld(net, frames)

    def to_json_dict(self) -> dict[str, Any]:
        ekf = {**dataclasses.asdict(self.ekf), "correlation": self.ekf.correlation.value}
        ekf.update({k: list(ekf[k]) for k in _PAIRS if ekf[k] is not None})
        ekf["torque"] = None if self.ekf.torque is None else self.ekf.torque.to_json_dict()
        out = {"prior": self.prior.to_json_dict(), "ekf": ekf, "augmented": self.augmented}
        if self.input_envelope is not None:
            out["input_envelope"] = self.input_envelope.to_json_dict()
        return out

    @classmethod
    def from_json_dict(cls, d: dict[str, Any]) -> FusionParams:
        ekf = {**d["ekf"], "correlation": Correlation(d["ekf"]["correlation"])}
        ekf.update({k: tuple(ekf[k]) for k in _PAIRS if ekf.get(k) is not None})
        ekf["torque"] = None if ekf.get("torque") is None else TorqueNoise.from_json_dict(ekf["torque"])
        envelope = None if d.get("input_envelope") is None else InputEnvelope.from_json_dict(d["input_envelope"])
        return cls(prior=PriorParams.from_json_dict(d["prior"]), ekf=EkfConfig(**ekf), augmented=d["augmented"],
                   input_envelope=envelope)


_PAIRS = ("r_inflation", "r_inflation_fast", "bias_rho", "bias_share")


NOISE_SCALES = (1.0, 2.0, 4.0, 8.0, 16.0)
# the torque ratio's growth with speed (per rad/s), chosen as the process-noise scale is: the
# residuals' spread by speed is not σ₀² + σ₁²ω² (flat up to ~0.6 rad/s, then several times larger,
# and correlated along a slide: the inertial term), so the least-squares σ₁ is only a candidate
TORQUE_SPEED_SIGMAS = (0.1, 0.2, 0.4, 0.8)
NOISE_SCALE_TRIALS = 150
MIN_NEES_IN_BOUNDS = 0.9


@dataclasses.dataclass(frozen=True)
class FusionFit:
    """What :func:`fit` found: the fusion's parameters, and every process-noise candidate it scored
    on the fit trials, one row each — ``noise_scale``, ``torque_sigma_per_rad_s`` (None without the
    torque), the EKF's α MAE in DR and SS (deg) and its NEES share in bound, their paired gap to
    the lowest (``gap_deg``, ``gap_se_deg``: :func:`paired_gaps`) and ``chosen``: how close the
    choice was, which the parameters alone do not say."""

    params: FusionParams
    candidates: tuple[dict[str, Any], ...]


def fit(network: Estimator, seqs: Sequence[TrialSequence], *, correlation: Correlation = Correlation.INFLATION,
        torque: bool = False, progress: Callable[[Sequence, str], Iterable] = lambda items, desc: items) -> FusionFit:
    """Identify the prior and measure the network's error correlation on (training) trials (the
    inflation over whole trials and over their fast runs, :func:`fusion.noise.measure_fast_inflation`);
    both treatments' numbers are stored, ``correlation`` picks the EKF's; and the band the pads'
    torque keeps in a still starting hold (:func:`fusion.grip_monitor.still_hold_torque_spread`).
    With ``torque``, the noise of the gravity-torque measurement too (:func:`fit_torque_noise`), and
    the trials' frames as the network's input envelope (:class:`~fusion.learned.envelope.InputEnvelope`):
    beyond it the ratio is what places the object, and without the torque the prior alone would (out of range
    it is the more wrong: a torque-free fusion with an envelope did worse there than one without,
    when it was measured). Then the process-noise
    scale (and with ``torque`` the ratio's σ₁, the fitted one or one of ``TORQUE_SPEED_SIGMAS``):
    of ``NOISE_SCALES``, the one whose EKF has the lowest α MAE over DR and SS on (up to
    ``NOISE_SCALE_TRIALS`` of) the trials, among those whose NEES stays inside its 95 % bound on
    at least ``MIN_NEES_IN_BOUNDS`` of the steps (the smallest scale if none does; ties, within
    the trials' standard error, to the widest: :func:`choose_candidate`) — the NEES of the
    filter's own covariance: the process noise is the model's, and the disagreement floor is for what
    the model does not explain, not a margin for a prior that is too sure of itself. The choice is
    then scored without the fast inflation too, and that wins if it ties or does better (on the
    bundled model's trials the torque-free fusion did better without it, the torque's with it).
    ``progress`` wraps the candidates as they are scored (a progress bar's signature: items,
    description)."""
    prior = identify([PivotRecord.from_sequence(s) for s in seqs])
    preds = [predict(network, s) for s in seqs]
    inflation, fast, rho, share = [], [], [], []
    for mean, std, label in (("alpha_deg", "alpha_std_deg", "alpha_deg"), ("omega_deg_s", "omega_std_deg_s", "omega_deg_s")):
        errors = [getattr(p, mean) - getattr(s, label) for p, s in zip(preds, seqs)]
        sigmas = [getattr(p, std) for p in preds]
        inflation.append(max(1.0, measure_inflation(errors, sigmas)))
        fast.append(measure_fast_inflation(errors, sigmas, [s.omega_deg_s for s in seqs]))
        r, sh = measure_bias(errors, sigmas)
        rho.append(r)
        share.append(sh)
    fast_pair = None if None in fast else tuple(max(1.0, f) for f in fast)
    still = still_hold_torque_spread((s.gripper_cmd, s.frames, s.alpha_deg) for s in seqs if s.gripper_cmd is not None)
    ekf = EkfConfig(correlation=correlation, r_inflation=tuple(inflation), r_inflation_fast=fast_pair,
                    bias_rho=tuple(rho), bias_share=tuple(share), still_torque_nmm=still)
    if torque:
        ekf = dataclasses.replace(ekf, torque=fit_torque_noise(seqs, ekf.hold_samples))
    envelope = None
    if torque:  # without it, the prior would be left alone where the network is not measured
        envelope = InputEnvelope.of([s.frames for s in seqs], network.input_std.detach().cpu().numpy())
    params = FusionParams(prior=prior, ekf=ekf, input_envelope=envelope)
    return _choose_noise_scale(params, seqs[:NOISE_SCALE_TRIALS], preds[:NOISE_SCALE_TRIALS], progress)


def fit_torque_noise(seqs: Sequence[TrialSequence], reference_samples: int) -> TorqueNoise:
    """The torque ratio's noise against the trials' labels (:func:`fusion.noise.fit_ratio_noise`)."""
    seqs = [s for s in seqs if s.phi0_rad is not None]
    ratios = [measured_ratios(s.frames.astype(np.float64), s.phi0_rad, reference_samples) for s in seqs]
    return fit_ratio_noise(ratios, [np.radians(s.alpha_deg) for s in seqs], [np.radians(s.omega_deg_s) for s in seqs],
                     [s.phi0_rad for s in seqs])


def _choose_noise_scale(params: FusionParams, seqs: Sequence[TrialSequence], preds: Sequence[Estimate],
                        progress: Callable[[Sequence, str], Iterable]) -> FusionFit:
    torque = params.ekf.torque
    torques = [None] if torque is None else [dataclasses.replace(torque, sigma_per_rad_s=s)
                                             for s in (torque.sigma_per_rad_s, *TORQUE_SPEED_SIGMAS)]
    candidates = [dataclasses.replace(params, prior=dataclasses.replace(params.prior, noise_scale=scale),
                                      ekf=dataclasses.replace(params.ekf, torque=t))
                  for t in torques for scale in NOISE_SCALES]
    rows, per_trial = [], []

    def add(candidate: FusionParams) -> None:
        fused = [run_fused(candidate, s, p, floor=False) for s, p in zip(seqs, preds)]
        row = score(fused, seqs, estimator="ekf", split="fit")[0]
        errors = [section_errors(f, s) for f, s in zip(fused, seqs)]
        per_trial.append(np.array([e["alpha_mae_deg_DR"] + e["alpha_mae_deg_SS"] for e in errors]))
        rows.append({"noise_scale": candidate.prior.noise_scale,
                     "torque_sigma_per_rad_s": None if candidate.ekf.torque is None
                     else candidate.ekf.torque.sigma_per_rad_s,
                     "fast_inflation": candidate.ekf.r_inflation_fast is not None,
                     **{k: row[k] for k in ("alpha_mae_deg_DR", "alpha_mae_deg_SS", "nees_in_bounds")}})

    for candidate in progress(candidates, "noise candidates"):
        add(candidate)
    if params.ekf.r_inflation_fast is not None:  # the choice, scored with one inflation at every speed too
        chosen = candidates[choose_candidate(rows, per_trial)]
        candidates.append(dataclasses.replace(chosen, ekf=dataclasses.replace(chosen.ekf, r_inflation_fast=None)))
        add(candidates[-1])
    best = choose_candidate(rows, per_trial)
    gaps = paired_gaps(rows, per_trial)
    return FusionFit(candidates[best], tuple({**row, "gap_deg": g, "gap_se_deg": se, "chosen": i == best}
                                             for i, (row, (g, se)) in enumerate(zip(rows, gaps))))


# a wider candidate (torque σ₁, then process-noise scale, then no fast inflation) wins unless the
# lowest α DR + SS beats it by more than this many standard errors of their paired per-trial
# difference: closer is not a difference
TIE_STANDARD_ERRORS = 2.0


def _passing(rows: Sequence[dict[str, Any]]) -> list[int]:
    return [i for i, r in enumerate(rows) if r["nees_in_bounds"] >= MIN_NEES_IN_BOUNDS] or [0]


def paired_gaps(rows: Sequence[dict[str, Any]], per_trial: Sequence[np.ndarray]) -> list[tuple[float, float]]:
    """Each candidate's α DR + SS (deg) above the lowest of those whose NEES passes, per trial
    (``per_trial``: each candidate's, over the same trials; NaN where a trial lacks a section):
    the mean gap and its standard error (NaN with fewer than two trials to pair)."""
    best = min(_passing(rows), key=lambda i: rows[i]["alpha_mae_deg_DR"] + rows[i]["alpha_mae_deg_SS"])
    gaps = []
    for errors in per_trial:
        d = np.asarray(errors) - np.asarray(per_trial[best])
        d = d[np.isfinite(d)]
        gaps.append((float(np.mean(d)) if len(d) else math.nan,
                     float(np.std(d, ddof=1) / math.sqrt(len(d))) if len(d) > 1 else math.nan))
    return gaps


def choose_candidate(rows: Sequence[dict[str, Any]], per_trial: Sequence[np.ndarray]) -> int:
    """Index of the process-noise candidate to use, of :class:`FusionFit`-style rows and their
    per-trial α DR + SS (:func:`paired_gaps`): among those whose NEES share passes
    ``MIN_NEES_IN_BOUNDS`` (the first row if none does) and whose gap to the lowest α DR + SS is
    within ``TIE_STANDARD_ERRORS`` standard errors (which the fit trials cannot tell from chance),
    the widest: the largest torque σ₁, then the largest scale, then one without the fast
    inflation (row key ``fast_inflation`` False: the network's R inflated as much at every speed).
    The fit trials are the network's own and in range, where a confident prior and ratio cost
    little; out of range the one too sure of itself is what fails (``pivot bench out-of-range``:
    the README has the figures), and the ratio's error is correlated along a slide, which a
    per-frame score does not see (a σ₁ of 0.4 chosen by 0.01° once cost the closed loop 0.5° TE)."""
    gaps = paired_gaps(rows, per_trial)
    near = [i for i in _passing(rows) if gaps[i][0] == 0.0 or gaps[i][0] <= TIE_STANDARD_ERRORS * gaps[i][1]]
    return max(near, key=lambda i: (rows[i]["torque_sigma_per_rad_s"] or 0.0, rows[i]["noise_scale"],
                                    not rows[i].get("fast_inflation", False)))


def _filter(params: FusionParams, phi0_rad: float, fallback: PriorFallback | None = PriorFallback(),
            floor: bool = True) -> PivotEkf:
    return PivotEkf(PivotModel(params.prior, augmented=params.augmented), params.ekf, phi0_rad=phi0_rad,
                    fallback=fallback, floor=floor)


def run_fused(params: FusionParams, seq: TrialSequence, net: Estimate, *,
              fallback: PriorFallback | None = PriorFallback(), floor: bool = True, envelope: bool = True) -> Estimate:
    """The EKF over a logged trial, given the network's raw estimate of it (its batch pass equals
    its streaming one, so this is what the online loop would have estimated); σ̂ is mapped by
    ``params.network_map`` first and frames beyond the network's input envelope are not measured,
    as :class:`FusedEstimator` does. ``fallback``: the filter's prior-fit fallback (None: off, for
    comparisons); ``envelope`` False: every frame measured (for comparisons). Returns the prior's
    state per frame, with the NIS."""
    if seq.phi0_rad is None or seq.gripper_cmd is None:
        raise ValueError(f"trial {seq.name} lacks φ0 or the gripper command; the EKF needs both")
    ekf = _filter(params, seq.phi0_rad, fallback, floor)
    frames = seq.frames.astype(np.float64)
    net = net.mapped(params.network_map)
    if envelope:
        net = params.withheld(net, frames)
    inputs = zip(grip_force(frames), seq.gripper_cmd, pad_torque(frames), pad_friction_estimate(frames))
    return Estimate.stack([ekf.step(net.at(t), normal_n=n, gripper_cmd=c, torque_nmm=tq, friction=f)
                           for t, (n, c, tq, f) in enumerate(inputs)])


class FusedEstimator:
    """The online loop's estimator: ``step(frame, gripper_cmd=...)`` at the sensor rate.

    A frame with non-finite values (a dropped or corrupt frame) does not reach the network, whose
    hidden state is kept; the filter makes a predict-only step and the returned network estimate
    is None. With ``params.network_map`` the network's variances are mapped before the filter uses
    them, and the returned estimate's ``network`` carries the mapped ones — also on a frame beyond
    the network's input envelope, which the filter does not measure (:meth:`FusionParams.withheld`).
    """

    def __init__(self, network: Estimator, params: FusionParams, *, phi0_rad: float) -> None:
        self.network = StreamingSensor(network)
        self.ekf = _filter(params, phi0_rad)
        self._last_force = 0.0
        self._params = params

    def step(self, frame: np.ndarray, *, gripper_cmd: float) -> Estimate:
        """The fused estimate of this frame; its ``network`` is the (mapped) network estimate it used."""
        frame = np.asarray(frame, dtype=np.float64)
        if frame.shape == (N_CHANNELS,) and not np.isfinite(frame).all():
            return self.ekf.step(None, normal_n=self._last_force, gripper_cmd=gripper_cmd)
        net = self.network.step(frame).mapped(self._params.network_map)  # refuses a wrong channel count
        self._last_force = float(grip_force(frame))
        measured = self._params.withheld(net, frame)
        fused = self.ekf.step(measured, normal_n=self._last_force, gripper_cmd=gripper_cmd,
                              torque_nmm=float(pad_torque(frame)), friction=pad_friction_estimate(frame))
        return fused if measured is net else dataclasses.replace(fused, network=net)  # what the network said
