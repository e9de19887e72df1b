"""The pads' torque as a measurement of the angle: the model against the simulator's physics, the
noise fit against known parameters, and the EKF update against the truth."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from fusion.data.trial import Protocol
from fusion.dynamics import PivotModel, grip_force
from fusion.ekf import PivotEkf, PriorFallback
from fusion.estimate import Estimate
from fusion.fused import FusionParams, choose_candidate, paired_gaps, run_fused
from fusion.learned import load
from fusion.learned.checkpoint import default_model_path
from fusion.noise import fit_ratio_noise
from fusion.sim import select_objects, simulate_trial
from fusion.sim.protocols import TrialSpec
from fusion.state_space import EkfConfig, StateSpace
from fusion.torque import TorqueNoise, TorqueReference, measured_ratios, pad_torque

REFERENCE = 15


@pytest.fixture(scope="module")
def angle_goal_trials():
    """Angle-Goal pivots of two objects from three approaches (φ0 below, at and above horizontal)."""
    specs = [TrialSpec(obj=o, protocol=Protocol.ANGLE_GOAL, approach_deg=a, perturb_deg=0.0, taped=False, seed=s, goal_deg=60.0)
             for s, (o, a) in enumerate([(o, a) for o in select_objects("shampoo,earbud") for a in (-30.0, 0.0, 30.0)])]
    return [simulate_trial(s).trial for s in specs]


def test_the_ratio_row_is_the_ratio_and_its_derivative():
    """The state space's torque row: h = cos(φ0 + α)/cos φ0 + b_τ, its α entry h's derivative
    (central differences), and the residual z − h at the state."""
    for alpha, phi0 in [(0.3, 0.2), (1.0, -0.5), (0.0, 0.0)]:
        space = StateSpace(PivotModel(_bundled_params().prior, augmented=True), EkfConfig(torque=FOLD_NOISE),
                           phi0_rad=phi0)
        x = np.zeros(space.dim)
        x[0], x[space.offset] = alpha, 0.02
        assert space.predicted_ratio(alpha, 0.02) == pytest.approx(math.cos(phi0 + alpha) / math.cos(phi0) + 0.02)
        step = 1e-6
        numeric = (space.predicted_ratio(alpha + step, 0.02) - space.predicted_ratio(alpha - step, 0.02)) / (2 * step)
        rows = space.torque(x, np.array(0.9))
        assert rows.h[0, 0] == pytest.approx(numeric, rel=1e-6, abs=1e-9) and rows.h[0, space.offset] == 1.0
        assert rows.residual[0] == pytest.approx(0.9 - space.predicted_ratio(alpha, 0.02))


def test_measured_ratio_follows_the_gravity_torque_of_the_simulated_pivot(angle_goal_trials):
    """Against the physics' α: the ratio is cos(φ0 + α)/cos φ0 up to the sensor's noise, at rest
    and while the object slides (at tens of °/s, as an Angle-Goal pivot does). The noise bound is
    the tare's: the two pads' gtZ tare (2.5 × 0.3 N·mm each) stays in the reference and the ratio,
    about 0.1 of a light earbud's 11 N·mm torque and 0.03 of the shampoo's 38 N·mm."""
    for trial in angle_goal_trials:
        phi0 = math.radians(trial.meta.phi0_deg)
        ratio = measured_ratios(trial.tactile, phi0, REFERENCE)
        assert np.isnan(ratio[:REFERENCE]).all() and np.isfinite(ratio[REFERENCE:]).all()
        truth = np.cos(phi0 + np.radians(trial.alpha_true_deg)) / math.cos(phi0)
        assert trial.alpha_true_deg.max() > 20.0  # it did pivot
        error = np.median(np.abs(ratio - truth)[REFERENCE:])
        assert error < 0.1 and error < 0.3 * np.ptp(truth)  # a light earbud's torque is the noisiest
        if trial.meta.object_name == "shampoo":
            assert error < 0.02


def _fast_fall(seed: int, **tactile: Any):
    """A fast Rotate-To-Stop fall of toothpaste (300–400 °/s), with these tactile settings."""
    from fusion.sim.config import SimConfig

    spec = TrialSpec(obj=select_objects("toothpaste")[0], protocol=Protocol.ROTATE_TO_STOP, approach_deg=30.0,
                     perturb_deg=0.0, taped=False, seed=seed)
    return simulate_trial(spec, SimConfig(tactile=dataclasses.replace(SimConfig().tactile, **tactile))).trial


def _after_the_stop(trial) -> slice:
    """The second after the slip ends."""
    from fusion.data.timing import DT_S

    stop = np.flatnonzero(np.radians(trial.omega_true_deg_s) > 0.5)[-1] + 2
    return slice(stop, stop + round(1.0 / DT_S))


def _gravity_ratio(trial) -> np.ndarray:
    phi0 = math.radians(trial.meta.phi0_deg)
    return np.cos(phi0 + np.radians(trial.alpha_true_deg)) / math.cos(phi0)


@pytest.mark.parametrize("seed", [2, 3])
def test_in_a_fast_fall_the_pads_carry_the_friction_torque_and_at_rest_the_gravity_torque(seed):
    """What the filter's torque model leaves out (measured here, not yet modelled): in a fast fall
    the pads carry the friction torque, m·g·r·cos(φ0 + α) − I·ω̇, so the ratio reads
    (cos(φ0 + α) − ω̇/κ)/cos φ0 (κ = m·g·r/I, Newton's law about the grip axis) — off the gravity
    torque's ratio by 0.3–0.4 at these 300–400 °/s falls, which no white noise explains. Once the
    object is at rest it carries its gravity torque again (statics), whatever shear the slip locked
    into the pillars."""
    from fusion.data.timing import DT_S
    from fusion.sim.objects import ObjectSpec

    trial = _fast_fall(seed)
    obj, phi0 = ObjectSpec.from_dict(trial.meta.object), math.radians(trial.meta.phi0_deg)
    kappa = obj.gravity_torque_max_nm / obj.inertia_kg_m2
    omega = np.radians(trial.omega_true_deg_s)
    ratio = measured_ratios(trial.tactile, phi0, REFERENCE)
    gravity = _gravity_ratio(trial)
    inertial = gravity - np.gradient(omega, DT_S) / (kappa * math.cos(phi0))
    sliding = (omega > 0.5) & np.isfinite(ratio)
    assert trial.omega_true_deg_s.max() > 250.0  # a fast fall
    gravity_error, inertial_error = (float(np.median(np.abs(ratio - m)[sliding])) for m in (gravity, inertial))
    assert gravity_error > 0.25 and inertial_error < 0.2 * gravity_error
    assert np.median(np.abs(ratio - gravity)[_after_the_stop(trial)]) < 0.05  # to the sensor's noise


def test_the_locked_shear_is_in_the_pillars_and_only_with_residue_carries_torque_in_the_net_torque():
    """The shear the slip locks into the pillars is internal stress by default: the pillars show it
    (against the same fall with the residue relaxed within a frame) and the ratio does not. With
    ``tactile.residue_carries_torque = true`` it adds to the net torque instead: for seconds after
    the stop the ratio reads the wrong angle, a residue of one sign relaxing at the simulator's
    ``residue_relax_s`` (2 s) — the regime the filter's torque model was first built against."""
    from fusion.data.channels import pillar_index
    from fusion.data.timing import DT_S

    internal, none, net = _fast_fall(2), _fast_fall(2, residue_relax_s=1e-9), _fast_fall(2, residue_carries_torque=True)
    np.testing.assert_array_equal(internal.alpha_true_deg, net.alpha_true_deg)  # the same motion
    after, phi0 = _after_the_stop(internal), math.radians(internal.meta.phi0_deg)
    shear = [pillar_index(s, p, f) for s in range(2) for p in range(9) for f in ("fX", "fY")]
    locked = np.abs(internal.tactile[after, shear] - none.tactile[after, shear]).max()
    assert locked > 0.02  # N: the same noise draws in all three, so this is the locked shear alone
    residue = (measured_ratios(net.tactile, phi0, REFERENCE) - _gravity_ratio(net))[after]
    assert abs(residue[0]) > 0.25 and np.all(residue * residue[0] > 0)  # a residue of one sign ...
    relax_s = -1.0 / np.polyfit(np.arange(len(residue)) * DT_S, np.log(np.abs(residue)), 1)[0]
    assert 1.5 < relax_s < 3.0  # ... relaxing at the simulator's 2 s


def test_reference_refuses_what_it_cannot_divide_by():
    assert math.isnan(TorqueReference(math.radians(85.0), 2).ratio(10.0))  # nearly vertical: no reference
    tiny = TorqueReference(0.0, 2)
    assert [tiny.ratio(0.1), tiny.ratio(0.1), tiny.ratio(0.1)] == pytest.approx([math.nan] * 3, nan_ok=True)
    ref = TorqueReference(0.0, 2)
    assert math.isnan(ref.ratio(10.0)) and math.isnan(ref.ratio(12.0)) and math.isnan(ref.ratio(math.nan))
    assert ref.ratio(5.5) == pytest.approx(0.5)
    assert pad_torque(np.eye(142)[[0]]).shape == (1,)


def test_a_reference_whose_frames_were_not_still_is_its_first_frame():
    """Within the tolerance of their mean the reference is the mean; a frame beyond it (the object
    fell while the reference was taken) leaves the first frame alone, the one the grasp held."""
    still = TorqueReference(0.0, 3, still_tolerance=0.1)
    assert all(math.isnan(still.ratio(t)) for t in (100.0, 105.0, 95.0))
    assert not still.moved and still.ratio(50.0) == pytest.approx(0.5)
    fell = TorqueReference(0.0, 3, still_tolerance=0.1)
    assert all(math.isnan(fell.ratio(t)) for t in (100.0, 70.0, 65.0))  # frame 0 is 28 % above their mean
    assert fell.moved and fell.ratio(50.0) == pytest.approx(0.5)  # against the mean it would read 0.64
    assert TorqueNoise(sigma_rest=0.05, sigma_per_rad_s=0.0, rho=0.9, share=0.5).still_tolerance == pytest.approx(0.15)


def test_fit_fusion_takes_the_lowest_error_unless_a_wider_ratio_noise_ties_it():
    """Of the candidates whose NEES passes, the lowest α DR + SS — unless a wider one (larger σ₁,
    then larger scale, then no fast inflation) has a paired per-trial gap to it within two standard errors; failing
    candidates never win, and with none passing the first does. The gaps are checked against a
    direct paired computation."""
    rng = np.random.default_rng(2)
    base = rng.uniform(8.0, 16.0, 40)  # per-trial α DR + SS of the lowest candidate
    noise = rng.normal(0.0, 1.0, 40)
    noise -= noise.mean()  # a paired difference of exactly the mean asked for, spread sd(noise)
    se = noise.std(ddof=1) / math.sqrt(40)

    def candidate(scale, sigma, gap, nees=0.95):
        errors = base + gap + (noise if gap else 0.0)
        return ({"noise_scale": scale, "torque_sigma_per_rad_s": sigma, "alpha_mae_deg_DR": float(errors.mean()),
                 "alpha_mae_deg_SS": 0.0, "nees_in_bounds": nees}, errors)

    def choose(*cands):
        rows, per_trial = zip(*cands)
        return choose_candidate(rows, per_trial)

    lowest, failing = candidate(8, 0.4, 0.0), candidate(16, 0.1, -5.0, nees=0.8)
    tie, tie_worse = candidate(8, 0.8, 1.5 * se), candidate(16, 0.8, 1.9 * se)
    assert choose(lowest, candidate(16, 0.4, 0.3 * se), tie, tie_worse, failing) == 3  # widest σ₁, then scale
    assert choose(lowest, candidate(16, 0.4, 0.3 * se), failing) == 1  # the same σ₁, a larger scale
    assert choose(lowest, candidate(16, 0.8, 2.5 * se), candidate(16, 0.4, 2.1 * se), failing) == 0  # differences
    with_fast = {**lowest[0], "fast_inflation": True}
    without = candidate(8, 0.4, 1.0 * se)
    assert choose((with_fast, lowest[1]), ({**without[0], "fast_inflation": False}, without[1])) == 1  # a tie: wider R
    without = candidate(8, 0.4, 2.5 * se)
    assert choose((with_fast, lowest[1]), ({**without[0], "fast_inflation": False}, without[1])) == 0
    rows, per_trial = zip(lowest, tie, failing)
    gaps = paired_gaps(rows, per_trial)
    assert gaps[0] == (0.0, 0.0)
    assert gaps[1] == pytest.approx((1.5 * se, se))
    assert gaps[2][0] == pytest.approx(-5.0)  # against the lowest that passes
    assert choose(candidate(1, None, 0.0, nees=0.5), candidate(2, None, -1.0, nees=0.6)) == 0
    assert choose(candidate(1, None, 1.0), candidate(2, None, 0.0)) == 1


def test_noise_fit_recovers_known_parameters():
    """Residuals made of an AR(1) offset (ρ, share of σ₀²) and white noise growing with ω."""
    rng = np.random.default_rng(3)
    s0, s1, rho, share = 0.04, 0.02, 0.97, 0.6
    ratios, alphas, omegas, phi0s = [], [], [], []
    for _ in range(80):
        n = 600
        omega = np.abs(rng.normal(0.0, 1.5, n))
        b = np.zeros(n)
        for k in range(1, n):
            b[k] = rho * b[k - 1] + rng.normal(0.0, math.sqrt((1 - rho**2) * share) * s0)
        white = rng.normal(0.0, 1.0, n) * np.sqrt((1 - share) * s0**2 + (s1 * omega) ** 2)
        alpha, phi0 = np.linspace(0.0, 1.0, n), 0.3
        ratios.append(np.cos(phi0 + alpha) / math.cos(phi0) + b + white)
        alphas.append(alpha), omegas.append(omega), phi0s.append(phi0)
    got = fit_ratio_noise(ratios, alphas, omegas, phi0s)
    assert got.sigma_rest == pytest.approx(s0, rel=0.1)
    assert got.sigma_per_rad_s == pytest.approx(s1, rel=0.1)
    # the offset's share is of the speed-dependent σ(ω)², so it reads lower than at rest alone
    assert 0.3 < got.share < share + 0.05
    assert got.rho == pytest.approx(rho, abs=0.02)


def _bundled_params() -> FusionParams:
    _, info = load(default_model_path())
    return FusionParams.from_checkpoint(info)


def _run(params: FusionParams, trial, network_gain: float, *, torque: bool) -> np.ndarray:
    """The EKF over a simulated trial with a stand-in network that sees only ``network_gain`` of
    the motion (as the network lags on an object it never saw); α estimates, deg."""
    phi0 = math.radians(trial.meta.phi0_deg)
    ekf = PivotEkf(PivotModel(params.prior, augmented=True), params.ekf, phi0_rad=phi0)
    force, torque_nmm = grip_force(trial.tactile), pad_torque(trial.tactile)
    omega = np.gradient(trial.alpha_true_deg, trial.t_s)
    out = []
    for k in range(len(trial.t_s)):
        net = Estimate.from_degrees(alpha_deg=network_gain * trial.alpha_true_deg[k], omega_deg_s=network_gain * omega[k],
                                    alpha_std_deg=3.0, omega_std_deg_s=5.0)
        est = ekf.step(net, normal_n=float(force[k]), gripper_cmd=float(trial.gripper_cmd[k]),
                       torque_nmm=float(torque_nmm[k]) if torque else math.nan)
        out.append(est.alpha_deg)
    return np.array(out)


def test_torque_update_pulls_a_lagging_network_to_the_true_angle(angle_goal_trials):
    base = _bundled_params()
    noise = TorqueNoise(sigma_rest=0.05, sigma_per_rad_s=0.015, rho=0.96, share=0.7)
    params = dataclasses.replace(base, ekf=dataclasses.replace(base.ekf, torque=noise))
    trial = next(t for t in angle_goal_trials if t.meta.approach_deg == 30.0)
    truth = trial.alpha_true_deg
    without = np.abs(_run(params, trial, 0.6, torque=False) - truth)[-30:].mean()
    with_torque = np.abs(_run(params, trial, 0.6, torque=True) - truth)[-30:].mean()
    network = np.abs(0.6 * truth - truth)[-30:].mean()
    assert with_torque < 0.5 * without
    assert with_torque < 0.3 * network


def test_fusion_params_keep_the_torque_noise_through_json():
    base = _bundled_params()
    noise = TorqueNoise(sigma_rest=0.05, sigma_per_rad_s=0.015, rho=0.96, share=0.7)
    params = dataclasses.replace(base, ekf=dataclasses.replace(base.ekf, torque=noise), recalibration=None)
    assert FusionParams.from_json_dict(params.to_json_dict()) == params
    without = dataclasses.replace(params, ekf=dataclasses.replace(base.ekf, torque=None))
    assert FusionParams.from_json_dict(without.to_json_dict()).ekf.torque is None


FOLD_PHI0 = math.radians(-20.0)  # started below the horizontal: the ratio peaks at α = 20° and is 1 again at 40°
FOLD_NOISE = TorqueNoise(sigma_rest=0.05, sigma_per_rad_s=0.015, rho=0.96, share=0.7)


def _fold_space() -> StateSpace:
    return StateSpace(PivotModel(_bundled_params().prior, augmented=True), EkfConfig(torque=FOLD_NOISE),
                      phi0_rad=FOLD_PHI0)


def _held_still(ekf: PivotEkf, network: Estimate) -> None:
    for _ in range(ekf.config.hold_samples):  # the reference: held at α = 0, 100 N·mm
        ekf.step(network, normal_n=5.0, gripper_cmd=100.0, torque_nmm=100.0)


@pytest.mark.parametrize(("state_deg", "ratio_at_deg", "expected_deg"), [
    (0.0, 60.0, 60.0),  # only the far side explains a ratio below 1 (cos(40°)/cos(20°)): linearise there
    (0.0, 10.0, 0.0),  # 10° and 30° both explain it: which side is not known, the state's is kept
    (70.0, 10.0, 70.0),  # ... from the far side too
    (30.0, 0.0, 30.0),  # the ratio at rest: explained by 0° and by 40°, on both sides
    (70.0, 5.0, 70.0),
])
def test_the_filter_linearises_the_ratio_past_its_fold_only_where_nothing_on_the_state_side_explains_it(
        state_deg, ratio_at_deg, expected_deg):
    space = _fold_space()
    ratio = math.cos(FOLD_PHI0 + math.radians(ratio_at_deg)) / math.cos(FOLD_PHI0)
    at = space.torque_linearisation_angle(np.array(math.radians(state_deg)), np.array(ratio))
    assert math.degrees(float(at)) == pytest.approx(expected_deg, abs=1e-9)
    near_rest = 1.0 - 2.5 * FOLD_NOISE.sigma_rest  # below 1, but within 3σ of the ratio at α = 0: no flip
    assert float(space.torque_linearisation_angle(np.array(0.0), np.array(near_rest))) == 0.0
    beyond_peak = 1.5 / math.cos(FOLD_PHI0)  # no angle gives this ratio: the state is kept
    assert float(space.torque_linearisation_angle(np.array(0.5), np.array(beyond_peak))) == 0.5


def test_a_state_short_of_the_fold_is_moved_past_it_by_a_ratio_only_the_far_side_explains():
    """A lagging network left the state at α ≈ 0 while the object rests at 60°. Linearised at the
    state, the row's Gauss–Newton step points below 0 (the ratio rises with α there); on the far
    branch it points at 60°. The filter, its covariance wide enough to accept it, follows."""
    space = _fold_space()
    x = space.initial_mean()
    ratio = np.array(math.cos(FOLD_PHI0 + math.radians(60.0)) / math.cos(FOLD_PHI0))
    at_state = space.torque(x, ratio)
    assert at_state.residual[0] / at_state.h[0, 0] < 0.0
    branch = space.torque(x, ratio, at_alpha=space.torque_linearisation_angle(x[0], ratio))
    assert math.degrees(x[0] + branch.residual[0] / branch.h[0, 0]) == pytest.approx(60.0)

    params = _bundled_params()
    params = dataclasses.replace(params, ekf=dataclasses.replace(params.ekf, torque=FOLD_NOISE))
    ekf = PivotEkf(PivotModel(params.prior, augmented=True), params.ekf, phi0_rad=FOLD_PHI0, fallback=None)
    _held_still(ekf, Estimate.from_degrees(alpha_deg=0.0, omega_deg_s=0.0, alpha_std_deg=1.0, omega_std_deg_s=1.0))
    ekf.kf.P[0, 0] = math.radians(30.0) ** 2  # the state is unsure where the object went
    for _ in range(30):  # no network (dropped frames), only the ratio of an object at rest at 60°
        est = ekf.step(None, normal_n=5.0, gripper_cmd=0.0, torque_nmm=100.0 * float(ratio))
    assert est.alpha_deg == pytest.approx(60.0, abs=3.0)


def test_the_ratio_side_is_judged_on_the_measured_ratio_not_on_the_offset_the_state_took_up():
    """Traced in the control grid (toothpaste from −30°, φ0 ≈ −17°, the object at 61° while the
    network lagged near 20°): the state stayed at α = 0 with its offset b_τ at its −3σ bound, and the
    measured ratio less that offset was within 3σ of the ratio at 0, so the side was "not known" and
    the state's kept, for good. Judged on the ratio itself (the offset's spread is in σ₀), only the far
    side explains it, and the filter follows the ratio there."""
    params = _bundled_params()
    params = dataclasses.replace(params, ekf=dataclasses.replace(params.ekf, torque=FOLD_NOISE))
    ekf = PivotEkf(PivotModel(params.prior, augmented=True), params.ekf, phi0_rad=FOLD_PHI0, fallback=None)
    _held_still(ekf, Estimate.from_degrees(alpha_deg=0.0, omega_deg_s=0.0, alpha_std_deg=1.0, omega_std_deg_s=1.0))
    space = ekf.space
    bound = 3.0 * math.sqrt(FOLD_NOISE.offset_variance)
    ratio = math.cos(FOLD_PHI0 + math.radians(60.0)) / math.cos(FOLD_PHI0)
    assert abs(ratio + bound - 1.0) <= 3.0 * FOLD_NOISE.sigma_rest < abs(ratio - 1.0)  # the case: explained only with b_τ
    ekf.kf.x[space.offset] = -bound  # the offset already took up what it could
    ekf.kf.P[0, 0] = math.radians(30.0) ** 2
    for _ in range(30):
        est = ekf.step(None, normal_n=5.0, gripper_cmd=0.0, torque_nmm=100.0 * ratio)
    assert est.alpha_deg == pytest.approx(60.0, abs=5.0)


@pytest.mark.parametrize(("state_deg", "ratio_at_deg", "expected_deg"), [
    (175.0, 100.0, 100.0),  # past the minimum at 160° (φ0 = 20°): only the near side's 100° explains it
    (150.0, 100.0, 150.0),  # on 100°'s own branch: linearised where the state is
])
def test_the_ratio_has_a_second_fold_at_its_minimum_when_started_above_the_horizontal(state_deg, ratio_at_deg,
                                                                                      expected_deg):
    space = StateSpace(PivotModel(_bundled_params().prior, augmented=True), EkfConfig(torque=FOLD_NOISE),
                       phi0_rad=-FOLD_PHI0)
    ratio = math.cos(-FOLD_PHI0 + math.radians(ratio_at_deg)) / math.cos(FOLD_PHI0)
    at = space.torque_linearisation_angle(np.array(math.radians(state_deg)), np.array(ratio))
    assert math.degrees(float(at)) == pytest.approx(expected_deg, abs=1e-9)


@pytest.mark.parametrize(("phi0_deg", "state_deg", "ratio_at_deg", "expected_deg"), [
    (0.0, 0.0, 40.0, 40.0),  # started level the state starts on the fold: only 40° explains the ratio
    (0.0, 0.0, 8.0, 0.0),  # within 3σ of the ratio at rest: α = 0 explains it too, the state is kept
    (-20.0, 20.0, 10.0, 20.0),  # on the first fold, 10° and 30° explain it: which side is not known
])
def test_a_state_on_a_fold_is_linearised_where_the_ratio_places_it_when_only_one_side_explains_it(
        phi0_deg, state_deg, ratio_at_deg, expected_deg):
    phi0 = math.radians(phi0_deg)
    space = StateSpace(PivotModel(_bundled_params().prior, augmented=True), EkfConfig(torque=FOLD_NOISE),
                       phi0_rad=phi0)
    ratio = math.cos(phi0 + math.radians(ratio_at_deg)) / math.cos(phi0)
    at = space.torque_linearisation_angle(np.array(math.radians(state_deg)), np.array(ratio))
    assert math.degrees(float(at)) == pytest.approx(expected_deg, abs=1e-9)
    assert space.torque(np.array([math.radians(state_deg), 0.0, 1.0, 1.0, 0.0]), np.array(ratio)).h[0, 0] == \
        pytest.approx(0.0, abs=1e-12)  # where the state is, the ratio has no gradient


def test_a_level_start_falls_with_the_ratio_without_a_network():
    """Traced out of range (a heavy object gripped level, φ0 = 0, every frame beyond the network's
    input envelope): the state starts at α = 0, the ratio's fold, where it has no gradient, and no
    network moved it, so the filter stayed at 0° for the whole trial while the object fell to 106°.
    Linearised where the ratio places it, the filter follows the ratio."""
    params = _bundled_params()
    params = dataclasses.replace(params, ekf=dataclasses.replace(params.ekf, torque=FOLD_NOISE))
    ekf = PivotEkf(PivotModel(params.prior, augmented=True), params.ekf, phi0_rad=0.0, fallback=None)
    _held_still(ekf, Estimate.from_degrees(alpha_deg=0.0, omega_deg_s=0.0, alpha_std_deg=1.0, omega_std_deg_s=1.0))
    ekf.kf.P[0, 0] = math.radians(30.0) ** 2  # the state is unsure where the object went
    for _ in range(30):  # no network, a grip the prior says holds, and the ratio of an object at rest at 60°
        est = ekf.step(None, normal_n=50.0, gripper_cmd=0.0, torque_nmm=100.0 * math.cos(math.radians(60.0)))
    assert est.alpha_deg == pytest.approx(60.0, abs=3.0)


def test_the_torque_offset_is_bounded_at_three_sigma():
    space = _fold_space()
    bound = 3.0 * math.sqrt(FOLD_NOISE.offset_variance)
    for offset, active in ((0.9 * bound, False), (1.5 * bound, True), (-2.0 * bound, True)):
        x = space.initial_mean()
        x[space.offset] = offset
        rows = space.constraints(x)
        assert bool(rows.active[2]) is active
        if active:
            assert x[space.offset] + rows.residual[2] == pytest.approx(math.copysign(bound, offset))


def test_a_ratio_update_near_the_fold_is_iterated_to_the_map():
    """Started above the horizontal (φ0 = 20°) the ratio has its minimum at α = 160°, where its
    slope vanishes. A state at 150°, unsure of α (σ 90°), reads the ratio of an object at 110°: one
    linearised step overshoots to about 38°; the iterated update lands on the update's maximum a
    posteriori, found here by scipy on the same cost."""
    from scipy.optimize import minimize

    phi0 = math.radians(20.0)
    params = _bundled_params()
    params = dataclasses.replace(params, ekf=dataclasses.replace(params.ekf, torque=FOLD_NOISE))
    ekf = PivotEkf(PivotModel(params.prior, augmented=True), params.ekf, phi0_rad=phi0, fallback=None)
    _held_still(ekf, Estimate.from_degrees(alpha_deg=0.0, omega_deg_s=0.0, alpha_std_deg=1.0, omega_std_deg_s=1.0))
    ekf.kf.x[0, 0] = math.radians(150.0)
    ekf.kf.P[0, :] = ekf.kf.P[:, 0] = 0.0
    ekf.kf.P[0, 0] = math.radians(90.0) ** 2
    ratio = math.cos(phi0 + math.radians(110.0)) / math.cos(phi0)
    x0, p0 = ekf.kf.x.ravel().copy(), ekf.kf.P.copy()
    rows = ekf._torque(ratio)
    _, gated = ekf._update_gated(rows, ekf.space.torque_gates)
    assert not gated and math.degrees(ekf.kf.x[0, 0]) < 60.0  # the linear step's overshoot
    ekf._iterate_torque(rows, ratio, x0, p0)
    offset, r = ekf.space.offset, rows.variance[0]
    info = np.linalg.inv(p0)

    def cost(x):
        miss = ratio - math.cos(phi0 + x[0]) / math.cos(phi0) - x[offset]
        return (x - x0) @ info @ (x - x0) + miss**2 / r

    start = x0.copy()
    start[0] = math.radians(110.0)
    best = minimize(cost, start, method="BFGS", options={"gtol": 1e-10}).x
    np.testing.assert_allclose(ekf.kf.x.ravel(), best, atol=1e-5)
    assert math.degrees(best[0]) == pytest.approx(110.0, abs=5.0)


def test_bounds_that_undo_each_other_through_a_correlation_are_applied_together():
    """α = −115° with b_τ correlated to it at 0.99: applied in turn, the α bound moves b_τ past its
    own bound, and that row moves α most of the way back (the −1351° of the out-of-range fault);
    the bounds still broken are then applied together, and all hold, the covariance untouched."""
    params = _bundled_params()
    params = dataclasses.replace(params, ekf=dataclasses.replace(params.ekf, torque=FOLD_NOISE))
    ekf = PivotEkf(PivotModel(params.prior, augmented=True), params.ekf, phi0_rad=FOLD_PHI0, fallback=None)
    offset, limit = ekf.space.offset, ekf.space.offset_limit
    ekf.kf.x[0, 0], ekf.kf.x[offset, 0] = -2.0, 0.0
    p = ekf.kf.P
    p[0, 0], p[offset, offset] = 100.0, 100.0 * limit**2
    p[0, offset] = p[offset, 0] = 0.99 * math.sqrt(p[0, 0] * p[offset, offset])
    before = p.copy()
    ekf._constrain()
    x = ekf.kf.x.ravel()
    assert -1e-3 < x[0] < math.pi + 1e-3 and abs(x[offset]) < limit * (1 + 1e-3) and x[1] >= -1e-3
    np.testing.assert_array_equal(ekf.kf.P, before)


@pytest.mark.parametrize("fallback", [True, False])
def test_a_ratio_that_keeps_failing_its_fit_test_is_let_in_where_network_and_prior_agree_wrongly(fallback):
    """Out of range: the object fell to 60° and rests there, but the network still says 0° ± 1°
    and the prior agrees. Gated against so tight a state, the ratio would be left out for good;
    its fit test raises P of α to its disagreement, and the filter follows the ratio (with the
    offset held within its bound, the disagreement cannot hide in b_τ)."""
    phi0 = math.radians(15.0)
    params = _bundled_params()
    params = dataclasses.replace(params, ekf=dataclasses.replace(params.ekf, torque=FOLD_NOISE))
    ekf = PivotEkf(PivotModel(params.prior, augmented=True), params.ekf, phi0_rad=phi0,
                   fallback=PriorFallback() if fallback else None)
    lost = Estimate.from_degrees(alpha_deg=0.0, omega_deg_s=0.0, alpha_std_deg=1.0, omega_std_deg_s=1.0)
    _held_still(ekf, lost)
    ratio = math.cos(phi0 + math.radians(60.0)) / math.cos(phi0)
    for _ in range(60):
        est = ekf.step(lost, normal_n=5.0, gripper_cmd=0.0, torque_nmm=100.0 * ratio)
    assert abs(ekf.kf.x[ekf.space.offset, 0]) <= 3.0 * math.sqrt(FOLD_NOISE.offset_variance) + 1e-9
    if fallback:
        assert est.alpha_deg == pytest.approx(60.0, abs=10.0)
    else:
        assert est.alpha_deg < 10.0


def test_out_of_range_the_fused_estimate_follows_the_ratio_where_the_network_is_lost():
    """Freshly drawn heavy, long objects (``OUT_OF_RANGE``, a seed no benchmark uses), held with the
    force each needs: they fall 24–180° while the network's α̂ stops well short. The EKF, which reads the
    fall from the torque ratio and does not take the network's estimate of frames beyond its input
    envelope, stays within the issue's 1.25× of the network in DR and SS on every one of them, is
    well below it pooled, and its covariance covers its error on most steps; taking the network's
    estimate there too, it would rest far off the ratio."""
    from fusion.learned.evaluate import score
    from fusion.learned.sensor import predict
    from fusion.studies.out_of_range import RATIO_LIMIT, draw_objects, simulate

    seqs, _ = simulate(draw_objects(n=3, seed=11), trials_per_object=2, seed=11, progress=False)
    network, _ = load(default_model_path())
    nets = [predict(network, s) for s in seqs]
    fused = [run_fused(_bundled_params(), s, p) for s, p in zip(seqs, nets)]
    net_rows, ekf_rows = ({r["object"]: r for r in score(estimates, seqs, estimator=name, split="out-of-range")}
                          for name, estimates in (("lstm", nets), ("ekf", fused)))
    assert len(net_rows) == 4 and net_rows["all"]["alpha_mae_deg_SS"] > 20.0  # three objects; the network is lost
    for obj, net_row in net_rows.items():
        for section in ("DR", "SS"):
            assert ekf_rows[obj][f"alpha_mae_deg_{section}"] <= RATIO_LIMIT * net_row[f"alpha_mae_deg_{section}"], obj
    assert ekf_rows["all"]["alpha_mae_deg_DR"] < 0.6 * net_rows["all"]["alpha_mae_deg_DR"]  # 0.45
    assert ekf_rows["all"]["alpha_mae_deg_SS"] < 0.2 * net_rows["all"]["alpha_mae_deg_SS"]  # 0.014
    assert ekf_rows["all"]["nees_in_bounds"] > 0.85  # its covariance says how wrong it is on most steps: 0.91
    # measuring the network on every frame, its confident errors at rest pull the state off the ratio: SS 14×
    every_frame = [run_fused(_bundled_params(), s, p, envelope=False) for s, p in zip(seqs, nets)]
    unfenced = next(r for r in score(every_frame, seqs, estimator="ekf", split="out-of-range") if r["object"] == "all")
    assert unfenced["alpha_mae_deg_SS"] > 3.0 * ekf_rows["all"]["alpha_mae_deg_SS"]


def test_a_fast_out_of_range_fall_keeps_the_fused_estimate_in_its_range():
    """A 314 mm, 237 g box held 88 mm from its CoM (``oor2_0053`` of ``pivot bench out-of-range
    --object-seed 2``, its Rotate-To-Stop trial 306) falls 100° at up to 315 °/s while the network's
    α̂ stays at 0°: the fused α must stay in [0°, 180°] (within a degree) and its σ within the range
    (the filter's own σ_α reached 580°, and its bounds, applied in turn, left α at −1351°)."""
    from fusion.data.sequences import TrialSequence
    from fusion.learned.sensor import predict
    from fusion.sim.protocols import sampled_trials
    from fusion.studies.out_of_range import PROTOCOLS, SIM_CONFIG, draw_objects

    spec = sampled_trials(draw_objects(n=100, seed=2), list(PROTOCOLS), n_trials=400, seed=0)[306]
    assert spec.obj.name == "oor2_0053"
    seq = TrialSequence.from_trial(simulate_trial(spec, SIM_CONFIG).trial, "oor2_0053")
    network, _ = load(default_model_path())
    fused = run_fused(_bundled_params(), seq, predict(network, seq))
    assert seq.alpha_true_deg.max() > 90.0  # the fall
    assert np.all((fused.alpha_deg > -1.0) & (fused.alpha_deg < 181.0))
    assert np.all(fused.alpha_std_deg < 180.0)
