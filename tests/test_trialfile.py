"""Trial files: channel layout, round trip, determinism, atomic writes, and every bad file refused."""

from __future__ import annotations

import json
import os
import re
import stat
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import assert_trials_equal, make_trial

from fusion.data import channels, trialfile
from fusion.data.channels import CHANNELS, N_CHANNELS
from fusion.data.trial import SCHEMA_VERSION, Protocol, TrialMeta
from fusion.data.trialfile import META_KEY, TrialFileError, atomic_write_bytes, read_trial, write_trial


def _columns(trial) -> dict[str, np.ndarray]:
    """The columns a trial file of ``trial`` holds, in file order."""
    cols = {"t_s": trial.t_s}
    cols.update({name: trial.tactile[:, i] for i, name in enumerate(CHANNELS)})
    cols.update({k: v for k, v in trial.series().items() if k != "t_s"})
    return cols


def _write_raw(path: Path, columns: dict[str, object], meta: bytes | None) -> Path:
    """A Parquet file with exactly these columns and metadata, bypassing write_trial's checks."""
    table = pa.table(columns)
    if meta is not None:
        table = table.replace_schema_metadata({META_KEY: meta})
    pq.write_table(table, path)
    return path


def _meta_bytes(**changes) -> bytes:
    d = make_trial(n=2).meta.to_json_dict()
    d.update(changes)
    return json.dumps(d).encode()


def _expect_refused(path: Path, problem: str) -> None:
    with pytest.raises(TrialFileError, match=problem) as info:
        read_trial(path)
    assert str(path) in str(info.value)


# --- channel layout ----------------------------------------------------------------------------


def test_channel_names_are_142_unique_and_ordered_per_sensor():
    assert N_CHANNELS == len(CHANNELS) == 142
    assert len(set(CHANNELS)) == N_CHANNELS
    assert CHANNELS[:9] == ("s0_gfX", "s0_gfY", "s0_gfZ", "s0_gtX", "s0_gtY", "s0_gtZ",
                            "s0_friction_est", "s0_target_grip_force", "s0_p0_dX")
    assert CHANNELS[71] == "s1_gfX"
    assert CHANNELS[-1] == "s1_p8_in_contact"


def test_channel_index_helpers_agree_with_names():
    assert all(channels.index(name) == i for i, name in enumerate(CHANNELS))
    assert channels.global_index(1, "gfZ") == channels.index("s1_gfZ")
    assert channels.pillar_index(0, 4, "fZ") == channels.index("s0_p4_fZ")
    assert channels.pillar_index(1, 8, "in_contact") == N_CHANNELS - 1
    with pytest.raises(ValueError, match="pillar must be in 0..8"):
        channels.pillar_index(0, 9, "fZ")
    with pytest.raises(KeyError, match="unknown tactile channel 's0_gfz'"):
        channels.index("s0_gfz")


# --- round trip and layout ---------------------------------------------------------------------


def test_round_trip_keeps_every_array_and_the_metadata(tmp_path):
    trial = make_trial(extra={"contact_ratio": np.linspace(0.0, 1.0, 150)})
    path = tmp_path / "trial.parquet"
    write_trial(trial, path)
    back = read_trial(path)
    assert_trials_equal(back, trial)
    assert back.meta.to_json_dict() == trial.meta.to_json_dict()
    assert back.tactile.dtype == np.float64 and back.tactile.shape == (150, N_CHANNELS)


def test_round_trip_keeps_absent_series_absent(tmp_path):
    trial = make_trial(n=20, gripper_pos=None, gripper_cmd=None, width_mm=None, alpha_cam_deg=None,
                       alpha_true_deg=None, omega_true_deg_s=None, protocol=Protocol.IMPORTED, source="csv:x.csv")
    path = tmp_path / "bare.parquet"
    write_trial(trial, path)
    back = read_trial(path)
    assert_trials_equal(back, trial)
    assert back.gripper_pos is None and back.alpha_true_deg is None


def test_file_columns_are_named_in_order_and_float64(tmp_path):
    trial = make_trial(n=30, extra={"z": np.zeros(30)})
    path = tmp_path / "t.parquet"
    write_trial(trial, path)
    schema = pq.read_schema(path)
    assert schema.names == ["t_s", *CHANNELS, "gripper_pos", "gripper_cmd", "width_mm", "alpha_cam_deg",
                            "alpha_deg", "omega_deg_s", "alpha_true_deg", "omega_true_deg_s", "extra_z"]
    assert all(t == pa.float64() for t in schema.types)
    table = pq.read_table(path)
    # Each channel column holds that channel's data, independent of how read_trial stacks them.
    for name in ("s0_gfZ", "s1_p4_dX", "s1_p8_in_contact"):
        np.testing.assert_array_equal(table.column(name).to_numpy(), trial.tactile[:, channels.index(name)])
    assert json.loads(schema.metadata[META_KEY])["schema_version"] == SCHEMA_VERSION


