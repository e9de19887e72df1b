"""`pivot train`, `evaluate`, `model info` and `bench infer` end to end on a handful of simulated trials."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from fusion.cli.main import main
from fusion.fused import MIN_NEES_IN_BOUNDS, NOISE_SCALES, FusionParams
from fusion.learned import load

DESIGN_KEYS = {"estimator", "object", "split", "n_trials", "alpha_mae_deg_IS", "alpha_mae_deg_DR", "alpha_mae_deg_SS",
               "omega_mae_deg_s_IS", "omega_mae_deg_s_DR", "omega_mae_deg_s_SS", "alpha_cov1", "alpha_cov2",
               "omega_cov1", "omega_cov2", "nll"}


@pytest.fixture(scope="module")
def data(pill_earbud_data):
    return pill_earbud_data


def test_train_then_evaluate_its_held_out_part(data, tmp_path, capsys):
    model = tmp_path / "m.safetensors"
    assert main(["train", "--data", str(data), "--model", "rse-lstm", "--split", "object:pill", "--epochs", "2",
                 "--out", str(model), "--json", str(tmp_path / "train.json"), "--no-progress"]) == 0
    trained = json.loads((tmp_path / "train.json").read_text())
    assert trained["kind"] == "evaluate" and DESIGN_KEYS <= set(trained["rows"][0])
    assert {r["object"] for r in trained["rows"]} == {"all", "pill"}
    capsys.readouterr()
    assert main(["evaluate", "--model", str(model), "--data", str(data), "--json", str(tmp_path / "ev.json")]) == 0
    assert "held-out part (object:pill" in capsys.readouterr().out
    again = json.loads((tmp_path / "ev.json").read_text())
    assert again["rows"][0]["alpha_mae_deg_DR"] == pytest.approx(trained["rows"][0]["alpha_mae_deg_DR"], rel=1e-6)
    assert main(["model", "info", str(model)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["model"]["kind"] == "rse-lstm" and info["training"]["split"] == "object:pill"
    assert info["n_channels"] == 142 and len(info["training"]["data_hash"]) == 16


def test_missing_model_and_bad_split_are_clear_errors(data, tmp_path, capsys):
    assert main(["evaluate", "--model", str(tmp_path / "none.safetensors"), "--data", str(data)]) == 2
    assert "no such model file" in capsys.readouterr().err
    assert main(["train", "--data", str(data), "--split", "object:magnet", "--epochs", "1",
                 "--out", str(tmp_path / "x.safetensors"), "--no-progress"]) == 2
    assert "holds out no trial" in capsys.readouterr().err


def test_bench_infer_reports_both_presets(tmp_path):
    assert main(["bench", "infer", "--frames", "30", "--json", str(tmp_path / "b.json")]) == 0
    rows = json.loads((tmp_path / "b.json").read_text())["rows"]
    assert [r["preset"] for r in rows] == ["small", "paper"]
    assert all(r["stage"] == "network" and r["n"] == 30 and 0 < r["p50_ms"] <= r["p99_ms"] for r in rows)


@pytest.mark.slow
def test_fit_fusion_then_evaluate_network_and_ekf_side_by_side(data, tmp_path, capsys):
    model = tmp_path / "m.safetensors"
    assert main(["train", "--data", str(data), "--split", "object:pill", "--epochs", "1", "--out", str(model),
                 "--no-progress"]) == 0
    assert main(["evaluate", "--model", str(model), "--data", str(data), "--fuse", "ekf"]) == 2
    assert "fit-fusion" in capsys.readouterr().err
    assert main(["model", "fit-fusion", str(model), "--data", str(data), "--json", str(tmp_path / "fit.json"),
                 "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "own training part" in out and "process-noise candidates" in out
    fitted = FusionParams.from_checkpoint(load(model)[1])
    assert fitted.input_envelope is None  # no torque: the network on every frame
    candidates = json.loads((tmp_path / "fit.json").read_text())["rows"]
    # one per scale (no torque σ₁ to choose), then, where a fast inflation was measured, the choice without it
    scales, extra = candidates[:len(NOISE_SCALES)], candidates[len(NOISE_SCALES):]
    assert [c["noise_scale"] for c in scales] == list(NOISE_SCALES)
    assert len(extra) <= 1 and all(not c["fast_inflation"] for c in extra)
    assert len({c["fast_inflation"] for c in scales}) == 1
    passing = [c for c in candidates if c["nees_in_bounds"] >= MIN_NEES_IN_BOUNDS] or candidates[:1]
    best = min(passing, key=lambda c: c["alpha_mae_deg_DR"] + c["alpha_mae_deg_SS"])
    assert best["gap_deg"] == 0.0
    (chosen,) = [c for c in candidates if c["chosen"]]
    assert chosen in passing and (chosen is best or chosen["gap_deg"] <= 2.0 * chosen["gap_se_deg"])
    assert fitted.prior.noise_scale == chosen["noise_scale"]
    assert (fitted.ekf.r_inflation_fast is not None) == chosen["fast_inflation"]
    assert main(["evaluate", "--model", str(model), "--data", str(data), "--fuse", "none,ekf",
                 "--json", str(tmp_path / "f.json")]) == 0
    rows = json.loads((tmp_path / "f.json").read_text())["rows"]
    assert [r["estimator"] for r in rows if r["object"] == "all"] == ["rse-lstm", "ekf"]
    ekf = next(r for r in rows if r["estimator"] == "ekf" and r["object"] == "all")
    assert DESIGN_KEYS | {"nees_in_bounds"} <= set(ekf) and 0.0 <= ekf["nees_in_bounds"] <= 1.0
    assert main(["evaluate", "--model", str(model), "--data", str(data), "--fuse", "kalman"]) == 2
    assert "--fuse takes none, ekf, smoother" in capsys.readouterr().err
    trial = sorted(data.glob("*pill*.parquet"))[0]
    assert main(["smooth", str(trial), "--model", str(model), "--out", str(tmp_path / "sm"),
                 "--json", str(tmp_path / "s.json")]) == 0
    smoothed = pq.read_table(tmp_path / "sm" / f"{trial.stem}.smoothed.parquet")
    assert smoothed.num_rows == pq.read_table(trial).num_rows
    assert {"alpha_deg", "omega_deg_s", "alpha_var_deg2", "omega_var_deg2_s2"} <= set(smoothed.column_names)
    assert np.all(smoothed.column("alpha_var_deg2").to_numpy() > 0)
    path = tmp_path / "sm" / f"{trial.stem}.smoothed.parquet"  # a CRC per page, as trial files carry
    chunk = pq.ParquetFile(path).metadata.row_group(0).column(smoothed.column_names.index("alpha_deg"))
    data = bytearray(path.read_bytes())
    data[chunk.data_page_offset + chunk.total_compressed_size - 8] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(OSError, match="(?i)checksum"):
        pq.ParquetFile(path, page_checksum_verification=True).read()
    assert json.loads((tmp_path / "s.json").read_text())["rows"][0]["trial"] == trial.name
    assert main(["smooth", str(tmp_path / "missing.parquet"), "--model", str(model), "--out", str(tmp_path)]) == 2


@pytest.mark.slow
def test_bench_fuse_reports_each_stage_and_smoother_throughput(data, torque_free_model, tmp_path):
    """On the bundled model less the torque (conftest): the bench's rows are the subject, not the torque factors."""
    assert main(["bench", "fuse", "--data", str(data), "--model", str(torque_free_model), "--trials", "2",
                 "--json", str(tmp_path / "b.json")]) == 0
    rows = {r["stage"]: r for r in json.loads((tmp_path / "b.json").read_text())["rows"]}
    assert set(rows) == {"network", "ekf", "tick", "smoother_batch", "smoother_fixed_lag_step", "isam2_fixed_lag_step"}
    assert rows["tick"]["p50_ms"] >= rows["network"]["p50_ms"] and rows["smoother_batch"]["per_second"] > 0
    assert rows["smoother_batch"]["mean_iterations"] >= 2 and rows["smoother_fixed_lag_step"]["n"] > 100
    assert rows["isam2_fixed_lag_step"]["n"] == rows["smoother_fixed_lag_step"]["n"]


