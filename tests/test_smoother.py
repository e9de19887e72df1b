"""The offline smoother: on a linear model it is filterpy's RTS smoother; with a lag longer than
the trial the fixed-lag smoother is the batch solve, with the pads' torque too; the torque pulls
a lagging network's angle toward the simulated truth."""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import KalmanFilter, rts_smoother

from fusion.data.channels import N_CHANNELS, global_index
from fusion.data.sequences import TrialSequence
from fusion.data.timing import DT_S
from fusion.data.trial import Protocol
from fusion.dynamics import PivotModel, PriorParams
from fusion.state_space import EkfConfig
from fusion.estimate import Estimate
from fusion.fused import FusionParams
from fusion.sim import select_objects, simulate_trial
from fusion.sim.protocols import TrialSpec
from fusion.smoother import TrialGraph, solve_batch, solve_fixed_lag
from fusion.torque import TorqueNoise

LINEAR = PriorParams(kappa=0.0, beta=0.0, damping=0.8, kappa_std=0, beta_std=0, sigma_alpha=2e-3, sigma_omega=0.05,
                     sigma_kappa_step=0, sigma_beta_step=0, falls_only=False)
CURVED = PriorParams(kappa=40.0, beta=2.0, damping=2.0, kappa_std=10.0, beta_std=0.5, sigma_alpha=3e-3,
                     sigma_omega=0.2, sigma_kappa_step=0.5, sigma_beta_step=0.05)
TORQUE = TorqueNoise(sigma_rest=0.05, sigma_per_rad_s=0.015, rho=0.96, share=0.7)


