"""calibration/: metrics against independent references (numerical integration, scipy.stats,
closed forms, hand-worked cases, Monte Carlo from known Gaussians) and recalibration maps that
must undo a known miscalibration on a fresh draw."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import integrate, stats

from calibration import (
    CalibrationSummary,
    IsotonicRecalibration,
    VarianceScaling,
    by_section,
    calibration_curve,
    chi2_bounds,
    ence,
    fit_map,
    gaussian_crps,
    gaussian_nll,
    interval_coverage,
    load_map,
    miscalibration_area,
    nees,
    nis,
    pit,
    pit_coverage,
    pit_histogram,
    share_in_bounds,
    sharpness,
    sigma_coverage,
    summarize,
    summarize_pit,
)
from calibration.recalibrate import MapKind
from fusion.data.timing import Section

N = 20_000


def _draw(seed: int, *, n: int = N, scale: float = 1.0, outputs: int | None = None):
    """Predicted (mean, std) and a truth whose error has σ = scale·std (heteroscedastic σ)."""
    rng = np.random.default_rng(seed)
    shape = (n,) if outputs is None else (n, outputs)
    mean = rng.normal(10.0, 5.0, shape)
    std = rng.lognormal(0.0, 0.5, shape)
    truth = mean + np.asarray(scale) * std * rng.standard_normal(shape)
    return mean, std, truth


def _tol(p: float, n: int = N) -> float:
    """Four binomial standard errors of a share p."""
    return 4 * math.sqrt(p * (1 - p) / n)


# --- scores -----------------------------------------------------------------------------------

@pytest.mark.parametrize(("mu", "sigma", "y"), [(0.0, 1.0, 0.3), (2.0, 0.5, -1.0), (-3.0, 4.0, 5.0), (1.0, 2.0, 1.0)])
def test_crps_closed_form_equals_the_integral_of_the_squared_cdf_gap(mu, sigma, y):
    """CRPS = ∫(F(x) − 1{x ≥ y})² dx, integrated numerically on each side of y."""
    cdf = stats.norm(mu, sigma).cdf
    below, _ = integrate.quad(lambda x: cdf(x) ** 2, -np.inf, y)
    above, _ = integrate.quad(lambda x: (1 - cdf(x)) ** 2, y, np.inf)
    assert gaussian_crps(mean=[mu], std=[sigma], truth=[y]) == pytest.approx(below + above, rel=1e-7, abs=1e-10)


def test_crps_matches_properscoring():
    ps = pytest.importorskip("properscoring")
    mean, std, truth = _draw(1, n=500)
    assert gaussian_crps(mean=mean, std=std, truth=truth) == pytest.approx(
        float(np.mean(ps.crps_gaussian(truth, mean, std))), rel=1e-10)


def test_nll_equals_scipy_logpdf_and_its_expectation_when_calibrated():
    mean, std, truth = _draw(2)
    nll = gaussian_nll(mean=mean, std=std, truth=truth)
    assert nll == pytest.approx(-np.mean(stats.norm.logpdf(truth, mean, std)), rel=1e-12)
    # E[NLL] = mean(log σ) + ½·log(2πe); the per-step spread of ½z² is 1/√2, so 4 SE ≈ 0.02
    assert nll - np.mean(np.log(std)) == pytest.approx(0.5 * math.log(2 * math.pi * math.e), abs=0.02)


def test_coverage_of_a_calibrated_gaussian():
    mean, std, truth = _draw(3)
    assert sigma_coverage(mean=mean, std=std, truth=truth, n_sigma=1) == pytest.approx(0.6827, abs=_tol(0.6827))
    assert sigma_coverage(mean=mean, std=std, truth=truth, n_sigma=2) == pytest.approx(0.9545, abs=_tol(0.9545))
    levels = np.array([0.1, 0.5, 0.9, 0.99])
    got = interval_coverage(mean=mean, std=std, truth=truth, levels=levels)
    assert got.shape == levels.shape
    np.testing.assert_allclose(got, levels, atol=max(_tol(p) for p in levels))


def test_interval_coverage_at_the_sigma_levels_equals_sigma_coverage():
    mean, std, truth = _draw(4, n=1000, scale=1.7)
    p1, p2 = 2 * stats.norm.cdf([1.0, 2.0]) - 1
    got = interval_coverage(mean=mean, std=std, truth=truth, levels=[p1, p2])
    want = [sigma_coverage(mean=mean, std=std, truth=truth, n_sigma=k) for k in (1, 2)]
    np.testing.assert_allclose(got, want, atol=1.5 / 1000)  # at most one step on the boundary


# --- calibration curve, PIT -------------------------------------------------------------------

def test_pit_is_the_normal_cdf_and_uniform_when_calibrated():
    mean, std, truth = _draw(5)
    values = pit(mean=mean, std=std, truth=truth)
    np.testing.assert_allclose(values, stats.norm.cdf(truth, mean, std), rtol=1e-12)
    edges, density = pit_histogram(values, n_bins=10)
    np.testing.assert_allclose(edges, np.linspace(0, 1, 11))
    np.testing.assert_allclose(density, 1.0, atol=10 * _tol(0.1))  # density = 10 × share per bin
    assert stats.kstest(values, "uniform").pvalue > 1e-3


def test_calibration_curve_counts_pit_values_at_or_below_each_level():
    expected, observed = calibration_curve([0.1, 0.2, 0.2, 0.9], n_levels=5)  # levels 0, .25, .5, .75, 1
    np.testing.assert_allclose(expected, [0.0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(observed, [0.0, 0.75, 0.75, 0.75, 1.0])
    assert miscalibration_area([0.1, 0.2, 0.2, 0.9], n_levels=5) == pytest.approx((0.5 + 0.25 + 0.0) / 5)


@pytest.mark.parametrize("scale", [2.0, 0.5])
def test_miscalibration_area_zero_when_calibrated_and_the_known_area_when_not(scale):
    """With the true σ = c·σ̂, P(PIT ≤ τ) = Φ(Φ⁻¹(τ)/c); the area is ∫|Φ(Φ⁻¹(τ)/c) − τ| dτ."""
    calibrated = pit(**dict(zip(("mean", "std", "truth"), _draw(6))))
    assert miscalibration_area(calibrated) < 0.01
    mean, std, truth = _draw(7, scale=scale)
    area = miscalibration_area(pit(mean=mean, std=std, truth=truth), n_levels=1000)
    reference, _ = integrate.quad(lambda t: abs(stats.norm.cdf(stats.norm.ppf(t) / scale) - t), 0, 1)
    assert reference > 0.05
    assert area == pytest.approx(reference, abs=0.01)


# --- ENCE, sharpness --------------------------------------------------------------------------

def test_ence_on_a_hand_worked_case():
    """Bins {σ=1, σ=1} with errors 1 → 0; {σ=2, σ=2} with errors 4 → |2 − 4|/2 = 1; mean 0.5."""
    std = np.array([2.0, 1.0, 2.0, 1.0])
    assert ence(mean=np.zeros(4), std=std, truth=[4.0, -1.0, -4.0, 1.0], n_bins=2) == pytest.approx(0.5)


@pytest.mark.parametrize(("scale", "want"), [(1.0, 0.0), (2.0, 1.0), (0.5, 0.5)])
def test_ence_is_zero_when_calibrated_and_the_scale_error_otherwise(scale, want):
    """RMSE ≈ c·RMV in every bin, so ENCE ≈ |c − 1|; per bin RMSE's relative error ≈ 1/√(2·2000)."""
    mean, std, truth = _draw(8, scale=scale)
    assert ence(mean=mean, std=std, truth=truth, n_bins=10) == pytest.approx(want, abs=0.04 * max(scale, 1))


