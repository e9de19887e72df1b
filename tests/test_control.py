"""Grip control: Algorithm 1 step by step, the risk-aware stop against a case with a closed-form
answer, the close pipeline measured against the simulated servo it came from, and the closed
loop end to end in the simulator (oracle and the bundled fused estimator)."""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np
import pytest
from scipy.stats import norm

from calibration import IsotonicRecalibration
from fusion.cli.main import main
from fusion.control import GripAction, PaperController, PaperControllerParams
from fusion.control.close_pipeline import ClosePipeline, measure
from fusion.control.estimators import EstimatorKind, OracleEstimator, make_estimator
from fusion.control.loop import ControlLoop, Policy, PolicyKind
from fusion.control.rest_forecast import RestPredictor
from fusion.control.risk_aware import RiskAwareController, RiskAwareParams
from fusion.data.gripper_counts import MAX_COUNT
from fusion.data.timing import DT_S
from fusion.data.trial import Protocol
from fusion.data.trialfile import read_trial
from fusion.dynamics import PivotModel, PriorParams
from fusion.estimate import Estimate
from fusion.sim import SimConfig, sampled_trials, select_objects, simulate_trial
from fusion.sim.closed_loop import simulate_closed_loop
from fusion.sim.objects import ObjectSpec, Shape
from fusion.sim.tactile import TactileSensorModel
from fusion.studies.control import FORECAST_QUANTILES, ControlSetup, control_specs, run_pair, score, score_by_approach
from fusion.studies.parallel import Backend

PIPELINE = ClosePipeline(dead_time_s=0.5, force_rate_n_s=4.0, close_to_rest_s=0.8)
# Pure friction from the force ramp: ω̇ = −β·N(t), N = 0 until the dead time, then rising at r.
RAMP_ONLY = PriorParams(kappa=0.0, beta=2.0, damping=0.0, kappa_std=1e-9, beta_std=1e-9, sigma_alpha=0, sigma_omega=0,
                        sigma_kappa_step=0, sigma_beta_step=0)


def test_algorithm_1_step_by_step():
    """A scripted estimate sequence: opening one count after each t_wait while slow, holding while
    fast, closing once α + d·ω reaches the goal less ε — each decision worked out by hand."""
    p = PaperControllerParams()  # ε 1°, ω_min 20 °/s, t_wait 0.75 s, d 0.83 s
    c = PaperController(goal_deg=45.0, start_s=0.0, params=p)
    script = [  # (t, α, ω, expected)
        (0.5, 0.0, 0.0, GripAction.HOLD),  # slow, but t_wait has not passed
        (0.8, 0.0, 0.0, GripAction.OPEN_ONE),  # 0.8 − 0 > 0.75
        (1.0, 0.0, 5.0, GripAction.HOLD),  # slow, last opening 0.2 s ago
        (1.6, 0.1, 5.0, GripAction.OPEN_ONE),  # 1.6 − 0.8 > 0.75
        (1.7, 5.0, 30.0, GripAction.HOLD),  # fast: α_F = 5 + 24.9 = 29.9 < 44
        (1.9, 19.0, 30.0, GripAction.HOLD),  # α_F = 43.9 < 44
        (2.0, 19.2, 30.0, GripAction.CLOSE),  # α_F = 44.1 ≥ 44
    ]
    for t, a, w, expected in script:
        assert c.decide(t_s=t, alpha_deg=a, omega_deg_s=w) is expected, (t, a, w)


def _ramp_rest(alpha0: float, omega0: float) -> tuple[float, float]:
    """Closed form for RAMP_ONLY (rad, rad/s): ω falls as β·r·τ²/2 after the dead time T, so it stops
    after τ = √(2ω₀/(βr)) having travelled ω₀·T + ⅔·ω₀·τ; d(travel)/dω₀ = T + τ."""
    tau = math.sqrt(2 * omega0 / (RAMP_ONLY.beta * PIPELINE.force_rate_n_s))
    return alpha0 + omega0 * PIPELINE.dead_time_s + 2.0 / 3.0 * omega0 * tau, PIPELINE.dead_time_s + tau


def _estimate(alpha_deg: float, omega_deg_s: float, *, sd_alpha_deg: float, sd_omega_deg_s: float) -> Estimate:
    state = np.array([math.radians(alpha_deg), math.radians(omega_deg_s), RAMP_ONLY.kappa, RAMP_ONLY.beta])
    cov = np.diag([math.radians(sd_alpha_deg) ** 2, math.radians(sd_omega_deg_s) ** 2, 1e-18, 1e-18])
    return Estimate(mean=state, cov=cov)