def _trial(n: int, seed: int = 0) -> tuple[TrialSequence, Estimate, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 60
    alpha = 0.2 + 0.5 * t + rng.normal(0, 0.01, n)
    omega = 0.5 + rng.normal(0, 0.05, n)
    std = np.column_stack([rng.uniform(0.7, 1.4, n) * 0.01, rng.uniform(0.7, 1.4, n) * 0.05])  # rad, rad/s
    frames = np.zeros((n, N_CHANNELS), np.float32)
    frames[:, [global_index(0, "gfZ"), global_index(1, "gfZ")]] = 2.0  # 2 N of grip
    phi0 = 0.1
    frames[:, global_index(0, "gtZ")] = 40.0 * np.cos(phi0 + alpha) + rng.normal(0, 1.0, n)  # the pads' torque, N·mm
    seq = TrialSequence(name="t", object_name="x", shape="box", frames=frames, alpha_deg=np.degrees(alpha),
                        omega_deg_s=np.degrees(omega), gripper_cmd=100.0 - np.arange(n), phi0_rad=phi0)
    net = Estimate(mean=np.column_stack([alpha, omega]), cov=std[:, :, None] ** 2 * np.eye(2))
    return seq, net, std


def test_batch_smoother_equals_filterpy_rts_on_a_linear_model():
    seq, net, std = _trial(120)
    params = FusionParams(prior=LINEAR, ekf=EkfConfig(), augmented=False)
    means, covs = solve_batch(TrialGraph(params, net, seq, robust=False))
    model = PivotModel(LINEAR)
    _, a = model.step_jacobian(np.zeros(2), [0.0, 0.0])
    kf = KalmanFilter(dim_x=2, dim_z=2)
    kf.F, kf.H, kf.Q = a, np.eye(2), model.process_noise()
    kf.x, kf.P = model.initial_state().reshape(2, 1), model.initial_covariance()
    xs, ps = [], []
    z = net.mean
    for k in range(len(z)):
        if k:
            kf.predict()
        kf.update(z[k].reshape(2, 1), R=np.diag(std[k] ** 2))
        xs.append(kf.x.ravel().copy())
        ps.append(kf.P.copy())
    xs_s, ps_s, _, _ = rts_smoother(np.array(xs), np.array(ps), np.array([a] * len(z)), np.array([kf.Q] * len(z)))
    np.testing.assert_allclose(means, xs_s, rtol=0, atol=1e-6)
    np.testing.assert_allclose(covs, ps_s, rtol=1e-5, atol=1e-12)


def test_fixed_lag_with_a_long_lag_equals_the_batch_solve():
    seq, net, _ = _trial(40, seed=1)
    params = FusionParams(prior=CURVED, ekf=EkfConfig(r_inflation=(3.0, 2.0)), augmented=True)
    graph = TrialGraph(params, net, seq, robust=True)
    batch_means, batch_covs = solve_batch(graph)
    lag_means, lag_covs = solve_fixed_lag(graph, lag_s=100.0)
    np.testing.assert_allclose(lag_means, batch_means, rtol=1e-5, atol=1e-5)  # κ is weakly observed: flat optimum
    np.testing.assert_allclose(lag_covs, batch_covs, rtol=1e-4, atol=1e-10)


def test_fixed_lag_with_a_long_lag_equals_the_batch_solve_with_the_torque():
    seq, net, _ = _trial(40, seed=4)
    params = FusionParams(prior=CURVED, ekf=EkfConfig(r_inflation=(3.0, 2.0), torque=TORQUE), augmented=True)
    graph = TrialGraph(params, net, seq, robust=True)
    assert sum(len(v) for v in graph.variables) == 40 + 40 - params.ekf.hold_samples  # offsets after the reference
    batch_means, batch_covs = solve_batch(graph)
    lag_means, lag_covs = solve_fixed_lag(graph, lag_s=100.0)
    np.testing.assert_allclose(lag_means, batch_means, rtol=1e-5, atol=1e-5)
    std = np.sqrt(np.diagonal(batch_covs, axis1=1, axis2=2))
    scale = std[:, :, None] * std[:, None, :]  # the α–κ terms are tiny beside κ's variance: compare correlations
    np.testing.assert_allclose(lag_covs / scale, batch_covs / scale, rtol=0, atol=1e-4)


def test_more_lag_means_less_uncertainty():
    seq, net, _ = _trial(60, seed=2)
    params = FusionParams(prior=CURVED, ekf=EkfConfig(), augmented=True)
    graph = TrialGraph(params, net, seq, robust=False)
    _, full = solve_batch(graph)
    ratios = []
    for lag_steps in (2, 5):
        _, short = solve_fixed_lag(graph, lag_s=lag_steps / 60)
        assert np.all(short[:, 0, 0] >= full[:, 0, 0] * (1 - 1e-3))  # never surer than the full smoother
        ratios.append(float(np.mean(short[:-lag_steps, 1, 1] / full[:-lag_steps, 1, 1])))
        assert math.isfinite(short.sum())
    assert ratios[0] > ratios[1] > 1.0  # ω gains most from seeing further ahead


def test_the_torque_pulls_a_lagging_network_toward_the_true_angle():
    """A simulated Angle-Goal pivot (the pads' torque from the physics) and a stand-in network that
    sees 0.6 of the motion, as it lags on an object it never saw: the torque's absolute angle
    brings the smoothed α nearer the truth once the object rests."""
    spec = TrialSpec(obj=select_objects("earbud")[0], protocol=Protocol.ANGLE_GOAL, approach_deg=30.0, perturb_deg=0.0,
                     taped=False, seed=5, goal_deg=60.0)
    seq = TrialSequence.from_trial(simulate_trial(spec).trial, "pivot")
    truth, n = seq.alpha_true_deg, len(seq.alpha_true_deg)
    net = Estimate.from_degrees(alpha_deg=0.6 * truth, omega_deg_s=0.6 * np.gradient(truth, DT_S),
                                alpha_std_deg=np.full(n, 3.0), omega_std_deg_s=np.full(n, 5.0))
    error = {}
    for torque in (None, TORQUE):
        params = FusionParams(prior=LINEAR, ekf=EkfConfig(r_inflation=(20.0, 10.0), torque=torque), augmented=False)
        means, _ = solve_batch(TrialGraph(params, net, seq, robust=False))
        error[torque] = np.abs(np.degrees(means[:, 0]) - truth)[-30:].mean()
    assert truth[-1] > 40.0 and error[None] > 0.3 * truth[-1]  # it pivoted, and without the torque the lag stays
    # Measured on approach-30° pivots of earbud, shampoo and spray1 (seeds 5, 6): 0.69–0.75 of the
    # error without the torque (a Gauss-Markov offset absorbs part of the ratio's pull at rest).
    assert error[TORQUE] < 0.8 * error[None]