def test_sharpness_is_the_rms_sigma():
    assert sharpness([3.0, 4.0]) == pytest.approx(math.sqrt(12.5))


# --- NEES / NIS -------------------------------------------------------------------------------

def test_chi2_bounds_against_closed_forms():
    """χ²(2) has CDF 1 − e^{−x/2}; χ²(1) is z², z standard normal."""
    lo, hi = chi2_bounds(dof=2, probability=0.95)
    assert (lo, hi) == pytest.approx((-2 * math.log(0.975), -2 * math.log(0.025)), rel=1e-10)
    lo, hi = chi2_bounds(dof=1, probability=0.95)
    assert (lo, hi) == pytest.approx((stats.norm.ppf(0.5125) ** 2, stats.norm.ppf(0.9875) ** 2), rel=1e-8)


def _random_covariances(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=(n, 2, 2))
    return a @ a.transpose(0, 2, 1) + 0.1 * np.eye(2)


def test_nees_equals_explicit_quadratic_form_and_is_chi2_when_consistent():
    rng = np.random.default_rng(9)
    cov = _random_covariances(rng, N)
    error = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.standard_normal((N, 2)))
    values = nees(error=error, cov=cov)
    for i in range(5):
        assert values[i] == pytest.approx(error[i] @ np.linalg.inv(cov[i]) @ error[i], rel=1e-9)
    assert values.mean() == pytest.approx(2.0, abs=4 * 2 / math.sqrt(N))  # χ²(2): mean 2, sd 2
    assert share_in_bounds(values, dof=2) == pytest.approx(0.95, abs=_tol(0.95))
    overconfident = nees(error=error, cov=cov / 4)  # P four times too small: NEES ~ 4·χ²(2)
    assert share_in_bounds(overconfident, dof=2) < 0.8


