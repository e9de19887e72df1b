"""The learned estimators: streaming equals batch, batching, checkpoints, the paper-layout import,
the evaluation's section errors, and a planted-signal training run that must learn."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from fusion.data.channels import CHANNELS, N_CHANNELS
from fusion.data.sequences import Split, TrialSequence
from fusion.data.timing import DT_S, IS_SAMPLES, SS_SAMPLES
from fusion.estimate import Estimate
from fusion.learned import (
    CheckpointError,
    ModelConfig,
    ModelKind,
    Outputs,
    StreamingSensor,
    TrainConfig,
    build,
    import_paper,
    load,
    predict,
    save,
    train,
)
from fusion.learned.checkpoint import META_KEY, read_info
from fusion.learned.data import crop_collate, input_statistics
from fusion.learned.evaluate import section_errors


def tiny(kind: ModelKind, **kw) -> ModelConfig:
    return ModelConfig(kind=kind, hidden=8, layers=2, dropout=0.1, head=(8,), window=5, **kw)


def seq(n: int = 120, seed: int = 0, obj: str = "pill", shape: str = "cylinder") -> TrialSequence:
    rng = np.random.default_rng(seed)
    return TrialSequence(name=f"{obj}{seed}", object_name=obj, shape=shape,
                         frames=rng.standard_normal((n, N_CHANNELS)).astype(np.float32),
                         alpha_deg=np.cumsum(rng.random(n)), omega_deg_s=rng.standard_normal(n) * 10)


@pytest.mark.parametrize("kind", list(ModelKind))
def test_streaming_equals_batch(kind):
    torch.manual_seed(0)
    model = build(tiny(kind)).eval()
    model.set_normalisation(torch.randn(N_CHANNELS), torch.rand(N_CHANNELS) + 0.5)
    x = torch.randn(3, 50, N_CHANNELS)
    with torch.inference_mode():
        batch = model(x)
        state, outs = None, []
        for t in range(x.shape[1]):
            out, state = model.step(x[:, t], state)
            outs.append(out)
    torch.testing.assert_close(torch.stack(outs, dim=1), batch, rtol=1e-5, atol=1e-6)


def test_streaming_sensor_equals_the_batch_pass_and_refuses_bad_frames():
    torch.manual_seed(1)
    model = build(tiny(ModelKind.RSE_LSTM)).eval()
    s = seq(30)
    est = StreamingSensor(model)
    got = [est.step(f) for f in s.frames]
    ref = predict(model, s)
    np.testing.assert_allclose([g.alpha_deg for g in got], ref.alpha_deg, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose([g.omega_std_deg_s for g in got], ref.omega_std_deg_s, rtol=1e-4)
    with torch.inference_mode():  # the units: the output head's scaled value times the config's scale
        raw = model(torch.from_numpy(s.frames)[None])[0].double().numpy()
    np.testing.assert_allclose(ref.alpha_deg, raw[:, 0] * model.config.alpha_scale_deg, rtol=1e-6)
    np.testing.assert_allclose(ref.omega_std_deg_s**2, np.exp(raw[:, 3]) * model.config.omega_scale_deg_s**2, rtol=1e-6)
    with pytest.raises(ValueError, match="142 channels"):
        est.step(np.zeros(141))
    bad = np.zeros(N_CHANNELS)
    bad[7] = np.nan
    with pytest.raises(ValueError, match="channel 7"):
        est.step(bad)


def test_crop_collate_crops_to_the_shortest_keeping_the_start():
    a, b = seq(40, 0), seq(25, 1)
    frames, tgt = crop_collate([(a.frames, np.ones((40, 2), np.float32)), (b.frames, np.zeros((25, 2), np.float32))])
    assert frames.shape == (2, 25, N_CHANNELS) and tgt.shape == (2, 25, 2)
    np.testing.assert_array_equal(frames[0].numpy(), a.frames[:25])
    np.testing.assert_array_equal(frames[1].numpy(), b.frames)


def test_input_statistics_are_the_training_frames_own():
    seqs = [seq(30, i) for i in range(3)]
    mean, std = input_statistics(seqs)
    allf = np.concatenate([s.frames for s in seqs])
    np.testing.assert_allclose(mean.numpy(), allf.mean(0), atol=1e-5)
    np.testing.assert_allclose(std.numpy(), allf.std(0), atol=1e-5)


def test_splits_hold_out_what_they_name():
    seqs = [seq(100, i, obj, shape) for i, (obj, shape) in enumerate(
        [("pill", "cylinder"), ("pill", "cylinder"), ("earbud", "box"), ("magnet", "box"), ("spray1", "cylinder")] * 2)]
    train_, test = Split("object:pill").parts(seqs, seed=0)
    assert {s.object_name for s in test} == {"pill"} and "pill" not in {s.object_name for s in train_}
    train_, test = Split("class:box").parts(seqs, seed=0)
    assert {s.shape for s in test} == {"box"} and {s.shape for s in train_} == {"cylinder"}
    train_, test = Split("random").parts(seqs, seed=3)
    assert len(test) == 2 and len(train_) == 8 and not {s.name for s in test} & {s.name for s in train_}
    assert [s.name for s in Split("random").parts(seqs, seed=3)[1]] == [s.name for s in test]
    with pytest.raises(ValueError, match="no trial"):
        Split("object:toothbrush").parts(seqs, seed=0)
    with pytest.raises(ValueError, match="unknown split"):
        Split("objects:pill")


def test_section_errors_match_a_hand_computation():
    s = seq(200, 4)
    rng = np.random.default_rng(5)
    p = Estimate.from_degrees(alpha_deg=s.alpha_deg + rng.standard_normal(200), omega_deg_s=s.omega_deg_s + 2.0,
                              alpha_std_deg=np.ones(200), omega_std_deg_s=np.ones(200))
    e = section_errors(p, s)
    err = np.abs(p.alpha_deg - s.alpha_deg)
    assert e["alpha_mae_deg_IS"] == pytest.approx(err[:IS_SAMPLES].mean())
    assert e["alpha_mae_deg_DR"] == pytest.approx(err[IS_SAMPLES:-SS_SAMPLES].mean())
    assert e["alpha_mae_deg_SS"] == pytest.approx(err[-SS_SAMPLES:].mean())
    assert e["omega_mae_deg_s_DR"] == pytest.approx(2.0)


def test_output_ablation_derives_the_untrained_output():
    torch.manual_seed(2)
    s = seq(60, 6)
    p_alpha = predict(build(tiny(ModelKind.RSE_LSTM, outputs=Outputs.ALPHA)).eval(), s)
    np.testing.assert_allclose(p_alpha.omega_deg_s[1:], np.diff(p_alpha.alpha_deg) / DT_S)
    p_omega = predict(build(tiny(ModelKind.GRU, outputs=Outputs.OMEGA)).eval(), s)
    np.testing.assert_allclose(np.diff(p_omega.alpha_deg), p_omega.omega_deg_s[1:] * DT_S)
    assert np.isnan(p_omega.alpha_std_deg).all()


@pytest.mark.parametrize("outputs", [Outputs.ALPHA, Outputs.OMEGA])
def test_a_streamed_single_output_model_derives_the_other_as_the_batch_pass_does(outputs):
    """Not the untrained head: an α-only model's ω is its α's finite difference with no variance (NaN),
    an ω-only model's α the integral of its ω — frame by frame exactly what the batch pass gives."""
    torch.manual_seed(7)
    model = build(tiny(ModelKind.RSE_LSTM, outputs=outputs)).eval()
    s = seq(40, 8)
    sensor = StreamingSensor(model)
    streamed = Estimate.stack([sensor.step(f) for f in s.frames])
    batch = predict(model, s)
    np.testing.assert_allclose(streamed.mean, batch.mean, rtol=1e-5, atol=1e-5)  # float32 steps; ω = Δα·60
    np.testing.assert_allclose(streamed.cov, batch.cov, rtol=1e-5, atol=1e-9)  # NaN where batch has NaN
    with torch.inference_mode():
        head = model(torch.from_numpy(s.frames)[None])[0].double().numpy()
    if outputs is Outputs.ALPHA:
        assert np.isnan(streamed.omega_std_deg_s).all() and np.isfinite(streamed.alpha_std_deg).all()
        np.testing.assert_allclose(streamed.omega_deg_s[1:], np.diff(streamed.alpha_deg) / DT_S, rtol=1e-6)
        untrained = head[:, 1] * model.config.omega_scale_deg_s
    else:
        assert np.isnan(streamed.alpha_std_deg).all() and np.isfinite(streamed.omega_std_deg_s).all()
        untrained = head[:, 0] * model.config.alpha_scale_deg
        assert streamed.alpha_deg[0] == 0.0
    derived = streamed.omega_deg_s if outputs is Outputs.ALPHA else streamed.alpha_deg
    assert not np.allclose(derived[1:], untrained[1:], rtol=1e-3)


