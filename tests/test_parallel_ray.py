"""Ray as the backend: the experiment grid's tasks give what one process gives, a failing task loses
only itself and a resumed run redoes only it, a killed worker's task is retried, offline smoothing
writes what sequential smoothing writes, and a Ray Tune sweep resumes without rerunning its trials."""

from __future__ import annotations

import json
import os
import sys

import pytest
import test_parallel
from test_parallel import _grid, _killed_then_resumed

from fusion.cli.main import main
from fusion.studies.parallel import Backend


@pytest.fixture(scope="module")
def local_ray():
    saved = os.environ.get("RAY_AUTH_MODE")
    os.environ["RAY_AUTH_MODE"] = "disabled"  # read when ray is imported; else ray.init writes ~/.ray/auth_token
    ray = pytest.importorskip("ray")
    for module in (sys.modules[__name__], test_parallel):  # the workers cannot import the test modules
        ray.cloudpickle.register_pickle_by_value(module)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()
    for module in (sys.modules[__name__], test_parallel):
        ray.cloudpickle.unregister_pickle_by_value(module)
    if saved is None:
        del os.environ["RAY_AUTH_MODE"]
    else:
        os.environ["RAY_AUTH_MODE"] = saved


@pytest.mark.slow
def test_ray_a_failing_job_loses_only_itself_and_the_resumed_run_redoes_only_it(local_ray, pill_earbud_seqs, tmp_path):
    _killed_then_resumed(pill_earbud_seqs, tmp_path, backend=Backend(ray_address="auto"), how="raise", retried=False)


@pytest.mark.slow
def test_ray_retries_a_job_whose_worker_was_killed_without_redoing_the_others(local_ray, pill_earbud_seqs, tmp_path):
    _killed_then_resumed(pill_earbud_seqs, tmp_path, backend=Backend(ray_address="auto"), how="kill", retried=True)


@pytest.mark.slow
def test_ray_results_equal_one_process(local_ray, pill_earbud_seqs, tmp_path, one_thread):
    alone = _grid(pill_earbud_seqs, tmp_path / "one", backend=Backend())
    on_ray = _grid(pill_earbud_seqs, tmp_path / "ray", backend=Backend(ray_address="auto"))
    assert [r["result"] for r in on_ray] == [r["result"] for r in alone]


@pytest.mark.slow
def test_smoothing_on_ray_writes_the_files_sequential_smoothing_writes(local_ray, pill_earbud_data, torque_free_model,
                                                                       tmp_path):
    test_parallel.assert_smoothing_alike(pill_earbud_data, torque_free_model, tmp_path, ["--ray", "auto"])


@pytest.mark.slow
def test_a_sweep_runs_on_ray_tune_and_resumes_without_rerunning_its_trials(local_ray, pill_earbud_data, tmp_path):
    toml = tmp_path / "sweep.toml"
    toml.write_text('[sweep]\nname = "tiny"\nepochs = 1\nsplit = "object:pill"\n[space.hidden]\ngrid = [8, 16]\n')
    command = ["sweep", "--config", str(toml), "--data", str(pill_earbud_data), "--out", str(tmp_path / "sw")]
    assert main(command) == 0
    doc = json.loads((tmp_path / "sw" / "tiny.json").read_text())
    rows = doc["rows"]
    assert doc["kind"] == "sweep" and sorted(r["hidden"] for r in rows) == [8, 16]
    assert rows[0]["alpha_mae_deg_DR"] <= rows[1]["alpha_mae_deg_DR"]  # best first
    assert all(r["n_validation"] >= 1 and r["n_fit"] >= 1 for r in rows)
    trial_results = sorted((tmp_path / "sw" / "tiny").glob("*/result.json"))
    assert len(trial_results) == 2
    reported = [p.read_text() for p in trial_results]  # each line a report, with its timestamp
    assert main(command) == 0
    assert [p.read_text() for p in trial_results] == reported  # restored, not rerun
    assert json.loads((tmp_path / "sw" / "tiny.json").read_text())["rows"] == rows
