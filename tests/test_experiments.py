"""The experiment runner: the paper's job lists, resuming without redoing finished jobs, the tables."""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest

from fusion.data.channels import N_CHANNELS
from fusion.data.sequences import TrialSequence
from fusion.learned import ModelConfig, Outputs, Preset, preset
from fusion.learned.config import ModelKind
from fusion.learned.evaluate import SECTION_COLUMNS
from fusion.studies.experiments import PAPER, Experiment, jobs, markdown, run, table

OBJECTS = ["earbud", "pill"]


def _seqs() -> list[TrialSequence]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(10):
        obj, shape = (OBJECTS[0], "box") if i % 2 else (OBJECTS[1], "cylinder")
        n = 100 + 5 * i
        out.append(TrialSequence(name=f"t{i}", object_name=obj, shape=shape,
                                 frames=rng.standard_normal((n, N_CHANNELS)).astype(np.float32),
                                 alpha_deg=np.linspace(0, 30, n), omega_deg_s=np.full(n, 5.0)))
    return out


def test_job_lists_follow_the_paper():
    assert len(jobs(Experiment.RANDOM, objects=OBJECTS, repeats=5)) == 6 * 5
    assert len(jobs(Experiment.UNSEEN_OBJECTS, objects=[f"o{i}" for i in range(10)], repeats=1)) == 20
    assert {j.window for j in jobs(Experiment.WINDOW, objects=OBJECTS, repeats=1)} == {5, 15, 30, 60, 90}
    unseen_class = jobs(Experiment.UNSEEN_CLASS, objects=OBJECTS, repeats=1)
    assert {j.row for j in unseen_class} == set(PAPER[Experiment.UNSEEN_CLASS])
    assert {j.row for j in jobs(Experiment.RANDOM, objects=OBJECTS, repeats=1)} == set(PAPER[Experiment.RANDOM])
    assert {j.row for j in jobs(Experiment.RECURRENT, objects=OBJECTS, repeats=1)} == set(PAPER[Experiment.RECURRENT])


def _window(seqs, out, *, data_hash="h1", epochs=1, seen=None, **kw):
    on_job = (lambda job, cached: seen.append(cached)) if seen is not None else (lambda job, cached: None)
    return run([Experiment.WINDOW], seqs, out, which=Preset.SMALL, repeats=1, epochs=epochs, data_hash=data_hash,
               on_job=on_job, **kw)[Experiment.WINDOW]


def test_a_resumed_experiment_does_not_redo_finished_jobs(tmp_path):
    seqs = _seqs()
    seen = []
    first = _window(seqs, tmp_path, seen=seen)
    assert seen == [False] * 5 and len(list(tmp_path.glob("mlp_both_w*.json"))) == 5
    victim = sorted(tmp_path.glob("mlp_both_w*.json"))[2]
    victim.unlink()  # as if the run had been killed before this job finished
    seen.clear()
    second = _window(seqs, tmp_path, seen=seen)
    assert seen.count(False) == 1 and seen.count(True) == 4
    kept = {r["job"]: r["result"] for r in first}
    for r in second:
        if f"{r['job']}.json" != victim.name:
            assert r["result"] == kept[r["job"]]
    seen.clear()
    _window(seqs, tmp_path, data_hash="other data", seen=seen)
    assert seen == [False] * 5  # results from other data are not reused
    seen.clear()
    _window(seqs, tmp_path, data_hash="other data", epochs=2, seen=seen)
    assert seen == [False] * 5  # nor results of another training config


def test_a_job_result_carries_what_rebuilds_it(tmp_path):
    [result] = [r for r in _window(_seqs(), tmp_path, data_hash="h9") if r["row"] == "window 30"]
    stored = json.loads((tmp_path / f"{result['job']}.json").read_text())
    assert stored["data_hash"] == "h9" and stored["seed"] == 0 and stored["epochs"] == 1
    assert ModelConfig.from_json_dict(stored["model"]) == preset(ModelKind.MLP, Preset.SMALL, window=30)
    assert stored["train"]["epochs"] == 1 and stored["train"]["seed"] == 0
    assert stored["spec"] == {"kind": "mlp", "split": "random", "seed": 0, "outputs": "both", "window": 30,
                              "subset": None}
    assert stored["n_train"] + stored["n_test"] == 10 and stored["elapsed_s"] > 0 and stored["git_commit"]