def test_nis_of_scalar_innovations_is_the_squared_normalised_innovation():
    rng = np.random.default_rng(10)
    s = rng.uniform(0.5, 2.0, 50)
    nu = rng.normal(0, 1, 50)
    np.testing.assert_allclose(nis(innovation=nu[:, None], cov=s[:, None, None]), nu**2 / s)
    with pytest.raises(ValueError, match="expected vectors"):
        nis(innovation=nu, cov=s)


# --- sections ---------------------------------------------------------------------------------

def test_by_section_cuts_each_trial_and_pools_the_sections():
    """IS = first 30, SS = last 60, DR = the rest; two trials (100 and 95 samples) pooled."""
    a, b = np.arange(100.0), 1000 + np.arange(95.0)
    got = by_section(np.mean, a=[a])
    assert got == {Section.IS: pytest.approx(14.5), Section.DR: pytest.approx(34.5), Section.SS: pytest.approx(69.5)}
    pooled = by_section(lambda x: np.sort(x).tolist(), x=[a, b])
    assert pooled[Section.DR] == [*range(30, 40), *range(1030, 1035)]
    assert len(pooled[Section.IS]) == 60 and len(pooled[Section.SS]) == 120
    mean, std, truth = _draw(11, n=100)
    nll = by_section(gaussian_nll, mean=[mean], std=[std], truth=[truth])
    assert nll[Section.DR] == pytest.approx(gaussian_nll(mean=mean[30:40], std=std[30:40], truth=truth[30:40]))
    with pytest.raises(TypeError):
        by_section(np.mean, a=a)
    with pytest.raises(ValueError, match="more than 90"):
        by_section(np.mean, a=[np.arange(90.0)])


# --- non-finite input, summary ----------------------------------------------------------------

def test_metrics_refuse_non_finite_input_and_summarize_excludes_it_with_a_count():
    mean, std, truth = _draw(12, n=2000)
    std_gap = std.copy()
    std_gap[::10] = np.nan
    with pytest.raises(ValueError, match="200 of 2000"):
        gaussian_nll(mean=mean, std=std_gap, truth=truth)
    with pytest.raises(ValueError, match="std must be > 0"):
        gaussian_crps(mean=mean, std=-std, truth=truth)
    summary = summarize(mean=mean, std=std_gap, truth=truth, name="alpha", unit="deg")
    keep = np.isfinite(std_gap)
    assert (summary.n_steps, summary.n_excluded) == (1800, 200)
    assert summary.nll == gaussian_nll(mean=mean[keep], std=std[keep], truth=truth[keep])
    assert summary.cov1 == sigma_coverage(mean=mean[keep], std=std[keep], truth=truth[keep], n_sigma=1)
    row = summary.to_row()
    assert set(row) == {"alpha_n_steps", "alpha_n_excluded", "alpha_nll", "alpha_crps_deg", "alpha_cov1",
                        "alpha_cov2", "alpha_miscal_area", "alpha_ence", "alpha_sharpness_deg"}
    json.dumps(row)


def test_summary_of_an_output_the_model_does_not_predict_is_nan():
    mean, _, truth = _draw(13, n=100)
    summary = summarize(mean=mean, std=np.full(100, np.nan), truth=truth, name="omega", unit="deg_s")
    assert isinstance(summary, CalibrationSummary)
    assert (summary.n_steps, summary.n_excluded) == (0, 100)
    assert math.isnan(summary.nll) and math.isnan(summary.to_row()["omega_crps_deg_s"])


# --- recalibration ----------------------------------------------------------------------------

def test_variance_scaling_recovers_the_true_sigma_ratio_per_output():
    mean, std, truth = _draw(14, scale=np.array([2.0, 0.5]), outputs=2)
    scaling = VarianceScaling.fit(mean=mean, std=std, truth=truth)
    assert scaling.factors == pytest.approx((2.0, 0.5), rel=0.03)
    m, s, t = _draw(15, scale=np.array([2.0, 0.5]), outputs=2)  # fresh draw
    fixed = scaling.apply(std=s)
    for k in range(2):
        assert sigma_coverage(mean=m[:, k], std=fixed[:, k], truth=t[:, k], n_sigma=1) == pytest.approx(
            0.6827, abs=_tol(0.6827) + 0.01)
    assert scaling.apply(std=np.array([1.0, np.nan])) == pytest.approx([scaling.factors[0], np.nan], nan_ok=True)


