"""Offline smoothing of logged trials: the network's per-step estimates and the dynamics prior as
one factor graph (``fusion.factors``), solved either whole (Levenberg–Marquardt, the reference) or
by gtsam's ``BatchFixedLagSmoother`` with a configurable lag (what a fixed delay allows online).

With ``params.ekf.torque`` the pads' torque ratio (:mod:`fusion.torque`) joins the graph as the
EKF takes it: one factor per frame with a ratio, on the state and the ratio's offset b, a 1-vector
per step (key :func:`offset_key`) chained by its Gauss-Markov step from its stationary prior at the
first ratio. States are keyed by the plain step index k; gtsam's symbol keys lie above 2⁵⁶, so the
offsets' never collide with them. Where the EKF gates a ratio on its NIS, the robust smoother
gives it Tukey's loss (no weight for gross outliers; ``fusion.factors.torque_factor``).

We use the batch fixed-lag smoother: it re-solves the window each step, which is exact and
stable; the incremental one (iSAM2) is faster per update but users report crashes and
marginalisation failures with it (gtsam#1795, #1935, #2478). Each step's output is its estimate
once ``lag_s`` of later data has been seen, with its marginal covariance. That covariance is
reported as it is; a model recalibrated by ``pivot calibrate`` also carries a map of it
(``Recalibration.smoother``), from which :func:`calibrated_intervals` reads calibrated intervals.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import gtsam
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from calibration.metrics import SIGMA_LEVELS
from calibration.recalibrate import EstimateSource, Recalibration, RecalibrationMap
from fusion.data.sequences import TrialSequence
from fusion.data.timing import DT_S
from fusion.data.trial import Trial
from fusion.data.trialfile import atomic_write_bytes
from fusion.dynamics import PivotModel, grip_force
from fusion.ekf import GripMonitor
from fusion.estimate import Estimate
from fusion.factors import (
    dynamics_factor,
    measurement_factor,
    offset_factor,
    prior_factor,
    torque_factor,
    zero_velocity_factor,
)
from fusion.fused import FusionParams
from fusion.learned.models import Estimator
from fusion.learned.sensor import predict
from fusion.torque import TorqueNoise, measured_ratios


@dataclasses.dataclass(frozen=True)
class SmootherConfig:
    lag_s: float = math.inf  # longer than any trial: the full smoothing solution
    robust: bool = True

    def to_json_dict(self) -> dict[str, Any]:
        """``lag_s`` null for the whole trial (JSON has no infinity)."""
        return {"lag_s": None if math.isinf(self.lag_s) else self.lag_s, "robust": self.robust}


def offset_key(k: int) -> int:
    """The gtsam key of the torque ratio's offset at step k (the state's is k itself)."""
    return gtsam.symbol("b", k)


class TrialGraph:
    """The factors of one trial, step by step (built once, used by both solvers): ``steps[k]`` the
    factors that step k adds, ``variables[k]`` the (key, initial guess) of the variables it adds."""

    def __init__(self, params: FusionParams, net: Estimate, seq: TrialSequence, *, robust: bool) -> None:
        if seq.phi0_rad is None or seq.gripper_cmd is None:
            raise ValueError(f"trial {seq.name} lacks φ0 or the gripper command; the smoother needs both")
        self.model = model = PivotModel(params.prior, augmented=params.augmented)
        inflation = np.asarray(params.ekf.r_inflation)
        frames = seq.frames.astype(np.float64)
        force = grip_force(frames)
        hold = GripMonitor(params.ekf.hold_samples)
        q = gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(np.diag(model.process_noise())))
        zero_sigma = math.radians(params.ekf.zero_velocity_sigma_deg_s)
        self.steps: list[list] = []
        self.variables: list[list[tuple[int, np.ndarray]]] = []
        for k in range(len(force)):
            factors = []
            if k == 0:
                factors.append(prior_factor(0, model.initial_state(), model.initial_covariance()))
            else:
                factors.append(dynamics_factor(model, k - 1, k, [force[k - 1], seq.phi0_rad], q))
            z = net.mean[k, :2]
            sigmas = np.sqrt(net.cov[k].diagonal()[:2] * inflation)
            if np.isfinite(z).all() and np.isfinite(sigmas).all():
                factors.append(measurement_factor(k, z, sigmas, n=model.n, robust=robust))
            if hold.update(gripper_cmd=seq.gripper_cmd[k], normal_n=force[k]):
                factors.append(zero_velocity_factor(k, zero_sigma, n=model.n))
            guess = model.initial_state()
            if np.isfinite(z).all():
                guess[:2] = z[0], max(z[1], 0.0)
            self.steps.append(factors)
            self.variables.append([(k, guess)])
        if params.ekf.torque is not None:
            self._add_torque(params.ekf.torque, measured_ratios(frames, seq.phi0_rad, params.ekf.hold_samples),
                             seq.phi0_rad, robust=robust)

    def _add_torque(self, noise: TorqueNoise, ratios: np.ndarray, phi0_rad: float, *, robust: bool) -> None:
        """The ratio's offset from the first frame with a ratio on, and a factor per finite ratio."""
        if noise.offset_variance <= 0.0:
            raise ValueError(f"the smoother needs a torque ratio offset with a variance; got {noise}")
        finite = np.flatnonzero(np.isfinite(ratios))
        if not finite.size:
            return
        first = int(finite[0])
        for k in range(first, len(ratios)):
            b = offset_key(k)
            self.variables[k].append((b, np.zeros(1)))
            if k == first:
                self.steps[k].append(prior_factor(b, np.zeros(1), np.array([[noise.offset_variance]])))
            else:
                step_sigma = math.sqrt(noise.offset_step_variance)
                self.steps[k].append(offset_factor(offset_key(k - 1), b, noise.rho, step_sigma))
            if math.isfinite(ratios[k]):
                # R grows with the speed; a fixed noise model cannot follow the state's ω as the
                # EKF's update does, so it takes the network's (the state's guess: ω̂ clipped at 0)
                omega = float(self.variables[k][0][1][1])
                self.steps[k].append(torque_factor(k, b, float(ratios[k]), phi0_rad,
                                                   math.sqrt(noise.white_variance(omega)), n=self.model.n,
                                                   robust=robust))

    def additions(self, k: int) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """Step k's new factors, and its new variables at their initial guesses."""
        factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for f in self.steps[k]:
            factors.add(f)
        for key, guess in self.variables[k]:
            values.insert(key, guess)
        return factors, values