def test_checkpoint_round_trip_and_refusals(tmp_path):
    torch.manual_seed(3)
    model = build(tiny(ModelKind.MLP)).eval()
    model.set_normalisation(torch.randn(N_CHANNELS), torch.rand(N_CHANNELS) + 0.1)
    path = save(model, tmp_path / "m.safetensors", training={"seed": 3})
    loaded, info = load(path)
    assert info.config == model.config and info.training == {"seed": 3}
    x = torch.randn(1, 20, N_CHANNELS)
    with torch.inference_mode():
        torch.testing.assert_close(loaded(x), model(x))
    with pytest.raises(CheckpointError, match="no such model file"):
        load(tmp_path / "missing.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a model")
    with pytest.raises(CheckpointError, match="not a safetensors checkpoint"):
        read_info(tmp_path / "junk.safetensors")
    save_file({"w": torch.zeros(1)}, str(tmp_path / "other.safetensors"), metadata={"x": "y"})
    with pytest.raises(CheckpointError, match="no pivot-fusion header"):
        read_info(tmp_path / "other.safetensors")
    header = json.dumps({"format": "pivot-fusion-model", "version": 99})
    save_file({"w": torch.zeros(1)}, str(tmp_path / "future.safetensors"), metadata={META_KEY: header})
    with pytest.raises(CheckpointError, match="version 99"):
        read_info(tmp_path / "future.safetensors")


