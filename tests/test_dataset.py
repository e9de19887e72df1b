"""Data set folders: manifest, listing, selection, summaries, and the published-CSV import."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_trials_equal, make_trial

from fusion.data.channels import CHANNELS, N_CHANNELS
from fusion.data.csv_import import import_csv
from fusion.data.dataset import (
    MANIFEST_NAME,
    DatasetError,
    ManifestEntry,
    iter_trials,
    read_manifest,
    summarize,
    trial_paths,
    write_manifest,
)
from fusion.data.sequences import data_hash
from fusion.data.timing import SAMPLE_RATE_HZ
from fusion.data.trial import Protocol
from fusion.data.trialfile import TrialFileError, read_trial, write_trial

N_LABELS = 7


def _folder(tmp_path: Path, trials: dict[str, object], *, manifest: bool) -> Path:
    """Write ``{file name: trial}`` into a data set folder, with or without a manifest."""
    folder = tmp_path / "set"
    for name, trial in trials.items():
        write_trial(trial, folder / name)
    if manifest:
        entries = [ManifestEntry.from_trial(t, name) for name, t in trials.items()]
        write_manifest(folder, entries, config={"seed": 1}, created_by="test")
    return folder


def _three_trials() -> dict[str, object]:
    return {
        "c.parquet": make_trial(n=40, seed=1, object_name="pill", protocol=Protocol.ROTATE_TO_STOP, goal_deg=None),
        "a.parquet": make_trial(n=50, seed=2, object_name="toothpaste", protocol=Protocol.ANGLE_GOAL),
        "b.parquet": make_trial(n=60, seed=3, object_name="pill", protocol=Protocol.ANGLE_GOAL, taped=True),
    }


def _csv_data(n: int = 40, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, 10.0, (n, N_CHANNELS + N_LABELS))


def _write_csv(path: Path, data: np.ndarray, *, header: list[str] | None = None) -> Path:
    """A CSV as the published ones are: a header row (by default the column numbers, as
    ``pandas.DataFrame(data).to_csv(path, index=False)`` writes it), then the data."""
    header = [str(c) for c in range(data.shape[1])] if header is None else header
    lines = [",".join(header)] + [",".join(f"{v:.17g}" for v in row) for row in data]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def _set_cell(lines: list[str], *, line: int, column: int, text: str) -> list[str]:
    """``lines`` with the cell at 1-based ``line`` and 0-based ``column`` replaced by ``text``."""
    cells = lines[line - 1].split(",")
    cells[column] = text
    return [*lines[: line - 1], ",".join(cells), *lines[line:]]


def _header() -> list[str]:
    return [*CHANNELS, "pos_raw", "vel_raw", "angle_filt", "x", "y", "angle_rate_raw", "vel_filt"]


# --- manifest ----------------------------------------------------------------------------------


def test_manifest_round_trip_sorts_entries_by_file(tmp_path):
    trials = _three_trials()
    entries = [ManifestEntry.from_trial(t, name) for name, t in trials.items()]
    write_manifest(tmp_path, entries, config={"objects": ["pill"], "seed": 7}, created_by="pivot simulate")
    config, back = read_manifest(tmp_path)
    assert config == {"objects": ["pill"], "seed": 7}
    assert back == sorted(entries, key=lambda e: e.file)
    doc = json.loads((tmp_path / MANIFEST_NAME).read_text())
    assert doc["version"] == 1 and doc["created_by"] == "pivot simulate"
    assert [e["file"] for e in doc["trials"]] == ["a.parquet", "b.parquet", "c.parquet"]


def test_manifest_entry_from_trial_copies_the_metadata():
    trial = make_trial(n=61, seed=9, object_name="magnet", goal_deg=45.0, taped=True)
    entry = ManifestEntry.from_trial(trial, "m.parquet")
    assert entry == ManifestEntry(file="m.parquet", object_name="magnet", protocol="angle-goal", n_samples=61,
                                  duration_s=pytest.approx(1.0), goal_deg=45.0, taped=True, seed=9)


def test_write_manifest_refuses_paths_outside_and_duplicates(tmp_path):
    entry = ManifestEntry.from_trial(make_trial(n=5), "a.parquet")
    with pytest.raises(DatasetError, match="must be a name relative to the manifest's folder"):
        write_manifest(tmp_path, [ManifestEntry.from_trial(make_trial(n=5), "../a.parquet")], config={}, created_by="t")
    with pytest.raises(DatasetError, match="'a.parquet' is listed twice"):
        write_manifest(tmp_path, [entry, entry], config={}, created_by="t")
    with pytest.raises(DatasetError, match="cannot be stored as JSON"):
        write_manifest(tmp_path, [entry], config={"path": Path("x")}, created_by="t")
    assert not (tmp_path / MANIFEST_NAME).exists()


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("{not json", "cannot read the manifest as JSON"),
        ("[1, 2]", "must be a JSON object, got list"),
        ('{"version": 2, "trials": []}', "manifest version 2 is not supported"),
        ('{"version": 1, "config": {}}', "needs a 'config' object and a 'trials' list"),
        ('{"version": 1, "trials": [{"file": "a.parquet"}]}', r"trials\[0\] has no 'object_name'"),
        ('{"version": 1, "trials": [{"file": "a.parquet", "object_name": "x", "protocol": "spin", "n_samples": 3,'
         ' "duration_s": 1, "goal_deg": null, "taped": null, "seed": null}]}', "unknown protocol 'spin'"),
        ('{"version": 1, "trials": [{"file": "a.parquet", "object_name": "x", "protocol": "imported",'
         ' "n_samples": "3", "duration_s": 1, "goal_deg": null, "taped": null, "seed": null}]}',
         "'n_samples' is '3', expected int"),
    ],
)
def test_broken_manifest_is_refused(tmp_path, text, problem):
    (tmp_path / MANIFEST_NAME).write_text(text)
    with pytest.raises(DatasetError, match=problem) as info:
        read_manifest(tmp_path)
    assert str(tmp_path / MANIFEST_NAME) in str(info.value)


def test_missing_manifest_is_refused(tmp_path):
    with pytest.raises(DatasetError, match="no manifest in this folder"):
        read_manifest(tmp_path)


# --- listing -----------------------------------------------------------------------------------


def test_trial_paths_without_manifest_are_the_sorted_parquet_files(tmp_path):
    folder = _folder(tmp_path, {"t10.parquet": make_trial(n=5), "t02.parquet": make_trial(n=5),
                                "t1.parquet": make_trial(n=5)}, manifest=False)
    (folder / "notes.txt").write_text("not a trial")
    assert trial_paths(folder) == [folder / "t02.parquet", folder / "t1.parquet", folder / "t10.parquet"]


def test_trial_paths_with_manifest_are_its_files_only_sorted(tmp_path):
    folder = _folder(tmp_path, _three_trials(), manifest=True)
    write_trial(make_trial(n=5), folder / "unlisted.parquet")
    assert trial_paths(folder) == [folder / "a.parquet", folder / "b.parquet", folder / "c.parquet"]


def test_trial_paths_refuses_a_listed_file_that_is_gone(tmp_path):
    folder = _folder(tmp_path, _three_trials(), manifest=True)
    (folder / "b.parquet").unlink()
    with pytest.raises(DatasetError, match="lists 1 trial file\\(s\\) that do not exist, first 'b.parquet'"):
        trial_paths(folder)


def test_trial_paths_refuses_an_empty_folder_and_a_file(tmp_path):
    with pytest.raises(DatasetError, match="holds no trials"):
        trial_paths(tmp_path)
    write_trial(make_trial(n=5), tmp_path / "t.parquet")
    with pytest.raises(DatasetError, match="not a folder"):
        trial_paths(tmp_path / "t.parquet")


# --- selection ---------------------------------------------------------------------------------


@pytest.mark.parametrize("manifest", [True, False])
def test_iter_trials_selects_by_object_and_protocol(tmp_path, manifest):
    trials = _three_trials()
    folder = _folder(tmp_path, trials, manifest=manifest)
    seeds = lambda **kw: [t.meta.seed for t in iter_trials(folder, **kw)]  # noqa: E731
    assert seeds() == [2, 3, 1]  # a, b, c
    assert seeds(objects=["pill"]) == [3, 1]
    assert seeds(protocols={Protocol.ANGLE_GOAL}) == [2, 3]
    assert seeds(objects={"pill"}, protocols=[Protocol.ANGLE_GOAL]) == [3]
    assert seeds(objects=["earbud"]) == []
    assert_trials_equal(next(iter_trials(folder, objects=["toothpaste"])), trials["a.parquet"])


def test_iter_trials_with_manifest_does_not_open_unselected_files(tmp_path):
    folder = _folder(tmp_path, _three_trials(), manifest=True)
    (folder / "c.parquet").write_bytes(b"garbage")  # the rotate-to-stop pill
    assert [t.meta.seed for t in iter_trials(folder, protocols=[Protocol.ANGLE_GOAL])] == [2, 3]
    with pytest.raises(TrialFileError, match="c.parquet: not a readable Parquet file"):
        list(iter_trials(folder))


def test_iter_trials_refuses_a_stale_manifest(tmp_path):
    folder = _folder(tmp_path, _three_trials(), manifest=True)
    write_trial(make_trial(n=5, object_name="earbud"), folder / "a.parquet")
    with pytest.raises(DatasetError, match="manifest says object 'toothpaste'.*file says 'earbud'"):
        list(iter_trials(folder))


def test_iter_trials_refuses_strings_where_collections_are_expected(tmp_path):
    folder = _folder(tmp_path, _three_trials(), manifest=True)
    with pytest.raises(TypeError, match=re.escape("e.g. ['pill']")):
        iter_trials(folder, objects="pill")
    with pytest.raises(TypeError, match="Protocol members"):
        iter_trials(folder, protocols=["angle-goal"])


# --- summary -----------------------------------------------------------------------------------


def test_summarize_against_hand_built_trials(tmp_path):
    n1, n2, n3 = 121, 61, 31  # durations 2.0, 1.0 and 0.5 s at 60 Hz
    a1 = 10.0 + np.linspace(0.0, 40.0, n1)  # relative 0 .. 40
    w1 = np.linspace(-5.0, 300.0, n1)
    a2 = 5.0 + np.concatenate([np.linspace(0.0, -2.0, 30), np.linspace(-2.0, 25.0, n2 - 30)])  # -2 .. 25
    w2 = np.linspace(0.0, 710.0, n2)
    a3 = np.full(n3, 90.0)  # relative 0
    w3 = np.linspace(-1.0, 1.0, n3)
    trials = {
        "p1.parquet": make_trial(n=n1, object_name="pill", protocol=Protocol.ROTATE_TO_STOP, alpha_deg=a1, omega_deg_s=w1),
        "p2.parquet": make_trial(n=n2, object_name="pill", protocol=Protocol.ROTATE_TO_STOP, alpha_deg=a2, omega_deg_s=w2),
        "s1.parquet": make_trial(n=n3, object_name="shampoo", protocol=Protocol.ANGLE_GOAL, alpha_deg=a3, omega_deg_s=w3),
    }
    rows = summarize(_folder(tmp_path, trials, manifest=False))
    assert [(r["object"], r["protocol"], r["n_trials"]) for r in rows] == [
        ("pill", "rotate-to-stop", 2), ("shampoo", "angle-goal", 1), ("all", "all", 3)]
    pill, shampoo, every = rows
    expected_pill = dict(duration_s_mean=1.5, duration_s_min=1.0, duration_s_max=2.0, alpha_deg_min=-2.0,
                         alpha_deg_max=40.0, omega_deg_s_min=-5.0, omega_deg_s_max=710.0)
    expected_shampoo = dict(duration_s_mean=0.5, duration_s_min=0.5, duration_s_max=0.5, alpha_deg_min=0.0,
                            alpha_deg_max=0.0, omega_deg_s_min=-1.0, omega_deg_s_max=1.0)
    expected_all = dict(duration_s_mean=3.5 / 3, duration_s_min=0.5, duration_s_max=2.0, alpha_deg_min=-2.0,
                        alpha_deg_max=40.0, omega_deg_s_min=-5.0, omega_deg_s_max=710.0)
    for row, expected in ((pill, expected_pill), (shampoo, expected_shampoo), (every, expected_all)):
        for key, value in expected.items():
            assert row[key] == pytest.approx(value, abs=1e-9), (row["object"], key)
    assert set(every) == {"object", "protocol", "n_trials", *expected_all}


# --- published CSV import ----------------------------------------------------------------------


@pytest.mark.parametrize("names", [False, True], ids=["numbered-header", "named-header"])
def test_import_csv_keeps_channels_labels_and_extras(tmp_path, names):
    """The first row is the header, numbers or names, as the authors' loader (pandas' defaults) reads it."""
    data = _csv_data(n=45)
    src = _write_csv(tmp_path / "csv" / "spray2_017.csv", data, header=_header() if names else None)
    paths = import_csv(src, tmp_path / "out")
    assert read_trial(paths[0]).n_samples == 45
    assert paths == [tmp_path / "out" / "spray2_017.parquet"]
    trial = read_trial(paths[0])
    np.testing.assert_array_equal(trial.tactile, data[:, :N_CHANNELS])
    np.testing.assert_array_equal(trial.alpha_deg, data[:, -5])
    np.testing.assert_array_equal(trial.omega_deg_s, data[:, -1])
    assert sorted(trial.extra) == ["label_0", "label_1", "label_3", "label_4", "label_5"]
    for k in (0, 1, 3, 4, 5):
        np.testing.assert_array_equal(trial.extra[f"label_{k}"], data[:, N_CHANNELS + k])
    np.testing.assert_allclose(trial.t_s, np.arange(45) / SAMPLE_RATE_HZ)
    assert trial.gripper_pos is None and trial.alpha_cam_deg is None and trial.alpha_true_deg is None
    assert trial.meta.object_name == "spray2"
    assert trial.meta.protocol is Protocol.IMPORTED
    assert trial.meta.source == "csv:spray2_017.csv"
    _, entries = read_manifest(tmp_path / "out")
    assert entries == [ManifestEntry.from_trial(trial, "spray2_017.parquet")]


def test_import_csv_from_a_folder_sorted_with_object_override(tmp_path):
    for name, seed in (("b_2.csv", 2), ("a_1.csv", 1)):
        _write_csv(tmp_path / "csv" / name, _csv_data(n=10, seed=seed))
    (tmp_path / "csv" / "readme.txt").write_text("ignored")
    paths = import_csv(tmp_path / "csv", tmp_path / "out", object_name="deodorant")
    assert paths == [tmp_path / "out" / "a_1.parquet", tmp_path / "out" / "b_2.parquet"]
    assert {t.meta.object_name for t in iter_trials(tmp_path / "out")} == {"deodorant"}
    np.testing.assert_array_equal(read_trial(paths[1]).alpha_deg, _csv_data(n=10, seed=2)[:, -5])


def test_import_csv_override_by_index(tmp_path):
    data = _csv_data(n=12)
    src = _write_csv(tmp_path / "t.csv", data)
    trial = read_trial(import_csv(src, tmp_path / "out", angle_column=-7, omega_column=147)[0])
    np.testing.assert_array_equal(trial.alpha_deg, data[:, 142])
    np.testing.assert_array_equal(trial.omega_deg_s, data[:, 147])
    assert sorted(trial.extra) == ["label_1", "label_2", "label_3", "label_4", "label_6"]
    assert trial.meta.config["angle_column"] == 142 and trial.meta.config["omega_column"] == 147


def test_import_csv_override_by_header_name(tmp_path):
    data = _csv_data(n=12)
    src = _write_csv(tmp_path / "t.csv", data, header=_header())
    trial = read_trial(import_csv(src, tmp_path / "out", angle_column="pos_raw", omega_column="vel_raw")[0])
    np.testing.assert_array_equal(trial.alpha_deg, data[:, N_CHANNELS])
    np.testing.assert_array_equal(trial.omega_deg_s, data[:, N_CHANNELS + 1])


def test_import_csv_refuses_bad_column_choices(tmp_path):
    src = _write_csv(tmp_path / "t.csv", _csv_data(n=5))
    with pytest.raises(DatasetError, match="names tactile channel 's0_gfY'; it must be one of the 7 label columns"):
        import_csv(src, tmp_path / "out", angle_column=1)
    with pytest.raises(DatasetError, match="outside the 149 columns"):
        import_csv(src, tmp_path / "out", omega_column=149)
    with pytest.raises(DatasetError, match="both name column 148"):
        import_csv(src, tmp_path / "out", angle_column=-1)
    with pytest.raises(DatasetError, match=r"'vel_filt': no such column; the label columns are \['142', '143'"):
        import_csv(src, tmp_path / "out", omega_column="vel_filt")
    named = _write_csv(tmp_path / "named.csv", _csv_data(n=5), header=_header())
    with pytest.raises(DatasetError, match="'speed': no such column; the label columns are"):
        import_csv(named, tmp_path / "out", omega_column="speed")
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").glob("*.parquet"))


@pytest.mark.parametrize(
    ("edit", "problem"),
    [
        (lambda lines: [ln.rsplit(",", 1)[0] for ln in lines],
         r"expected 149 = 142 tactile \+ 7 label columns, found 148 on line 1; angle_column/omega_column"),
        (lambda lines: lines[:4] + [lines[4].rsplit(",", 1)[0]] + lines[5:],
         "line 5 has 148 cells, expected 149 like the header"),
        (lambda lines: _set_cell(lines, line=3, column=10, text="abc"),
         r"line 3, column 10 \(s0_p0_dZ\) holds 'abc', not a number"),
        (lambda lines: _set_cell(lines, line=7, column=144, text="nan"),
         r"line 7, column 144 \(label_2\) holds nan, not a finite number"),
        (lambda lines: ["\xff\xfe"], "cannot be read as a text CSV"),
        (lambda lines: [], "the file is empty"),
    ],
)
def test_import_csv_refuses_a_bad_file(tmp_path, edit, problem):
    path = _write_csv(tmp_path / "bad.csv", _csv_data(n=8))
    path.write_bytes(("\n".join(edit(path.read_text().splitlines())) + "\n").encode("latin-1"))
    with pytest.raises(DatasetError, match=problem) as info:
        import_csv(path, tmp_path / "out")
    assert str(path.name) in str(info.value)


@pytest.mark.parametrize(
    ("names", "edit", "problem"),
    [
        (False, lambda lines: lines[1:], r"the header \(line 1, read as the authors' loader reads it\) must be the "
         r"column numbers 0\.\.148 or 149 column names, but holds other numbers \(column 0: '.*'\): a data row, so "
         "the file has lost its header"),
        (False, lambda lines: _set_cell(lines[1:], line=1, column=7, text="1.2e"),
         r"but mixes numbers and text \(column 7, s0_target_grip_force: '1\.2e'\): a damaged header, or a damaged "
         "data row"),
        (True, lambda lines: _set_cell(lines, line=1, column=145, text="7"),
         r"but mixes numbers and text \(column 145, label_3: '7'\): a damaged header"),
        (False, lambda lines: _set_cell(lines, line=1, column=3, text="3.0"), r"holds other numbers \(column 3: '3\.0'\)"),
    ],
    ids=["no-header", "damaged-data-row", "number-among-names", "not-the-column-numbers"],
)
def test_import_csv_refuses_a_first_row_that_is_not_a_header(tmp_path, names, edit, problem):
    """The first row is always the header: one that is not (a data row, damaged) is refused, not dropped."""
    path = _write_csv(tmp_path / "bad.csv", _csv_data(n=8), header=_header() if names else None)
    path.write_text("\n".join(edit(path.read_text().splitlines())) + "\n")
    with pytest.raises(DatasetError, match=problem) as info:
        import_csv(path, tmp_path / "out")
    assert str(path) in str(info.value)


def test_import_csv_header_only_is_refused(tmp_path):
    path = tmp_path / "h.csv"
    path.write_text(",".join(_header()) + "\n")
    with pytest.raises(DatasetError, match="h.csv: has a header row but no data rows"):
        import_csv(path, tmp_path / "out")


def test_import_csv_keeps_the_good_files_when_one_fails(tmp_path):
    _write_csv(tmp_path / "csv" / "a.csv", _csv_data(n=6, seed=1))
    _write_csv(tmp_path / "csv" / "b.csv", _csv_data(n=6, seed=2)[:, :-1])
    _write_csv(tmp_path / "csv" / "c.csv", _csv_data(n=6, seed=3))
    with pytest.raises(DatasetError, match=r"1 of 3 CSVs could not be imported(.|\n)*b\.csv: .*found 148") as info:
        import_csv(tmp_path / "csv", tmp_path / "out")
    assert "a.csv:" not in str(info.value)
    out = tmp_path / "out"
    assert [e.file for e in read_manifest(out)[1]] == ["a.parquet", "c.parquet"]
    assert trial_paths(out) == [out / "a.parquet", out / "c.parquet"]
    assert not (out / "b.parquet").exists()


def test_import_csv_refuses_a_folder_holding_another_data_set(tmp_path):
    folder = _folder(tmp_path, _three_trials(), manifest=True)
    src = _write_csv(tmp_path / "t.csv", _csv_data(n=5))
    with pytest.raises(DatasetError, match="already holds a data set whose manifest lists 3 other trial"):
        import_csv(src, folder)
    import_csv(src, tmp_path / "fresh")
    assert import_csv(src, tmp_path / "fresh") == [tmp_path / "fresh" / "t.parquet"]  # re-import is fine


def test_import_csv_refuses_a_missing_source(tmp_path):
    with pytest.raises(DatasetError, match="no such file or folder"):
        import_csv(tmp_path / "nope", tmp_path / "out")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no \\*.csv files in this folder"):
        import_csv(tmp_path / "empty", tmp_path / "out")


def test_data_hash_names_the_trials_not_the_bytes(tmp_path):
    """The same trials written with a longer simulator configuration (as after a new config field) are
    the same data set; a trial of another length is not; an unreadable trial file is named."""
    trials = _three_trials()
    first = data_hash(_folder(tmp_path / "first", trials, manifest=False))
    longer = {name: dataclasses.replace(t, meta=dataclasses.replace(t.meta, config={**t.meta.config, "new": [1.0] * 50}))
              for name, t in trials.items()}
    again = _folder(tmp_path / "again", longer, manifest=False)
    assert (again / "a.parquet").stat().st_size != (tmp_path / "first" / "set" / "a.parquet").stat().st_size
    assert data_hash(again) == first
    shorter = {**trials, "a.parquet": make_trial(n=49, seed=2, object_name="toothpaste", protocol=Protocol.ANGLE_GOAL)}
    assert data_hash(_folder(tmp_path / "shorter", shorter, manifest=False)) != first
    (again / "b.parquet").write_bytes((again / "b.parquet").read_bytes()[:100])
    with pytest.raises(TrialFileError, match=r"b\.parquet: not a readable Parquet file"):
        data_hash(again)
