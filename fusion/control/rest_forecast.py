"""Where the object will come to rest if the close went out now: the risk-aware controller's
forecast, and its calibration on closed-loop trials.

:class:`RestPredictor` integrates the dynamics prior (casadi) through the close pipeline — the
grip force holds for the dead time, then rises at the force rate to its plateau, and friction
brings the object to rest — from sigma points (filterpy's Merwe points) of everything uncertain at
that moment: the estimate's α, ω and the object's gains κ, β (first conditioned on the
acceleration seen over the last ``ACCEL_WINDOW`` frames, a Kalman update with the casadi Jacobian
of ω̇, which ties gravity and friction together for this object and grip), and the pipeline's dead
time and force rate, each with the spread measured from close to close on the rig. That gives the
rest angle's mean μ and spread σ.

A Gaussian on (μ, σ) is not yet a calibrated forecast: the gains' spread over the training objects
is wider than what the acceleration leaves of it, and the errors need not be symmetric. The
:class:`ForecastCalibration` maps the probability integral transform Φ((rest − μ)/σ) through an
isotonic map (the one `calibration/` fits for the network's σ̂), one per estimator and overshoot
risk, fitted on the forecasts made at the frame each close went out and the realised rests, in
closed-loop trials of the training objects (`pivot calibrate-forecast`). :class:`RestForecast` is one forecast
with that map: its CDF, quantiles and overshoot probability.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints
from scipy.special import ndtr, ndtri

from calibration import IsotonicRecalibration
from fusion.control.close_pipeline import ClosePipeline
from fusion.dynamics import PivotModel, PriorParams
from fusion.estimate import Estimate

ACCEL_MODEL_STD = 1.0  # rad/s²: how far the prior's ω̇ may be off at a known state
MIN_STD_DEG = 1e-6  # a forecast's spread is never exactly zero (a held object's α still has its σ)


@dataclasses.dataclass(frozen=True)
class RestForecast:
    """The rest angle's predictive distribution (deg): R(Φ((x − μ)/σ)), R the calibration's map
    (the identity without one: a Gaussian)."""

    mean_deg: float
    std_deg: float
    calibration: IsotonicRecalibration | None = None

    def _z(self, x_deg: float) -> float:
        return (x_deg - self.mean_deg) / max(self.std_deg, MIN_STD_DEG)

    def cdf(self, x_deg: float) -> float:
        """P(rest ≤ x_deg)."""
        if self.calibration is None:
            return float(ndtr(self._z(x_deg)))
        return float(self.calibration.cdf(mean=self.mean_deg, std=max(self.std_deg, MIN_STD_DEG), x=x_deg))

    def quantile(self, level: float) -> float:
        """The rest angle (deg) below which the object comes to rest with probability ``level`` in (0, 1)."""
        if self.calibration is None:
            if not 0 < level < 1:
                raise ValueError(f"level must be in (0, 1), got {level}")
            return self.mean_deg + max(self.std_deg, MIN_STD_DEG) * float(ndtri(level))
        return float(self.calibration.quantile(mean=self.mean_deg, std=max(self.std_deg, MIN_STD_DEG), level=level)[0])

    def pit(self, rest_deg: float) -> float:
        """The forecast's CDF at the realised rest: uniform on [0, 1] over trials if it is calibrated."""
        return self.cdf(rest_deg)


class RestPredictor:
    """The resting angle (deg, mean and std) if the close went out now, by the prior through the pipeline."""

    def __init__(self, prior: PriorParams, pipeline: ClosePipeline, *, phi0_rad: float, still_deg_s: float) -> None:
        self.model = PivotModel(prior, augmented=True)
        self.still_rad_s = math.radians(still_deg_s)
        self.pipeline = pipeline
        self.phi0 = phi0_rad
        # The sigma points span the state and the pipeline's dead time (s) and force rate (N/s).
        self._pipeline_mean = np.array([pipeline.dead_time_s, pipeline.force_rate_n_s])
        # (a spread not measured is none: a negligible variance keeps the points' covariance positive definite)
        self._pipeline_cov = np.diag(np.maximum([pipeline.dead_time_std_s**2, pipeline.force_rate_std_n_s**2], 1e-12))
        self.points = MerweScaledSigmaPoints(self.model.n + 2, alpha=0.5, beta=2.0, kappa=0.0)
        self._warm_up()

    def _warm_up(self) -> None:
        """One prediction from a sliding state, discarded: casadi builds the sigma points' path
        through the close pipeline (a fold over the horizon, mapped over the points) on its first
        call, which would otherwise land in the first frame that predicts, in every trial."""
        x = self.model.initial_state()
        x[1] = 2.0 * self.still_rad_s
        self.predict(Estimate(mean=x, cov=self.model.initial_covariance()), normal_n=0.0, accel=0.0, accel_var=1.0)

    def predict(self, estimate: Estimate, *, normal_n: float, accel: float, accel_var: float) -> RestForecast:
        """The rest angle's forecast (deg, uncalibrated) from ``estimate``, the measured grip force
        (N) and the acceleration observed now (rad/s², with its variance)."""
        x, p = estimate.mean, estimate.cov
        if len(x) != self.model.n:
            raise ValueError(f"the rest prediction needs the prior's gains in the estimate (state of {self.model.n}), "
                             f"got {len(x)}; give the estimator the model's fusion parameters")
        if x[1] < self.still_rad_s:  # held still: closing only adds friction (and a zero ω̇ says only that it holds)
            return RestForecast(estimate.alpha_deg, estimate.alpha_std_deg)
        u = [normal_n, self.phi0]
        predicted, h = self.model.acceleration_jacobian(x, u)
        ph = p @ h
        gain = ph / (h @ ph + accel_var + ACCEL_MODEL_STD**2)
        x = x + gain * (accel - predicted)
        p = p - np.outer(gain, ph)
        n = self.model.n
        joint = np.zeros((n + 2, n + 2))
        joint[:n, :n], joint[n:, n:] = 0.5 * (p + p.T), self._pipeline_cov
        sigmas = self.points.sigma_points(np.concatenate([x, self._pipeline_mean]), joint)
        steps = self.pipeline.horizon_steps
        force = self.pipeline.force_after_close(normal_n, steps, dead_time_s=sigmas[:, n],
                                                force_rate_n_s=sigmas[:, n + 1])
        inputs = np.stack([force, np.full_like(force, self.phi0)], axis=-1)
        starts = sigmas[:, :n]
        if not self.model.params.swings:
            starts[:, 1] = np.maximum(starts[:, 1], 0.0)  # the prior's object only falls
        rest = self.model.simulate_final(starts, inputs)[:, 0]
        mean = float(self.points.Wm @ rest)
        var = float(self.points.Wc @ (rest - mean) ** 2)
        return RestForecast(math.degrees(mean), math.degrees(math.sqrt(max(var, 0.0))))