def test_experiments_that_need_the_same_training_share_it(tmp_path):
    results = run([Experiment.UNSEEN_OBJECTS, Experiment.RECURRENT], _seqs(), tmp_path, which=Preset.SMALL,
                  repeats=1, epochs=1, data_hash="h", run_one=_stub)
    assert len(list(tmp_path.glob("*.json"))) == 2 * 4  # LSTM, MLP, GRU, RNN × 2 held-out objects
    lstm = {r["job"] for e in results for r in results[e] if r["row"] == "LSTM"}
    assert len(lstm) == 2 and len(results[Experiment.RECURRENT]) == 6 and len(results[Experiment.UNSEEN_OBJECTS]) == 4
    both_random = [j for j in jobs(Experiment.RANDOM, objects=OBJECTS, repeats=1)
                   if j.kind is ModelKind.MLP and j.outputs is Outputs.BOTH]
    window_15 = [j for j in jobs(Experiment.WINDOW, objects=OBJECTS, repeats=1) if j.window == 15]
    assert [j.name for j in both_random] == [j.name for j in window_15]


def _stub(job, *, seqs, which, epochs):
    """A job result without training: what ``run`` needs to file it and to recognise it later."""
    model, train_config = job.configs(which=which, epochs=epochs)
    return {"job": job.name, "model": model.to_json_dict(), "train": train_config.to_json_dict(),
            "result": {k: float(job.seed) for k in SECTION_COLUMNS}}


def test_table_is_mean_and_std_over_a_rows_jobs(tmp_path):
    results = []
    for seed, value in enumerate((1.0, 3.0)):
        result = {k: value for k in SECTION_COLUMNS}
        results.append({"row": "LSTM both", "job": f"j{seed}", "result": result})
    rows = table(Experiment.RANDOM, results)
    assert rows[0]["n_jobs"] == 2
    assert rows[0]["alpha_mae_deg_DR"] == pytest.approx(2.0) and rows[0]["alpha_mae_deg_DR_std"] == pytest.approx(1.0)
    assert rows[0]["paper_alpha_mae_deg_DR"] == "4.39±0.18"
    text = markdown(Experiment.RANDOM, rows)
    assert "| LSTM both | " in text and "2.00±1.00 (4.39±0.18)" in text
    json.dumps(rows)  # plain JSON


def test_finished_only_tabulates_without_training(tmp_path):
    seqs = _seqs()
    assert _window(seqs, tmp_path, data_hash="h", finished_only=True) == []
    _window(seqs, tmp_path, data_hash="h")
    sorted(tmp_path.glob("mlp_both_w*.json"))[0].unlink()
    partial = _window(seqs, tmp_path, data_hash="h", finished_only=True)
    assert len(partial) == 4 and len(list(tmp_path.glob("mlp_both_w*.json"))) == 4


def test_the_example_sweep_file_reads_into_its_configs():
    from pathlib import Path

    from fusion.studies.sweep import Distribution, SweepConfig

    config = SweepConfig.from_toml(Path(__file__).parent.parent / "examples" / "sweep.toml", data=Path("d"))
    assert config.name == "lstm-small" and config.data == Path("d") and config.kind is ModelKind.RSE_LSTM
    assert {p.name: p.distribution for p in config.space} == {"hidden": Distribution.GRID,
                                                             "layers": Distribution.GRID,
                                                             "lr": Distribution.LOGUNIFORM}
    model, train_config = config.configs({"hidden": 128, "layers": 1, "lr": 1e-3})
    assert model == dataclasses.replace(preset(ModelKind.RSE_LSTM, Preset.SMALL), hidden=128, layers=1)
    assert train_config.lr == 1e-3 and train_config.epochs == 20
    fit, validation = config.parts(_seqs())
    assert len(fit) + len(validation) == 8 and not {s.name for s in fit} & {s.name for s in validation}


@pytest.mark.parametrize("text, message", [
    ('[sweep]\ndata = "d"\n[space.width]\ngrid = [1]\n', "cannot sweep 'width'"),
    ('[sweep]\ndata = "d"\n[space.lr]\nuniform = [1]\n', "[low, high]"),
    ('[sweep]\ndata = "d"\nmetric = "loss"\n[space.lr]\nchoice = [1e-3]\n', "metric 'loss'"),
    ('[sweep]\ndata = "d"\nepoch = 3\n[space.lr]\nchoice = [1e-3]\n', "unknown [sweep] keys ['epoch']"),
    ('[sweep]\ndata = "d"\n', "nothing to sweep"),
])
def test_a_bad_sweep_file_is_refused_with_the_reason(tmp_path, text, message):
    from fusion.studies.sweep import SweepConfig

    (tmp_path / "s.toml").write_text(text)
    with pytest.raises(ValueError, match=re.escape(message)):
        SweepConfig.from_toml(tmp_path / "s.toml")
