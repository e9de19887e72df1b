"""The crash-safe recorder: a finished recording becomes a trial file, a killed one is recovered.

The crash is real: a subprocess records frames and reports each one it has written on a pipe, and
is killed with SIGKILL mid-trial; every frame it reported must come back. Torn records are made
deterministically by cutting a recording inside its last record.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from fusion.data.channels import N_CHANNELS
from fusion.data.labels import label_angles
from fusion.data.trial import Protocol, TrialMeta
from fusion.data.trialfile import read_trial
from fusion.hw.recorder import RecordingError, RecordKind, TrialRecorder, read_recording, recover

META = TrialMeta(object_name="pill", protocol=Protocol.ANGLE_GOAL, source="rig", goal_deg=30.0, seed=5,
                 config={"rig": {"gripper": "2F-85"}})
REPO = Path(__file__).resolve().parents[1]


def _frame(k: int) -> dict:
    """Frame k of a seeded, planted trial: every value can be recomputed from k."""
    rng = np.random.default_rng(k)
    return dict(t_s=k / 60.0 + 1e-4 * (k % 3), tactile=rng.normal(size=N_CHANNELS) + k, gripper_pos=float(100 - k % 50),
                gripper_cmd=float(100 - k % 50 + 1), width_mm=85.0 - 0.33 * (100 - k % 50), alpha_cam_deg=0.25 * k + 3.0)


def _record(path: Path, n: int) -> list[int]:
    """Record n frames with commands, estimates and events; returns the file size after each frame."""
    sizes = []
    with TrialRecorder(path, meta=META) as rec:
        for k in range(n):
            f = _frame(k)
            rec.frame(**f)
            if k % 2 == 0:
                rec.estimate(t_s=f["t_s"], alpha_deg=0.2 * k, omega_deg_s=12.0, alpha_std_deg=1.5, omega_std_deg_s=4.0)
            if k == 30:
                rec.command(t_s=f["t_s"], position_counts=99, speed=255, force=0)
                rec.event(name="loosen_s", t_s=f["t_s"])
            sizes.append(path.stat().st_size)
    return sizes


def _assert_frames(trial, n: int) -> None:
    frames = [_frame(k) for k in range(n)]
    assert trial.n_samples == n
    np.testing.assert_array_equal(trial.t_s, [f["t_s"] for f in frames])
    np.testing.assert_array_equal(trial.tactile, np.stack([f["tactile"] for f in frames]))
    for name in ("gripper_pos", "gripper_cmd", "width_mm"):
        np.testing.assert_array_equal(getattr(trial, name), [f[name] for f in frames], err_msg=name)
    cam = np.array([f["alpha_cam_deg"] for f in frames])
    np.testing.assert_allclose(trial.alpha_cam_deg, cam - cam[0])


def test_a_finished_recording_becomes_a_valid_trial_file(tmp_path):
    path = tmp_path / "trial_001.arrows"
    _record(path, 90)
    recording = read_recording(path)
    assert recording.complete and not recording.torn and recording.meta == META
    assert recording.of_kind(RecordKind.FRAME).num_rows == 90
    out = recover(path)  # a complete recording converts the same way
    assert out == tmp_path / "trial_001.parquet"
    trial = read_trial(out)
    _assert_frames(trial, 90)
    alpha, omega = label_angles(trial.alpha_cam_deg)
    np.testing.assert_array_equal(trial.alpha_deg, alpha)
    np.testing.assert_array_equal(trial.omega_deg_s, omega)
    np.testing.assert_array_equal(trial.extra["est_valid"], np.arange(90) % 2 == 0)
    np.testing.assert_allclose(trial.extra["est_alpha_deg"], np.where(np.arange(90) % 2 == 0, 0.2 * np.arange(90), 0.0))
    assert trial.meta.object_name == "pill" and trial.meta.goal_deg == 30.0 and trial.meta.config["rig"] == {"gripper": "2F-85"}
    assert trial.meta.events == {"loosen_s": _frame(30)["t_s"]}
    state = trial.meta.config["recording"]
    assert state["complete"] and not state["torn_record_dropped"] and state["frames"] == 90
    assert state["commands"] == [[_frame(30)["t_s"], 99, 255, 0]]


def test_finish_closes_and_converts(tmp_path):
    rec = TrialRecorder(tmp_path / "t.arrows", meta=META)
    for k in range(5):
        rec.frame(**_frame(k))
    out = rec.finish(trial_path=tmp_path / "elsewhere" / "t.parquet")
    _assert_frames(read_trial(out), 5)
    with pytest.raises(RecordingError, match="closed"):
        rec.frame(**_frame(5))


def test_a_torn_last_record_is_dropped_and_the_rest_kept(tmp_path):
    path = tmp_path / "full.arrows"
    sizes = _record(path, 40)
    data = path.read_bytes()
    last_frame_start = sizes[-2]  # frame 39's record starts where round 38's records end
    for cut in (last_frame_start + 1, last_frame_start + 200, sizes[-1] - 1):
        torn = tmp_path / f"cut_{cut}.arrows"
        torn.write_bytes(data[:cut])
        recording = read_recording(torn)
        assert recording.torn and not recording.complete
        trial = read_trial(recover(torn))
        _assert_frames(trial, 39)
        assert trial.meta.config["recording"]["torn_record_dropped"]
    # Cut exactly between records: nothing is torn, the stream just has no end marker.
    clean = tmp_path / "clean_cut.arrows"
    clean.write_bytes(data[:sizes[-1]])
    recording = read_recording(clean)
    assert not recording.torn and not recording.complete
    _assert_frames(read_trial(recover(clean)), 40)


CHILD = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, sys.argv[2])
    from test_hw_recorder import META, _frame
    from fusion.hw.recorder import TrialRecorder

    rec = TrialRecorder(sys.argv[1], meta=META, sync_every_s=3600.0)
    k = 0
    while True:
        f = _frame(k)
        rec.frame(**f)
        if k % 5 == 0:
            rec.estimate(t_s=f["t_s"], alpha_deg=0.0, omega_deg_s=0.0, alpha_std_deg=1.0, omega_std_deg_s=1.0)
        k += 1
        print(k, flush=True)  # k frames are on disk
        time.sleep(0.001)
""")