def _blend(a: IsotonicRecalibration, b: IsotonicRecalibration, w: float) -> IsotonicRecalibration:
    """(1 − w)·a + w·b on the union of their knots: a CDF map between two fitted ones."""
    x = np.union1d(a.levels[0], b.levels[0])
    y = (1 - w) * np.interp(x, a.levels[0], a.frequencies[0]) + w * np.interp(x, b.levels[0], b.frequencies[0])
    return IsotonicRecalibration(levels=(tuple(x.tolist()),), frequencies=(tuple(y.tolist()),))


@dataclasses.dataclass(frozen=True)
class ForecastCalibration:
    """Isotonic PIT maps per estimator (``EstimatorKind`` values) and per overshoot risk, and what
    they were fitted on. One map per risk, because which frames are close frames depends on the
    risk: a low risk closes early in the slide, where the forecast errs otherwise than at the
    median's later closes, and the risk can only mean what it says if the forecast is calibrated
    where that risk's closes happen. A risk between two fitted ones gets their maps blended
    linearly in the risk; one outside, the nearest."""

    maps: dict[str, dict[float, IsotonicRecalibration]]
    fitted_on: dict[str, Any] = dataclasses.field(default_factory=dict)

    def for_estimator(self, estimator: str, risk: float) -> IsotonicRecalibration | None:
        """The map for ``estimator``'s forecast at the closes of overshoot risk ``risk`` (None: not fitted)."""
        by_risk = self.maps.get(estimator)
        if not by_risk:
            return None
        risks = sorted(by_risk)
        if risk <= risks[0] or risk >= risks[-1]:
            return by_risk[risks[0] if risk <= risks[0] else risks[-1]]
        hi = int(np.searchsorted(risks, risk))
        lo_risk, hi_risk = risks[hi - 1], risks[hi]
        return _blend(by_risk[lo_risk], by_risk[hi_risk], (risk - lo_risk) / (hi_risk - lo_risk))

    @classmethod
    def fit(cls, forecasts: dict[str, dict[float, Sequence[tuple[RestForecast, float]]]], *,
            fitted_on: dict[str, Any]) -> ForecastCalibration:
        """Maps from (uncalibrated forecast at the close, realised rest deg) pairs per estimator and risk."""
        maps: dict[str, dict[float, IsotonicRecalibration]] = {}
        for name, by_risk in forecasts.items():
            for risk, pairs in by_risk.items():
                if len(pairs) < 10:
                    raise ValueError(f"calibrating the {name} rest forecast at risk {risk:g} needs at least 10 "
                                     f"closed-loop trials that closed and came to rest, got {len(pairs)}")
                mean, std, rest = (np.array(v, dtype=float) for v in zip(*[(f.mean_deg, max(f.std_deg, MIN_STD_DEG), r)
                                                                         for f, r in pairs]))
                maps.setdefault(name, {})[float(risk)] = IsotonicRecalibration.fit(mean=mean, std=std, truth=rest)
        return cls(maps=maps, fitted_on=fitted_on)

    def to_json_dict(self) -> dict[str, Any]:
        return {"kind": "rest_forecast_calibration", "fitted_on": self.fitted_on,
                "maps": {k: [{"risk": r, "map": m.to_json_dict()} for r, m in sorted(by_risk.items())]
                         for k, by_risk in self.maps.items()}}

    @classmethod
    def from_json_dict(cls, d: dict[str, Any]) -> ForecastCalibration:
        if d.get("kind") != "rest_forecast_calibration":
            raise ValueError("not a rest-forecast calibration file (its 'kind' is not 'rest_forecast_calibration'); "
                             "write one with `pivot calibrate-forecast --out FILE`")
        return cls(maps={k: {float(e["risk"]): IsotonicRecalibration.from_json_dict(e["map"]) for e in entries}
                         for k, entries in d["maps"].items()}, fitted_on=d.get("fitted_on", {}))

    def save(self, path: Path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_json_dict(), indent=1) + "\n")
        return path

    @classmethod
    def load(cls, path: Path) -> ForecastCalibration:
        try:
            return cls.from_json_dict(json.loads(Path(path).read_text()))
        except FileNotFoundError:
            raise FileNotFoundError(f"no rest-forecast calibration at {path}; fit one with "
                                    "`pivot calibrate-forecast --out FILE`") from None


def default_forecast_calibration_path() -> Path:
    """The bundled models' rest-forecast calibration in the simulator, fitted by `pivot calibrate-forecast`."""
    return Path(__file__).with_name("sim_rest_forecast.json")
