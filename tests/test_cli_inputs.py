"""Bad command-line input is refused before any work, with the exit code and a message that names the
option or file and what is wrong, never a traceback; an interrupted ``control --save-trials`` keeps
every finished trial; a Ray started here listens on loopback only. In-process through ``main``."""

from __future__ import annotations

import argparse
import importlib.util
import ipaddress
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import assert_trials_equal
from safetensors.torch import save_file
from torch import nn

import fusion
from fusion.cli import _args
from fusion.cli.main import build_parser, main
from fusion.data.channels import CHANNELS
from fusion.data.dataset import read_manifest
from fusion.data.trialfile import read_trial
from fusion.learned.checkpoint import FORMAT, META_KEY, VERSION
from fusion.learned.config import ModelKind, Preset, preset
from fusion.studies.parallel import Backend

CONTROL = ["control", "--sim", "--object", "pill", "--estimator", "oracle", "--policy", "paper", "--no-progress"]


def _refused(capsys, argv: list[str]) -> str:
    """``pivot ARGV`` refused while parsing (argparse's exit 2); its stderr."""
    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and f"pivot {argv[0]}" in err
    return err


def _failed(capsys, argv: list[str]) -> str:
    """``pivot ARGV`` ended by the CLI's user-error handler (exit 2); its stderr."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.startswith("pivot: error: ")
    return err


@pytest.mark.parametrize("mode", [["--sim"], ["--rig", "--config", "rig.toml"]])
@pytest.mark.parametrize("goal", ["200", "-10", "nan", "inf", "0", "180", "30,181", ""])
def test_a_goal_outside_the_pivots_range_is_refused(capsys, mode, goal):
    err = _refused(capsys, ["control", *mode, "--goal", goal])
    assert "argument --goal: goal angles lie strictly between 0 and 180 deg" in err and repr(goal) in err


def test_goals_inside_the_range_parse_and_a_non_number_is_named(capsys):
    args = build_parser().parse_args(["control", "--sim", "--goal", "0.5,45,179.5"])
    assert args.goal == [0.5, 45.0, 179.5]
    assert "argument --goal: expected comma-separated numbers, got '30,abc'" in _refused(
        capsys, ["control", "--sim", "--goal", "30,abc"])


@pytest.mark.parametrize(("argv", "option", "says"), [
    (["simulate", "--objects", "", "--out", "D"], "--objects", "no object named in ''"),
    (["sim", "check", "--objects", " , "], "--objects", "no object named in ' , '"),
    (["control", "--sim", "--goal", "30", "--object", ""], "--object", "no object named"),
    (["simulate", "--seed", "-5", "--out", "D"], "--seed", "a seed is a non-negative integer, got -5"),
    (["simulate", "--object-seed", "-1", "--random-objects", "2", "--out", "D"], "--object-seed", "non-negative"),
    (["control", "--sim", "--goal", "30", "--seed", "-1"], "--seed", "non-negative"),
    (["train", "--data", "D", "--out", "m.safetensors", "--seed", "-2"], "--seed", "non-negative"),
    (["control", "--sim", "--goal", "30", "--trials", "0"], "--trials", "must be at least 1, got 0"),
    (["bench", "control", "--repeats", "0"], "--repeats", "must be at least 1, got 0"),
])
def test_bad_counts_seeds_and_empty_object_lists_name_the_option(tmp_path, capsys, monkeypatch, argv, option, says):
    monkeypatch.chdir(tmp_path)
    err = _refused(capsys, argv)
    assert f"argument {option}: " in err and says in err
    assert not (tmp_path / "D").exists()


def _parsers_with(option: str):
    """(command, parser) for every ``pivot`` subcommand that takes ``option``."""
    todo = [("pivot", build_parser())]
    while todo:
        name, parser = todo.pop()
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                todo += [(f"{name} {sub}", p) for sub, p in action.choices.items()]
            elif option in action.option_strings:
                yield name, action


def test_every_json_option_is_checked_for_writability_when_parsed():
    found = dict(_parsers_with("--json"))
    assert len(found) >= 15 and {"pivot train", "pivot control", "pivot sweep", "pivot calibrate"} <= set(found)
    assert {name for name, action in found.items() if action.type is not _args.output_file} == set()


@pytest.mark.parametrize("where", ["under_a_file", "a_folder"])
def test_json_to_an_unwritable_path_is_refused_before_the_work(pill_earbud_data, tmp_path, capsys, where):
    (tmp_path / "file").write_text("")
    bad = tmp_path / "file" / "out.json" if where == "under_a_file" else tmp_path
    says = f"{tmp_path / 'file'} is a file, not a folder" if where == "under_a_file" else "is a folder; give a file"
    model = tmp_path / "m.safetensors"
    for argv in (["train", "--data", str(pill_earbud_data), "--epochs", "1", "--out", str(model), "--no-progress"],
                 ["simulate", "--trials", "1", "--out", str(tmp_path / "D")],
                 [*CONTROL, "--goal", "30"],
                 ["dataset", "info", str(pill_earbud_data)]):
        err = _refused(capsys, [*argv, "--json", str(bad)])
        assert "argument --json: " in err and says in err
    assert not model.exists() and not (tmp_path / "D").exists()  # nothing was trained or simulated
    err = _refused(capsys, [*CONTROL, "--goal", "30", "--save-trials", str(tmp_path / "file")])
    assert "argument --save-trials: " in err and "is a file, not a folder" in err


def _paper_state_dict(hidden: int = 8, head: int = 6) -> dict[str, torch.Tensor]:
    """The paper's RegressionLSTM layout: ``lstm.*`` (2 layers), ``output_linear``, ``output_linear_final``."""
    parts = {"lstm": nn.LSTM(len(CHANNELS), hidden, num_layers=2, batch_first=True),
             "output_linear": nn.Linear(hidden, head), "output_linear_final": nn.Linear(head, 2)}
    return {f"{name}.{k}": v for name, module in parts.items() for k, v in module.state_dict().items()}