def _rewritten(path, out, *, channels=None, tensors=None):
    """A copy of the checkpoint ``path`` with its header's channels or its tensors replaced."""
    with safe_open(str(path), framework="pt") as f:
        header = json.loads(f.metadata()[META_KEY])
    header["channels"] = list(channels) if channels is not None else header["channels"]
    save_file(tensors if tensors is not None else load_file(str(path)), str(out), metadata={META_KEY: json.dumps(header)})
    return out


def test_load_refuses_another_channel_layout_and_non_finite_weights(tmp_path):
    """The loader every command goes through: a header whose layout is not the data's (two channels
    swapped, one missing) and NaN or infinite weights are refused, saying what differs."""
    path = save(build(tiny(ModelKind.MLP)).eval(), tmp_path / "m.safetensors", training={})
    swapped = list(CHANNELS)
    swapped[3], swapped[5] = swapped[5], swapped[3]
    with pytest.raises(CheckpointError, match=r"same channels in another order\): 2 of 142 columns differ, first "
                                              r"column 3, which the model reads as 's0_gtZ' and the data holds as "
                                              r"'s0_gtX'; retrain it with `pivot train`") as err:
        load(_rewritten(path, tmp_path / "swapped.safetensors", channels=swapped))
    assert str(tmp_path / "swapped.safetensors") in str(err.value)
    with pytest.raises(CheckpointError, match="expects 141 input channels, the data has 142"):
        load(_rewritten(path, tmp_path / "short.safetensors", channels=CHANNELS[:-1]))
    for bad in (float("nan"), float("inf")):
        tensors = load_file(str(path))
        tensors["input_std"][7] = bad
        with pytest.raises(CheckpointError, match="1 weight tensor\\(s\\) hold NaN or infinity, first 'input_std'"):
            load(_rewritten(path, tmp_path / "nan.safetensors", tensors=tensors))
    assert load(_rewritten(path, tmp_path / "same.safetensors"))[1].channels == CHANNELS


class PaperRegressionLstm(nn.Module):
    """A reference built from the paper's description: LSTM, then two Linear layers, outputs [ω/400, α/90]."""

    def __init__(self, hidden: int, layers: int, head: int) -> None:
        super().__init__()
        self.lstm = nn.LSTM(N_CHANNELS, hidden, num_layers=layers, batch_first=True)
        self.output_linear = nn.Linear(hidden, head)
        self.output_linear_final = nn.Linear(head, 2)

    def forward(self, x):
        return self.output_linear_final(self.output_linear(self.lstm(x)[0]))


def test_paper_layout_import_gives_the_reference_outputs(tmp_path):
    torch.manual_seed(4)
    ref = PaperRegressionLstm(hidden=12, layers=3, head=10).eval()
    torch.save(ref.state_dict(), tmp_path / "paper.pt")
    model, info = load(import_paper(tmp_path / "paper.pt", tmp_path / "paper.safetensors"))
    x = torch.randn(2, 30, N_CHANNELS) * 3
    with torch.inference_mode():
        want, got = ref(x), model(x)
    torch.testing.assert_close(got[..., 0], want[..., 1])  # α/90
    torch.testing.assert_close(got[..., 1], want[..., 0])  # ω/400
    assert info.config.hidden == 12 and info.config.layers == 3 and not info.config.variance_head
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="RegressionLSTM layout"):
        import_paper(tmp_path / "other.pt", tmp_path / "x.safetensors")


def test_a_tiny_training_run_learns_a_planted_signal():
    """α is the running sum of channel 0, ω channel 1: an LSTM must learn to integrate."""
    rng = np.random.default_rng(7)
    seqs = []
    for i in range(16):
        frames = rng.standard_normal((60, N_CHANNELS)).astype(np.float32) * 0.1
        frames[:, 0] = np.abs(rng.standard_normal(60)) * (rng.random() < 0.8)
        seqs.append(TrialSequence(name=str(i), object_name="x", shape="box", frames=frames,
                                  alpha_deg=np.cumsum(frames[:, 0]) * 0.9, omega_deg_s=frames[:, 1] * 40.0))
    config = ModelConfig(kind=ModelKind.RSE_LSTM, hidden=16, layers=1, dropout=0.0, head=(16,))
    model, history = train(config, seqs, config=TrainConfig(epochs=25, batch_size=8, lr=1e-2, seed=0), progress=False)
    assert history[-1]["mean_loss"] < 0.25 * history[0]["mean_loss"]
    assert history[-1]["variance_loss"] < history[0]["variance_loss"]  # the variance head learns too