def test_same_trial_written_twice_gives_identical_bytes(tmp_path):
    first, second = tmp_path / "a.parquet", tmp_path / "b.parquet"
    write_trial(make_trial(seed=3), first)
    write_trial(make_trial(seed=3), second)
    assert first.read_bytes() == second.read_bytes()
    write_trial(make_trial(seed=4), second)
    assert first.read_bytes() != second.read_bytes()


def test_write_creates_folders_and_leaves_no_temporary_files(tmp_path):
    path = tmp_path / "deep" / "er" / "t.parquet"
    write_trial(make_trial(n=10), path)
    write_trial(make_trial(n=12), path)  # overwrite in place
    assert [p.name for p in path.parent.iterdir()] == ["t.parquet"]
    assert read_trial(path).n_samples == 12


def test_a_failed_write_keeps_the_old_file_and_no_partial_one(tmp_path, monkeypatch):
    path = tmp_path / "t.parquet"
    write_trial(make_trial(n=10), path)
    before = path.read_bytes()

    def crash(fd):
        raise OSError("disk unplugged")

    monkeypatch.setattr(trialfile.os, "fsync", crash)
    with pytest.raises(OSError, match="disk unplugged"):
        atomic_write_bytes(path, b"new contents")
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["t.parquet"]


@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077], ids=oct)
def test_files_are_created_with_the_mode_the_umask_allows(tmp_path, umask):
    """Trial files and manifests are made like any other file (0o666 less the umask), not private to their writer."""
    from fusion.data.dataset import MANIFEST_NAME, write_manifest

    old = os.umask(umask)
    try:
        write_trial(make_trial(n=5), tmp_path / "t.parquet")
        write_manifest(tmp_path, [], config={}, created_by="test")
    finally:
        os.umask(old)
    for name in ("t.parquet", MANIFEST_NAME):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o666 & ~umask, name


def test_writer_refuses_what_the_reader_would_refuse(tmp_path):
    path = tmp_path / "t.parquet"
    alpha = make_trial(n=10).alpha_deg.copy()
    alpha[4] = np.nan
    with pytest.raises(TrialFileError, match=r"'alpha_deg' has a non-finite value \(nan\) at row 4"):
        write_trial(make_trial(n=10, alpha_deg=alpha), path)
    t = np.arange(10.0)
    t[6] = t[5]
    with pytest.raises(TrialFileError, match="t_s is not strictly increasing at row 6"):
        write_trial(make_trial(n=10, t_s=t), path)
    with pytest.raises(TrialFileError, match="writes version 1"):
        write_trial(make_trial(n=10, schema_version=2), path)
    with pytest.raises(TrialFileError, match="cannot be stored as JSON"):
        write_trial(make_trial(n=10, config={"bad": object()}), path)
    assert not path.exists()


# --- bad files ---------------------------------------------------------------------------------


def test_missing_file_is_refused(tmp_path):
    _expect_refused(tmp_path / "nope.parquet", "no such trial file")


def test_folder_is_refused(tmp_path):
    _expect_refused(tmp_path, "is not a file")


def test_non_parquet_file_is_refused(tmp_path):
    path = tmp_path / "notes.parquet"
    path.write_text("t_s,alpha_deg\n0,1\n")
    _expect_refused(path, "not a readable Parquet file")