def _without(sd: dict, key: str) -> dict:
    return {k: v for k, v in sd.items() if k != key}


@pytest.mark.parametrize(("content", "says"), [
    (lambda sd: torch.zeros(3), "a Tensor, not a state_dict"),
    (lambda sd: _without(sd, "output_linear.bias"), "missing ['output_linear.bias']"),
    (lambda sd: _without(sd, "lstm.weight_hh_l0"), "missing ['lstm.weight_hh_l0']"),
    (lambda sd: {**sd, "output_linear.weight": torch.zeros(6)}, "weights must be matrices and biases vectors"),
    (lambda sd: {**sd, "lstm.weight_hh_l1": torch.zeros(32, 5)}, "the tensors do not fit one RegressionLSTM"),
    (lambda sd: _without(sd, "lstm.bias_ih_l1"), "the tensors do not fit one RegressionLSTM"),
])
def test_import_paper_refuses_what_is_not_the_papers_layout(tmp_path, capsys, content, says):
    torch.manual_seed(0)
    src, out = tmp_path / "paper.pt", tmp_path / "m.safetensors"
    torch.save(content(_paper_state_dict()), src)
    err = _failed(capsys, ["model", "import-paper", str(src), "--out", str(out)])
    assert str(src) in err and says in err
    assert not out.exists()


def test_import_paper_of_the_layout_itself_works(tmp_path):
    torch.save(_paper_state_dict(), tmp_path / "paper.pt")
    assert main(["model", "import-paper", str(tmp_path / "paper.pt"), "--out", str(tmp_path / "m.safetensors")]) == 0


@pytest.mark.parametrize(("change", "says"), [({"kind": None}, "(no 'kind')"),
                                               ({"kind": "transformer"}, "'transformer' is not a valid ModelKind")])
def test_a_checkpoint_header_that_cannot_rebuild_the_model_names_the_file(tmp_path, capsys, change, says):
    model = {**preset(ModelKind.GRU, Preset.SMALL).to_json_dict(), **change}
    model = {k: v for k, v in model.items() if v is not None}
    header = {"format": FORMAT, "version": VERSION, "model": model, "channels": list(CHANNELS), "training": {}}
    path = tmp_path / "m.safetensors"
    save_file({"w": torch.zeros(1)}, str(path), metadata={META_KEY: json.dumps(header)})
    err = _failed(capsys, ["model", "info", str(path)])
    assert str(path) in err and "model description cannot rebuild the network" in err and says in err