def test_bench_out_of_range_scores_network_and_ekf_on_fresh_objects(tmp_path):
    """Per object, the EKF/network ratio is its own two MAEs' ratio; the pooled NEES share lies between
    its held and slipped-in-the-hold parts, and between its fast-fall and slower parts."""
    assert main(["bench", "out-of-range", "--objects", "2", "--trials-per-object", "2", "--no-progress",
                 "--json", str(tmp_path / "o.json")]) == 0
    rows = json.loads((tmp_path / "o.json").read_text())["rows"]
    objects = [r for r in rows if r["object"].startswith("oor")]
    assert len(objects) == 2
    for r in objects:
        for section in ("DR", "SS"):
            assert r[f"ekf_ratio_{section}"] == pytest.approx(r[f"ekf_alpha_mae_deg_{section}"]
                                                               / r[f"lstm_alpha_mae_deg_{section}"])
    # the NEES share apart for trials the hold held and those it did not is the pooled one's split
    overall = next(r for r in rows if r["object"] == "all")
    for split in (("slipped_in_hold", "held", "slipped"), ("fast_fall", "fast", "slower")):
        share, one, other = (overall[k] for k in (f"share_{split[0]}", f"ekf_nees_in_bounds_{split[1]}",
                                                   f"ekf_nees_in_bounds_{split[2]}"))
        assert 0.0 <= share <= 1.0
        if 0.0 < share < 1.0:
            assert min(one, other) <= overall["ekf_nees_in_bounds"] <= max(one, other)