def _lm_params() -> gtsam.LevenbergMarquardtParams:
    """Converge tightly: both solvers must reach the same optimum, not merely nearby ones."""
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    params.setMaxIterations(100)
    return params


def solve_batch(graph: TrialGraph) -> tuple[np.ndarray, np.ndarray]:
    """Every step at once: the states' (means (T, n), marginal covariances (T, n, n))."""
    g, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for k in range(len(graph.steps)):
        factors, new = graph.additions(k)
        g.push_back(factors)
        values.insert(new)
    result = gtsam.LevenbergMarquardtOptimizer(g, values, _lm_params()).optimize()
    marginals = gtsam.Marginals(g, result)
    keys = range(len(graph.steps))
    return np.array([result.atVector(k) for k in keys]), np.array([marginals.marginalCovariance(k) for k in keys])


def solve_fixed_lag(graph: TrialGraph, lag_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Step by step through gtsam's BatchFixedLagSmoother; each state as estimated ``lag_s`` later."""
    smoother = gtsam.BatchFixedLagSmoother(lag_s, _lm_params())
    n_steps = len(graph.steps)
    # A state is marginalised once it is lag_s older than the newest; take it one step before that.
    lag_steps = n_steps if math.isinf(lag_s) else max(int(round(lag_s / DT_S)) - 1, 0)
    means, covs = [None] * n_steps, [None] * n_steps
    for k in range(n_steps):
        factors, values = graph.additions(k)
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        for key in values.keys():
            stamps.insert((key, k * DT_S))
        smoother.update(factors, values, stamps)
        done = k - lag_steps
        if done >= 0 or k == n_steps - 1:
            estimate = smoother.calculateEstimate()
            marginals = gtsam.Marginals(smoother.getFactors(), estimate)
            for j in ([done] if k < n_steps - 1 else range(max(done, 0), n_steps)):
                means[j] = estimate.atVector(j)
                covs[j] = marginals.marginalCovariance(j)
    return np.array(means), np.array(covs)


def smooth(params: FusionParams, seq: TrialSequence, net: Estimate,
           config: SmootherConfig = SmootherConfig()) -> Estimate:
    """Smoothed (α, ω) with covariance for a logged trial, given the network's predictions of it."""
    graph = TrialGraph(params, net, seq, robust=config.robust)
    means, covs = solve_batch(graph) if math.isinf(config.lag_s) else solve_fixed_lag(graph, config.lag_s)
    return Estimate(mean=means, cov=covs, joint=True)


def run_smoothed(params: FusionParams, seq: TrialSequence, net: Estimate,
                 config: SmootherConfig = SmootherConfig()) -> Estimate:
    """The smoother over a logged trial, given the network's raw predictions of it; σ̂ is mapped
    by ``params.network_map`` first, as :func:`fusion.fused.run_fused` does for the EKF."""
    return smooth(params, seq, net.mapped(params.network_map), config)


def smooth_network(seq: TrialSequence, *, model: Estimator, params: FusionParams,
                   config: SmootherConfig = SmootherConfig()) -> Estimate:
    """The whole offline pipeline for one trial: the network over it, its σ̂ recalibrated by the
    model's map, smoothed with the prior. Module-level so that worker processes and Ray tasks
    can run it (``pivot smooth --workers/--ray``)."""
    return run_smoothed(params, seq, predict(model, seq), config)


def output_map_for(recalibration: Recalibration | None,
                   config: SmootherConfig) -> tuple[RecalibrationMap | None, str | None]:
    """(the model's map of the smoother's output, None) when it was fitted on a smoother with
    ``config``'s settings (``record["fusions"]["smoother"]``, as ``pivot calibrate`` writes it);
    else (None, why not) — why is None when the model has no smoother map at all. A map fitted on
    the batch solve does not describe a fixed-lag smoother's (wider) marginals, nor the reverse."""
    if recalibration is None or recalibration.smoother is None:
        return None, None
    fitted = recalibration.record.get("fusions", {}).get(EstimateSource.SMOOTHER.value)
    if fitted != config.to_json_dict():
        return None, f"the model's smoother map was fitted with {fitted}, this run is {config.to_json_dict()}"
    return recalibration.smoother, None


# (output, unit) of the calibrated interval columns, in the maps' column order (α, ω)
_INTERVAL_OUTPUTS = (("alpha", "deg"), ("omega", "deg_s"))


def calibrated_intervals(pred: Estimate, output_map: RecalibrationMap) -> dict[str, np.ndarray]:
    """The smoother output's calibrated central intervals of the probability of a Gaussian's ±1σ
    and ±2σ (68.27 %, 95.45 %) under ``output_map`` (``Recalibration.smoother``), per step:
    ``alpha_cal1_lo_deg``, ``alpha_cal1_hi_deg``, ``alpha_cal2_lo_deg``, …, ``omega_cal2_hi_deg_s``.
    For an isotonic map they need not be centred on the mean, nor the ±2σ one twice as wide."""
    mean = np.stack([pred.alpha_deg, pred.omega_deg_s], axis=1)
    std = np.stack([pred.alpha_std_deg, pred.omega_std_deg_s], axis=1)
    columns = {}
    for n, level in enumerate(SIGMA_LEVELS, start=1):
        lo, hi = output_map.interval(mean=mean, std=std, level=level)
        for k, (name, unit) in enumerate(_INTERVAL_OUTPUTS):
            columns[f"{name}_cal{n}_lo_{unit}"], columns[f"{name}_cal{n}_hi_{unit}"] = lo[:, k], hi[:, k]
    return columns


def write_smoothed(path: Path, trial: Trial, pred: Estimate, *, meta: dict,
                   output_map: RecalibrationMap | None = None) -> Path:
    """The smoothed estimate as Parquet: t_s, alpha_deg, omega_deg_s, alpha_var_deg2,
    omega_var_deg2_s2, alpha_omega_cov_deg2_s (deg units; the smoother's own marginal covariance),
    and with ``output_map`` (the model's smoother map) the calibrated intervals of
    :func:`calibrated_intervals`; metadata under ``pivot_fusion``."""
    columns = {
        "t_s": trial.t_s, "alpha_deg": pred.alpha_deg, "omega_deg_s": pred.omega_deg_s,
        "alpha_var_deg2": pred.alpha_std_deg**2, "omega_var_deg2_s2": pred.omega_std_deg_s**2,
        "alpha_omega_cov_deg2_s": pred.alpha_omega_cov,
    }
    if output_map is not None:
        columns.update(calibrated_intervals(pred, output_map))
    table = pa.table(columns).replace_schema_metadata(
        {b"pivot_fusion": json.dumps({"kind": "smoothed", **meta}).encode()})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    path = Path(path)
    atomic_write_bytes(path, sink.getvalue().to_pybytes())
    return path
