"""The rest forecast: its PIT against a case with a known answer (a scripted prior with known gains
and a close pipeline with a measured spread, the truths drawn from the very distributions the
forecast claims and stopped by the closed form), its calibration map on skewed errors, and the
file it is bundled in."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm

from calibration import pit_coverage
from fusion.control.close_pipeline import ClosePipeline
from fusion.control.rest_forecast import (
    ForecastCalibration,
    RestForecast,
    RestPredictor,
    default_forecast_calibration_path,
)
from fusion.dynamics import PriorParams
from fusion.estimate import Estimate

# Pure friction from the force ramp: ω̇ = −β·N(t), N = 0 until the dead time, then rising at the rate.
RAMP_ONLY = PriorParams(kappa=0.0, beta=2.0, damping=0.0, kappa_std=1e-9, beta_std=1e-9, sigma_alpha=0, sigma_omega=0,
                        sigma_kappa_step=0, sigma_beta_step=0)
SPREAD = ClosePipeline(dead_time_s=0.5, force_rate_n_s=4.0, close_to_rest_s=0.8, dead_time_std_s=0.1,
                       force_rate_std_n_s=0.4)
LEVELS = (0.5, 0.8, 0.95)


def _closed_form_rest(alpha0, omega0, dead_s, rate):
    """Where RAMP_ONLY stops (rad): ω₀ for the dead time, then ω falls as β·r·τ²/2 until τ = √(2ω₀/(βr))."""
    return alpha0 + omega0 * dead_s + 2.0 / 3.0 * omega0 * np.sqrt(2 * omega0 / (RAMP_ONLY.beta * rate))


def test_the_forecast_pit_is_uniform_when_the_truth_follows_what_it_assumes():
    """The estimate (α, ω) and the pipeline's dead time and rate are drawn from the distributions the
    forecast is given; each draw stops where the closed form says. The forecast's central intervals
    must hold their share of those rests — and without the pipeline's spread they must not."""
    mean_deg, sd_deg = np.array([10.0, 40.0]), np.array([2.0, 2.0])
    estimate = Estimate(mean=np.array([*np.radians(mean_deg), RAMP_ONLY.kappa, RAMP_ONLY.beta]),
                        cov=np.diag([*np.radians(sd_deg) ** 2, 1e-18, 1e-18]))
    rng = np.random.default_rng(0)
    n = 4000
    alpha0, omega0 = (np.radians(m + s * rng.standard_normal(n)) for m, s in zip(mean_deg, sd_deg))
    dead = SPREAD.dead_time_s + SPREAD.dead_time_std_s * rng.standard_normal(n)
    rate = SPREAD.force_rate_n_s + SPREAD.force_rate_std_n_s * rng.standard_normal(n)
    rests = np.degrees(_closed_form_rest(alpha0, omega0, dead, rate))
    coverage = {}
    for name, pipeline in (("with spread", SPREAD), ("without", ClosePipeline(0.5, 4.0, 0.8))):
        forecast = RestPredictor(RAMP_ONLY, pipeline, phi0_rad=0.0, still_deg_s=5.0).predict(
            estimate, normal_n=0.0, accel=0.0, accel_var=1e12)  # an acceleration that says nothing
        coverage[name] = pit_coverage(np.array([forecast.pit(r) for r in rests]), levels=LEVELS)
    # binomial sd at n = 4000 is ≤ 0.008; the forecast is a Gaussian on a slightly skewed truth
    assert coverage["with spread"] == pytest.approx(LEVELS, abs=0.03)
    assert (coverage["without"] < np.array(LEVELS) - 0.05).all()  # the dead time's spread is a real part


def test_the_calibration_map_makes_skewed_errors_calibrated():
    """Rests skewed past the forecast (a shifted exponential in units of σ): the Gaussian's intervals
    miss, the fitted map's hold their share on fresh trials, and its quantiles invert its CDF."""
    rng = np.random.default_rng(1)

    def pairs(n):
        mean, std = rng.uniform(20, 60, n), rng.uniform(2, 10, n)
        return [(RestForecast(m, s), m + s * (rng.exponential(2.0) - 1.0)) for m, s in zip(mean, std)]

    calibration = ForecastCalibration.fit({"fused": {0.1: pairs(3000)}}, fitted_on={"test": True})
    fresh = pairs(3000)
    raw = np.array([f.pit(r) for f, r in fresh])
    mapped = [RestForecast(f.mean_deg, f.std_deg, calibration.for_estimator("fused", 0.1)) for f, _ in fresh]
    calibrated = np.array([f.pit(r) for f, (_, r) in zip(mapped, fresh)])
    assert np.abs(pit_coverage(raw, levels=LEVELS) - LEVELS).max() > 0.1
    assert pit_coverage(calibrated, levels=LEVELS) == pytest.approx(LEVELS, abs=0.03)
    f = mapped[0]
    for level in (0.05, 0.3, 0.5, 0.9):
        assert f.cdf(f.quantile(level)) == pytest.approx(level, abs=1e-6)
    assert calibration.for_estimator("lstm", 0.1) is None  # not fitted for it: the Gaussian


