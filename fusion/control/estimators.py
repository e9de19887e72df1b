"""What the controller believes each frame: the state estimators it can run with.

Every estimator gives the same thing, an :class:`~fusion.estimate.Estimate` of the prior's state
[α, ω(, κ, β)] (rad, rad/s, the prior's gains) with its covariance, so any policy works with any
estimator:

* ``oracle``: the ground truth (the simulator's, or a camera's on the rig): the paper's upper bound;
* ``lstm`` / ``mlp``: the raw network, streaming, with its own predicted variance;
* ``fused``: the network and the dynamics prior in the EKF (``fusion.fused.FusedEstimator``).

Where an estimator has no estimate of the gains κ, β, they are the prior's means with its spread.
"""

from __future__ import annotations

import abc
import dataclasses
import enum
import math

import numpy as np

from fusion.data.channels import N_CHANNELS
from fusion.dynamics import PriorParams
from fusion.estimate import Estimate
from fusion.fused import FusedEstimator, FusionParams
from fusion.learned.models import Estimator
from fusion.learned.sensor import StreamingSensor

ORACLE_STD = (math.radians(0.05), math.radians(0.5))  # rad, rad/s: the truth, as a near-certain estimate


class EstimatorKind(enum.Enum):
    ORACLE = "oracle"
    LSTM = "lstm"
    MLP = "mlp"
    FUSED = "fused"


class StateEstimator(abc.ABC):
    """One estimate per 60 Hz frame. ``oracle`` is the true (α deg, ω deg/s), which only the oracle
    estimator reads (the loop passes it where it is known, to score and for the oracle).
    ``gated``: the last frame's measurement was rejected as inconsistent (a filter's NIS gate)."""

    gated: bool = False

    @abc.abstractmethod
    def step(self, frame: np.ndarray, *, gripper_cmd: float, oracle: tuple[float, float] | None) -> Estimate:
        ...


def _with_gains(estimate: Estimate, prior: PriorParams | None) -> Estimate:
    """Append the prior's gains (mean ± spread, uncorrelated) to an [α, ω] estimate."""
    if prior is None:
        return estimate
    cov = np.zeros((4, 4))
    cov[:2, :2] = estimate.cov
    cov[2, 2], cov[3, 3] = prior.kappa_std**2, prior.beta_std**2
    return dataclasses.replace(estimate, mean=np.r_[estimate.mean, prior.kappa, prior.beta], cov=cov)


class OracleEstimator(StateEstimator):
    def __init__(self, prior: PriorParams | None) -> None:
        self.prior = prior

    def step(self, frame: np.ndarray, *, gripper_cmd: float, oracle: tuple[float, float] | None) -> Estimate:
        if oracle is None:
            raise ValueError("the oracle estimator needs the true angle each frame (the simulator, or a camera)")
        return _with_gains(Estimate(mean=np.radians(oracle), cov=np.diag(np.square(ORACLE_STD))), self.prior)


class NetworkStateEstimator(StateEstimator):
    """The raw network (any kind), its predicted variances as the covariance — mapped by the
    model's recalibration (σ factors per output) when it carries one."""

    def __init__(self, network: Estimator, prior: PriorParams | None, sigma_map=None) -> None:
        self.network = StreamingSensor(network)
        self.prior = prior
        self._sigma_map = sigma_map  # the model's recalibration map of the network, or None

    def step(self, frame: np.ndarray, *, gripper_cmd: float, oracle: tuple[float, float] | None) -> Estimate:
        return _with_gains(self.network.step(frame).mapped(self._sigma_map), self.prior)


class FusedStateEstimator(StateEstimator):
    """Network + prior in the EKF; a corrupt frame is a predict-only step (FusedEstimator)."""

    def __init__(self, network: Estimator, params: FusionParams, *, phi0_rad: float) -> None:
        self.fused = FusedEstimator(network, params, phi0_rad=phi0_rad)
        self.gated = False  # the last update was rejected by the NIS gate (the rig's watchdog counts these)

    def step(self, frame: np.ndarray, *, gripper_cmd: float, oracle: tuple[float, float] | None) -> Estimate:
        fused = self.fused.step(frame, gripper_cmd=gripper_cmd)
        self.gated = fused.gated
        return fused


def make_estimator(kind: EstimatorKind, *, network: Estimator | None, params: FusionParams | None,
                   phi0_rad: float) -> StateEstimator:
    """The estimator of ``kind`` for one trial, warmed up. ``params`` (the network's fusion
    parameters) gives the prior's gains to every kind, and is required by ``fused``.

    Warm-up: one blank frame through a twin of the estimator, discarded. What is built or
    allocated on a first call (torch's kernels, the filter's casadi and linear-algebra work
    memory) is then built here, in the loop's setup, and not in the first tick of the first
    trial; the twin leaves the returned estimator's state (the network's memory, the filter's)
    untouched."""
    _build(kind, network=network, params=params, phi0_rad=phi0_rad).step(
        np.zeros(N_CHANNELS), gripper_cmd=0.0, oracle=(0.0, 0.0))
    return _build(kind, network=network, params=params, phi0_rad=phi0_rad)


def _build(kind: EstimatorKind, *, network: Estimator | None, params: FusionParams | None,
           phi0_rad: float) -> StateEstimator:
    prior = params.prior if params is not None else None
    if kind is EstimatorKind.ORACLE:
        return OracleEstimator(prior)
    if network is None:
        raise ValueError(f"the {kind.value} estimator needs a network (--model)")
    if kind is EstimatorKind.FUSED:
        if params is None:
            raise ValueError("the fused estimator needs the model's fusion parameters; run `pivot model fit-fusion`")
        return FusedStateEstimator(network, params, phi0_rad=phi0_rad)
    sigma_map = params.network_map if params is not None and kind is EstimatorKind.LSTM else None
    return NetworkStateEstimator(network, prior, sigma_map)