def test_fine_tuning_starts_from_the_checkpoint_and_keeps_its_normalisation(data, tmp_path):
    """--init: the same architecture and input normalisation, weights moved from the start point,
    and the record says where it started."""
    import torch

    from fusion.learned import load

    base, tuned = tmp_path / "base.safetensors", tmp_path / "tuned.safetensors"
    assert main(["train", "--data", str(data), "--model", "gru", "--split", "object:pill", "--epochs", "1",
                 "--out", str(base), "--no-progress"]) == 0
    assert main(["train", "--data", str(data), "--init", str(base), "--split", "object:earbud", "--epochs", "1",
                 "--lr", "1e-4", "--out", str(tuned), "--no-progress"]) == 0
    (m0, i0), (m1, i1) = load(base), load(tuned)
    assert m1.config == m0.config and i1.channels == i0.channels and i1.training["init"]["model"] == str(base)
    torch.testing.assert_close(m1.input_mean, m0.input_mean)
    torch.testing.assert_close(m1.input_std, m0.input_std)
    moved = [not torch.equal(a, b) for (n, a), (_, b) in zip(m0.state_dict().items(), m1.state_dict().items())
             if not n.startswith("input_")]
    assert any(moved) and i1.training["train"]["lr"] == 1e-4


@pytest.fixture(scope="module")
def swapped_model(tmp_path_factory):
    """The bundled model with two channels swapped in its header's layout (its weights untouched)."""
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    from fusion.learned import default_model_path
    from fusion.learned.checkpoint import META_KEY

    with safe_open(str(default_model_path()), framework="pt") as f:
        header = json.loads(f.metadata()[META_KEY])
    header["channels"][0], header["channels"][1] = header["channels"][1], header["channels"][0]
    path = tmp_path_factory.mktemp("swapped") / "swapped.safetensors"
    save_file(load_file(str(default_model_path())), str(path), metadata={META_KEY: json.dumps(header)})
    return path


