"""The per-frame control loop: tactile frame → estimate → policy decision → gripper position.

The same loop runs in the simulator's closed loop and on the rig. It sees only what the rig
sees — the tactile frame, the gripper command it sent, the measured grip force (from the frame)
and φ0 from the arm — plus, in the simulator, the truth for the oracle estimator only.
"""

from __future__ import annotations

import abc
import dataclasses
import enum
import time
from collections.abc import Callable

import numpy as np

from calibration import IsotonicRecalibration
from fusion.control.close_pipeline import ClosePipeline
from fusion.control.estimators import StateEstimator
from fusion.control.paper_policy import GripAction, PaperController, PaperControllerParams
from fusion.control.rest_forecast import RestForecast, RestPredictor
from fusion.control.risk_aware import RiskAwareController, RiskAwareParams
from fusion.data.gripper_counts import MAX_COUNT
from fusion.dynamics import PriorParams, grip_force
from fusion.estimate import Estimate

FORCE_SMOOTHING = 0.3  # exponential smoothing of the measured grip force for the rest prediction


class PolicyKind(enum.Enum):
    PAPER = "paper"
    RISK_AWARE = "risk-aware"


class Policy(abc.ABC):
    """A grip policy over one trial; ``finished`` once it has closed for good."""

    finished: bool = False
    predicted_rest_deg: float = float("nan")  # where it expects the object to stop, deg
    forecast: RestForecast | None = None  # its predictive distribution of that, where it has one
    creeps: int = 0  # re-openings after a stop
    brakes: int = 0  # one-count re-closes while sliding

    @abc.abstractmethod
    def decide(self, *, t_s: float, estimate: Estimate, normal_n: float) -> GripAction:
        ...


class PaperPolicy(Policy):
    """Algorithm 1 on any estimator; its close is final."""

    def __init__(self, *, goal_deg: float, start_s: float, params: PaperControllerParams = PaperControllerParams()) -> None:
        self.controller = PaperController(goal_deg=goal_deg, start_s=start_s, params=params)

    def decide(self, *, t_s: float, estimate: Estimate, normal_n: float) -> GripAction:
        if self.finished:
            return GripAction.HOLD
        action = self.controller.decide(t_s=t_s, alpha_deg=estimate.alpha_deg, omega_deg_s=estimate.omega_deg_s)
        self.finished = action is GripAction.CLOSE
        p = self.controller.params
        self.predicted_rest_deg = estimate.alpha_deg + p.delay_s * estimate.omega_deg_s
        return action


class RiskAwarePolicy(Policy):
    def __init__(self, *, goal_deg: float, start_s: float, prior: PriorParams, pipeline: ClosePipeline,
                 phi0_rad: float, params: RiskAwareParams = RiskAwareParams(),
                 calibration: IsotonicRecalibration | None = None) -> None:
        predictor = RestPredictor(prior, pipeline, phi0_rad=phi0_rad, still_deg_s=params.still_deg_s)
        self.controller = RiskAwareController(goal_deg=goal_deg, start_s=start_s, params=params, calibration=calibration,
                                              predictor=predictor)

    @property
    def finished(self) -> bool:
        return self.controller.finished

    @property
    def creeps(self) -> int:
        return self.controller.creeps

    @property
    def brakes(self) -> int:
        return self.controller.brakes

    def decide(self, *, t_s: float, estimate: Estimate, normal_n: float) -> GripAction:
        action = self.controller.decide(t_s=t_s, estimate=estimate, normal_n=normal_n)
        self.forecast = self.controller.last_forecast
        self.predicted_rest_deg = float("nan") if self.forecast is None else self.forecast.mean_deg
        return action


@dataclasses.dataclass(frozen=True)
class Tick:
    """One frame of the loop, for the trial's record and its plot (deg, deg/s)."""

    t_s: float
    alpha_deg: float
    omega_deg_s: float
    alpha_std_deg: float
    omega_std_deg_s: float
    predicted_rest_deg: float
    predicted_rest_std_deg: float  # the forecast's σ (NaN where the policy has no forecast)
    network_alpha_deg: float
    action: GripAction