def test_rest_prediction_against_the_closed_form():
    predictor = RestPredictor(RAMP_ONLY, PIPELINE, phi0_rad=0.0, still_deg_s=5.0)
    est = _estimate(10.0, 40.0, sd_alpha_deg=0.5, sd_omega_deg_s=2.0)
    forecast = predictor.predict(est, normal_n=0.0, accel=0.0, accel_var=1.0)
    mean, std = forecast.mean_deg, forecast.std_deg
    rest, slope = _ramp_rest(math.radians(10.0), math.radians(40.0))
    assert mean == pytest.approx(math.degrees(rest), abs=0.3)  # 60 Hz sampling of the ramp
    assert std == pytest.approx(math.hypot(0.5, slope * 2.0), rel=0.05)
    # held still: closing cannot move it, so it rests where it is
    still = _estimate(10.0, 0.0, sd_alpha_deg=0.5, sd_omega_deg_s=2.0)
    held = predictor.predict(still, normal_n=0.0, accel=0.0, accel_var=1.0)
    assert (held.mean_deg, held.std_deg) == pytest.approx((10.0, 0.5))


@pytest.mark.parametrize("risk", [0.05, 0.3, 0.8])
@pytest.mark.parametrize("widened", [1.0, 2.0])
def test_chance_constraint_stops_at_the_tick_the_closed_form_says(risk, widened):
    """Constant ω: the rest forecast's overshoot probability, half a frame ahead, reaches the risk
    where μ + ω·Δt/2 + z·σ' = goal + ε, z = Φ⁻¹(1 − risk) — an α we can compute — and the
    controller must close on the first tick past it. σ' = σ without a calibration map; with an
    isotonic map fitted on errors twice the forecast's σ, σ' = 2σ."""
    params = RiskAwareParams(overshoot_risk=risk)
    goal, omega, sd_a, sd_w = 50.0, 40.0, 0.5, 2.0
    rest, slope = _ramp_rest(0.0, math.radians(omega))
    travel = math.degrees(rest)
    step = omega / 60.0
    sigma = math.hypot(sd_a, slope * sd_w)
    alpha_stop = goal + params.epsilon_deg - travel - step / 2 - norm.ppf(1 - risk) * widened * sigma
    errors = widened * norm.ppf((np.arange(20000) + 0.5) / 20000)  # standardised errors of spread `widened`
    calibration = None if widened == 1.0 else IsotonicRecalibration.fit(mean=np.zeros_like(errors),
                                                                        std=np.ones_like(errors), truth=errors)
    c = RiskAwareController(goal_deg=goal, start_s=0.0, params=params, calibration=calibration,
                            predictor=RestPredictor(RAMP_ONLY, PIPELINE, phi0_rad=0.0, still_deg_s=params.still_deg_s))
    alphas = np.arange(0.0, goal, step)
    actions = [c.decide(t_s=k / 60.0, estimate=_estimate(a, omega, sd_alpha_deg=sd_a, sd_omega_deg_s=sd_w), normal_n=0.0)
               for k, a in enumerate(alphas)]
    first = actions.index(GripAction.CLOSE)
    assert alphas[first] >= alpha_stop - 0.3 and alphas[first] - step < alpha_stop + 0.3
    assert all(a is GripAction.HOLD for a in actions[:first])  # fast: never opens


def test_a_slide_slower_than_omega_min_is_predicted_once_it_has_moved():
    """At 10 °/s (below ω_min) the paper's rule never counts the slide; once the estimate has moved
    ``arm_travel_deg`` the rest prediction does, and the close comes the closed-form travel before
    the goal instead of at it."""
    goal, omega = 20.0, 10.0
    travel = math.degrees(_ramp_rest(0.0, math.radians(omega))[0])
    alphas = np.arange(0.0, goal + 5.0, omega / 60.0)
    closes = {}
    for arm in (RiskAwareParams().arm_travel_deg, math.inf):
        params = RiskAwareParams(arm_travel_deg=arm)
        c = RiskAwareController(goal_deg=goal, start_s=0.0, params=params,
                                predictor=RestPredictor(RAMP_ONLY, PIPELINE, phi0_rad=0.0, still_deg_s=params.still_deg_s))
        actions = [c.decide(t_s=k / 60.0, estimate=_estimate(a, omega, sd_alpha_deg=0.5, sd_omega_deg_s=1.0), normal_n=0.0)
                   for k, a in enumerate(alphas)]
        closes[arm] = alphas[actions.index(GripAction.CLOSE)]
    step = omega / 60.0
    assert goal + 1.0 - travel <= closes[RiskAwareParams().arm_travel_deg] < goal + 1.0 - travel + step + 0.3
    assert goal + 1.0 <= closes[math.inf] < goal + 1.0 + step


