"""The risk-aware grip controller: stop by a chance constraint on where the object will come to
rest, and creep up to the goal from below.

Each frame it predicts the resting angle if the close command went out now: the dynamics prior
integrated (casadi) through the measured close pipeline — the grip force holds for the dead time,
then rises at the measured rate, and friction brings the object to rest — from sigma points of the
estimate's distribution (filterpy's Merwe scaled points, over α, ω and the gains κ, β), giving
the rest angle's mean μ and spread σ. The gains differ a lot between objects (the prior holds
their spread over the training objects); before predicting, the estimate is conditioned on the
acceleration seen over the last ``ACCEL_WINDOW`` frames (a Kalman update with the casadi
Jacobian of ω̇), which ties gravity and friction gains together for this object and grip. It
closes once

    μ + z·σ ≥ goal + ε,        z = Φ⁻¹(1 − overshoot_risk)

so that an overshoot beyond the tolerance has probability at most ``overshoot_risk``. Overshoot
cannot be undone (the object only falls), undershoot can: once the object has settled below the
goal, it re-opens to where it last slid and stops again — but only if that creep can end near
the goal: a re-started slide runs at about the speed of the first one for the dead time before
the grip acts, so the creep is taken only when the gap is at least that travel less ε.
Opening follows the paper's rule (one count when slower than ω_min for t_wait), and so does what
counts as sliding: until the estimate has once reached ω_min, or moved ``arm_travel_deg`` from
where control began (a slide slower than ω_min), the rest prediction is the current angle — a
network's estimate briefly shows motion when the grip changes on an object it never saw, and a
prediction from that phantom slide would stop the object before it has moved.

The default risk is the median (0.5), measured: the prediction's spread, from the gains' spread
over the training objects, is wider than its errors, and any z > 0 stops early (README).
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import math

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints
from scipy.stats import norm

from fusion.control.close_pipeline import ClosePipeline
from fusion.control.paper_policy import GripAction
from fusion.data.timing import DT_S
from fusion.dynamics import PivotModel, PriorParams
from fusion.estimate import Estimate

ACCEL_WINDOW = 15  # frames over which the acceleration is differenced (0.25 s)
ACCEL_MODEL_STD = 1.0  # rad/s²: how far the prior's ω̇ may be off at a known state
SLIDE_SAMPLES = 20  # the first slide's speed: the median estimate over its first frames


@dataclasses.dataclass(frozen=True)
class RiskAwareParams:
    overshoot_risk: float = 0.5  # P(rest > goal + ε) allowed when stopping
    epsilon_deg: float = 1.0
    omega_min_deg_s: float = 20.0  # the paper's opening rule
    t_wait_s: float = 0.75
    creep_below_deg: float = 1.5  # settled further below the goal than this: creep again (if it can)
    rest_omega_deg_s: float = 3.0  # "settled": estimated ω below this ...
    settle_s: float = 0.25  # ... for this long, at least the close → rest time after a stop
    max_creeps: int = 1
    still_deg_s: float = 5.0  # estimated slower than this, the object is held: a close cannot move it
    arm_travel_deg: float = 3.0  # a slide slower than ω_min counts once the estimate has moved this far


class RestPredictor:
    """The resting angle (deg, mean and std) if the close went out now, by the prior through the pipeline."""

    def __init__(self, prior: PriorParams, pipeline: ClosePipeline, *, phi0_rad: float, still_deg_s: float) -> None:
        self.model = PivotModel(prior, augmented=True)
        self.still_rad_s = math.radians(still_deg_s)
        self.pipeline = pipeline
        self.phi0 = phi0_rad
        self.points = MerweScaledSigmaPoints(self.model.n, alpha=0.5, beta=2.0, kappa=0.0)
        self._warm_up()

    def _warm_up(self) -> None:
        """One prediction from a sliding state, discarded: casadi builds the sigma points' path
        through the close pipeline (a fold over the horizon, mapped over the points) on its first
        call, which would otherwise land in the first frame that predicts, in every trial."""
        x = self.model.initial_state()
        x[1] = 2.0 * self.still_rad_s
        self.predict(Estimate(mean=x, cov=self.model.initial_covariance()), normal_n=0.0, accel=0.0, accel_var=1.0)

    def predict(self, estimate: Estimate, *, normal_n: float, accel: float, accel_var: float) -> tuple[float, float]:
        """(mean, std) of the resting angle (deg) from ``estimate``, the measured grip force (N)
        and the acceleration observed now (rad/s², with its variance)."""
        x, p = estimate.mean, estimate.cov
        if len(x) != self.model.n:
            raise ValueError(f"the rest prediction needs the prior's gains in the estimate (state of {self.model.n}), "
                             f"got {len(x)}; give the estimator the model's fusion parameters")
        if x[1] < self.still_rad_s:  # held still: closing only adds friction (and a zero ω̇ says only that it holds)
            return estimate.alpha_deg, estimate.alpha_std_deg
        u = [normal_n, self.phi0]
        predicted, h = self.model.acceleration_jacobian(x, u)
        ph = p @ h
        gain = ph / (h @ ph + accel_var + ACCEL_MODEL_STD**2)
        x = x + gain * (accel - predicted)
        p = p - np.outer(gain, ph)
        p = 0.5 * (p + p.T)
        steps = self.pipeline.horizon_steps
        inputs = np.stack([self.pipeline.force_after_close(normal_n, steps), np.full(steps, self.phi0)], axis=1)
        sigmas = self.points.sigma_points(x, p)
        sigmas[:, 1] = np.maximum(sigmas[:, 1], 0.0)  # the object only falls
        rest = self.model.simulate_final(sigmas, inputs)[:, 0]
        mean = float(self.points.Wm @ rest)
        var = float(self.points.Wc @ (rest - mean) ** 2)
        return math.degrees(mean), math.degrees(math.sqrt(max(var, 0.0)))


class _Phase(enum.Enum):
    OPENING = "opening"
    STOPPING = "stopping"


class RiskAwareController:
    """The per-frame decision; ``finished`` once it has closed for good."""

    def __init__(self, *, goal_deg: float, predictor: RestPredictor, params: RiskAwareParams = RiskAwareParams(),
                 start_s: float) -> None:
        self.goal_deg, self.predictor, self.params = goal_deg, predictor, params
        self._z = float(norm.ppf(1.0 - params.overshoot_risk))
        self._phase = _Phase.OPENING
        self._last_open_s = start_s
        self._closed_s = start_s
        self._still_since: float | None = None
        self.creeps = 0
        self.finished = False
        self.last_prediction: tuple[float, float] = (float("nan"), float("nan"))
        self._omegas: collections.deque[tuple[float, float]] = collections.deque(maxlen=ACCEL_WINDOW + 1)
        self._slide_deg_s: list[float] = []
        self._armed = False
        self._start_deg: float | None = None

    def decide(self, *, t_s: float, estimate: Estimate, normal_n: float) -> GripAction:
        p = self.params
        self._omegas.append((float(estimate.mean[1]), float(estimate.cov[1, 1])))
        if self.finished:
            return GripAction.HOLD
        if self._phase is _Phase.OPENING:
            self._start_deg = estimate.alpha_deg if self._start_deg is None else self._start_deg
            self._armed |= (estimate.omega_deg_s >= p.omega_min_deg_s
                            or estimate.alpha_deg - self._start_deg >= p.arm_travel_deg)
            if self._armed and self.creeps == 0 and len(self._slide_deg_s) < SLIDE_SAMPLES:
                self._slide_deg_s.append(estimate.omega_deg_s)
            if self._armed:
                (w0, v0), (w1, v1) = self._omegas[0], self._omegas[-1]
                span = max(len(self._omegas) - 1, 1) * DT_S
                mean, std = self.predictor.predict(estimate, normal_n=normal_n, accel=(w1 - w0) / span,
                                                   accel_var=(v0 + v1) / span**2)
            else:  # not yet seen sliding as the paper's rule counts it: it rests where it is
                mean, std = estimate.alpha_deg, estimate.alpha_std_deg
            self.last_prediction = mean, std
            if mean + self._z * std >= self.goal_deg + p.epsilon_deg:
                self._phase, self._closed_s, self._still_since = _Phase.STOPPING, t_s, None
                # Final already if no creep could follow: none left, or the expected gap too small for one.
                self.finished = self.creeps >= p.max_creeps or not self._worth_creeping(self.goal_deg - mean)
                return GripAction.CLOSE
            if estimate.omega_deg_s < p.omega_min_deg_s and t_s - self._last_open_s > p.t_wait_s:
                self._last_open_s = t_s
                return GripAction.OPEN_ONE
            return GripAction.HOLD
        # Stopping: wait until the object has settled, then creep again or finish.
        if estimate.omega_deg_s >= p.rest_omega_deg_s:
            self._still_since = None
            return GripAction.HOLD
        self._still_since = t_s if self._still_since is None else self._still_since
        waited = t_s - self._closed_s >= self.predictor.pipeline.close_to_rest_s
        if not waited or t_s - self._still_since < p.settle_s:
            return GripAction.HOLD
        if self._worth_creeping(self.goal_deg - estimate.alpha_deg) and self.creeps < p.max_creeps:
            self.creeps += 1
            self._phase, self._last_open_s = _Phase.OPENING, t_s
            return GripAction.REOPEN
        self.finished = True
        return GripAction.HOLD

    def _worth_creeping(self, gap_deg: float) -> bool:
        """A creep can help: the gap is real and a new slide would not carry past goal + ε."""
        return gap_deg > self.params.creep_below_deg and self.creep_travel_deg() <= gap_deg + self.params.epsilon_deg

    def creep_travel_deg(self) -> float:
        """How far a re-started slide would carry the object before the grip acts (deg)."""
        if not self._slide_deg_s:
            return 0.0
        return float(np.median(self._slide_deg_s)) * self.predictor.pipeline.dead_time_s
