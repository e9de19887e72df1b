"""The experiment runner: the paper's job lists, resuming without redoing finished jobs, the tables."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fusion.channels import N_CHANNELS
from fusion.learned import Preset, TrialSequence
from fusion.learned.evaluate import SECTION_COLUMNS
from fusion.learned.experiments import PAPER, Experiment, jobs, markdown, run, table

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


def test_a_resumed_experiment_does_not_redo_finished_jobs(tmp_path):
    seqs = _seqs()
    seen = []
    first = run(Experiment.WINDOW, seqs, tmp_path, which=Preset.SMALL, repeats=1, epochs=1, data_hash="h1",
                on_job=lambda job, cached: seen.append(cached))
    assert seen == [False] * 5 and len(list(tmp_path.glob("window_*.json"))) == 5
    victim = sorted(tmp_path.glob("window_*.json"))[2]
    victim.unlink()  # as if the run had been killed before this job finished
    seen.clear()
    second = run(Experiment.WINDOW, seqs, tmp_path, which=Preset.SMALL, repeats=1, epochs=1, data_hash="h1",
                 on_job=lambda job, cached: seen.append(cached))
    assert seen.count(False) == 1 and seen.count(True) == 4
    kept = {r["job"]: r["result"] for r in first}
    for r in second:
        if f"window_{r['job']}.json" != victim.name:
            assert r["result"] == kept[r["job"]]
    seen.clear()
    run(Experiment.WINDOW, seqs, tmp_path, which=Preset.SMALL, repeats=1, epochs=1, data_hash="other data",
        on_job=lambda job, cached: seen.append(cached))
    assert seen == [False] * 5  # results from other data are not reused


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
    assert run(Experiment.WINDOW, seqs, tmp_path, which=Preset.SMALL, repeats=1, epochs=1, data_hash="h",
               finished_only=True) == []
    run(Experiment.WINDOW, seqs, tmp_path, which=Preset.SMALL, repeats=1, epochs=1, data_hash="h")
    sorted(tmp_path.glob("window_*.json"))[0].unlink()
    partial = run(Experiment.WINDOW, seqs, tmp_path, which=Preset.SMALL, repeats=1, epochs=1, data_hash="h",
                  finished_only=True)
    assert len(partial) == 4 and len(list(tmp_path.glob("window_*.json"))) == 4