@pytest.mark.parametrize("risk", [0.05, 0.1])
def test_a_creep_is_taken_only_when_it_keeps_to_the_risk(risk):
    """After a stop below the goal the controller re-opens only if the stop rule would not already
    stop a slide re-started there at the first slide's speed (15 °/s, as its estimates said): that
    slide's rest has the closed form, so from a rest 1° below the boundary where its overshoot
    probability is the risk it creeps, and from 1° above it finishes. (The first slide's σ of 12°
    makes it stop well short.) A confident slide that lands near the goal finishes with its close."""
    params = RiskAwareParams(overshoot_risk=risk)
    predictor = RestPredictor(RAMP_ONLY, PIPELINE, phi0_rad=0.0, still_deg_s=params.still_deg_s)
    goal, omega, sd_a, sd_w = 40.0, 15.0, 0.2, 1.0
    travel, slope = _ramp_rest(0.0, math.radians(omega))
    boundary = goal + params.epsilon_deg - math.degrees(travel) - norm.ppf(1 - risk) * math.hypot(sd_a, slope * sd_w)
    for rest, creeps in ((boundary - 1.0, True), (boundary + 1.0, False)):
        c = RiskAwareController(goal_deg=goal, start_s=0.0, params=params, predictor=predictor)
        t, action = 0.0, None
        for a in np.arange(0.0, goal, omega / 60):  # the first slide, stopped when the forecast says so
            action = c.decide(t_s=t, estimate=_estimate(a, omega, sd_alpha_deg=12.0, sd_omega_deg_s=sd_w), normal_n=0.0)
            t += 1 / 60
            if action is GripAction.CLOSE:
                break
        assert action is GripAction.CLOSE and not c.finished and a < rest
        for _ in range(120):  # settled at rest, 2 s
            action = c.decide(t_s=t, estimate=_estimate(rest, 0.0, sd_alpha_deg=sd_a, sd_omega_deg_s=sd_w), normal_n=0.0)
            t += 1 / 60
            if action is not GripAction.HOLD:
                break
        assert (action, c.finished) == ((GripAction.REOPEN, False) if creeps else (GripAction.HOLD, True))
    confident = RiskAwareController(goal_deg=goal, start_s=0.0, params=params, predictor=predictor)
    for k, a in enumerate(np.arange(0.0, goal, 0.5)):
        if confident.decide(t_s=k / 60, estimate=_estimate(a, 30.0, sd_alpha_deg=0.2, sd_omega_deg_s=1.0),
                            normal_n=0.0) is GripAction.CLOSE:
            break
    assert confident.finished


def test_a_brake_goes_out_once_per_dead_time_and_only_while_the_close_is_further_away():
    """At 30 °/s (above ``brake_above_deg_s``) from 0° towards a 60° goal: a brake on the first
    frame, none while it is on its way (a dead time), the next a dead time later, and none once a
    close a dead time from now would rest at the goal (the forecast's closed form plus ω·T); the
    close itself comes on the same frame as without braking. Never without ``brake_above_deg_s``."""
    goal, omega = 60.0, 30.0
    travel = math.degrees(_ramp_rest(0.0, math.radians(omega))[0])
    actions = {}
    for brake in (None, 25.0):
        params = RiskAwareParams(brake_above_deg_s=brake)
        c = RiskAwareController(goal_deg=goal, start_s=0.0, params=params,
                                predictor=RestPredictor(RAMP_ONLY, PIPELINE, phi0_rad=0.0, still_deg_s=params.still_deg_s))
        actions[brake] = []
        for k, a in enumerate(np.arange(0.0, goal, omega / 60.0)):
            actions[brake].append(c.decide(t_s=k / 60.0, estimate=_estimate(a, omega, sd_alpha_deg=0.2, sd_omega_deg_s=1.0),
                                           normal_n=0.0))
            if actions[brake][-1] is GripAction.CLOSE:
                break
    assert GripAction.BRAKE not in actions[None]
    braked = actions[25.0]
    assert braked.index(GripAction.CLOSE) == actions[None].index(GripAction.CLOSE)
    frames = [k for k, a in enumerate(braked) if a is GripAction.BRAKE]
    dead_frames = PIPELINE.dead_time_s * 60.0
    assert frames[0] == 0 and all(dead_frames <= b - a < dead_frames + 1 for a, b in zip(frames, frames[1:]))
    last_allowed = (goal - travel - omega * PIPELINE.dead_time_s) / (omega / 60.0)  # the frame after which none may go
    assert frames[-1] < last_allowed <= frames[-1] + dead_frames + 1