def test_sigkill_mid_trial_loses_no_written_frame(tmp_path):
    path = tmp_path / "killed.arrows"
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path), str(Path(__file__).parent)], cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        reported = 0
        for line in child.stdout:
            reported = int(line)
            if reported >= 40:
                break
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        child.stdout.close()
        child.stderr.close()
    assert reported >= 40, "the recording child died before writing 40 frames"
    assert child.returncode == -signal.SIGKILL
    recording = read_recording(path)
    assert not recording.complete
    n = recording.of_kind(RecordKind.FRAME).num_rows
    assert n >= reported
    _assert_frames(read_trial(recover(path)), n)
    from fusion.cli.main import main  # the same through the command line, to a chosen file

    assert main(["dataset", "recover", str(path), "--out", str(tmp_path / "again.parquet")]) == 0
    _assert_frames(read_trial(tmp_path / "again.parquet"), n)


def test_refusals(tmp_path):
    path = tmp_path / "r.arrows"
    rec = TrialRecorder(path, meta=META)
    with pytest.raises(RecordingError, match="already exists"):
        TrialRecorder(path, meta=META)
    rec.frame(**_frame(0))
    with pytest.raises(ValueError, match="increase"):
        rec.frame(**_frame(0))
    with pytest.raises(ValueError, match="non-finite"):
        rec.frame(**{**_frame(1), "alpha_cam_deg": float("nan")})
    with pytest.raises(ValueError, match="shape"):
        rec.frame(**{**_frame(1), "tactile": np.zeros(141)})
    with pytest.raises(ValueError, match="non-finite"):
        rec.estimate(t_s=0.0, alpha_deg=1.0, omega_deg_s=0.0, alpha_std_deg=float("inf"), omega_std_deg_s=1.0)
    rec.event(name="close_cmd_s", t_s=0.5)
    with pytest.raises(ValueError, match="already"):
        rec.event(name="close_cmd_s", t_s=0.6)
    rec.close()
    rec.close()
    header_only = tmp_path / "header.arrows"
    with TrialRecorder(header_only, meta=META):
        pass
    with pytest.raises(RecordingError, match="no complete frame"):
        recover(header_only)
    stub = tmp_path / "stub.arrows"
    stub.write_bytes(header_only.read_bytes()[:20])
    with pytest.raises(RecordingError, match="no complete recording header"):
        read_recording(stub)
