"""The offline smoother: on a linear model it is filterpy's RTS smoother and its covariances are
gtsam's Marginals; on whole simulated trials with the bundled model the fixed-lag smoother with a
lag longer than the trial is the batch solve, and every start reaches the same optimum; the
torque pulls a lagging network's angle toward the simulated truth."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from filterpy.kalman import KalmanFilter, rts_smoother

from fusion import linear_solve, trial_factors
from fusion.data.channels import N_CHANNELS, global_index
from fusion.data.sequences import TrialSequence
from fusion.data.timing import DT_S
from fusion.data.trial import Protocol
from fusion.dynamics import PivotModel, PriorParams
from fusion.estimate import Estimate
from fusion.fused import FusionParams, run_fused
from fusion.learned.sensor import predict
from fusion.sim import select_objects, simulate_trial
from fusion.sim.protocols import TrialSpec
from fusion.smoother import STEP_RANGE, Solution, _anderson, _line_search, solve_batch, solve_fixed_lag
from fusion.state_space import EkfConfig, StateSpace
from fusion.torque import TorqueNoise
from fusion.trial_problem import Blocks, TrialProblem

LINEAR = PriorParams(kappa=0.0, beta=0.0, damping=0.8, kappa_std=0, beta_std=0, sigma_alpha=2e-3, sigma_omega=0.05,
                     sigma_kappa_step=0, sigma_beta_step=0, friction_stops=False)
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


def _solve(params: FusionParams, seq: TrialSequence, net: Estimate, *, gate: bool = False) -> Solution:
    return solve_batch(TrialProblem(params, net, seq), gate=gate)


def test_batch_smoother_equals_filterpy_rts_on_a_linear_model():
    seq, net, std = _trial(120)
    params = FusionParams(prior=LINEAR, ekf=EkfConfig(), augmented=False)
    solution = _solve(params, seq, net)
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
    assert solution.converged and solution.iterations <= 3  # linear: the first step is the answer, the next confirm it
    np.testing.assert_allclose(solution.mean, xs_s, rtol=0, atol=1e-9)
    np.testing.assert_allclose(solution.cov, ps_s, rtol=1e-6, atol=1e-14)


def _along(cost0: float, model: float, curvature: float):
    """The blocks at x = 0 of a one-state problem whose step δ = 1 the linear model says lowers the
    cost ``cost0`` by ``model``, and a linearisation whose cost along δ is the quadratic
    cost0 − 2·model·t + curvature·t² (the linear model's: curvature = model)."""
    def blocks(cost: float) -> Blocks:
        return Blocks(start=0, a_prev=np.zeros((1, 1, 1)), a_cur=np.full((1, 1, 1), math.sqrt(2.0 * model)),
                      b=np.array([[math.sqrt(2.0 * cost)]]), choices=None)

    return blocks(cost0), lambda x: blocks(cost0 - 2.0 * model * x[0, 0] + curvature * x[0, 0] ** 2)


@pytest.mark.parametrize(("curvature", "share", "linearisations"),
                         [(1.0, 1.0, 1),  # the cost bends as the model says: the whole step
                          (1.2, 1.0, 1),  # within MODEL_AGREEMENT of it: the whole step
                          (2.0, 0.5, 2),  # twice: Gauss-Newton would land on the far side, as far up
                          (4.0, 0.25, 2),  # the whole step raises the cost: the quadratic's floor
                          (0.5, 2.0, 2)])  # half: the floor is beyond the step, as far as STEP_RANGE lets
def test_the_line_search_lands_on_the_floor_along_the_step(curvature, share, linearisations):
    start, linearise = _along(10.0, 1.0, curvature)
    step, blocks, used = _line_search(np.zeros((1, 1)), start, np.ones((1, 1)), np.zeros((0, 1)), 30, linearise)
    assert step[0, 0] == pytest.approx(share) and used == linearisations
    assert blocks.cost == pytest.approx(10.0 - 2.0 * share + curvature * share**2)


def test_the_mixed_step_lands_on_the_fixed_point_of_an_affine_map():
    """Where Gauss-Newton's steps are an affine map's, x ↦ M·x + c (a linearly converging
    iteration, each step 0.6–0.9 of the last), two earlier steps span its two dimensions and the
    Anderson-mixed step lands on its fixed point, (I − M)⁻¹·c, where the plain steps are still far."""
    m, c = np.array([[0.9, 0.05], [0.0, 0.6]]), np.array([0.3, -0.2])
    x, history = np.zeros((1, 2)), []
    for _ in range(3):
        step = x @ m.T + c - x
        history.append((x, step))
        x = x + step
    fixed = np.linalg.solve(np.eye(2) - m, c)
    assert np.abs(x[0] - fixed).max() > 0.5
    np.testing.assert_allclose(_anderson(history)[0], fixed, rtol=1e-9)
    assert _anderson(history[:1]) is None


def test_the_line_search_gives_up_where_nothing_along_the_step_is_lower():
    start, _ = _along(10.0, 1.0, 1.0)
    tried = []

    def rising(x):
        tried.append(float(x[0, 0]))
        return _along(10.0 + x[0, 0], 1.0, 1.0)[0]

    step, blocks, used = _line_search(np.zeros((1, 1)), start, np.ones((1, 1)), np.zeros((0, 1)), 30, rising)
    assert step is None and blocks is start and used == len(tried)
    assert tried[0] == 1.0 and STEP_RANGE[0] ** 2 <= min(tried) < 2 * STEP_RANGE[0] ** 2  # halved down to a hundredth


def test_the_marginal_covariances_are_gtsams_own():
    """The Bayes net's backward recursion against gtsam.Marginals on the same linear graph."""
    seq, net, _ = _trial(60, seed=3)
    params = FusionParams(prior=CURVED, ekf=EkfConfig(r_inflation=(3.0, 2.0), torque=TORQUE), augmented=True)
    problem = TrialProblem(params, net, seq)
    x = solve_batch(problem).mean
    blocks = problem.linearise(x, gate=True)
    graph = linear_solve.graph(blocks, problem.prior_rows(x[0]))
    _, bayes_net = linear_solve.solve(blocks, problem.prior_rows(x[0]))
    ours = linear_solve.marginal_covariances(bayes_net, problem.dim)
    marginals = gtsam.Marginals(graph, gtsam.VectorValues(bayes_net.optimize()))
    np.testing.assert_allclose(ours, np.array([marginals.marginalCovariance(k) for k in range(problem.steps)]),
                               rtol=1e-8, atol=1e-14)


def _simulated(obj: str, protocol: Protocol, seed: int) -> TrialSequence:
    spec = TrialSpec(obj=select_objects(obj)[0], protocol=protocol, approach_deg=30.0, perturb_deg=0.0, taped=False,
                     seed=seed, goal_deg=60.0)
    return TrialSequence.from_trial(simulate_trial(spec).trial, "pivot")


def _assert_same_trajectory(x: np.ndarray, reference: np.ndarray) -> None:
    """α within 0.01° and ω within 0.1 °/s at every step."""
    np.testing.assert_allclose(np.degrees(x[:, 0]), np.degrees(reference[:, 0]), rtol=0, atol=1e-2)
    np.testing.assert_allclose(np.degrees(x[:, 1]), np.degrees(reference[:, 1]), rtol=0, atol=1e-1)


@pytest.fixture(scope="module")
def bundled():
    from fusion.learned import default_model_path, load

    network, info = load(default_model_path())
    return network, FusionParams.from_checkpoint(info)


@pytest.mark.parametrize("protocol", [Protocol.ROTATE_TO_STOP, Protocol.ANGLE_GOAL])
def test_fixed_lag_with_a_long_lag_is_the_batch_solve_on_a_full_trial(bundled, protocol):
    """The bundled model (torque and all) on a whole simulated trial of an unseen object."""
    network, params = bundled
    seq = _simulated("spray1", protocol, seed=3)
    problem = TrialProblem(params, predict(network, seq).mapped(params.network_map), seq)
    batch, lagged = solve_batch(problem), solve_fixed_lag(problem, lag_s=100.0)
    assert batch.converged and lagged.converged and problem.steps > 100
    # the last window, the whole trial here, is solved as the batch is, from where the lag left it
    _assert_same_trajectory(lagged.mean, batch.mean)
    assert lagged.cost == pytest.approx(batch.cost, rel=1e-4)
    std = np.sqrt(np.diagonal(batch.cov, axis1=1, axis2=2))
    np.testing.assert_allclose(np.sqrt(np.diagonal(lagged.cov, axis1=1, axis2=2)) / std, 1.0, atol=1e-2)


def test_the_fast_path_is_the_custom_factor_graph(bundled):
    """The vectorised rows against gtsam's own nonlinear machinery on the same problem: the same
    cost at the smoothed trajectory, and gtsam's Levenberg–Marquardt, started there on the graph of
    Python CustomFactors with the same held choices, finds nothing better nor elsewhere."""
    network, params = bundled
    seq = _simulated("shampoo", Protocol.ANGLE_GOAL, seed=2)
    problem = TrialProblem(params, predict(network, seq).mapped(params.network_map), seq)
    fast = solve_batch(problem)
    graph = trial_factors.trial_graph(problem, fast.choices)
    assert graph.error(trial_factors.values_of(fast.mean)) == pytest.approx(fast.cost, rel=1e-9)
    lm = gtsam.LevenbergMarquardtParams()
    lm.setRelativeErrorTol(1e-12)
    lm.setAbsoluteErrorTol(1e-14)
    result = gtsam.LevenbergMarquardtOptimizer(graph, trial_factors.values_of(fast.mean), lm).optimize()
    assert graph.error(result) >= fast.cost * (1.0 - 1e-5)
    x = np.array([result.atVector(k) for k in range(problem.steps)])
    np.testing.assert_allclose(np.degrees(x[:, 0]), np.degrees(fast.mean[:, 0]), rtol=0, atol=0.05)
    np.testing.assert_allclose(np.degrees(x[:, 1]), np.degrees(fast.mean[:, 1]), rtol=0, atol=0.5)


def _rts(problem: TrialProblem, ekf: Estimate) -> np.ndarray:
    """The EKF's trajectory (T, dim) with a Rauch–Tung–Striebel pass back over it: its covariances,
    the prior's Jacobians and process noise at its states."""
    n = ekf.cov.shape[1]
    x = problem.initial_guess()
    x[:, :n] = ekf.mean
    predicted, f, _, _ = problem.space.transition_each(x[:-1], problem.inputs[:-1], held=problem.holding[1:])
    q = problem.process_sigma[1:, :n] ** 2
    for k in range(problem.steps - 2, -1, -1):
        p_pred = f[k, :n, :n] @ ekf.cov[k] @ f[k, :n, :n].T + np.diag(q[k])
        gain = ekf.cov[k] @ f[k, :n, :n].T @ np.linalg.inv(p_pred)
        x[k, :n] += gain @ (x[k + 1, :n] - predicted[k, :n])
    return x


def _starts(bundled, protocol: Protocol) -> tuple[TrialProblem, list[np.ndarray]]:
    """A full-length simulated trial of an unseen object and five starts other than the network's
    trajectory: the EKF's, the EKF's with an RTS pass, iSAM2's and our fixed-lag smoother's (1 s
    lag), and two perturbed ones."""
    network, params = bundled
    seq = _simulated("toothpaste", protocol, seed=7)
    problem = TrialProblem(params, predict(network, seq).mapped(params.network_map), seq)
    guess, fused = problem.initial_guess(), run_fused(params, seq, predict(network, seq))
    ekf = guess.copy()
    ekf[:, :fused.mean.shape[1]] = fused.mean
    isam2 = trial_factors.Isam2FixedLag(problem, lag_s=1.0)
    isam2_states = sorted(s for _ in range(problem.steps) for s in isam2.step()) + isam2.finish()
    rng = np.random.default_rng(0)
    perturbed = [guess + rng.normal(0.0, 1.0, guess.shape) * [0.05, 0.2, 10.0, 1.0, 0.02][: problem.dim]
                 for _ in range(2)]
    return problem, [ekf, _rts(problem, fused), np.array([s[1] for s in isam2_states]),
                     solve_fixed_lag(problem, lag_s=1.0).mean, *perturbed]


@pytest.mark.parametrize("protocol", [Protocol.ROTATE_TO_STOP, Protocol.ANGLE_GOAL])
def test_every_start_reaches_the_same_optimum(bundled, protocol):
    """The network's trajectory and the six other starts: the same smoothed α to 0.01° and ω to
    0.1 °/s (a well-posed problem, not a solver's path), though the whitened Jacobian at the optimum
    is badly conditioned (above 10⁶, measured 3·10⁶ and 10⁷), along the gain κ."""
    problem, starts = _starts(bundled, protocol)
    reference = solve_batch(problem)
    assert reference.converged
    prior = problem.prior_rows(reference.mean[0])
    blocks = problem.linearise(reference.mean, gate=True, choices=reference.choices, prior=prior)
    _, singular, vt = np.linalg.svd(linear_solve.graph(blocks, prior).jacobian()[0], full_matrices=False)
    assert singular[0] / singular[-1] > 1e6
    assert (vt[-1].reshape(problem.steps, problem.dim) ** 2).sum(axis=0)[2] > 0.9  # κ (α, ω, κ, β, b_τ)
    for start in starts:
        other = solve_batch(problem, start)
        assert other.converged
        _assert_same_trajectory(other.mean, reference.mean)
        assert other.cost == pytest.approx(reference.cost, rel=1e-3)  # a gate or an R at its threshold may differ


def test_the_clips_branch_chosen_with_a_blend_moves_with_the_state_across_its_boundary():
    """The held choice the batch solve makes after its smooth start: on either side of the clip's
    boundary, beyond the blend's width, it is the clip's own branch; within it, the weight of the
    branch that stops the object ramps with the speed, so the step and its Jacobian move by a
    bounded amount as the state crosses, where the unblended branch jumps (the clip's kink)."""
    space, blend = StateSpace(PivotModel(CURVED), EkfConfig(), phi0_rad=1.2), 0.1
    u = np.tile([25.0, 1.2], (401, 1))  # friction 50 rad/s² against gravity's 14: the object stops
    xs = np.column_stack([np.full(401, 0.3), np.linspace(0.0, 1.5, 401)])  # the boundary lies at ω ≈ 0.6 rad/s
    clipped, f_clipped, stuck, _ = space.transition_each(xs, u)
    blended, f_blended, weight, _ = space.transition_each(xs, u, blend_rad_s=blend)
    free = space.unclipped.step_jacobian_each(xs, u, np.ones(len(xs)))[0]
    margin = np.column_stack([(free[:, 0] - xs[:, 0]) / DT_S, free[:, 1]])  # (α, ω) in rad/s: < 0, the clip holds
    for k in range(2):
        outside = np.abs(margin[:, k]) > blend
        np.testing.assert_array_equal(weight[outside, k], stuck[outside, k])
        np.testing.assert_array_equal(blended[outside, k], clipped[outside, k])
        inside = np.abs(margin[:, k]) < blend / 2
        assert inside.sum() > 10 and np.all((weight[inside, k] > 0.0) & (weight[inside, k] < 1.0))
        jump = np.abs(np.diff(f_clipped[:, k, k])).max()
        assert np.abs(np.diff(f_blended[:, k, k])).max() < 0.2 * jump  # ramped, where the branch jumps by ``jump``


def test_more_lag_means_less_uncertainty():
    seq, net, _ = _trial(60, seed=2)
    params = FusionParams(prior=CURVED, ekf=EkfConfig(), augmented=True)
    problem = TrialProblem(params, net, seq)
    full = solve_batch(problem, gate=False).cov
    ratios = []
    for lag_steps in (2, 5):
        short = solve_fixed_lag(problem, lag_s=lag_steps / 60, gate=False).cov
        assert np.all(short[:, 0, 0] >= full[:, 0, 0] * (1 - 1e-3))  # never surer than the full smoother
        ratios.append(float(np.mean(short[:-lag_steps, 1, 1] / full[:-lag_steps, 1, 1])))
        assert math.isfinite(short.sum())
    assert ratios[0] > ratios[1] > 1.0  # ω gains most from seeing further ahead


def test_the_torque_pulls_a_lagging_network_toward_the_true_angle():
    """A simulated Angle-Goal pivot (the pads' torque from the physics) and a stand-in network that
    sees 0.6 of the motion, as it lags on an object it never saw: the torque's absolute angle
    brings the smoothed α nearer the truth once the object rests."""
    seq = _simulated("earbud", Protocol.ANGLE_GOAL, seed=5)
    truth, n = seq.alpha_true_deg, len(seq.alpha_true_deg)
    net = Estimate.from_degrees(alpha_deg=0.6 * truth, omega_deg_s=0.6 * np.gradient(truth, DT_S),
                                alpha_std_deg=np.full(n, 3.0), omega_std_deg_s=np.full(n, 5.0))
    error = {}
    for torque in (None, TORQUE):
        params = FusionParams(prior=LINEAR, ekf=EkfConfig(r_inflation=(20.0, 10.0), torque=torque), augmented=False)
        means = _solve(params, seq, net).mean
        error[torque] = np.abs(np.degrees(means[:, 0]) - truth)[-30:].mean()
    assert truth[-1] > 40.0 and error[None] > 0.3 * truth[-1]  # it pivoted, and without the torque the lag stays
    assert error[TORQUE] < 0.8 * error[None]