def test_close_pipeline_measured_from_the_simulated_servo():
    """Measured from Angle-Goal trials: the dead time no shorter than the rig's close path and the
    servo's reaction (the numbers the simulator was built with) and spread as its jitter, the rise
    set by the jaw speed and the press stiffness, the plateau the gripper's force setting."""
    config = SimConfig()
    objects = select_objects("toothpaste,spray1,magnet")
    specs = sampled_trials(objects, [Protocol.ANGLE_GOAL], n_trials=12, seed=3)
    pipeline = measure(o.trial for o in map(simulate_trial, specs) if o.valid)
    g = config.gripper
    jitter = math.hypot(g.command_latency_jitter_s, g.close_path_jitter_s)
    assert pipeline.dead_time_s >= g.command_latency_s + g.close_path_s + g.reaction_s - 2 * jitter
    assert pipeline.dead_time_s < pipeline.close_to_rest_s
    stiffness = [TactileSensorModel(o, config.tactile, np.random.default_rng(0)).press_model().stiffness(g.force_limit_n / 2)
                 for o in objects]
    # At 60 Hz the rise spans about two samples, in which the jaws are still accelerating to full
    # speed (150 mm/s after 37 ms): the fitted rate lies below the press stiffness times full speed.
    assert min(stiffness) * g.speed_mm_s / 4 < pipeline.force_rate_n_s < max(stiffness) * g.speed_mm_s
    assert pipeline.force_limit_n == pytest.approx(g.force_limit_n, rel=0.1)  # the measured gfZ: noise and tare
    # the dead time's spread from close to close is the simulated path's jitter (12 closes: a loose bound)
    assert 0.4 * jitter < pipeline.dead_time_std_s < 2.0 * jitter
    assert 0.0 < pipeline.force_rate_std_n_s < pipeline.force_rate_n_s
    assert ClosePipeline.from_json_dict(pipeline.to_json_dict()) == pipeline


def test_the_predicted_force_stops_at_the_measured_limit():
    pipeline = dataclasses.replace(PIPELINE, force_limit_n=6.0)
    force = pipeline.force_after_close(3.0, 200)
    assert force.max() == 6.0 and force[0] == 3.0
    assert np.all(np.diff(force) >= 0)
    assert PIPELINE.force_after_close(3.0, 200).max() > 6.0  # no measured limit: the ramp goes on


def test_measuring_needs_closed_trials():
    with pytest.raises(ValueError, match="at least 3 Angle-Goal trials"):
        measure([])


@pytest.fixture(scope="module")
def setup():
    from fusion.control.close_pipeline import default_pipeline_path
    from fusion.fused import FusionParams
    from fusion.learned import default_model_path, load
    from fusion.learned.checkpoint import default_mlp_path
    from fusion.learned.threads import one_thread

    one_thread()
    network, info = load(default_model_path())
    mlp, _ = load(default_mlp_path())
    return ControlSetup(network=network, params=FusionParams.from_json_dict(info.fusion), mlp=mlp,
                        pipeline=ClosePipeline.load(default_pipeline_path()))


@pytest.mark.parametrize("estimator,policy", [(EstimatorKind.ORACLE, PolicyKind.PAPER),
                                              (EstimatorKind.ORACLE, PolicyKind.RISK_AWARE),
                                              (EstimatorKind.FUSED, PolicyKind.PAPER)])
def test_closed_loop_smoke_on_one_object(setup, estimator, policy):
    specs = control_specs(select_objects("toothpaste"), goals=[40.0], approaches=[0.0], seed=5)
    (out,) = run_pair(setup, specs, estimator=estimator, policy=policy)
    trial = out.outcome.trial
    assert not out.failed, out.reason
    assert trial.tactile.shape == (trial.n_samples, 142)
    assert all(len(v) == trial.n_samples for v in trial.extra.values())
    assert trial.meta.events["close_cmd_s"] > trial.meta.events["loosen_s"]
    assert 0.0 < out.rest_deg < 180.0
    if estimator is EstimatorKind.ORACLE:  # the truth in the loop must land near the goal
        assert out.te_deg < 10.0
    row = score([out], estimator=estimator.value, policy=policy.value)[0]
    assert row["n_trials"] == 1 and row["fr"] == 0.0 and row["te_deg_mean"] == pytest.approx(out.te_deg)
    assert row["overshoot"] == float(out.rest_deg > out.goal_deg + RiskAwareParams().epsilon_deg)
    if policy is PolicyKind.RISK_AWARE:  # the forecast at the close, scored against where it came to rest
        close = np.flatnonzero(trial.extra["action_close"])[-1]
        assert out.forecast.mean_deg == trial.extra["predicted_rest_deg"][close]
        assert out.forecast.std_deg == trial.extra["predicted_rest_std_deg"][close] > 0
        inside = abs(2 * out.forecast.pit(out.rest_deg) - 1) <= np.array([0.5, 0.8, 0.95])
        assert row["n_forecasts"] == 1 and [row["cov50"], row["cov80"], row["cov95"]] == inside.tolist()
    else:
        assert out.forecast is None and "n_forecasts" not in row