@pytest.mark.parametrize("channels", [None, "dX", [1, 2]])
def test_a_checkpoint_header_without_its_channel_names_names_the_file(tmp_path, capsys, channels):
    header = {"format": FORMAT, "version": VERSION, "model": preset(ModelKind.GRU, Preset.SMALL).to_json_dict(),
              "channels": channels, "training": {}}
    header = {k: v for k, v in header.items() if v is not None}
    path = tmp_path / "m.safetensors"
    save_file({"w": torch.zeros(1)}, str(path), metadata={META_KEY: json.dumps(header)})
    err = _failed(capsys, ["model", "info", str(path)])
    assert str(path) in err and "names no input channels" in err


def test_interrupted_control_keeps_every_finished_trial(tmp_path, monkeypatch, capsys):
    """Ctrl-C in the second trial: the first is on disk, readable, in the manifest; the exit code says so."""
    import fusion.sim.closed_loop as closed_loop

    real, finished = closed_loop.simulate_closed_loop, []

    def first_then_interrupted(spec, make):
        if finished:
            raise KeyboardInterrupt
        finished.append(real(spec, make))
        return finished[-1]

    monkeypatch.setattr(closed_loop, "simulate_closed_loop", first_then_interrupted)
    out = tmp_path / "trials"
    assert main([*CONTROL, "--goal", "30", "--trials", "3", "--save-trials", str(out)]) == 130
    assert f"the 1 finished trial(s) are kept in {out}" in capsys.readouterr().err
    assert [p.name for p in out.glob("*.parquet")] == ["oracle_paper_000.parquet"]
    assert_trials_equal(read_trial(out / "oracle_paper_000.parquet"), finished[0].outcome.trial)
    config, entries = read_manifest(out)
    assert [e.file for e in entries] == ["oracle_paper_000.parquet"] and config["complete"] is False
    assert entries[0].goal_deg == 30.0 and entries[0].object_name == "pill"


def test_saved_trials_form_a_complete_data_set_and_are_never_overwritten(tmp_path, capsys):
    out = tmp_path / "trials"
    assert main([*CONTROL, "--goal", "30", "--trials", "2", "--save-trials", str(out)]) == 0
    config, entries = read_manifest(out)
    assert [e.file for e in entries] == ["oracle_paper_000.parquet", "oracle_paper_001.parquet"]
    assert config["complete"] is True and config["goal_deg"] == [30.0] and config["trials"] == 2
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    err = _failed(capsys, [*CONTROL, "--goal", "45", "--save-trials", str(out)])
    assert f"{out} already holds trials" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_ray_bind_is_only_for_a_ray_started_here():
    with pytest.raises(ValueError, match="--ray-bind 10.1.2.3: where a Ray started here listens"):
        list(Backend(ray_address="auto", ray_bind="10.1.2.3").map_unordered(abs, [1], shared={}))


LISTENING = """
import json, os, psutil
from fusion.studies.parallel import Backend

def listening(_, *, driver):
    found = set()
    for p in psutil.Process(driver).children(recursive=True):
        try:
            found |= {c.laddr.ip for c in p.net_connections(kind="inet") if c.status == psutil.CONN_LISTEN}
        except psutil.Error:
            pass
    return sorted(found)

[(_, found)] = Backend(ray_address="local").map_unordered(listening, [0], shared={"driver": os.getpid()})
print(json.dumps(found))
"""


@pytest.mark.slow
def test_a_ray_started_here_listens_on_loopback_only():
    """``--ray local``: every socket Ray's processes listen on is a loopback address (its own process,
    so that how ray is imported is this test's alone)."""
    if importlib.util.find_spec("ray") is None:  # not imported here: how ray is first imported is read once
        pytest.skip("ray is not installed")
    env = {**os.environ, "RAY_AUTH_MODE": "disabled", "PYTHONPATH": str(Path(fusion.__file__).parents[1])}
    env.pop("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", None)
    run = subprocess.run([sys.executable, "-c", LISTENING], env=env, capture_output=True, text=True, check=True)
    found = [ipaddress.ip_address(a) for a in json.loads(run.stdout.strip().splitlines()[-1])]
    assert found  # the GCS, the raylet and the worker listen
    assert [str(a) for a in found if not (getattr(a, "ipv4_mapped", None) or a).is_loopback] == []
