"""The ``pivot`` command line, run in-process through ``fusion.cli.main`` in a temporary folder."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fusion.cli.main import main
from fusion.data.dataset import MANIFEST_NAME, read_manifest
from fusion.data.trialfile import read_trial

PAPER_NAMES = ["toothpaste", "earbud", "breadboard", "magnet", "deodorant", "spray2", "shampoo", "spray1",
               "pill", "toothbrush"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _results(path: Path, kind: str) -> list[dict]:
    doc = json.loads(path.read_text())
    assert doc["kind"] == kind
    assert doc["version"] == 1
    assert isinstance(doc["config"], dict)
    assert isinstance(doc["rows"], list) and doc["rows"]
    return doc["rows"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """``pivot simulate --trials 4`` into a fresh folder: (folder, results JSON path)."""
    root = tmp_path_factory.mktemp("cli")
    out, js = root / "D", root / "J.json"
    assert main(["simulate", "--trials", "4", "--out", str(out), "--seed", "1", "--no-progress", "--json", str(js)]) == 0
    return out, js


def test_list_objects_prints_the_ten(capsys):
    assert main(["simulate", "--list-objects"]) == 0
    out = capsys.readouterr().out
    listed = [line.split()[0] for line in out.splitlines()[2:] if line.strip()]
    assert listed == PAPER_NAMES


def test_simulate_writes_trials_a_manifest_and_results(dataset):
    out, js = dataset
    files = sorted(out.glob("*.parquet"))
    assert 1 <= len(files) <= 4
    assert (out / MANIFEST_NAME).exists()
    _, entries = read_manifest(out)
    assert sorted(e.file for e in entries) == [f.name for f in files]
    rows = _results(js, "simulate")
    assert sum(r["n_valid"] for r in rows) == len(files)
    assert sum(r["n_valid"] + r["n_invalid"] for r in rows) == 4
    assert {r["protocol"] for r in rows} <= {"rotate-to-stop", "angle-goal"}


def test_simulate_is_reproducible_from_its_seed(tmp_path, dataset):
    out, _ = dataset
    again = tmp_path / "again"
    assert main(["simulate", "--trials", "4", "--out", str(again), "--seed", "1", "--no-progress"]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(p.name for p in again.iterdir())
    for name in names:
        assert (out / name).read_bytes() == (again / name).read_bytes(), name


def test_simulate_refuses_to_overwrite_without_the_flag(tmp_path, capsys):
    out = tmp_path / "D"
    args = ["simulate", "--trials", "1", "--objects", "pill", "--out", str(out), "--no-progress"]
    assert main(args) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    assert main(args + ["--seed", "2"]) == 2
    err = capsys.readouterr().err
    assert "--overwrite" in err and str(out) in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # nothing was touched
    assert main(args + ["--seed", "2", "--overwrite"]) == 0


def test_simulate_overwrite_deletes_only_the_trials_its_manifest_lists(tmp_path, capsys):
    """Other files in the folder, Parquet or not, are not its trials: --overwrite leaves them alone."""
    out = tmp_path / "D"
    args = ["simulate", "--trials", "2", "--objects", "pill", "--out", str(out), "--no-progress"]
    assert main(args) == 0
    old = [e.file for e in read_manifest(out)[1]]
    (out / "results.parquet").write_bytes(b"someone else's table")
    assert main(args[:2] + ["1"] + args[3:] + ["--seed", "2", "--overwrite"]) == 0
    new = [e.file for e in read_manifest(out)[1]]
    assert len(new) == 1 and sorted(p.name for p in out.iterdir()) == sorted({*new, MANIFEST_NAME, "results.parquet"})
    assert (out / "results.parquet").read_bytes() == b"someone else's table"
    assert set(old) - set(new)  # a trial of the old data set that the new one did not write again is gone
    (out / MANIFEST_NAME).unlink()  # no manifest: which of the Parquet files are trials is unknown
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    assert main(args + ["--overwrite"]) == 2
    assert "no manifest.json" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_dataset_info_counts_every_file(tmp_path, dataset):
    out, _ = dataset
    js = tmp_path / "J2.json"
    assert main(["dataset", "info", str(out), "--json", str(js)]) == 0
    rows = _results(js, "dataset-info")
    every = [r for r in rows if r["object"] == "all"]
    assert len(every) == 1
    n_files = len(list(out.glob("*.parquet")))
    assert every[0]["n_trials"] == n_files
    assert sum(r["n_trials"] for r in rows if r["object"] != "all") == n_files


def test_plot_writes_a_png(tmp_path, dataset, capsys):
    out, _ = dataset
    trial = sorted(out.glob("*.parquet"))[0]
    png = tmp_path / "P.png"
    assert main(["plot", str(trial), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == PNG_MAGIC
    assert str(png) in capsys.readouterr().out


def test_plot_of_a_missing_file_fails_naming_it(tmp_path, capsys):
    missing = tmp_path / "nowhere" / "trial.parquet"
    assert main(["plot", str(missing), "--out", str(tmp_path / "x.png")]) == 2
    assert str(missing) in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


@pytest.mark.parametrize("command", [["simulate", "--list-objects"], ["simulate", "--trials", "1"],
                                     ["sim", "check", "--trials", "2"]])
def test_unknown_object_fails_and_lists_the_known_ones(tmp_path, capsys, command):
    args = command + ["--objects", "toothpaste,banana"]
    if command[:2] == ["simulate", "--trials"]:
        args += ["--out", str(tmp_path / "D")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "banana" in err
    assert all(name in err for name in PAPER_NAMES)
    assert not (tmp_path / "D").exists()


def test_simulate_without_out_fails_with_a_message(capsys):
    assert main(["simulate", "--trials", "1"]) == 2
    assert "--out" in capsys.readouterr().err


def test_bad_object_file_fails_with_a_message(tmp_path, capsys):
    bad = tmp_path / "objects.toml"
    bad.write_text('[[object]]\nname = "blob"\nshape = "sphere"\n')
    assert main(["simulate", "--object-file", str(bad), "--list-objects"]) == 2
    err = capsys.readouterr().err
    assert "blob" in err and "shape" in err


def test_sim_check_reports_the_named_metrics(tmp_path):
    js = tmp_path / "J3.json"
    assert main(["sim", "check", "--trials", "20", "--objects", "toothpaste,pill", "--no-progress",
                 "--controlled-repeats", "1", "--json", str(js)]) == 0
    rows = _results(js, "sim-check")
    assert all({"metric", "value", "target"} <= set(r) for r in rows)
    metrics = {r["metric"] for r in rows}
    for name in ("valid_share", "rts_peak_omega_deg_s_median", "rts_peak_omega_deg_s_max", "close_to_rest_s_mean",
                 "close_to_rest_s_object_spread", "dr_under_1s_share", "controlled_peak_omega_deg_s_median",
                 "controlled_share_above_300_deg_s", "controlled_peak_omega_deg_s_max", "controlled_dr_under_1s_share",
                 "controlled_close_to_rest_s_mean", "oracle_te_deg_mean", "oracle_te_deg_std",
                 "oracle_fr", "ridge_alpha_mae_deg_seen_objects", "ridge_alpha_mae_deg_unseen_objects",
                 "ridge_unseen_over_seen", "constant_alpha_mae_deg"):
        assert name in metrics, name
    per_object = {r["object"] for r in rows if r["metric"] == "close_to_rest_s"}
    assert per_object <= {"toothpaste", "pill"} and per_object
    value = {r["metric"]: r["value"] for r in rows if "object" not in r}
    assert 0.0 <= value["valid_share"] <= 1.0 and 0.0 <= value["oracle_fr"] <= 1.0
    assert value["rts_peak_omega_deg_s_median"] <= value["rts_peak_omega_deg_s_max"]
    assert value["controlled_n_trials"] == 2 * 9  # the controller grid once per object


def test_simulate_with_settings_records_them_in_every_trial(tmp_path, capsys):
    out = tmp_path / "D"
    assert main(["simulate", "--trials", "2", "--objects", "pill", "--out", str(out), "--no-progress",
                 "--set", "gripper.close_path_s=0.3", "--set", "friction.saturation=1.2"]) == 0
    for path in sorted(out.glob("*.parquet")):
        config = read_trial(path).meta.config
        assert config["gripper"]["close_path_s"] == 0.3 and config["friction"]["saturation"] == 1.2
    assert json.loads((out / "manifest.json").read_text())["config"]["set"] == ["gripper.close_path_s=0.3",
                                                                                "friction.saturation=1.2"]
    assert main(["simulate", "--trials", "1", "--out", str(tmp_path / "E"), "--set", "gripper.nope=1"]) == 2
    assert "known: command_latency_s" in capsys.readouterr().err and not (tmp_path / "E").exists()


def test_sim_check_settings_change_the_simulator_and_are_recorded(tmp_path, capsys):
    js = tmp_path / "J.json"
    args = ["sim", "check", "--trials", "4", "--objects", "pill,earbud", "--controlled-repeats", "1", "--no-progress"]
    assert main(args + ["--set", "gripper.close_path_s=0.2", "--json", str(js)]) == 0
    doc = json.loads(js.read_text())
    assert doc["config"]["sim_config"]["gripper"]["close_path_s"] == 0.2
    value = {r["metric"]: r["value"] for r in doc["rows"] if "object" not in r}
    assert value["controlled_close_to_rest_s_mean"] < 0.5  # the default close path alone is 0.7 s
    for bad, says in (("gripper.close_path=1", "known: command_latency_s"), ("friction.saturation=x", "JSON"),
                      ("gripper=1", "section"), ("friction.saturation=true", "takes a float")):
        assert main(args + ["--set", bad]) == 2
        assert says in capsys.readouterr().err


def test_results_json_to_stdout(tmp_path, capsys, dataset):
    out, _ = dataset
    assert main(["dataset", "info", str(out), "--json", "-"]) == 0
    text = capsys.readouterr().out
    doc = json.loads(text[text.index("{"):])
    assert doc["kind"] == "dataset-info" and doc["version"] == 1


def test_dataset_recover_never_replaces_the_recording_and_asks_before_replacing_a_file(tmp_path, capsys):
    import numpy as np

    from fusion.data.trial import Protocol, TrialMeta
    from fusion.hw.recorder import TrialRecorder

    recording = tmp_path / "r.arrows"
    with TrialRecorder(recording, meta=TrialMeta(object_name="pill", protocol=Protocol.ANGLE_GOAL, source="rig")) as rec:
        for k in range(3):
            rec.frame(t_s=k / 60, tactile=np.full(142, float(k)), gripper_pos=100.0, gripper_cmd=100.0, width_mm=52.0,
                      alpha_cam_deg=float(k))
    raw = recording.read_bytes()
    for same in (recording, tmp_path / "sub" / ".." / "r.arrows"):  # the recording itself, however spelt
        for extra in ([], ["--overwrite"]):
            assert main(["dataset", "recover", str(recording), "--out", str(same), *extra]) == 2
            assert "is the recording itself" in capsys.readouterr().err
    assert recording.read_bytes() == raw
    out = tmp_path / "t.parquet"
    out.write_bytes(b"an earlier trial")
    assert main(["dataset", "recover", str(recording), "--out", str(out)]) == 2
    assert f"{out} already exists; pass --overwrite to replace it" in capsys.readouterr().err
    assert out.read_bytes() == b"an earlier trial"
    assert main(["dataset", "recover", str(recording), "--out", str(out), "--overwrite"]) == 0
    assert read_trial(out).n_samples == 3 and recording.read_bytes() == raw
    assert main(["dataset", "recover", str(recording)]) == 0  # the default: beside it, .parquet
    assert main(["dataset", "recover", str(recording)]) == 2
    assert f"{tmp_path / 'r.parquet'} already exists" in capsys.readouterr().err


def test_dataset_import_csv_imports_a_published_style_file(tmp_path, capsys):
    """A CSV as DataFrame.to_csv(index=False) writes it: the column numbers, then one row per sample."""
    import numpy as np

    data = np.random.default_rng(1).normal(size=(6, 149))
    src = tmp_path / "pill_003.csv"
    src.write_text("\n".join([",".join(str(c) for c in range(149)), *(",".join(f"{v:.17g}" for v in row) for row in data)]))
    assert main(["dataset", "import-csv", str(src), "--out", str(tmp_path / "out")]) == 0
    assert "imported 1 trial(s)" in capsys.readouterr().out
    trial = read_trial(tmp_path / "out" / "pill_003.parquet")
    assert trial.n_samples == 6 and trial.meta.object_name == "pill"
    assert (trial.alpha_deg == data[:, -5]).all() and (trial.omega_deg_s == data[:, -1]).all()
