"""The EKF against filterpy's linear KalmanFilter, its constraints, gating, the
measured R inflation, the prior-fit fallback, and the streaming fused estimator against the logged-trial run."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from filterpy.kalman import KalmanFilter
from scipy.stats import chi2

from fusion.data.channels import N_CHANNELS, global_index
from fusion.data.sequences import TrialSequence
from fusion.disagreement import DisagreementFloor
from fusion.dynamics import PivotModel, PriorParams
from fusion.ekf import PivotEkf, PriorFallback, PriorFitMonitor
from fusion.estimate import Estimate
from fusion.fused import FusedEstimator, FusionParams, run_fused
from fusion.learned import ModelConfig, ModelKind, build, predict
from fusion.learned.evaluate import NEES_BOUND_95
from fusion.noise import measure_bias, measure_fast_inflation, measure_inflation
from fusion.smoother import run_smoothed
from fusion.state_space import (
    ALPHA_VARIANCE_BOUND,
    FAST_SPEED_DEG_S,
    Correlation,
    EkfConfig,
    StateSpace,
    bounded_angle_covariance,
)
from fusion.torque import TorqueNoise

LINEAR = PriorParams(kappa=0.0, beta=0.0, damping=0.8, kappa_std=0, beta_std=0, sigma_alpha=2e-3, sigma_omega=0.05,
                     sigma_kappa_step=0, sigma_beta_step=0, friction_stops=False)
NO_GATE = EkfConfig(gate_nis=1e12)


def _net(alpha_deg: float, omega_deg_s: float, alpha_var: float, omega_var: float) -> Estimate:
    """A network estimate from degrees and variances in deg², (deg/s)²."""
    return Estimate.from_degrees(alpha_deg=alpha_deg, omega_deg_s=omega_deg_s, alpha_std_deg=math.sqrt(alpha_var),
                                 omega_std_deg_s=math.sqrt(omega_var))


def _measurements(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 60
    alpha = 0.2 + 0.5 * t + rng.normal(0, 0.01, n)  # rad, inside [0, π], rising
    omega = 0.5 + rng.normal(0, 0.05, n)  # rad/s, positive
    var = np.column_stack([rng.uniform(0.5, 2, n) * 1e-4, rng.uniform(0.5, 2, n) * 2.5e-3])
    return alpha, omega, var


def _filter_covariance(ekf: PivotEkf, est: Estimate) -> np.ndarray:
    """The filter's own P of the estimate's states (what filterpy's KF carries): the estimate differs
    from it only by the disagreement floor it adds to α's variance (≥ 0)."""
    n = len(est.mean)
    p = ekf.kf.P[:n, :n]
    extra = est.cov - p
    assert extra[0, 0] >= 0.0 and not extra.ravel()[1:].any()
    return p


def test_ekf_equals_filterpy_kalman_filter_on_a_linear_model():
    """No gravity and no friction: the prior is linear, so our EKF must be filterpy's KF exactly."""
    model = PivotModel(LINEAR)
    alpha, omega, var = _measurements(200)
    ekf, bare = PivotEkf(model, NO_GATE, phi0_rad=0.0), PivotEkf(model, NO_GATE, phi0_rad=0.0, floor=False)
    _, a = model.step_jacobian(np.zeros(2), [0.0, 0.0])
    kf = KalmanFilter(dim_x=2, dim_z=2)
    kf.F, kf.H, kf.Q = a, np.eye(2), model.process_noise()
    kf.x, kf.P = np.zeros((2, 1)), model.initial_covariance()
    for k in range(len(alpha)):
        net = Estimate(mean=np.array([alpha[k], omega[k]]), cov=np.diag(var[k]))
        got = ekf.step(net, normal_n=1.0, gripper_cmd=100.0 - k)  # the grip only opens: no zero-velocity updates
        without_floor = bare.step(net, normal_n=1.0, gripper_cmd=100.0 - k)
        if k:
            kf.predict()
        kf.update(np.array([[alpha[k]], [omega[k]]]), R=np.diag(var[k]))
        np.testing.assert_allclose(got.mean, kf.x.ravel(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(_filter_covariance(ekf, got), kf.P, rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(without_floor.cov, kf.P, rtol=1e-6, atol=1e-12)


def test_an_estimate_without_omega_variance_is_a_one_row_update_as_filterpy_makes_it():
    """An α-only network's estimate (ω variance NaN, ω a finite difference) updates α alone; its ω
    value never enters, however wrong."""
    model = PivotModel(LINEAR)
    ekf = PivotEkf(model, NO_GATE, phi0_rad=0.0)
    _, a = model.step_jacobian(np.zeros(2), [0.0, 0.0])
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F, kf.H, kf.Q = a, np.array([[1.0, 0.0]]), model.process_noise()
    kf.x, kf.P = np.zeros((2, 1)), model.initial_covariance()
    alpha, omega, var = _measurements(100, seed=2)
    for k in range(len(alpha)):
        net = Estimate(mean=np.array([alpha[k], 50.0 * omega[k]]), cov=np.diag([var[k, 0], np.nan]))
        got = ekf.step(net, normal_n=1.0, gripper_cmd=100.0 - k)
        if k:
            kf.predict()
        kf.update(np.array([[alpha[k]]]), R=np.array([[var[k, 0]]]))
        np.testing.assert_allclose(got.mean, kf.x.ravel(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(_filter_covariance(ekf, got), kf.P, rtol=1e-6, atol=1e-12)
        assert math.isfinite(got.nis)


def test_gating_rejects_an_outlier_and_a_dropped_frame_only_predicts():
    model = PivotModel(LINEAR)
    ekf = PivotEkf(model, EkfConfig(), phi0_rad=0.0)
    for k in range(30):
        est = ekf.step(_net(0.0, 0.0, 0.01, 1.0), normal_n=1, gripper_cmd=50 - k)
    outlier = ekf.step(_net(90.0, 0.0, 0.01, 1.0), normal_n=1, gripper_cmd=10)
    assert outlier.gated and abs(outlier.alpha_deg) < 1.0
    dropped = ekf.step(None, normal_n=1, gripper_cmd=9)
    assert math.isnan(dropped.nis) and not dropped.gated
    assert dropped.cov[0, 0] > est.cov[0, 0]  # predict-only: the covariance grows


def test_an_angle_variance_beyond_its_range_is_bounded_keeping_the_correlations():
    """Both fusions' estimates: where α's variance exceeds the most an angle in [0, π] can have, it
    is that bound, the correlations are kept and the covariance stays positive semi-definite;
    elsewhere nothing changes."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(4, 3, 3))
    cov = a @ a.transpose(0, 2, 1) + 0.1 * np.eye(3)
    cov[:2] *= np.array([20.0, 0.01])[:, None, None]  # the first over the bound, the second far inside
    bounded = bounded_angle_covariance(cov)
    over = cov[:, 0, 0] > ALPHA_VARIANCE_BOUND
    assert over[0] and not over[1]
    np.testing.assert_allclose(bounded[over, 0, 0], ALPHA_VARIANCE_BOUND)
    np.testing.assert_array_equal(bounded[~over], cov[~over])
    np.testing.assert_array_equal(bounded[:, 1:, 1:], cov[:, 1:, 1:])

    def correlation(c):
        d = np.sqrt(np.diagonal(c, axis1=-2, axis2=-1))
        return c / (d[..., :, None] * d[..., None, :])

    np.testing.assert_allclose(correlation(bounded), correlation(cov), rtol=1e-12)
    assert np.linalg.eigvalsh(bounded).min() > 0.0
    inside = cov[1]
    assert bounded_angle_covariance(inside) is inside  # one frame's, within the bound: as it was


def test_constraints_keep_the_object_falling_and_in_range():
    model = PivotModel(LINEAR)
    ekf = PivotEkf(model, NO_GATE, phi0_rad=0.0)
    for k in range(60):
        est = ekf.step(_net(-5.0, -30.0, 1.0, 25.0), normal_n=1, gripper_cmd=-k)
    assert est.omega_deg_s > -2.0 and est.alpha_deg > -0.5


def test_a_constraint_moves_the_mean_to_its_bound_and_leaves_the_covariance():
    """A state pushed below α = 0 and ω = 0 is moved into the bounds (α to 0 within the
    constraint's σ; ω to 0 first, then up with α through their correlation), and the covariance is
    what it was: a bound is not a measurement of where the object is."""
    ekf = PivotEkf(PivotModel(LINEAR), NO_GATE, phi0_rad=0.0)
    ekf.kf.x = np.array([[-0.2], [-0.5]])
    ekf.kf.P = np.array([[0.04, 0.01], [0.01, 0.09]])
    before = ekf.kf.P.copy()
    ekf._constrain()
    alpha, omega = ekf.kf.x.ravel()
    assert alpha == pytest.approx(0.0, abs=1e-4) and 0.0 <= omega < 0.1
    np.testing.assert_array_equal(ekf.kf.P, before)


def test_a_slide_the_prior_says_friction_holds_still_reaches_omega_and_the_gains():
    """The prior clips ω at 0, where its derivative is 0; the covariance must follow the unclipped
    step (central differences here), or the network's ω could never raise the estimate."""
    holding = PriorParams(kappa=5.0, beta=10.0, damping=0.5, kappa_std=2.0, beta_std=4.0, sigma_alpha=1e-3,
                          sigma_omega=0.02, sigma_kappa_step=0.01, sigma_beta_step=0.01)
    model = PivotModel(holding, augmented=True)
    free = PivotModel(dataclasses.replace(holding, friction_stops=False), augmented=True)
    ekf = PivotEkf(model, EkfConfig(), phi0_rad=0.0)
    omega = 0.2  # rad/s, while the prior's own gains say the object is held (κ − β·N < 0)
    for k in range(60):
        x, p = ekf.kf.x.ravel().copy(), ekf.kf.P.copy()
        est = ekf.step(_net(math.degrees(omega * k / 60), math.degrees(omega), 0.25, 4.0), normal_n=1.0,
                       gripper_cmd=100.0 - k)
        if k == 1:
            u, h = [1.0, 0.0], 1e-6
            f = np.column_stack([(free.step(x + h * e, u) - free.step(x - h * e, u)) / (2 * h) for e in np.eye(4)])
            np.testing.assert_allclose(ekf.kf.P_prior, f @ p @ f.T + model.process_noise(), rtol=1e-5, atol=1e-12)
    assert est.omega_deg_s > 0.5 * math.degrees(omega)
    assert est.mean[3] < holding.beta - holding.beta_std  # the slide says friction is weaker than the prior's


def test_zero_velocity_update_while_the_grip_holds():
    model = PivotModel(LINEAR)
    held, loose = (PivotEkf(model, NO_GATE, phi0_rad=0.0) for _ in range(2))
    for k in range(40):
        a = held.step(_net(0, 10.0, 1, 400), normal_n=5, gripper_cmd=200)
        b = loose.step(_net(0, 10.0, 1, 400), normal_n=5, gripper_cmd=200 - k)
    assert abs(a.omega_deg_s) < 1.0 < abs(b.omega_deg_s)


def test_a_network_drifting_while_the_grip_holds_moves_neither_fusion():
    """In the starting hold the object is still (ω = 0 measured, α and ω without the prior's
    noise): a network drifting away moves neither the EKF's α nor the smoother's; let go, it does."""
    n = 60
    drift = np.r_[np.linspace(0.0, 10.0, 30), np.full(n - 30, 10.0)]
    frames = np.zeros((n, N_CHANNELS), np.float32)
    frames[:, global_index(0, "gfZ")] = frames[:, global_index(1, "gfZ")] = 5.0
    seq = TrialSequence(name="t", object_name="x", shape="box", frames=frames, alpha_deg=np.zeros(n),
                        omega_deg_s=np.zeros(n), gripper_cmd=np.r_[np.full(30, 200.0), np.full(n - 30, 190.0)],
                        phi0_rad=0.3)
    net = Estimate.from_degrees(alpha_deg=drift, omega_deg_s=np.gradient(drift) * 60.0, alpha_std_deg=np.ones(n),
                                omega_std_deg_s=np.full(n, 10.0))
    params = FusionParams(prior=PriorParams(kappa=40.0, beta=3.0, damping=2.0, kappa_std=10.0, beta_std=1.0,
                                            sigma_alpha=3e-3, sigma_omega=0.2, sigma_kappa_step=0.5,
                                            sigma_beta_step=0.1), ekf=EkfConfig(r_inflation=(4.0, 2.0)))
    opening = dataclasses.replace(seq, gripper_cmd=200.0 - np.arange(n))
    for run in (run_fused, run_smoothed):
        held, loose = run(params, seq, net), run(params, opening, net)
        assert np.abs(held.alpha_deg[:30]).max() < 0.5 < 3.0 < loose.alpha_deg[29]
        assert held.alpha_deg[-1] > 3.0


def test_measured_inflation_of_an_ar1_error():
    """For AR(1) errors with coefficient ρ the integrated autocorrelation is (1 + ρ)/(1 − ρ)."""
    rng = np.random.default_rng(3)
    rho, errors = 0.8, []
    for _ in range(50):
        e = np.zeros(400)
        for k in range(1, 400):
            e[k] = rho * e[k - 1] + rng.normal()
        errors.append(e)
    sigmas = [np.full(400, 1 / math.sqrt(1 - rho**2))] * 50
    assert measure_inflation(errors, sigmas) == pytest.approx((1 + rho) / (1 - rho), rel=0.1)
    white = [rng.normal(size=400) for _ in range(50)]
    assert measure_inflation(white, [np.ones(400)] * 50) == pytest.approx(1.0, abs=0.1)


def _ar1(rng: np.random.Generator, rho: float, n: int) -> np.ndarray:
    """n samples of a unit-variance AR(1) with coefficient ρ."""
    e = np.zeros(n)
    e[0] = rng.normal()
    for k in range(1, n):
        e[k] = rho * e[k - 1] + rng.normal(0.0, math.sqrt(1 - rho**2))
    return e


def test_fast_inflation_is_measured_on_the_fast_runs_alone():
    """Trials that sit still with a slowly drifting error (AR(1), ρ = 0.99) and then turn fast with
    an error of ρ = 0.5: over the fast runs, the integrated autocorrelation is (1 + ρ)/(1 − ρ) = 3,
    where over whole trials it is the still part's; a trial that never turns fast adds no run."""
    rng = np.random.default_rng(8)
    errors, omegas = [], []
    for _ in range(40):
        errors.append(np.r_[_ar1(rng, 0.99, 300), _ar1(rng, 0.5, 300)])
        omegas.append(np.r_[np.zeros(300), np.full(300, FAST_SPEED_DEG_S + 1.0)])
    sigmas = [np.ones(600)] * 40
    assert measure_fast_inflation(errors, sigmas, omegas) == pytest.approx(3.0, rel=0.1)
    assert measure_inflation(errors, sigmas) > 30.0
    assert measure_fast_inflation(errors, sigmas, [-w for w in omegas]) == pytest.approx(3.0, rel=0.1)  # |ω|
    slow = [np.full(600, FAST_SPEED_DEG_S)] * 40  # at the threshold is not above it
    assert measure_fast_inflation(errors, sigmas, slow) is None


def test_the_network_r_takes_the_fast_inflation_at_the_states_own_speed():
    """R = σ̂²·r_inflation_fast where the state's |ω| exceeds fast_speed_deg_s, σ̂²·r_inflation
    elsewhere; without a fast inflation, r_inflation at every speed. The JSON round trip keeps
    it, and a header written before it existed reads as None."""
    config = EkfConfig(r_inflation=(100.0, 30.0), r_inflation_fast=(10.0, 15.0), fast_speed_deg_s=60.0)
    variance = np.array([[0.01, 0.04]] * 4)
    x = np.zeros((4, 2))
    x[:, 1] = np.radians([0.0, 59.0, 61.0, -61.0])
    expected = variance * np.array([[100.0, 30.0], [100.0, 30.0], [10.0, 15.0], [10.0, 15.0]])
    space = StateSpace(PivotModel(LINEAR), config, phi0_rad=0.3)
    np.testing.assert_allclose(space.network(x, np.zeros((4, 2)), variance).variance, expected)
    plain = StateSpace(PivotModel(LINEAR), dataclasses.replace(config, r_inflation_fast=None), phi0_rad=0.3)
    np.testing.assert_allclose(plain.network(x, np.zeros((4, 2)), variance).variance, variance * [100.0, 30.0])
    params = FusionParams(prior=LINEAR, ekf=config, augmented=False)
    assert FusionParams.from_json_dict(params.to_json_dict()).ekf == config
    old = params.to_json_dict()
    del old["ekf"]["r_inflation_fast"]
    assert FusionParams.from_json_dict(old).ekf.r_inflation_fast is None


def test_streaming_fused_estimator_equals_the_logged_trial_run():
    torch.manual_seed(0)
    net = build(ModelConfig(kind=ModelKind.RSE_LSTM, hidden=8, layers=1, dropout=0.0, head=(8,))).eval()
    rng = np.random.default_rng(4)
    n = 80
    frames = rng.standard_normal((n, N_CHANNELS)).astype(np.float32)
    seq = TrialSequence(name="t", object_name="x", shape="box", frames=frames, alpha_deg=np.zeros(n),
                        omega_deg_s=np.zeros(n), gripper_cmd=np.r_[np.full(30, 200.0), np.full(50, 190.0)], phi0_rad=0.1)
    params = FusionParams(prior=PriorParams(kappa=40.0, beta=3.0, damping=2.0, kappa_std=10.0, beta_std=1.0,
                                            sigma_alpha=3e-3, sigma_omega=0.2, sigma_kappa_step=0.5,
                                            sigma_beta_step=0.1), ekf=EkfConfig(r_inflation=(4.0, 2.0)))
    logged = run_fused(params, seq, predict(net, seq))
    online = FusedEstimator(net, params, phi0_rad=0.1)
    steps = [online.step(f, gripper_cmd=c) for f, c in zip(frames, seq.gripper_cmd)]
    np.testing.assert_allclose([s.alpha_deg for s in steps], logged.alpha_deg, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose([s.omega_std_deg_s for s in steps], logged.omega_std_deg_s, rtol=1e-4)


def test_measured_bias_of_an_ar1_plus_white_error():
    """A share s of AR(1) with coefficient ρ, the rest white: measure_bias returns (ρ, s)."""
    rng = np.random.default_rng(5)
    rho, share, errors = 0.95, 0.7, []
    for _ in range(60):
        b = np.zeros(500)
        for k in range(1, 500):
            b[k] = rho * b[k - 1] + rng.normal(0, math.sqrt(1 - rho**2))
        errors.append(math.sqrt(share) * b + math.sqrt(1 - share) * rng.normal(size=500))
    got_rho, got_share = measure_bias(errors, [np.ones(500)] * 60)
    assert got_rho == pytest.approx(rho, abs=0.01)
    assert got_share == pytest.approx(share, abs=0.05)
    assert measure_bias([rng.normal(size=500) for _ in range(20)], [np.ones(500)] * 20)[1] < 0.05


def test_bias_state_ekf_equals_filterpy_on_the_augmented_linear_system():
    """With error states z = x + b + v, b ← ρ·b + w, the filter is a linear KF on [α, ω, b_α, b_ω]."""
    model = PivotModel(LINEAR)
    rho, share = (0.97, 0.9), (0.8, 0.6)
    sigma = np.array([0.01, 0.05])  # constant network σ̂ (rad, rad/s), so the reference's Q is constant
    config = EkfConfig(correlation=Correlation.BIAS, bias_rho=rho, bias_share=share, gate_nis=1e12)
    ekf = PivotEkf(model, config, phi0_rad=0.0)
    _, a = model.step_jacobian(np.zeros(2), [0.0, 0.0])
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.F = np.block([[a, np.zeros((2, 2))], [np.zeros((2, 2)), np.diag(rho)]])
    kf.H = np.hstack([np.eye(2), np.eye(2)])
    kf.Q = np.diag(np.r_[np.diag(model.process_noise()), (1 - np.square(rho)) * np.array(share) * sigma**2])
    kf.R = np.diag((1 - np.array(share)) * sigma**2)
    kf.x = np.zeros((4, 1))
    kf.P = np.diag(np.r_[np.diag(model.initial_covariance()), np.array(share) * sigma**2])
    alpha, omega, _ = _measurements(150, seed=6)
    for k in range(150):
        got = ekf.step(Estimate(mean=np.array([alpha[k], omega[k]]), cov=np.diag(sigma**2)), normal_n=1.0,
                       gripper_cmd=100.0 - k)
        if k:
            kf.predict()
        kf.update(np.array([[alpha[k]], [omega[k]]]))
        np.testing.assert_allclose(got.mean, kf.x[:2, 0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(_filter_covariance(ekf, got), kf.P[:2, :2], rtol=1e-6, atol=1e-12)


def test_a_corrupt_frame_online_is_a_predict_only_step_not_a_crash():
    torch.manual_seed(1)
    net = build(ModelConfig(kind=ModelKind.RSE_LSTM, hidden=8, layers=1, dropout=0.0, head=(8,))).eval()
    params = FusionParams(prior=LINEAR, ekf=EkfConfig(), augmented=False)
    online = FusedEstimator(net, params, phi0_rad=0.0)
    frames = np.random.default_rng(8).standard_normal((20, N_CHANNELS))
    for k, f in enumerate(frames[:10]):
        before = online.step(f, gripper_cmd=100 - k)
    bad = frames[10].copy()
    bad[5] = np.nan
    fused = online.step(bad, gripper_cmd=90)
    assert fused.network is None and math.isnan(fused.nis) and fused.cov[0, 0] > before.cov[0, 0]
    fused = online.step(frames[11], gripper_cmd=89)
    assert fused.network is not None and math.isfinite(fused.alpha_deg)
    with pytest.raises(ValueError, match="142 channels"):
        online.step(np.zeros(100), gripper_cmd=88)


# --- the prior-fit fallback ------------------------------------------------------------------

# a confident prior that says friction holds the object (κ = 0, β·N brakes it), on a trial where it slides
HOLDS = PriorParams(kappa=0.0, beta=2.0, damping=0.0, kappa_std=0, beta_std=0, sigma_alpha=1e-4, sigma_omega=1e-3,
                    sigma_kappa_step=0, sigma_beta_step=0)
SLIDE_RAD_S = 0.8
NETWORK_SIGMA = (math.radians(1.0), math.radians(5.0))  # the network's σ̂ of α, ω (rad, rad/s), honest here


def _slide(fallback, *, n: int = 240, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(α error (deg), NEES, gated) per frame of the EKF with the ``HOLDS`` prior on a steady slide
    at ``SLIDE_RAD_S``, measured by a network that is right within its σ̂."""
    rng = np.random.default_rng(seed)
    ekf = PivotEkf(PivotModel(HOLDS), EkfConfig(), phi0_rad=0.0, fallback=fallback)
    errors, nees, gated = [], [], []
    for k in range(n):
        truth = np.array([SLIDE_RAD_S * k / 60, SLIDE_RAD_S])
        z = truth + rng.normal(0.0, NETWORK_SIGMA)
        est = ekf.step(Estimate(mean=z, cov=np.diag(np.square(NETWORK_SIGMA))), normal_n=1.0, gripper_cmd=100.0 - k)
        e = est.mean - truth
        errors.append(math.degrees(e[0]))
        nees.append(float(e @ np.linalg.solve(est.cov, e)))
        gated.append(est.gated)
    return np.array(errors), np.array(nees), np.array(gated)


def test_a_wrong_prior_locks_the_network_out_without_the_fallback():
    """The old behaviour: every update gated, the estimate the prior's, its covariance blind to it."""
    errors, nees, gated = _slide(None)
    assert gated.all()
    assert abs(errors[-1]) > 0.9 * math.degrees(SLIDE_RAD_S * 239 / 60)  # the prior's "held still"
    assert np.mean(nees <= NEES_BOUND_95) < 0.05


def test_with_the_fallback_the_ekf_follows_the_network_and_its_covariance_covers_the_error():
    fallback = PriorFallback()
    errors, nees, gated = _slide(fallback)
    settled = slice(2 * fallback.window_samples, None)  # the test needs a full window, then the filter catches up
    sigma_deg = math.degrees(NETWORK_SIGMA[0])
    assert np.mean(np.abs(errors[settled])) < 2.0 * sigma_deg
    assert np.max(np.abs(errors[settled])) < 5.0 * sigma_deg
    assert np.mean(gated[settled]) < 0.25
    assert np.mean(nees[settled] <= NEES_BOUND_95) > 0.75


def test_the_fallback_never_triggers_on_a_consistent_trial():
    """A trial drawn from the filter's own model (a damped slide, measurements with their stated
    variance): the EKF with the fallback is the one without it to the last bit, and filterpy's KF, and the
    disagreement floor adds nothing on nearly every frame (5 % of them at most)."""
    model = PivotModel(dataclasses.replace(LINEAR, sigma_alpha=1e-4, sigma_omega=1e-3))
    rng = np.random.default_rng(11)
    q, r = model.process_noise(), np.diag([1e-4, 2.5e-3])
    x = np.array([0.3, 0.4])  # rad, rad/s: a slide under way, ω > 0 throughout (no constraint applies)
    with_fallback, without = PivotEkf(model, NO_GATE, phi0_rad=0.0), PivotEkf(model, NO_GATE, phi0_rad=0.0, fallback=None)
    for ekf in (with_fallback, without):
        ekf.kf.x = x.reshape(-1, 1).copy()
    _, a = model.step_jacobian(np.zeros(2), [0.0, 0.0])
    kf = KalmanFilter(dim_x=2, dim_z=2)
    kf.F, kf.H, kf.Q, kf.x, kf.P = a, np.eye(2), q, x.reshape(-1, 1).copy(), model.initial_covariance()
    floored = 0
    for k in range(300):
        if k:
            x = a @ x + rng.multivariate_normal(np.zeros(2), q)
            kf.predict()
        net = Estimate(mean=x + rng.multivariate_normal(np.zeros(2), r), cov=r)
        got = with_fallback.step(net, normal_n=1.0, gripper_cmd=100.0 - k)
        plain = without.step(net, normal_n=1.0, gripper_cmd=100.0 - k)
        kf.update(net.mean.reshape(-1, 1), R=r)
        np.testing.assert_array_equal(got.mean, plain.mean)
        np.testing.assert_array_equal(got.cov, plain.cov)
        np.testing.assert_allclose(got.mean, kf.x.ravel(), rtol=0, atol=1e-9)
        floored += got.cov[0, 0] > _filter_covariance(with_fallback, got)[0, 0]
    assert not with_fallback._fit.failing
    assert floored <= 15, floored  # the network agrees with the state within their variances: no floor


def test_the_fit_test_needs_half_the_window_beyond_its_bound_and_then_holds_for_the_trial():
    fallback = PriorFallback(window_samples=4)
    monitor = PriorFitMonitor(fallback)
    bound = chi2.ppf(fallback.probability, 1)
    one = {"prior_cov": np.zeros((1, 1)), "frame_var": np.ones(1)}  # ν = y²
    far, near = np.array([10.0 * math.sqrt(bound)]), np.array([0.99 * math.sqrt(bound)])
    assert monitor.inflation(residual=np.array([1e3]), **one)[0] == 0.0  # one outlier: the NIS gate's
    for _ in range(8):  # just inside the bound: fits
        assert monitor.inflation(residual=near, **one)[0] == 0.0
    assert monitor.inflation(residual=far, **one)[0] == 0.0  # one of the last four beyond the bound
    assert monitor.inflation(residual=far, **one)[0] == 0.0  # two: not more than half
    extra = monitor.inflation(residual=far, **one)
    assert monitor.failing and extra[0] == pytest.approx(100.0 * bound - 1.0)  # y² − R₁ − H·P⁻·Hᵀ
    assert monitor.inflation(residual=np.array([0.5]), **one)[0] == 0.0  # y² ≤ R₁: nothing to add
    assert monitor.failing


def test_frames_the_torque_confirms_do_not_count_against_the_prior():
    """A network that disagrees with a prior the torque ratio agrees with is the one in error:
    such frames never fail the fit test; the same residuals unconfirmed do, at half the window."""
    fallback = PriorFallback(window_samples=4)
    confirmed, unconfirmed = PriorFitMonitor(fallback), PriorFitMonitor(fallback)
    one = {"residual": np.array([10.0 * math.sqrt(chi2.ppf(fallback.probability, 1))]),
           "prior_cov": np.zeros((1, 1)), "frame_var": np.ones(1)}
    for _ in range(8):
        assert confirmed.inflation(**one, confirmed=True)[0] == 0.0
        unconfirmed.inflation(**one)
    assert not confirmed.failing and unconfirmed.failing


# --- the disagreement floor --------------------------------------------------------------------

def test_disagreement_is_each_sources_squared_gap_and_its_expected_variance():
    noise = TorqueNoise(sigma_rest=0.05, sigma_per_rad_s=0.02, rho=0.9, share=0.6)
    phi0, p_alpha = 0.3, 1e-4
    space = StateSpace(PivotModel(LINEAR), EkfConfig(torque=noise), phi0_rad=phi0)
    x = np.zeros(space.dim)
    x[:2] = 0.2, 0.5  # the state: α 0.2 rad at 0.5 rad/s
    ratio = math.cos(phi0 + 0.5) / math.cos(phi0)  # the ratio of the object at 0.5 rad
    gap2, variance = space.disagreement(x, p_alpha, 0.25, 4e-4, np.array(ratio))
    slope = math.sin(phi0 + 0.2) / math.cos(phi0)
    np.testing.assert_allclose(gap2, [0.05**2, 0.3**2])
    np.testing.assert_allclose(variance, [4e-4 + p_alpha, (0.05**2 + (0.02 * 0.5) ** 2) / slope**2 + p_alpha])
    gap2, variance = space.disagreement(x, p_alpha, math.nan, math.nan, np.array(math.nan))
    assert np.isnan(gap2).all() and np.isnan(variance).all()  # neither source measured


def test_the_floor_is_a_sources_mean_excess_where_its_window_fails_the_chi2_test():
    nan = math.nan
    agreeing = DisagreementFloor(window_samples=4)
    assert all(agreeing.add(np.array([1.0, 0.5]), np.array([1.0, 1.0])) == 0.0 for _ in range(10))  # ≤ χ² quantile
    floor = DisagreementFloor(window_samples=4)
    assert floor.add(np.array([9.0, nan]), np.array([1.0, nan])) == pytest.approx(8.0)  # 9 > χ²₁ 3.84: 9 − 1
    assert floor.add(np.array([9.0, 30.0]), np.array([1.0, 2.0])) == pytest.approx(28.0)  # the larger source's
    assert floor.add(np.array([0.0, nan]), np.array([1.0, nan])) == pytest.approx(28.0)  # the ratio: one frame
    assert floor.add(np.array([0.0, nan]), np.array([1.0, nan])) == pytest.approx(28.0)
    # the first frame left: the network's window 9, 0, 0, 0 sums to 9 ≤ χ²₄ 9.49; the ratio's still 30 − 2
    assert floor.add(np.array([0.0, nan]), np.array([1.0, nan])) == pytest.approx(28.0)
    assert floor.add(np.array([0.0, nan]), np.array([1.0, nan])) == 0.0  # and now the ratio's frame has left