def test_isotonic_recalibration_calibrates_a_fresh_draw():
    """Student-t errors (3 dof, scaled ×2): not Gaussian, so no σ scaling can fix every level."""
    def draw(seed):
        rng = np.random.default_rng(seed)
        mean, std = rng.normal(0, 5, N), rng.lognormal(0, 0.5, N)
        return mean, std, mean + 2 * std * rng.standard_t(3, N)

    recal = IsotonicRecalibration.fit(**dict(zip(("mean", "std", "truth"), draw(16))))
    mean, std, truth = draw(17)
    assert miscalibration_area(pit(mean=mean, std=std, truth=truth)) > 0.05
    recal_pit = recal.cdf(mean=mean, std=std, x=truth)
    assert miscalibration_area(recal_pit) <= 0.02
    lo, hi = recal.interval(mean=mean, std=std, level=0.9)
    assert np.mean((truth >= lo) & (truth <= hi)) == pytest.approx(0.9, abs=_tol(0.9) + 0.01)
    np.testing.assert_allclose(recal.cdf(mean=mean[:50], std=std[:50],
                                         x=recal.quantile(mean=mean[:50], std=std[:50], level=0.3)), 0.3, atol=1e-9)


def test_isotonic_equivalent_sigma_of_a_scaled_gaussian_is_the_scale():
    """True σ = (2, 0.5)·σ̂: R(Φ(z)) = Φ(z/c), whose central 68.27 % interval is ±c·σ̂."""
    mean, std, truth = _draw(18, scale=np.array([2.0, 0.5]), outputs=2)
    recal = IsotonicRecalibration.fit(mean=mean, std=std, truth=truth)
    np.testing.assert_allclose(recal.sigma_factors, [2.0, 0.5], rtol=0.04)
    np.testing.assert_allclose(recal.apply(std=std[0]), std[0] * recal.sigma_factors)
    with pytest.raises(ValueError, match="2 outputs"):
        recal.apply(std=std[:, :1])


def test_maps_round_trip_through_json_and_load_map_dispatches_by_kind():
    mean, std, truth = _draw(19, n=500, scale=np.array([1.5, 0.7]), outputs=2)
    for fitted in (VarianceScaling.fit(mean=mean, std=std, truth=truth),
                   IsotonicRecalibration.fit(mean=mean, std=std, truth=truth, n_knots=21)):
        d = json.loads(json.dumps(fitted.to_json_dict()))
        loaded = load_map(d)
        assert type(loaded) is type(fitted) and loaded == fitted
        np.testing.assert_array_equal(loaded.apply(std=std), fitted.apply(std=std))
    with pytest.raises(ValueError, match="unknown recalibration map kind"):
        load_map({"kind": "platt"})
    with pytest.raises(ValueError, match="not a 'isotonic' map"):
        IsotonicRecalibration.from_json_dict({"kind": "variance_scaling", "factors": [1.0]})


# --- PIT-only metrics and the maps' common face ----------------------------------------------

def test_pit_coverage_counts_central_intervals_and_matches_interval_coverage_for_a_gaussian():
    levels = np.array([0.1, 0.5, 0.6827, 0.9545])
    mean, std, truth = _draw(20, scale=1.3)
    np.testing.assert_array_equal(pit_coverage(pit(mean=mean, std=std, truth=truth), levels=levels),
                                  interval_coverage(mean=mean, std=std, truth=truth, levels=levels))
    # by hand: u inside [(1 − p)/2, (1 + p)/2]
    u = np.array([0.5, 0.25, 0.9, 0.99, 0.01, 0.7])
    assert pit_coverage(u, levels=0.6) == pytest.approx(3 / 6)  # 0.5, 0.25, 0.7 lie in [0.2, 0.8]
    with pytest.raises(ValueError, match="in \\[0, 1\\]"):
        pit_coverage(u, levels=1.5)


def test_summarize_pit_agrees_with_summarize_on_a_gaussian_and_leaves_density_metrics_nan():
    mean, std, truth = _draw(21, n=5000, scale=0.8)
    gaussian = summarize(mean=mean, std=std, truth=truth, name="alpha", unit="deg")
    from_pit = summarize_pit(np.r_[pit(mean=mean, std=std, truth=truth), np.nan], name="alpha", unit="deg")
    assert from_pit.cov1 == pytest.approx(gaussian.cov1, abs=1e-12)  # |z| ≤ 1 ⇔ |2Φ(z) − 1| ≤ 2Φ(1) − 1
    assert from_pit.cov2 == pytest.approx(gaussian.cov2, abs=1e-12)
    assert from_pit.miscalibration_area == gaussian.miscalibration_area
    assert (from_pit.n_steps, from_pit.n_excluded) == (5000, 1)
    assert all(math.isnan(v) for v in (from_pit.nll, from_pit.crps, from_pit.ence, from_pit.sharpness))