def test_the_calibration_file_round_trips_and_is_refused_when_wrong(tmp_path):
    rng = np.random.default_rng(2)
    pairs = [(RestForecast(30.0, 5.0), 30.0 + 5.0 * z) for z in rng.standard_normal(50)]
    calibration = ForecastCalibration.fit({"fused": {0.1: pairs, 0.5: pairs[::-1]}}, fitted_on={"objects": ["pill"]})
    loaded = ForecastCalibration.load(calibration.save(tmp_path / "f.json"))
    assert loaded == calibration
    with pytest.raises(ValueError, match="at least 10"):
        ForecastCalibration.fit({"fused": {0.1: pairs[:5]}}, fitted_on={})
    (tmp_path / "bad.json").write_text('{"kind": "close_pipeline"}')
    with pytest.raises(ValueError, match="not a rest-forecast calibration"):
        ForecastCalibration.load(tmp_path / "bad.json")
    with pytest.raises(FileNotFoundError, match="pivot calibrate-forecast"):
        ForecastCalibration.load(tmp_path / "missing.json")


def test_the_bundled_calibration_was_fitted_on_the_training_objects_only():
    """Never on the objects the controller is scored on (the bundled model's held-out three)."""
    from fusion.learned import default_model_path, load

    bundled = ForecastCalibration.load(default_forecast_calibration_path())
    _, info = load(default_model_path())
    assert set(bundled.fitted_on["objects"]).isdisjoint(info.unseen_objects())
    assert "fused" in bundled.maps and all(0 < r < 1 for r in bundled.maps["fused"])


def test_a_gaussian_forecast_is_its_closed_form():
    f = RestForecast(40.0, 4.0)
    assert f.cdf(44.0) == pytest.approx(norm.cdf(1.0))
    assert f.quantile(0.9) == pytest.approx(40.0 + 4.0 * norm.ppf(0.9))
    assert math.isfinite(RestForecast(40.0, 0.0).cdf(40.0))  # a zero spread is floored, not a division by zero


def test_a_risk_between_two_fitted_ones_blends_their_maps():
    """Maps fitted at risks 0.1 (errors of spread 1) and 0.5 (spread 3): at 0.3 the CDF is their
    average, at 0.05 and 0.9 the nearest one's."""
    z = norm.ppf((np.arange(2000) + 0.5) / 2000)

    def pairs(spread):
        return [(RestForecast(0.0, 1.0), spread * v) for v in z]

    calibration = ForecastCalibration.fit({"fused": {0.1: pairs(1.0), 0.5: pairs(3.0)}}, fitted_on={})
    x = np.linspace(-4, 4, 17)

    def cdf(risk):
        return np.array([RestForecast(0.0, 1.0, calibration.for_estimator("fused", risk)).cdf(v) for v in x])

    assert cdf(0.3) == pytest.approx(0.5 * (cdf(0.1) + cdf(0.5)), abs=1e-9)
    assert cdf(0.1) == pytest.approx(norm.cdf(x), abs=0.01) and cdf(0.5) == pytest.approx(norm.cdf(x / 3), abs=0.01)
    assert (cdf(0.05) == cdf(0.1)).all() and (cdf(0.9) == cdf(0.5)).all()


def test_the_compiled_horizon_is_the_prior_stepped_frame_by_frame():
    """The forecast's fold over the horizon (machine code where a C compiler is found) against the
    prior's own step, one sample at a time, each start with its own force sequence."""
    from fusion.dynamics import PivotModel

    model = PivotModel(RAMP_ONLY, augmented=True)
    rng = np.random.default_rng(3)
    starts = np.column_stack([rng.uniform(0, 1, 5), rng.uniform(0, 3, 5), np.zeros(5), np.full(5, RAMP_ONLY.beta)])
    inputs = np.stack([rng.uniform(0, 2, (5, 40)), np.full((5, 40), 0.2)], axis=-1)
    expected = []
    for x, u in zip(starts, inputs):
        for u_k in u:
            x = model.step(x, u_k)
        expected.append(x)
    np.testing.assert_allclose(model.simulate_final(starts, inputs), np.array(expected), rtol=1e-12, atol=1e-12)