def test_truncated_file_is_refused(tmp_path):
    path = tmp_path / "t.parquet"
    write_trial(make_trial(), path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    _expect_refused(path, "not a readable Parquet file, it may be truncated")


def test_a_flipped_bit_inside_a_page_is_refused_naming_the_file(tmp_path):
    """Bit rot in a column's values: without page checksums it would read as a slightly different number."""
    path = tmp_path / "t.parquet"
    write_trial(make_trial(n=40), path)
    chunk = pq.ParquetFile(path).metadata.row_group(0).column(1 + channels.index("s0_gfZ"))
    data = bytearray(path.read_bytes())
    data[chunk.data_page_offset + chunk.total_compressed_size - 8] ^= 0x01  # a low mantissa bit of the last value
    path.write_bytes(bytes(data))
    _expect_refused(path, "is damaged: a page's checksum does not match its contents")


def test_a_file_written_without_page_checksums_still_reads(tmp_path):
    """Files written before the checksums: the same table without them reads back the same trial."""
    trial, path = make_trial(n=30), tmp_path / "t.parquet"
    write_trial(trial, path)
    pq.write_table(pq.read_table(path), tmp_path / "old.parquet", compression="snappy", use_dictionary=False)
    assert_trials_equal(read_trial(tmp_path / "old.parquet"), trial)


def test_file_without_metadata_is_refused(tmp_path):
    path = _write_raw(tmp_path / "plain.parquet", _columns(make_trial(n=5)), meta=None)
    _expect_refused(path, "has no 'pivot_fusion' metadata")


def test_metadata_that_is_not_json_is_refused(tmp_path):
    path = _write_raw(tmp_path / "t.parquet", _columns(make_trial(n=5)), meta=b"{not json")
    _expect_refused(path, "metadata is not valid JSON")


def test_metadata_without_a_protocol_is_refused(tmp_path):
    d = make_trial(n=5).meta.to_json_dict()
    del d["protocol"]
    path = _write_raw(tmp_path / "t.parquet", _columns(make_trial(n=5)), meta=json.dumps(d).encode())
    _expect_refused(path, "does not describe a TrialMeta")


def test_unknown_schema_version_is_refused(tmp_path):
    path = _write_raw(tmp_path / "t.parquet", _columns(make_trial(n=5)), meta=_meta_bytes(schema_version=99))
    _expect_refused(path, "unknown schema_version 99; this reader supports 1")


def test_missing_channel_is_refused_with_count_and_name(tmp_path):
    cols = _columns(make_trial(n=5))
    del cols["s0_gtY"]
    path = _write_raw(tmp_path / "t.parquet", cols, meta=_meta_bytes())
    _expect_refused(path, "found 141 of the 142 tactile channels, first missing 's0_gtY'")


def test_misnamed_channel_is_refused_and_the_stranger_named(tmp_path):
    cols = _columns(make_trial(n=5))
    cols = {("s1_p4_dx" if k == "s1_p4_dX" else k): v for k, v in cols.items()}
    path = _write_raw(tmp_path / "t.parquet", cols, meta=_meta_bytes())
    _expect_refused(path, re.escape("first missing 's1_p4_dX'; unrecognised columns: ['s1_p4_dx']"))


def test_unknown_column_is_refused(tmp_path):
    cols = _columns(make_trial(n=5))
    cols["temperature_c"] = np.zeros(5)
    path = _write_raw(tmp_path / "t.parquet", cols, meta=_meta_bytes())
    _expect_refused(path, re.escape("unknown columns ['temperature_c']"))


def test_duplicate_column_is_refused(tmp_path):
    cols = _columns(make_trial(n=5))
    table = pa.table(cols)
    table = table.append_column("alpha_deg", pa.array(np.zeros(5)))
    path = tmp_path / "t.parquet"
    pq.write_table(table.replace_schema_metadata({META_KEY: _meta_bytes()}), path)
    _expect_refused(path, re.escape("duplicate columns ['alpha_deg']"))


@pytest.mark.parametrize("series", ["t_s", "alpha_deg", "omega_deg_s"])
def test_missing_required_series_is_refused(tmp_path, series):
    cols = _columns(make_trial(n=5))
    del cols[series]
    path = _write_raw(tmp_path / "t.parquet", cols, meta=_meta_bytes())
    _expect_refused(path, re.escape(f"missing required columns ['{series}']"))


def test_time_that_does_not_increase_is_refused_at_the_first_bad_row(tmp_path):
    cols = _columns(make_trial(n=20))
    t = cols["t_s"].copy()
    t[12], t[15] = t[10], t[1]
    cols["t_s"] = t
    path = _write_raw(tmp_path / "t.parquet", cols, meta=_meta_bytes())
    _expect_refused(path, "t_s is not strictly increasing at row 12")


@pytest.mark.parametrize(("column", "row", "value"), [("s0_p3_fZ", 7, np.nan), ("omega_deg_s", 0, np.inf),
                                                     ("extra_k", 3, -np.inf)])
def test_non_finite_value_is_refused_with_column_and_row(tmp_path, column, row, value):
    cols = _columns(make_trial(n=10, extra={"k": np.ones(10)}))
    col = cols[column].copy()
    col[row] = value
    cols[column] = col
    path = _write_raw(tmp_path / "t.parquet", cols, meta=_meta_bytes())
    _expect_refused(path, re.escape(f"column '{column}' has a non-finite value ({value}) at row {row}"))


def test_null_value_is_refused(tmp_path):
    cols = _columns(make_trial(n=6))
    cols["width_mm"] = pa.array([1.0, 2.0, None, 4.0, 5.0, 6.0])
    path = _write_raw(tmp_path / "t.parquet", cols, meta=_meta_bytes())
    _expect_refused(path, "column 'width_mm' has a missing \\(null\\) value at row 2")


def test_text_column_is_refused(tmp_path):
    cols = _columns(make_trial(n=3))
    cols["alpha_deg"] = pa.array(["a", "b", "c"])
    path = _write_raw(tmp_path / "t.parquet", cols, meta=_meta_bytes())
    _expect_refused(path, "column 'alpha_deg' has type string, expected float64")


def test_empty_trial_is_refused(tmp_path):
    cols = {k: v[:0] for k, v in _columns(make_trial(n=3)).items()}
    path = _write_raw(tmp_path / "t.parquet", cols, meta=_meta_bytes())
    _expect_refused(path, "the trial has no samples")


def test_integer_columns_and_extra_columns_are_read(tmp_path):
    trial = make_trial(n=8)
    cols = _columns(trial)
    cols["gripper_pos"] = pa.array(np.arange(8, dtype=np.int64))
    cols["extra_slip"] = np.full(8, 0.5)
    path = _write_raw(tmp_path / "t.parquet", cols, meta=json.dumps(trial.meta.to_json_dict()).encode())
    back = read_trial(path)
    assert back.gripper_pos.dtype == np.float64
    np.testing.assert_array_equal(back.gripper_pos, np.arange(8))
    assert set(back.extra) == {"slip"}
    assert isinstance(back.meta, TrialMeta)