def test_variance_scaling_cdf_is_the_scaled_normal_cdf_and_both_maps_expose_sigma_factors():
    mean, std, truth = _draw(22, n=2000, scale=np.array([1.4, 0.6]), outputs=2)
    scaling = fit_map(MapKind.VARIANCE_SCALING, mean=mean, std=std, truth=truth)
    assert isinstance(scaling, VarianceScaling) and scaling.n_outputs == 2
    np.testing.assert_allclose(scaling.cdf(mean=mean, std=std, x=truth),
                               stats.norm.cdf(truth, loc=mean, scale=std * np.asarray(scaling.factors)), rtol=1e-12)
    np.testing.assert_array_equal(scaling.sigma_factors, scaling.factors)
    iso = fit_map(MapKind.ISOTONIC, mean=mean, std=std, truth=truth)
    assert isinstance(iso, IsotonicRecalibration)
    for m in (scaling, iso):
        np.testing.assert_allclose(m.apply(std=std), std * m.sigma_factors)


def test_variance_scaling_quantiles_and_intervals_are_the_scaled_gaussians():
    mean, std, _ = _draw(24, n=200, outputs=2)
    scaling = VarianceScaling(factors=(2.0, 0.5))
    for level in (0.6827, 0.9545, 0.3):
        lo, hi = scaling.interval(mean=mean, std=std, level=level)
        want_lo, want_hi = stats.norm.interval(level, loc=mean, scale=std * [2.0, 0.5])
        np.testing.assert_allclose(lo, want_lo, rtol=1e-12)
        np.testing.assert_allclose(hi, want_hi, rtol=1e-12)
    np.testing.assert_allclose(scaling.quantile(mean=mean, std=std, level=0.3),
                               stats.norm.ppf(0.3, loc=mean, scale=std * [2.0, 0.5]), rtol=1e-12)
    with pytest.raises(ValueError, match="level must be in"):
        scaling.interval(mean=mean, std=std, level=1.0)


def _maps():
    mean, std, truth = _draw(23, n=500, scale=np.array([1.5, 0.7]), outputs=2)
    return (IsotonicRecalibration.fit(mean=mean, std=std, truth=truth, n_knots=11), VarianceScaling(factors=(2.0, 3.0)),
            IsotonicRecalibration.fit(mean=mean, std=std, truth=mean + 0.4 * (truth - mean), n_knots=11))


def test_recalibration_round_trips_through_json_with_any_of_the_fusion_maps():
    from calibration import FUSIONS, EstimateSource, Recalibration

    network, ekf, smoother = _maps()
    full = Recalibration(network=network, ekf=ekf, smoother=smoother,
                         record={"method": "isotonic", "n_trials": 3, "fusions": {"smoother": {"lag_s": None}}})
    for recal in (Recalibration(network=network), Recalibration(network=network, ekf=ekf), full):
        d = json.loads(json.dumps(recal.to_json_dict()))
        assert set(d) == {"network", "ekf", "smoother", "record"}
        assert Recalibration.from_json_dict(d) == recal
    assert [full.output_map(e) for e in EstimateSource] == [network, ekf, smoother]
    assert FUSIONS == (EstimateSource.EKF, EstimateSource.SMOOTHER)
    assert full.network_only() == Recalibration(network=network, record=full.record)
    with pytest.raises(ValueError, match="the smoother map must have 2 outputs"):
        Recalibration(network=network, smoother=VarianceScaling(factors=(1.0,)))


def test_a_recalibration_from_before_the_smoother_had_a_map_loads_its_ekf_map_from_fused():
    """The older header: the EKF's map under ``fused``, no smoother key."""
    from calibration import Recalibration

    network, ekf, _ = _maps()
    old = {"network": network.to_json_dict(), "fused": ekf.to_json_dict(), "record": {"method": "isotonic"}}
    loaded = Recalibration.from_json_dict(json.loads(json.dumps(old)))
    assert loaded == Recalibration(network=network, ekf=ekf, record={"method": "isotonic"}) and loaded.smoother is None
    assert Recalibration.from_json_dict({"network": network.to_json_dict(), "fused": None}).ekf is None
    with pytest.raises(ValueError, match="needs the network's map"):
        Recalibration.from_json_dict({"fused": ekf.to_json_dict()})
