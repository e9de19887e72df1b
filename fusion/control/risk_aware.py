"""The risk-aware grip controller: stop by a chance constraint on where the object will come to
rest, and creep up to the goal from below.

Each frame it forecasts the resting angle if the close command went out now
(:mod:`fusion.control.rest_forecast`: the prior through the measured close pipeline from sigma
points of the estimate, the object's gains and the pipeline's dead time and force rate, recalibrated
on closed-loop trials of the training objects), and closes once

    P(rest > goal + ε) ≥ overshoot_risk,

the overshoot probability read off the forecast's CDF half a frame ahead (at goal + ε − ω̂·Δt/2):
a close one frame later rests about ω̂·Δt further on, so of the two frames around the crossing it
takes the one whose overshoot probability is nearer the risk asked for, rather than always the later
one (at a few hundred °/s a frame is several degrees). Without a calibration map the forecast is
Gaussian and the rule is μ + ω̂·Δt/2 + z·σ ≥ goal + ε, z = Φ⁻¹(1 − overshoot_risk). Overshoot
cannot be undone (the object only falls), undershoot can: once the object has settled below the
goal, it re-opens to where it last slid and stops again — but only if that creep keeps to the
same risk: a re-started slide runs at about the speed of the first one for the dead time before
the grip acts, so the creep is taken only when the stop rule, applied to such a slide from where
the object rests, would not already stop it (its overshoot probability is below the risk).
Opening follows the paper's rule (one count when slower than ω_min for t_wait), and so does what
counts as sliding: until the estimate has once reached ω_min, or moved ``arm_travel_deg`` from
where control began (a slide slower than ω_min), the rest forecast is the current angle — a
network's estimate briefly shows motion when the grip changes on an object it never saw, and a
forecast from that phantom slide would stop the object before it has moved.

Braking (``brake_above_deg_s``, off by default): while the object slides faster than that, re-close
by one count, which slows it (by 5–10 °/s, or to a stop, at the control grid's 15–25 °/s slides) a dead time
later — so a brake goes out only while the close is still more than a dead time away (the forecast
at the median, a dead time of travel further on, still short of the goal), one at a time, so the
close is decided on the braked slide and its measured grip force.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import math

import numpy as np

from calibration import IsotonicRecalibration
from fusion.control.paper_policy import GripAction
from fusion.control.rest_forecast import RestForecast, RestPredictor
from fusion.data.timing import DT_S
from fusion.estimate import Estimate

ACCEL_WINDOW = 15  # frames over which the acceleration is differenced (0.25 s)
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
    brake_above_deg_s: float | None = None  # brake a slide faster than this (None: never)


class _Phase(enum.Enum):
    OPENING = "opening"
    STOPPING = "stopping"


class RiskAwareController:
    """The per-frame decision; ``finished`` once it has closed for good."""

    def __init__(self, *, goal_deg: float, predictor: RestPredictor, params: RiskAwareParams = RiskAwareParams(),
                 start_s: float, calibration: IsotonicRecalibration | None = None) -> None:
        self.goal_deg, self.predictor, self.params, self.calibration = goal_deg, predictor, params, calibration
        self._phase = _Phase.OPENING
        self._last_open_s = start_s
        self._closed_s = start_s
        self._still_since: float | None = None
        self.creeps = 0
        self.brakes = 0
        self.finished = False
        self.last_forecast: RestForecast | None = None
        self._omegas: collections.deque[tuple[float, float]] = collections.deque(maxlen=ACCEL_WINDOW + 1)
        self._slide: list[tuple[float, float]] = []  # the first slide's first frames: (ω̂ deg/s, grip force N)
        self._armed = False
        self._start_deg: float | None = None
        self._braked_s = -math.inf

    def decide(self, *, t_s: float, estimate: Estimate, normal_n: float) -> GripAction:
        p = self.params
        self._omegas.append((float(estimate.mean[1]), float(estimate.cov[1, 1])))
        if self.finished:
            return GripAction.HOLD
        if self._phase is _Phase.OPENING:
            self._start_deg = estimate.alpha_deg if self._start_deg is None else self._start_deg
            self._armed |= (estimate.omega_deg_s >= p.omega_min_deg_s
                            or estimate.alpha_deg - self._start_deg >= p.arm_travel_deg)
            if self._armed and self.creeps == 0 and len(self._slide) < SLIDE_SAMPLES:
                self._slide.append((estimate.omega_deg_s, normal_n))
            if self._armed:
                (w0, v0), (w1, v1) = self._omegas[0], self._omegas[-1]
                span = max(len(self._omegas) - 1, 1) * DT_S
                raw = self.predictor.predict(estimate, normal_n=normal_n, accel=(w1 - w0) / span,
                                             accel_var=(v0 + v1) / span**2)
            else:  # not yet seen sliding as the paper's rule counts it: it rests where it is
                raw = RestForecast(estimate.alpha_deg, estimate.alpha_std_deg)
            forecast = self.last_forecast = dataclasses.replace(raw, calibration=self.calibration)
            half_frame_deg = 0.5 * max(estimate.omega_deg_s, 0.0) * DT_S
            if self._overshoots(forecast, half_frame_deg):
                self._phase, self._closed_s, self._still_since = _Phase.STOPPING, t_s, None
                # Final already if no creep could follow: none left, or no gap expected (whether a
                # creep would keep to the risk is asked once the object has settled and α is known).
                self.finished = self.creeps >= p.max_creeps or not self._short_of_goal(forecast.quantile(0.5))
                return GripAction.CLOSE
            if self._brakes(t_s, estimate, forecast):
                self._braked_s = self._last_open_s = t_s
                self.brakes += 1
                return GripAction.BRAKE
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
        if self._creep_is_safe(estimate):
            self.creeps += 1
            self._phase, self._last_open_s = _Phase.OPENING, t_s
            return GripAction.REOPEN
        self.finished = True
        return GripAction.HOLD

    def _brakes(self, t_s: float, estimate: Estimate, forecast: RestForecast) -> bool:
        """Brake now? Asked to, sliding faster than asked, no brake still on its way, and the close
        more than a dead time away: a close then would still stop short of the goal."""
        p, dead_s = self.params, self.predictor.pipeline.dead_time_s
        return (p.brake_above_deg_s is not None and self._armed and estimate.omega_deg_s > p.brake_above_deg_s
                and t_s - self._braked_s >= dead_s
                and forecast.quantile(0.5) + estimate.omega_deg_s * dead_s < self.goal_deg)

    def _short_of_goal(self, angle_deg: float) -> bool:
        """Would a rest at ``angle_deg`` leave a gap to the goal worth a creep?"""
        return self.goal_deg - angle_deg > self.params.creep_below_deg

    def _overshoots(self, forecast: RestForecast, ahead_deg: float = 0.0) -> bool:
        """The stop rule: P(rest > goal + ε), read ``ahead_deg`` early, has reached the overshoot risk."""
        return 1.0 - forecast.cdf(self.goal_deg + self.params.epsilon_deg - ahead_deg) >= self.params.overshoot_risk

    def _creep_is_safe(self, estimate: Estimate) -> bool:
        """A creep from where ``estimate`` has the object can help: one is left, the gap is real, and
        the stop rule would not already hold for a slide re-started there at the first one's speed
        (the median of its first frames' estimates, spread as they spread) under the first one's
        grip force — the least a creep travels, since it closes at the earliest once it slides."""
        p = self.params
        if self.creeps >= p.max_creeps or not self._short_of_goal(estimate.alpha_deg) or not self._slide:
            return False
        speeds_deg_s, forces_n = np.array(self._slide).T
        speeds = np.radians(speeds_deg_s)
        mean, cov = np.array(estimate.mean, dtype=float), np.array(estimate.cov, dtype=float)
        mean[1] = np.median(speeds)
        cov[1, :] = cov[:, 1] = 0.0
        cov[1, 1] = max(float(speeds.var()), estimate.cov[1, 1])
        forecast = self.predictor.predict(Estimate(mean=mean, cov=cov), normal_n=float(np.median(forces_n)),
                                          accel=0.0, accel_var=math.inf)
        return not self._overshoots(dataclasses.replace(forecast, calibration=self.calibration))