@pytest.mark.parametrize("command", [
    ["evaluate", "--model", "{model}", "--data", "{data}"],
    ["train", "--data", "{data}", "--init", "{model}", "--epochs", "1", "--out", "{out}", "--no-progress"],
    ["model", "fit-fusion", "{model}", "--data", "{data}", "--out", "{out}"],
    ["bench", "fuse", "--data", "{data}", "--model", "{model}", "--trials", "1"],
    ["smooth", "{trial}", "--model", "{model}", "--out", "{out}"],
    ["calibrate", "--data", "{data}", "--model", "{model}", "--out", "{out}", "--no-progress"],
    ["control", "--sim", "--model", "{model}", "--goal", "30", "--no-progress"],
    ["control", "--sim", "--mlp-model", "{model}", "--goal", "30", "--no-progress"],
    ["control", "--hil", "--model", "{model}", "--goal", "30", "--no-progress"],
], ids=["evaluate", "train-init", "fit-fusion", "bench-fuse", "smooth", "calibrate", "control-sim", "control-sim-mlp",
        "control-hil"])
def test_every_command_refuses_a_model_whose_channel_layout_is_not_the_data(data, swapped_model, tmp_path, capsys,
                                                                           command):
    """The layout is checked where every model is loaded: no command runs it, none writes anything."""
    out = tmp_path / "out.safetensors"
    fill = {"model": str(swapped_model), "data": str(data), "out": str(out), "trial": str(sorted(data.glob("*.parquet"))[0])}
    assert main([arg.format(**fill) for arg in command]) == 2
    err = capsys.readouterr().err
    assert f"{swapped_model}: the model's input layout is not the data's (the same channels in another order)" in err
    assert "which the model reads as 's0_gfY' and the data holds as 's0_gfX'" in err
    assert not out.exists()


def test_train_and_import_paper_replace_a_checkpoint_only_with_overwrite(data, tmp_path, capsys):
    """Refused before any training; never onto the input itself."""
    import torch
    from torch import nn

    out = tmp_path / "m.safetensors"
    out.write_bytes(b"a checkpoint worth keeping")
    train = ["train", "--data", str(data), "--model", "mlp", "--epochs", "1", "--out", str(out), "--no-progress"]
    assert main(train) == 2
    captured = capsys.readouterr()
    assert f"{out} already exists; pass --overwrite to replace it" in captured.err and "training" not in captured.out
    assert out.read_bytes() == b"a checkpoint worth keeping"
    assert main([*train, "--overwrite"]) == 0
    assert out.read_bytes() != b"a checkpoint worth keeping"
    assert main([*train, "--init", str(out), "--overwrite"]) == 2  # fine-tuning in place would lose its start
    assert "is the --init checkpoint itself" in capsys.readouterr().err

    paper = tmp_path / "paper.pt"
    torch.save({"lstm.weight_ih_l0": torch.zeros(16, 142), "lstm.weight_hh_l0": torch.zeros(16, 4),
                "lstm.bias_ih_l0": torch.zeros(16), "lstm.bias_hh_l0": torch.zeros(16),
                **{f"{name}.{p}": getattr(layer, p).detach() for name, layer in
                   (("output_linear", nn.Linear(4, 3)), ("output_linear_final", nn.Linear(3, 2)))
                   for p in ("weight", "bias")}}, paper)
    trained = out.read_bytes()
    assert main(["model", "import-paper", str(paper), "--out", str(out)]) == 2
    assert f"{out} already exists; pass --overwrite" in capsys.readouterr().err and out.read_bytes() == trained
    assert main(["model", "import-paper", str(paper), "--out", str(paper), "--overwrite"]) == 2
    assert "is the state_dict itself" in capsys.readouterr().err
    assert main(["model", "import-paper", str(paper), "--out", str(out), "--overwrite"]) == 0
    assert out.read_bytes() != trained