def test_the_trials_are_also_scored_per_approach(setup):
    specs = control_specs(select_objects("toothpaste"), goals=[40.0], approaches=[30.0, -30.0], repeats=2, seed=5)
    runs = run_pair(setup, specs, estimator=EstimatorKind.ORACLE, policy=PolicyKind.PAPER)
    rows = score_by_approach(runs, estimator="oracle", policy="paper")
    assert [r["approach_deg"] for r in rows] == [-30.0, 30.0]
    for row in rows:
        mine = [o for s, o in zip(specs, runs) if s.approach_deg == row["approach_deg"]]
        overall = score(mine, estimator="oracle", policy="paper")[0]
        assert row["n_trials"] == len(mine) == 2
        assert {k: row[k] for k in ("te_deg_mean", "te_deg_std", "fr", "overshoot")} == pytest.approx(
            {k: overall[k] for k in ("te_deg_mean", "te_deg_std", "fr", "overshoot")})
        assert row["te_deg_mean"] == pytest.approx(np.mean([o.te_deg for o in mine if not o.failed]))


def test_a_fast_controlled_fall_past_the_fold_is_followed_by_the_fused_estimate(setup):
    """Traced in the control grid (toothpaste from −30°, φ0 ≈ −16°): the object falls past the ratio's
    fold to 70–100° while the network lags near 0. The network pulled the state back and the torque
    offset b_τ took up the ratio's whole disagreement, so α̂ stayed at 0 and the trial timed out
    (the object at 99°); with b_τ held within its 3σ the ratio is followed and the trial finishes."""
    _, spec = control_specs(select_objects("toothpaste"), goals=[30.0, 45.0], approaches=[-30.0], seed=0)
    (out,) = run_pair(setup, [spec], estimator=EstimatorKind.FUSED, policy=PolicyKind.PAPER)
    trial = out.outcome.trial
    assert not out.failed, out.reason
    assert trial.extra["est_alpha_deg"][-1] == pytest.approx(trial.alpha_true_deg[-1], abs=10.0)


def test_closed_loop_is_deterministic_and_the_oracle_sees_truth_only_through_the_estimator(setup):
    specs = control_specs(select_objects("pill"), goals=[30.0], approaches=[30.0], seed=2)
    a, b = (run_pair(setup, specs, estimator=EstimatorKind.ORACLE, policy=PolicyKind.PAPER)[0] for _ in range(2))
    np.testing.assert_array_equal(a.outcome.trial.tactile, b.outcome.trial.tactile)
    np.testing.assert_allclose(a.outcome.trial.extra["est_alpha_deg"], a.outcome.trial.alpha_true_deg, atol=1e-9)


def test_each_loop_gets_the_forecast_map_of_its_estimator_and_risk(setup):
    from fusion.control.rest_forecast import ForecastCalibration, RestForecast

    def fitted(spread):
        return [(RestForecast(0.0, 1.0), spread * z) for z in norm.ppf((np.arange(50) + 0.5) / 50)]

    forecasts = ForecastCalibration.fit({"fused": {0.1: fitted(1.0), 0.5: fitted(2.0)}}, fitted_on={})
    for risk in (0.1, 0.3, 0.5):
        calibrated = dataclasses.replace(setup, forecasts=forecasts, risk=RiskAwareParams(overshoot_risk=risk))
        loop = calibrated.factory(EstimatorKind.FUSED, PolicyKind.RISK_AWARE)(0.0, 45.0, 1.0)
        assert loop.policy.controller.calibration == forecasts.for_estimator("fused", risk)
        oracle = calibrated.factory(EstimatorKind.ORACLE, PolicyKind.RISK_AWARE)(0.0, 45.0, 1.0)
        assert oracle.policy.controller.calibration is None  # not fitted for it: the Gaussian


