"""The experiment grid and offline smoothing in local worker processes give what one process gives,
a killed job loses only itself, and a resumed run redoes only it (Ray: tests/test_parallel_ray.py)."""

from __future__ import annotations

import functools
import json
import os
import signal
import time

import pyarrow.parquet as pq
import pytest

from fusion.cli.main import main
from fusion.data.sequences import load_sequences
from fusion.learned import Preset
from fusion.studies.experiments import Experiment, run, run_job
from fusion.studies.parallel import Backend, JobsFailed

GRID = [Experiment.UNSEEN_OBJECTS]  # LSTM and MLP, each holding out pill, then earbud: four jobs


@pytest.fixture(scope="module")
def data(pill_earbud_data):
    return pill_earbud_data


@pytest.fixture(scope="module")
def seqs(data):
    return load_sequences(data)




def _grid(seqs, out, *, backend, run_one=run_job, seen=None):
    on_job = (lambda job, cached: seen.append((job.name, cached))) if seen is not None else (lambda job, cached: None)
    return run(GRID, seqs, out, which=Preset.SMALL, repeats=1, epochs=1, data_hash="h", backend=backend,
               run_one=run_one, on_job=on_job)[GRID[0]]


VICTIM = "rse-lstm_both_w15_object-earbud_all_s0"


def _flaky(job, *, tries, out, how, **shared):
    """``run_job``, except that the victim's first attempt dies (``how``: "kill" its own process with
    SIGKILL, or "raise") once every other job's result is filed; each training leaves a mark in ``tries``."""
    if job.name == VICTIM and not (tries / "victim-tried").exists():
        (tries / "victim-tried").touch()
        deadline = time.monotonic() + 60
        while len([p for p in out.glob("*.json") if p.stem != VICTIM]) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        if how == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        raise RuntimeError("planted failure")
    (tries / f"{job.name}.{os.getpid()}.{time.monotonic_ns()}").touch()
    return run_job(job, **shared)


def _trainings(tries) -> dict[str, int]:
    counts: dict[str, int] = {}
    for p in tries.glob("*.*.*"):
        counts[p.name.split(".")[0]] = counts.get(p.name.split(".")[0], 0) + 1
    return counts


def _killed_then_resumed(seqs, tmp_path, *, backend, how, retried):
    """Run the grid with a victim that dies on its first attempt; resume it if the run failed. The
    finished jobs are trained once and their files never rewritten; the victim's file appears."""
    out, tries = tmp_path / "out", tmp_path / "tries"
    tries.mkdir()
    flaky = functools.partial(_flaky, tries=tries, out=out, how=how)
    if retried:  # the executor itself retries a task whose worker died
        _grid(seqs, out, backend=backend, run_one=flaky)
    else:
        with pytest.raises(JobsFailed) as failed:
            _grid(seqs, out, backend=backend, run_one=flaky)
        assert [name for name, _ in failed.value.failures] == [VICTIM]
        assert not (out / f"{VICTIM}.json").exists()
    finished = {p.stem: p.stat().st_mtime_ns for p in out.glob("*.json")}
    assert len(finished) == (4 if retried else 3)
    seen = []
    results = _grid(seqs, out, backend=backend, run_one=flaky, seen=seen)
    assert len(results) == 4 and (out / f"{VICTIM}.json").exists()
    assert sorted(seen) == sorted((name, name != VICTIM or retried) for name in [*finished, VICTIM][:4])
    assert _trainings(tries) == {r["job"]: 1 for r in results}  # nothing trained twice
    assert all((out / f"{name}.json").stat().st_mtime_ns == mtime for name, mtime in finished.items())


@pytest.mark.slow
def test_two_local_workers_give_what_one_process_gives(seqs, tmp_path, one_thread):
    alone = _grid(seqs, tmp_path / "one", backend=Backend())
    pooled = _grid(seqs, tmp_path / "two", backend=Backend(workers=2))
    assert [r["job"] for r in pooled] == [r["job"] for r in alone]
    assert [r["result"] for r in pooled] == [r["result"] for r in alone]


@pytest.mark.slow
def test_a_local_worker_killed_loses_only_its_job_and_the_resumed_run_redoes_only_it(seqs, tmp_path):
    _killed_then_resumed(seqs, tmp_path, backend=Backend(workers=2), how="kill", retried=False)


def _smooth(data, model, out, *extra):
    trials = sorted(data.glob("*.parquet"))[:2]
    assert main(["smooth", *map(str, trials), "--model", str(model), "--out", str(out), "--json",
                 str(out / "rows.json"), *extra]) == 0
    return trials


@pytest.mark.slow
def test_parallel_smoothing_writes_the_files_sequential_smoothing_writes(data, torque_free_model, tmp_path):
    """The bundled model less the torque (conftest's ``torque_free_model``): the same files either way
    is the subject, not the torque factors, which make each trial several times slower to smooth."""
    assert_smoothing_alike(data, torque_free_model, tmp_path, ["--workers", "2"])


def assert_smoothing_alike(data, model, tmp_path, how):
    """Smoothing two trials sequentially and as ``how`` says writes the same files and rows."""
    trials = _smooth(data, model, tmp_path / "seq")
    _smooth(data, model, tmp_path / "par", *how)
    for trial in trials:
        name = f"{trial.stem}.smoothed.parquet"
        a, b = pq.read_table(tmp_path / "seq" / name), pq.read_table(tmp_path / "par" / name)
        assert a.equals(b) and a.schema.metadata == b.schema.metadata
    rows = [json.loads((tmp_path / d / "rows.json").read_text())["rows"] for d in ("seq", "par")]
    assert rows[0] == rows[1] and [r["trial"] for r in rows[1]] == [t.name for t in trials]


def test_workers_and_ray_together_is_refused(data, tmp_path, capsys):
    assert main(["smooth", str(sorted(data.glob("*.parquet"))[0]), "--out", str(tmp_path), "--workers", "2",
                 "--ray", "auto"]) == 2
    assert "not both" in capsys.readouterr().err


@pytest.mark.slow
def test_the_paper_command_tabulates_every_experiment_and_shares_trainings(data, tmp_path, capsys):
    out = tmp_path / "res"
    assert main(["experiment", "window", "--data", str(data), "--out", str(out), "--epochs", "1", "--workers", "2",
                 "--no-progress"]) == 0
    assert len(list(out.glob("mlp_*.json"))) == 5 and (out / "window.md").exists()
    capsys.readouterr()
    assert main(["experiment", "paper", "--data", str(data), "--out", str(out), "--epochs", "1", "--finished-only",
                 "--no-progress"]) == 0
    doc = json.loads((out / "paper.json").read_text())
    assert doc["kind"] == "experiment-paper" and doc["config"]["data_hash"]
    # the window-15 MLP is the random split's "MLP both": done once, in both tables
    assert [(r["experiment"], r["row"]) for r in doc["rows"]][:2] == [("random", "MLP both"), ("window", "window 5")]
    assert "| MLP both | " in (out / "paper.md").read_text() and "(10.58±0.57)" in capsys.readouterr().out
