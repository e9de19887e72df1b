"""The network's input envelope: the range of its training frames, and the fusions not measuring the
network on a frame beyond it — the EKF, streaming and over a logged trial, and the smoother alike."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fusion.data.channels import N_CHANNELS, global_index
from fusion.data.sequences import TrialSequence
from fusion.data.trial import Protocol
from fusion.fused import FusedEstimator, FusionParams, run_fused
from fusion.learned import default_model_path, load
from fusion.learned.envelope import MARGIN_STD, InputEnvelope
from fusion.learned.sensor import predict
from fusion.sim import select_objects, simulate_trial
from fusion.sim.protocols import TrialSpec
from fusion.smoother import solve_batch
from fusion.trial_problem import TrialProblem


def test_the_envelope_is_the_training_range_widened_by_the_margin():
    rng = np.random.default_rng(0)
    trials = [rng.uniform(-1.0, 1.0, (50, N_CHANNELS)), rng.uniform(0.0, 3.0, (20, N_CHANNELS))]
    std = np.full(N_CHANNELS, 0.5)
    envelope = InputEnvelope.of(trials, std)
    both = np.concatenate(trials)
    np.testing.assert_allclose(envelope.low, both.min(axis=0) - MARGIN_STD * 0.5)
    np.testing.assert_allclose(envelope.high, both.max(axis=0) + MARGIN_STD * 0.5)
    assert not envelope.outside(both).any()
    frame = both[0].copy()
    frame[7] = envelope.high[7] - 1e-9  # beyond every training frame, within the margin
    assert not envelope.outside(frame)
    frame[7] = envelope.high[7] + 1e-9
    low = both[1].copy()
    low[140] = envelope.low[140] - 1e-9
    assert envelope.outside(frame) and envelope.outside(low)
    assert envelope.outside(np.stack([both[2], frame, low])).tolist() == [False, True, True]
    with pytest.raises(ValueError, match="one bound per channel"):
        InputEnvelope(low=np.zeros(3), high=np.ones(3))


def test_fusion_params_keep_the_envelope_through_json():
    _, info = load(default_model_path())
    params = FusionParams.from_checkpoint(info)
    envelope = InputEnvelope(low=np.arange(N_CHANNELS) - 0.25, high=np.arange(N_CHANNELS) + 1.5)
    back = FusionParams.from_json_dict(dataclasses.replace(params, input_envelope=envelope).to_json_dict())
    np.testing.assert_array_equal(back.input_envelope.low, envelope.low)
    np.testing.assert_array_equal(back.input_envelope.high, envelope.high)
    assert back.input_envelope == envelope and back.input_envelope != InputEnvelope(envelope.low, envelope.high + 1.0)
    bare = dataclasses.replace(params, input_envelope=None).to_json_dict()
    assert "input_envelope" not in bare and FusionParams.from_json_dict(bare).input_envelope is None


@pytest.fixture(scope="module")
def cut_trial():
    """A simulated Angle-Goal trial of an unseen object, the bundled network's estimate of it, and
    the bundled fusion with an envelope that every frame fits but the ones whose normal force on
    pad 0 exceeds its median over the trial (about half of them, during the hold and the slide)."""
    network, info = load(default_model_path())
    spec = TrialSpec(obj=select_objects("spray1")[0], protocol=Protocol.ANGLE_GOAL, approach_deg=30.0,
                     perturb_deg=0.0, taped=False, seed=4, goal_deg=60.0)
    seq = TrialSequence.from_trial(simulate_trial(spec).trial, "cut")
    channel = global_index(0, "gfZ")
    high = np.full(N_CHANNELS, np.inf)
    high[channel] = np.median(seq.frames[:, channel])
    envelope = InputEnvelope(low=np.full(N_CHANNELS, -np.inf), high=high)
    params = dataclasses.replace(FusionParams.from_checkpoint(info), input_envelope=envelope)
    cut = seq.frames[:, channel] > high[channel]
    assert 0.2 < cut.mean() < 0.8
    return network, params, seq, predict(network, seq), cut


def _unmeasured(net, cut):
    return dataclasses.replace(net, mean=np.where(cut[:, None], np.nan, net.mean))


def test_the_ekf_does_not_measure_the_network_beyond_the_envelope(cut_trial):
    """Over the trial: as the EKF fed the network's estimate with those frames dropped. Streaming:
    the same, and each frame's estimate still carries what the network said."""
    network, params, seq, net, cut = cut_trial
    bare = dataclasses.replace(params, input_envelope=None)
    enveloped = run_fused(params, seq, net)
    np.testing.assert_array_equal(enveloped.mean, run_fused(bare, seq, _unmeasured(net, cut)).mean)
    np.testing.assert_array_equal(enveloped.cov, run_fused(bare, seq, _unmeasured(net, cut)).cov)
    assert np.abs(enveloped.alpha_deg - run_fused(bare, seq, net).alpha_deg).max() > 0.1  # it did change something
    estimator = FusedEstimator(network, params, phi0_rad=seq.phi0_rad)
    steps = [estimator.step(frame, gripper_cmd=cmd) for frame, cmd in zip(seq.frames, seq.gripper_cmd)]
    np.testing.assert_allclose([s.mean for s in steps], enveloped.mean, rtol=1e-7, atol=1e-6)  # the gains ~40 rad/s²
    said = np.array([s.network.alpha_deg for s in steps])
    assert np.isfinite(said).all()
    np.testing.assert_allclose(said, net.alpha_deg, rtol=0, atol=1e-3)


def test_the_smoother_does_not_measure_the_network_beyond_the_envelope(cut_trial):
    _, params, seq, net, cut = cut_trial
    mapped = net.mapped(params.network_map)
    problem = TrialProblem(params, mapped, seq)
    assert np.isnan(problem.z[cut]).all() and np.isfinite(problem.z[~cut]).all()
    reference = TrialProblem(dataclasses.replace(params, input_envelope=None), _unmeasured(mapped, cut), seq)
    np.testing.assert_array_equal(solve_batch(problem).mean, solve_batch(reference).mean)


def test_a_fusion_with_the_torque_records_its_trials_envelope_and_one_without_none(pill_earbud_seqs):
    """``fit`` with the torque: the envelope holds every frame of the trials it was fitted on, with
    the margin to spare; without the torque there is none (the prior would be left alone)."""
    from fusion.fused import fit

    network, _ = load(default_model_path())
    seqs = pill_earbud_seqs[:3]
    envelope = fit(network, seqs, torque=True).params.input_envelope
    frames = np.concatenate([s.frames for s in seqs])
    assert not envelope.outside(frames).any()
    margin = MARGIN_STD * network.input_std.numpy()
    np.testing.assert_allclose(envelope.high, frames.max(axis=0) + margin, rtol=1e-6)
    np.testing.assert_allclose(envelope.low, frames.min(axis=0) - margin, rtol=1e-6)
    assert fit(network, seqs, torque=False).params.input_envelope is None