def test_trials_in_worker_processes_are_the_same_trials_in_the_same_order(setup):
    specs = control_specs(select_objects("pill,magnet"), goals=[45.0], approaches=[0.0], seed=4)
    serial = run_pair(setup, specs, estimator=EstimatorKind.ORACLE, policy=PolicyKind.RISK_AWARE)
    seen = []
    parallel = run_pair(setup, specs, estimator=EstimatorKind.ORACLE, policy=PolicyKind.RISK_AWARE,
                        backend=Backend(workers=2), on_trial=lambda i, out: seen.append((i, out)))
    assert [o.outcome.trial.meta.object_name for o in parallel] == ["pill", "magnet"]
    for a, b in zip(serial, parallel):
        np.testing.assert_array_equal(a.outcome.trial.tactile, b.outcome.trial.tactile)
        assert (a.rest_deg, a.forecast.mean_deg) == (b.rest_deg, b.forecast.mean_deg)
    assert sorted((i, o.rest_deg) for i, o in seen) == [(i, o.rest_deg) for i, o in enumerate(parallel)]


def test_pivot_control_cli(tmp_path, capsys):
    import json

    out = tmp_path / "control.json"
    plot = tmp_path / "control.png"
    assert main(["control", "--sim", "--object", "toothpaste", "--goal", "35", "--estimator", "oracle",
                 "--policy", "paper,risk-aware", "--json", str(out), "--plot", str(plot), "--no-progress",
                 "--save-trials", str(tmp_path / "trials")]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert {(r["estimator"], r["policy"]) for r in rows} == {("oracle", "paper"), ("oracle", "risk-aware")}
    assert all(r["fr"] == 0.0 for r in rows)
    assert plot.stat().st_size > 0 and len(list((tmp_path / "trials").glob("*.parquet"))) == 2
    # one record a trial, which the summary rows and the saved trial files agree with
    trials = {t["pair"]: t for t in json.loads(out.read_text())["trials"]}
    assert sorted(trials) == ["oracle/paper", "oracle/risk-aware"]
    for name, t in trials.items():
        saved = read_trial(tmp_path / "trials" / f"{name.replace('/', '_')}_000.parquet").meta
        assert (t["seed"], t["goal_deg"], t["approach_deg"]) == (saved.seed, saved.goal_deg, saved.approach_deg)
        assert t["te_deg"] == pytest.approx(abs(t["rest_deg"] - 35.0))
        row = next(r for r in rows if f"{r['estimator']}/{r['policy']}" == name and r["object"] == "all")
        assert row["te_deg_mean"] == pytest.approx(t["te_deg"])
    assert "forecast_mean_deg" not in trials["oracle/paper"]  # the paper's rule forecasts nothing
    forecast = trials["oracle/risk-aware"]
    quantiles = [forecast[f"forecast_q{round(100 * level):02d}_deg"] for level in FORECAST_QUANTILES]
    assert quantiles == sorted(quantiles)
    # the pit is the same distribution's CDF at the rest: it falls between the quantiles around the rest
    below = [level for level, q in zip(FORECAST_QUANTILES, quantiles) if q <= forecast["rest_deg"]]
    above = [level for level, q in zip(FORECAST_QUANTILES, quantiles) if q > forecast["rest_deg"]]
    assert max(below, default=0.0) <= forecast["pit"] <= min(above, default=1.0)
    assert main(["control", "--sim", "--goal", "35", "--estimator", "camera"]) == 2
    assert "choose from oracle, lstm, mlp, fused" in capsys.readouterr().err


def test_saved_trials_are_numbered_by_their_place_in_the_grid_whatever_order_workers_finish_them(tmp_path):
    """Goal 60 first, goal 30 second: in two worker processes the shorter pivot to 30° finishes
    first, and is still file 001 of each pair, as the manifest says."""
    import json

    folder = tmp_path / "trials"
    assert main(["control", "--sim", "--object", "toothpaste", "--goal", "60,30", "--estimator", "oracle",
                 "--policy", "paper", "--workers", "2", "--no-progress", "--save-trials", str(folder)]) == 0
    goals = [read_trial(folder / f"oracle_paper_{i:03d}.parquet").meta.goal_deg for i in range(2)]
    assert goals == [60.0, 30.0]
    entries = json.loads((folder / "manifest.json").read_text())["trials"]
    assert {e["file"]: e["goal_deg"] for e in entries} == {"oracle_paper_000.parquet": 60.0,
                                                           "oracle_paper_001.parquet": 30.0}


def test_pivot_measure_close_cli(tmp_path):
    data = tmp_path / "data"
    assert main(["simulate", "--objects", "toothpaste,pill", "--protocol", "angle-goal", "--trials", "8",
                 "--seed", "1", "--out", str(data), "--no-progress"]) == 0
    out = tmp_path / "pipeline.json"
    assert main(["measure-close", "--data", str(data), "--out", str(out)]) == 0
    pipeline = ClosePipeline.load(out)
    assert pipeline.n_trials >= 3 and 0.5 < pipeline.dead_time_s < pipeline.close_to_rest_s
    assert main(["control", "--sim", "--goal", "30", "--close-pipeline", str(tmp_path / "missing.json")]) == 2


def test_falls_only_prior_never_lifts_the_object():
    """Held still with friction far above gravity, the prior keeps α and ω where they are."""
    model = PivotModel(dataclasses.replace(RAMP_ONLY, kappa=20.0))
    states = model.simulate(np.array([0.3, 0.0]), np.tile([10.0, 0.0], (60, 1)))
    np.testing.assert_allclose(states, np.tile([0.3, 0.0], (60, 1)))


SOFT_THIN_BOX = ObjectSpec(name="softbox", shape=Shape.BOX, length_mm=150, width_mm=50, depth_mm=12, mass_g=70,
                           grip_to_com_mm=45, mu_static=0.5, mu_kinetic=0.38, stiffness_n_per_mm=0.8, deformable=True)


class _CloseAtOnce(Policy):
    """Closes on its first decision, for good."""

    def decide(self, *, t_s: float, estimate: Estimate, normal_n: float) -> GripAction:
        if self.finished:
            return GripAction.HOLD
        self.finished = True
        return GripAction.CLOSE


class _FinishWithoutClosing(Policy):
    def decide(self, *, t_s: float, estimate: Estimate, normal_n: float) -> GripAction:
        self.finished = True
        return GripAction.HOLD


def _scripted_loop(policy: type[Policy]):
    return lambda phi0, goal, start: ControlLoop(OracleEstimator(None), policy())


def test_a_close_with_the_jaws_already_closed_is_the_close_command_and_the_slide_is_the_grasps():
    """A 12 mm box at 0.8 N/mm: even fully closed (255 counts) the jaws squeeze it to less than the
    hold force, it slides from the grasp on, and the loosening leaves the jaws at 255. A close
    decided on the first control frame does not move them; it is the close command all the same
    (the rig sends it), and the trial fails for what really happened: the grasp could not hold it."""
    (spec,) = control_specs([SOFT_THIN_BOX], goals=[30.0], approaches=[0.0], seed=0)
    out = simulate_closed_loop(spec, _scripted_loop(_CloseAtOnce))
    events = out.outcome.trial.meta.events
    assert out.outcome.trial.gripper_cmd.min() == MAX_COUNT  # the jaws never opened
    assert events["close_cmd_s"] == pytest.approx(events["loosen_s"] + DT_S, abs=1e-6)  # the first control frame
    assert out.failed and "slid" in out.reason and "during the hold with the jaws fully closed" in out.reason


class _BrakeOnce(Policy):
    """Opens a count every 0.75 s until the object slides (oracle ω > 5 °/s), brakes once 0.3 s into
    the slide (``brake``; else holds), and closes 2.5 s into it."""

    brake = True

    def __init__(self) -> None:
        self.slid_s: float | None = None
        self.opened_s = -math.inf
        self.braked_s: float | None = None

    def decide(self, *, t_s: float, estimate: Estimate, normal_n: float) -> GripAction:
        if self.finished:
            return GripAction.HOLD
        if self.slid_s is None and estimate.omega_deg_s > 5.0:
            self.slid_s = t_s
        if self.slid_s is None:
            if t_s - self.opened_s > 0.75:
                self.opened_s = t_s
                return GripAction.OPEN_ONE
            return GripAction.HOLD
        if self.brake and self.braked_s is None and t_s >= self.slid_s + 0.3:
            self.braked_s = t_s
            return GripAction.BRAKE
        if t_s >= self.slid_s + 2.5:
            self.finished = True
            return GripAction.CLOSE
        return GripAction.HOLD


class _HoldOn(_BrakeOnce):
    brake = False


def test_a_brake_slows_a_scripted_slide_a_dead_time_later():
    """The same slide (spray1, the same seed) braked 0.3 s in and not: the brake goes out as one
    count tighter, the two slides are the same until the close path has passed it to the servo
    (≈ 0.8 s: the command latency and the rig's close path), and then the braked one is slower (the
    count's grip force brakes it; in the training objects' slides by 5–10 °/s, here to a stop) and
    comes to rest short of the other."""
    (spec,) = control_specs(select_objects("spray1"), goals=[90.0], approaches=[0.0], seed=7)
    runs = {}
    for policy in (_BrakeOnce, _HoldOn):
        policies = []
        out = simulate_closed_loop(spec, lambda phi0, goal, start, p=policy: ControlLoop(OracleEstimator(None),
                                                                                        policies.append(p()) or policies[-1]))
        runs[policy] = (out.outcome.trial, policies[0])
    (braked, brake), (free, _) = runs[_BrakeOnce], runs[_HoldOn]
    k = int(np.searchsorted(braked.t_s, brake.braked_s))
    assert braked.gripper_cmd[k + 1] == braked.gripper_cmd[k] + 1  # one count tighter, from the next frame
    same, later = slice(k, k + 30), slice(k + 60, k + 78)  # the brake's first 0.5 s; 1.0–1.3 s after it
    np.testing.assert_allclose(braked.omega_true_deg_s[same], free.omega_true_deg_s[same])
    slowed = free.omega_true_deg_s[later].mean() - braked.omega_true_deg_s[later].mean()
    assert slowed > 3.0  # slower (this one to a stop: a count's force is the difference here)
    assert braked.alpha_true_deg[-1] < free.alpha_true_deg[-1] - 2.0


def test_a_policy_that_finishes_without_closing_is_refused():
    (spec,) = control_specs(select_objects("toothpaste"), goals=[30.0], approaches=[0.0], seed=0)
    with pytest.raises(ValueError, match="_FinishWithoutClosing finished at t=.* without ever closing"):
        simulate_closed_loop(spec, _scripted_loop(_FinishWithoutClosing))


def test_the_loop_is_built_before_its_first_tick(setup, monkeypatch):
    """Every casadi Function the fused / risk-aware loop uses is built in the loop's setup, none in
    its ticks (a fold or map built on a first call would land in the frame that first predicts), and
    so are the buffers they are evaluated through."""
    import fusion.casadi_calls
    import fusion.dynamics

    monkeypatch.setattr(fusion.casadi_calls, "COMPILED", {})  # as in a fresh process: nothing compiled yet
    monkeypatch.setattr(fusion.dynamics, "_BUFFERED", {})
    builds = [0]
    for name in ("fold", "map"):
        original = getattr(ca.Function, name)
        monkeypatch.setattr(ca.Function, name, lambda self, *a, _f=original: builds.__setitem__(0, builds[0] + 1)
                            or _f(self, *a))
    factory, at_setup = setup.factory(EstimatorKind.FUSED, PolicyKind.RISK_AWARE), []

    def make(*args):
        loop = factory(*args)
        at_setup.append((builds[0], len(fusion.casadi_calls.COMPILED), len(fusion.dynamics._BUFFERED)))
        return loop

    (spec,) = control_specs(select_objects("toothpaste"), goals=[45.0], approaches=[0.0], seed=0)
    out = simulate_closed_loop(spec, make)
    extra = out.outcome.trial.extra
    assert (extra["predicted_rest_deg"] != extra["est_alpha_deg"]).any()  # the ticks did predict through casadi
    assert at_setup[0][0] > 0 and builds[0] == at_setup[0][0]
    assert at_setup[0][1] > 0 and len(fusion.casadi_calls.COMPILED) == at_setup[0][1]  # nor compiled in a tick
    assert at_setup[0][2] > 0 and len(fusion.dynamics._BUFFERED) == at_setup[0][2]  # nor buffered


def test_the_network_runs_once_in_setup_and_the_warm_up_leaves_the_estimator_untouched(setup, monkeypatch):
    from fusion.fused import FusedEstimator

    steps = []
    original = setup.network.step
    monkeypatch.setattr(setup.network, "step", lambda *a: steps.append(1) or original(*a))
    est = make_estimator(EstimatorKind.FUSED, network=setup.network, params=setup.params, phi0_rad=0.3)
    assert len(steps) == 1  # the twin's blank frame
    monkeypatch.undo()
    plain = FusedEstimator(setup.network, setup.params, phi0_rad=0.3)  # never warmed
    for frame in np.random.default_rng(0).normal(1.0, 0.5, (20, 142)):
        np.testing.assert_array_equal(est.step(frame, gripper_cmd=200.0, oracle=None).mean,
                                      plain.step(frame, gripper_cmd=200.0).mean)
