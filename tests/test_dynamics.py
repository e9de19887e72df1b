"""The dynamics prior: casadi's Jacobian against finite differences, RK4 against scipy's solver,
batch simulation against stepping, and identification recovering known constants."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from fusion.data.timing import DT_S
from fusion.dynamics import PivotModel, PivotRecord, PriorParams, identify

PARAMS = PriorParams(kappa=60.0, beta=4.0, damping=1.5, kappa_std=10.0, beta_std=1.0, sigma_alpha=1e-3,
                     sigma_omega=0.05, sigma_kappa_step=0.5, sigma_beta_step=0.1)


@pytest.mark.parametrize("augmented", [False, True])
@pytest.mark.parametrize("swings", [False, True])
def test_jacobian_matches_central_differences(augmented, swings):
    model = PivotModel(dataclasses.replace(PARAMS, swings=swings), augmented=augmented)
    rng = np.random.default_rng(0)
    for _ in range(5):
        speed = rng.uniform(-5, -0.2) if swings and rng.random() < 0.5 else rng.uniform(0, 5)
        x = model.initial_state() + np.r_[rng.uniform(0, 1.5), speed, [0.0] * (model.n - 2)]
        if augmented:
            x[2:] += rng.normal(0, [5, 0.5])
        u = np.array([rng.uniform(0, 8), rng.uniform(-0.6, 0.6)])
        _, f = model.step_jacobian(x, u)
        eps = 1e-6
        numeric = np.column_stack([(model.step(x + eps * e, u) - model.step(x - eps * e, u)) / (2 * eps)
                                   for e in np.eye(model.n)])
        np.testing.assert_allclose(f, numeric, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("friction_stops", [False, True])
@pytest.mark.parametrize("swings", [False, True])
def test_the_compiled_jacobian_over_many_states_is_the_one_step_jacobian(friction_stops, swings):
    """The step's Jacobian mapped over a window (the smoother's linearisation, compiled to machine
    code where a C compiler is found) against casadi's virtual machine, one state at a time."""
    model = PivotModel(dataclasses.replace(PARAMS, friction_stops=friction_stops, swings=swings), augmented=True)
    rng = np.random.default_rng(4)
    xs = np.column_stack([rng.uniform(-0.2, 1.5, 20), rng.uniform(-1, 5, 20), rng.normal(60, 5, 20), rng.normal(4, 1, 20)])
    us = np.column_stack([rng.uniform(0, 8, 20), rng.uniform(-0.6, 0.6, 20)])
    x_next, f = model.step_jacobian_each(xs, us)
    for x, u, x1, f1 in zip(xs, us, x_next, f):
        one_x, one_f = model.step_jacobian(x, u)
        np.testing.assert_allclose(x1, one_x, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(f1, one_f, rtol=1e-13, atol=1e-13)


def test_the_step_along_a_held_direction_is_the_step_where_it_is_the_states_own():
    """What the smoother holds while it iterates: friction's direction given, the step (and its
    Jacobian) is the state's own where the direction is its own, and the other branch where not."""
    model = PivotModel(dataclasses.replace(PARAMS, swings=True))
    xs = np.array([[0.5, 2.0], [2.0, -1.5], [1.2, 0.0], [2.5, 0.0]])
    us = np.tile([3.0, 0.0], (len(xs), 1))
    own = model.direction(xs, us)
    np.testing.assert_array_equal(own, [1.0, -1.0, 1.0, -1.0])  # at rest: the side gravity pulls to
    auto, f_auto = model.step_jacobian_each(xs, us)
    along, f_along = model.step_jacobian_each(xs, us, own)
    np.testing.assert_allclose(along, auto, rtol=0, atol=1e-15)
    np.testing.assert_allclose(f_along, f_auto, rtol=0, atol=1e-15)
    free = PivotModel(dataclasses.replace(PARAMS, swings=True, friction_stops=False))  # the unclipped step
    (one,), (other,) = (free.step_jacobian_each(xs[:1], us[:1], d)[0] for d in (own[:1], -own[:1]))
    assert other[1] - one[1] == pytest.approx(2 * DT_S * PARAMS.beta * us[0, 0], rel=0.05)  # friction pushing it on


@pytest.mark.parametrize("augmented", [False, True])
def test_the_regularised_step_is_the_sliding_step_away_from_rest_and_creeps_where_friction_holds(augmented):
    """The smoother's smooth stand-in: sliding well above the speed scale v, tanh(ω/v) is the sign
    and the step (RK4 on finer sub-steps) is the clipped prior's, either way; where static friction
    beats gravity the object, started at rest, creeps at a speed of order v instead of staying; and
    its Jacobian is the derivative of its step (central differences)."""
    model = PivotModel(dataclasses.replace(PARAMS, swings=True), augmented=augmented)
    gains = [PARAMS.kappa, PARAMS.beta] if augmented else []
    xs = np.array([[0.4, 3.0, *gains], [2.6, -2.5, *gains]])
    us = np.array([[2.0, 0.0], [2.0, 0.0]])
    sliding, _ = model.regularised_step_jacobian_each(xs, us, 1e-3)
    np.testing.assert_allclose(sliding, model.simulate_each(xs, us), rtol=0, atol=1e-6)  # RK4 on 2 or 4 sub-steps
    v, held = 0.5, np.array([[0.0, 0.0, *gains]])
    u = np.array([[PARAMS.kappa / PARAMS.beta * 1.5, 0.0]])  # friction 1.5× gravity at α = 0
    x = held
    for _ in range(60):
        x, _ = model.regularised_step_jacobian_each(x, u, v)
    assert 0.3 * v < x[0, 1] < v  # creeping at ≈ v·atanh(2/3), where gravity alone would have reached 60 rad/s
    eps, (_, f) = 1e-6, model.regularised_step_jacobian_each(xs, us, 0.5)
    for e in np.eye(model.n):
        numeric = (model.regularised_step_jacobian_each(xs + eps * e, us, 0.5)[0]
                   - model.regularised_step_jacobian_each(xs - eps * e, us, 0.5)[0]) / (2 * eps)
        np.testing.assert_allclose(f @ e, numeric, rtol=1e-6, atol=1e-7)


def test_one_step_matches_an_accurate_ode_solution():
    model = PivotModel(PARAMS)
    x0, u = np.array([0.2, 3.0]), np.array([2.5, 0.3])

    def ode(_t, x):
        return [x[1], PARAMS.kappa * math.cos(u[1] + x[0]) - PARAMS.beta * u[0] - PARAMS.damping * x[1]]

    ref = solve_ivp(ode, (0.0, DT_S), x0, rtol=1e-12, atol=1e-12).y[:, -1]
    np.testing.assert_allclose(model.step(x0, u), ref, rtol=0, atol=1e-7)


def test_a_swinging_prior_swings_back_past_the_vertical_and_friction_holds_it_either_side():
    """Friction opposes the motion either way (``swings``): one step of a back swing against an
    accurate solution of ω̇ = κ·cos φ + N·(β + γ·s(|ω|)) − c·ω; released at rest past the vertical
    where gravity beats static friction the object swings back, where it does not (either side of
    the vertical) it stays; the falls-only prior stops past the vertical and stays."""
    params = dataclasses.replace(PARAMS, gamma=3.0, omega_c=1.5, swings=True)
    model, falls_only = PivotModel(params), PivotModel(dataclasses.replace(params, swings=False))
    x0, u = np.array([2.0, -3.0]), np.array([2.5, 0.0])  # φ = 115°, swinging back at 172 °/s

    def ode(_t, x):
        return [x[1], params.kappa * math.cos(u[1] + x[0]) + u[0] * (params.beta + params.gamma * (1 - math.exp(x[1] / 1.5)))
                - params.damping * x[1]]

    ref = solve_ivp(ode, (0.0, DT_S), x0, rtol=1e-12, atol=1e-12).y[:, -1]
    np.testing.assert_allclose(model.step(x0, u), ref, rtol=0, atol=1e-7)
    beyond = np.array([2.0, 0.0])  # κ·|cos φ| = 25 rad/s²
    weak, strong = 25.0 / params.beta * np.array([0.5, 1.5])  # grip forces whose static friction is below / above it
    swing = model.simulate(beyond, np.tile([weak, 0.0], (30, 1)))
    assert swing[:, 1].min() < -0.5 and swing[-1, 0] < beyond[0] - 0.05
    for start in (beyond, np.array([math.pi - 2.0, 0.0])):  # the same |cos φ| either side
        np.testing.assert_allclose(model.simulate(start, np.tile([strong, 0.0], (30, 1))), np.tile(start, (30, 1)))
    np.testing.assert_allclose(falls_only.simulate(beyond, np.tile([weak, 0.0], (30, 1))), np.tile(beyond, (30, 1)))


def test_batch_simulation_equals_stepping():
    model = PivotModel(PARAMS, augmented=True)
    rng = np.random.default_rng(1)
    inputs = np.column_stack([rng.uniform(0, 6, 50), np.full(50, -0.2)])
    x, stepped = model.initial_state(), []
    for u in inputs:
        x = model.step(x, u)
        stepped.append(x)
    np.testing.assert_allclose(model.simulate(model.initial_state(), inputs), np.array(stepped), rtol=1e-12, atol=1e-12)
    states = np.array(stepped)
    np.testing.assert_allclose(model.simulate_each(states, inputs), np.array([model.step(s, u) for s, u in zip(states, inputs)]),
                               rtol=1e-12, atol=1e-12)


def test_identification_recovers_known_constants():
    """Trials generated by the prior itself (grip opened in steps) give back its constants."""
    truth = PriorParams(kappa=50.0, beta=5.0, damping=2.0, kappa_std=0, beta_std=0, sigma_alpha=0, sigma_omega=0,
                        sigma_kappa_step=0, sigma_beta_step=0)
    rng = np.random.default_rng(2)
    records = []
    for _ in range(6):
        phi0 = rng.uniform(-0.5, 0.5)
        hold = 1.2 * truth.kappa * math.cos(phi0) / truth.beta
        force = np.concatenate([np.full(30, hold), np.linspace(0.8, 0.3, 90) * hold, np.full(60, 3 * hold)])
        x, states = np.zeros(2), []
        model = PivotModel(truth)
        for n in force:
            states.append(x)
            x = model.step(x, [n, phi0])
            x[1] = max(x[1], 0.0)
        states = np.array(states)
        records.append(PivotRecord(alpha_rad=states[:, 0], omega_rad_s=states[:, 1], normal_n=force, phi0_rad=phi0))
    fitted = identify(records)
    assert fitted.kappa == pytest.approx(truth.kappa, rel=0.05)
    assert fitted.beta == pytest.approx(truth.beta, rel=0.05)
    assert fitted.damping == pytest.approx(truth.damping, rel=0.2, abs=0.3)
    assert fitted.sigma_omega < 0.05  # the model explains its own trajectories


def test_identification_recovers_the_constants_of_falls_that_swing_back():
    """Falls past the vertical that swing back and forth (the grip loose throughout): friction
    opposes the motion both ways, and the fit gives back the swinging prior's constants."""
    truth = PriorParams(kappa=50.0, beta=5.0, damping=2.0, kappa_std=0, beta_std=0, sigma_alpha=0, sigma_omega=0,
                        sigma_kappa_step=0, sigma_beta_step=0, swings=True)
    rng = np.random.default_rng(5)
    records = []
    for _ in range(6):
        phi0 = rng.uniform(-0.3, 0.3)
        force = np.full(240, 0.15 * truth.kappa / truth.beta)
        states = PivotModel(truth).simulate(np.zeros(2), np.stack([force, np.full(240, phi0)], axis=1))
        states = np.vstack([np.zeros(2), states[:-1]])
        assert (states[:, 1] < -0.5).any()  # it swings back
        records.append(PivotRecord(alpha_rad=states[:, 0], omega_rad_s=states[:, 1], normal_n=force, phi0_rad=phi0))
    fitted = identify(records)
    assert fitted.swings
    assert fitted.kappa == pytest.approx(truth.kappa, rel=0.05)
    assert fitted.beta == pytest.approx(truth.beta, rel=0.05)
    assert fitted.sigma_omega < 0.05


def test_a_checkpoint_fitted_before_the_swinging_prior_loads_its_falls_only_prior():
    """Checkpoints store the prior's fields; those written before ``swings`` name the clip
    ``falls_only`` and have no ``swings``: they load as the prior they were fitted with."""
    old = {k: v for k, v in PARAMS.to_json_dict().items() if k not in ("friction_stops", "swings")}
    for clip in (True, False):
        loaded = PriorParams.from_json_dict({**old, "falls_only": clip})
        assert loaded == dataclasses.replace(PARAMS, friction_stops=clip, swings=False)
    assert PriorParams.from_json_dict(dataclasses.replace(PARAMS, swings=True).to_json_dict()).swings


def test_identification_needs_moving_trials():
    still = PivotRecord(alpha_rad=np.zeros(100), omega_rad_s=np.zeros(100), normal_n=np.ones(100), phi0_rad=0.0)
    with pytest.raises(ValueError, match="at least 3 trials"):
        identify([still] * 5)


def test_acceleration_jacobian_matches_central_differences():
    """ω̇ and its Jacobian (what the risk-aware controller conditions the gains with), with the
    speed-strengthening friction term switched on."""
    import dataclasses

    model = PivotModel(dataclasses.replace(PARAMS, gamma=3.0, omega_c=1.5), augmented=True)
    rng = np.random.default_rng(1)
    for _ in range(5):
        x = np.r_[rng.uniform(0, 1.5), rng.uniform(0.2, 5), 60.0 + rng.normal(0, 5), 4.0 + rng.normal(0, 0.5)]
        u = [rng.uniform(0, 8), rng.uniform(-0.6, 0.6)]
        a, h = model.acceleration_jacobian(x, u)
        eps = 1e-6
        numeric = [(model.acceleration_jacobian(x + eps * e, u)[0] - model.acceleration_jacobian(x - eps * e, u)[0])
                   / (2 * eps) for e in np.eye(4)]
        np.testing.assert_allclose(h, numeric, rtol=1e-6, atol=1e-6)
        s = 1 - math.exp(-x[1] / 1.5)
        assert a == pytest.approx(x[2] * math.cos(u[1] + x[0]) - u[0] * (x[3] + 3.0 * s) - PARAMS.damping * x[1])


def test_final_states_of_many_starts_equal_simulating_each():
    model = PivotModel(PARAMS, augmented=True)
    rng = np.random.default_rng(3)
    starts = np.c_[rng.uniform(0, 1, (7, 2)), 60.0 + rng.normal(0, 5, 7), 4.0 + rng.normal(0, 0.5, 7)]
    inputs = np.c_[np.linspace(2.0, 6.0, 50), np.full(50, 0.2)]
    expected = np.array([model.simulate(x, inputs)[-1] for x in starts])
    np.testing.assert_allclose(model.simulate_final(starts, inputs), expected, rtol=1e-12, atol=1e-12)