class NonFiniteEstimate(ValueError):
    """The estimator gave a non-finite α, ω or variance: no policy may decide on it."""


class ControlLoop:
    """One trial. ``tick`` returns the new position command (counts), or None to keep the last."""

    def __init__(self, estimator: StateEstimator, policy: Policy) -> None:
        self.estimator, self.policy = estimator, policy
        self.ticks: list[Tick] = []
        self.tick_s: list[float] = []  # wall time of each tick's estimate + decision (the loop's budget)
        self.close_forecast: RestForecast | None = None  # the policy's forecast at its last close
        self._open_counts: int | None = None
        self._force: float | None = None

    @property
    def finished(self) -> bool:
        return self.policy.finished

    def tick(self, *, t_s: float, frame: np.ndarray, gripper_cmd: int, control: bool,
             oracle: tuple[float, float] | None = None) -> int | None:
        """One frame. The estimator sees every frame of the trial (the network's memory, the
        filter's); the policy decides only once ``control`` is on (after the loosening). Raises
        :class:`NonFiniteEstimate` (the tick recorded) rather than decide on a non-finite estimate."""
        start = time.perf_counter()
        force = float(grip_force(frame)) if np.isfinite(frame).all() else self._force
        if force is not None:
            self._force = force if self._force is None else self._force + FORCE_SMOOTHING * (force - self._force)
        estimate = self.estimator.step(frame, gripper_cmd=gripper_cmd, oracle=oracle)
        finite = bool(np.isfinite(estimate.mean[:2]).all() and np.isfinite(np.diag(estimate.cov)[:2]).all())
        action = GripAction.HOLD
        if control and finite:
            if self._open_counts is None:
                self._open_counts = gripper_cmd
            action = self.policy.decide(t_s=t_s, estimate=estimate, normal_n=self._force or 0.0)
        self.tick_s.append(time.perf_counter() - start)
        sd = np.degrees(np.sqrt(np.diag(estimate.cov)[:2]))
        forecast = self.policy.forecast if control else None
        if action is GripAction.CLOSE:
            self.close_forecast = forecast
        self.ticks.append(Tick(t_s=t_s, alpha_deg=estimate.alpha_deg, omega_deg_s=estimate.omega_deg_s,
                               alpha_std_deg=float(sd[0]), omega_std_deg_s=float(sd[1]),
                               predicted_rest_deg=self.policy.predicted_rest_deg if control else float("nan"),
                               predicted_rest_std_deg=float("nan") if forecast is None else forecast.std_deg,
                               network_alpha_deg=float("nan") if estimate.network is None else estimate.network.alpha_deg,
                               action=action))
        if not finite:
            tick = self.ticks[-1]
            raise NonFiniteEstimate("non-finite estimate at t = {:.3f} s: α {} °, ω {} °/s, σ_α {} °, σ_ω {} °/s".format(
                t_s, *(f"{v:.3g}" for v in (tick.alpha_deg, tick.omega_deg_s, tick.alpha_std_deg, tick.omega_std_deg_s))))
        if action is GripAction.OPEN_ONE:
            self._open_counts = max(gripper_cmd - 1, 0)
            return self._open_counts
        if action is GripAction.BRAKE:  # the grip it slides under now: a creep re-opens to it
            self._open_counts = min(gripper_cmd + 1, MAX_COUNT)
            return self._open_counts
        if action is GripAction.CLOSE:
            return MAX_COUNT
        if action is GripAction.REOPEN:
            return self._open_counts
        return None


# make_loop(phi0_rad as the arm knows it, goal_deg, control start s) → the trial's loop (simulated or rig)
LoopFactory = Callable[[float, float, float], ControlLoop]
