"""Crash-safe trial recording: every record goes to disk as it happens, and a crashed recording is recovered.

A recording is one Arrow IPC *stream* file (``.arrows``), append-only: the schema first, carrying
the trial's :class:`~fusion.data.trial.TrialMeta` as JSON, then one single-row record batch per record,
written straight to the file descriptor (no user-space buffer), so a process that dies — even by
SIGKILL — leaves every record it had written on disk; ``sync_every_s`` bounds what a power loss
can take by fsync-ing at most that long after a write. Records are of four kinds
(:class:`RecordKind`): a 60 Hz *frame* (time, the 142 tactile channels, gripper position and its
request echo, jaw width, camera angle), a gripper *command*, an *estimate* of (α, ω) with standard
deviations, and a named protocol *event* (``loosen_s``, ``close_cmd_s``…). Columns that a kind
does not use are null.

:meth:`TrialRecorder.finish` converts the recording into our trial Parquet file; :func:`recover`
does the same for a recording whose writer died: every complete record is kept, a torn last record
(the write the crash interrupted) is dropped. In the trial, frames become rows, labels come from
the camera angle through the paper's label filter, estimates become ``extra_est_*`` columns with
``extra_est_valid`` = 1 on the frames they belong to (matched by frame time), events go to
``meta.events``, and commands and the recording's state to ``meta.config["recording"]``.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from fusion.data.channels import N_CHANNELS
from fusion.data.labels import label_angles
from fusion.data.trial import Trial, TrialMeta
from fusion.data.trialfile import META_KEY, write_trial

RECORDING_KEY = b"pivot_fusion_recording"
RECORDING_VERSION = 1
_EOS = b"\xff\xff\xff\xff\x00\x00\x00\x00"  # the IPC stream's end-of-stream marker
_F64 = pa.float64()

FRAME_FIELDS = ("gripper_pos", "gripper_cmd", "width_mm", "alpha_cam_deg")
COMMAND_FIELDS = ("cmd_position", "cmd_speed", "cmd_force")
ESTIMATE_FIELDS = ("est_alpha_deg", "est_omega_deg_s", "est_alpha_std_deg", "est_omega_std_deg_s")


class RecordKind(enum.IntEnum):
    FRAME = 0
    COMMAND = 1
    ESTIMATE = 2
    EVENT = 3


SCHEMA = pa.schema(
    [("kind", pa.int8()), ("t_s", _F64), ("tactile", pa.list_(_F64, N_CHANNELS))]
    + [(name, _F64) for name in FRAME_FIELDS]
    + [(name, pa.int16()) for name in COMMAND_FIELDS]
    + [(name, _F64) for name in ESTIMATE_FIELDS]
    + [("event", pa.string())]
)
_COLUMN = {name: i for i, name in enumerate(SCHEMA.names)}


class RecordingError(ValueError):
    """A recording that cannot be written, read or converted; the message names the file."""


class TrialRecorder:
    """Append one trial's records to ``path`` (a new ``.arrows`` file) as they happen.

    Times ``t_s`` are seconds from the trial start on the rig's clock; frames must come in strictly
    increasing time with finite values, as the trial file needs. Use as a context manager; leaving
    the block closes the stream (:meth:`finish` also converts it).
    """

    def __init__(self, path: Path, *, meta: TrialMeta, sync_every_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.path = Path(path)
        self.meta = meta
        self._sync_every_s, self._clock = sync_every_s, clock
        self._nulls = [pa.nulls(1, field.type) for field in SCHEMA]
        self._last_frame_t: float | None = None
        self._events: set[str] = set()
        self.n_frames = 0
        metadata = {META_KEY: json.dumps(meta.to_json_dict(), sort_keys=True, allow_nan=False).encode(),
                    RECORDING_KEY: str(RECORDING_VERSION).encode()}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file = open(self.path, "xb", buffering=0)  # noqa: SIM115 - closed in close()
        except FileExistsError:
            raise RecordingError(f"{self.path}: already exists; a recording is never overwritten, pick a new name") from None
        try:
            self._writer = pa.ipc.new_stream(self._file, SCHEMA.with_metadata(metadata))
            self._synced_at = clock()
            self._sync()
        except BaseException:
            self._file.close()
            self.path.unlink()
            raise

    def frame(self, *, t_s: float, tactile: np.ndarray, gripper_pos: float, gripper_cmd: float, width_mm: float,
              alpha_cam_deg: float) -> None:
        """One 60 Hz sample: tactile (142,) in channel order; gripper counts; width mm; raw camera angle deg."""
        values = np.asarray(tactile, dtype=np.float64)
        if values.shape != (N_CHANNELS,):
            raise ValueError(f"tactile must have shape ({N_CHANNELS},), got {values.shape}")
        scalars = (t_s, gripper_pos, gripper_cmd, width_mm, alpha_cam_deg)
        if not (np.isfinite(values).all() and all(math.isfinite(v) for v in scalars)):
            raise ValueError(f"frame at t={t_s} s has a non-finite value; trial files refuse them")
        if self._last_frame_t is not None and t_s <= self._last_frame_t:
            raise ValueError(f"frame times must increase: {t_s} s after {self._last_frame_t} s")
        columns = {"tactile": pa.FixedSizeListArray.from_arrays(pa.array(values), N_CHANNELS)}
        columns.update({name: pa.array([float(v)], _F64) for name, v in zip(FRAME_FIELDS, scalars[1:], strict=True)})
        self._write(RecordKind.FRAME, t_s, columns)
        self._last_frame_t = t_s
        self.n_frames += 1

    def command(self, *, t_s: float, position_counts: int, speed: int, force: int) -> None:
        """A gripper command as sent: position, speed and force in the gripper's 0–255 units."""
        values = (position_counts, speed, force)
        self._write(RecordKind.COMMAND, t_s, {name: pa.array([int(v)], pa.int16()) for name, v in zip(COMMAND_FIELDS, values, strict=True)})

    def estimate(self, *, t_s: float, alpha_deg: float, omega_deg_s: float, alpha_std_deg: float,
                 omega_std_deg_s: float) -> None:
        """An estimate for the frame stamped ``t_s``: α deg, ω deg/s and their standard deviations."""
        values = (alpha_deg, omega_deg_s, alpha_std_deg, omega_std_deg_s)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"estimate at t={t_s} s has a non-finite value; trial files refuse them")
        self._write(RecordKind.ESTIMATE, t_s, {name: pa.array([float(v)], _F64) for name, v in zip(ESTIMATE_FIELDS, values, strict=True)})

    def event(self, *, name: str, t_s: float) -> None:
        """A protocol milestone (``meta.events`` key, e.g. ``close_cmd_s``) at ``t_s``; each name once."""
        if name in self._events:
            raise ValueError(f"event {name!r} was already recorded")
        self._events.add(name)
        self._write(RecordKind.EVENT, t_s, {"event": pa.array([name], pa.string())})

    def close(self) -> None:
        """End the stream and sync it to disk; safe to call twice."""
        if not self._file.closed:
            self._writer.close()
            os.fsync(self._file.fileno())
            self._file.close()

    def finish(self, *, trial_path: Path | None = None) -> Path:
        """Close, then write the trial file (default: the recording's path with ``.parquet``)."""
        self.close()
        return _convert(self.path, trial_path)

    def __enter__(self) -> TrialRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _write(self, kind: RecordKind, t_s: float, columns: dict[str, pa.Array]) -> None:
        if self._file.closed:
            raise RecordingError(f"{self.path}: the recording is closed")
        arrays = list(self._nulls)
        arrays[_COLUMN["kind"]] = pa.array([int(kind)], pa.int8())
        arrays[_COLUMN["t_s"]] = pa.array([float(t_s)], _F64)
        for name, array in columns.items():
            arrays[_COLUMN[name]] = array
        self._writer.write_batch(pa.RecordBatch.from_arrays(arrays, schema=SCHEMA))
        if self._clock() - self._synced_at >= self._sync_every_s:
            self._sync()

    def _sync(self) -> None:
        os.fsync(self._file.fileno())
        self._synced_at = self._clock()


@dataclasses.dataclass(frozen=True)
class Recording:
    """A recording read back: its metadata, every complete record, and how it ended.

    ``complete``: the stream was closed properly; ``torn``: the last record was cut short (and is
    not in ``records``).
    """

    path: Path
    meta: TrialMeta
    records: pa.Table
    complete: bool
    torn: bool

    def of_kind(self, kind: RecordKind) -> pa.Table:
        return self.records.filter(pc.equal(self.records.column("kind"), int(kind)))


def read_recording(path: Path) -> Recording:
    """Every complete record of the recording at ``path``, whether or not its writer finished."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise RecordingError(f"{path}: cannot be read ({err})") from None
    try:
        reader = pa.ipc.open_stream(pa.BufferReader(data))
    except (pa.ArrowInvalid, OSError) as err:
        raise RecordingError(f"{path}: holds no complete recording header, so nothing was recorded ({err})") from None
    metadata = reader.schema.metadata or {}
    if metadata.get(RECORDING_KEY) != str(RECORDING_VERSION).encode() or META_KEY not in metadata:
        raise RecordingError(f"{path}: is not a trial recording of version {RECORDING_VERSION} written by TrialRecorder")
    batches, torn = [], False
    while True:
        try:
            batches.append(reader.read_next_batch())
        except StopIteration:
            break
        except (pa.ArrowInvalid, OSError):  # the write a crash interrupted
            torn = True
            break
    meta = TrialMeta.from_json_dict(json.loads(metadata[META_KEY]))
    table = pa.Table.from_batches(batches, schema=SCHEMA)
    return Recording(path=path, meta=meta, records=table, complete=data.endswith(_EOS) and not torn, torn=torn)


def recording_to_trial(recording: Recording) -> Trial:
    """The trial a recording describes (see the module docstring for what goes where)."""
    frames = recording.of_kind(RecordKind.FRAME)
    if frames.num_rows == 0:
        raise RecordingError(f"{recording.path}: has no complete frame, so there is no trial to write")
    t_s = frames.column("t_s").to_numpy()
    tactile = frames.column("tactile").combine_chunks().flatten().to_numpy().reshape(-1, N_CHANNELS)
    column = {name: frames.column(name).to_numpy() for name in FRAME_FIELDS}
    alpha_cam = column["alpha_cam_deg"] - column["alpha_cam_deg"][0]
    alpha, omega = label_angles(alpha_cam)
    extra = _estimate_columns(recording, t_s)
    events = recording.of_kind(RecordKind.EVENT)
    commands = recording.of_kind(RecordKind.COMMAND)
    meta = recording.meta
    state = {
        "file": recording.path.name, "complete": recording.complete, "torn_record_dropped": recording.torn,
        "frames": int(frames.num_rows),
        "commands": [[t, p, s, f] for t, p, s, f in zip(*(commands.column(c).to_pylist() for c in ("t_s", *COMMAND_FIELDS)), strict=True)],
    }
    meta = dataclasses.replace(
        meta,
        events={**meta.events, **dict(zip(events.column("event").to_pylist(), events.column("t_s").to_pylist(), strict=True))},
        config={**meta.config, "recording": state},
    )
    return Trial(meta=meta, t_s=t_s, tactile=tactile, alpha_deg=alpha, omega_deg_s=omega,
                 gripper_pos=column["gripper_pos"], gripper_cmd=column["gripper_cmd"], width_mm=column["width_mm"],
                 alpha_cam_deg=alpha_cam, extra=extra)


def _estimate_columns(recording: Recording, t_s: np.ndarray) -> dict[str, np.ndarray]:
    """est_* per frame, matched by frame time (the last estimate for a frame wins); 0 with est_valid = 0 elsewhere."""
    estimates = recording.of_kind(RecordKind.ESTIMATE)
    if estimates.num_rows == 0:
        return {}
    row_of = {t: i for i, t in enumerate(t_s.tolist())}
    rows = np.array([row_of.get(t, -1) for t in estimates.column("t_s").to_pylist()])
    matched = rows >= 0
    valid = np.zeros(len(t_s))
    valid[rows[matched]] = 1.0
    extra = {"est_valid": valid}
    for name in ESTIMATE_FIELDS:
        col = np.zeros(len(t_s))
        col[rows[matched]] = estimates.column(name).to_numpy()[matched]
        extra[name] = col
    return extra


def recover(partial_path: Path, *, trial_path: Path | None = None) -> Path:
    """Turn a recording whose writer died into a valid trial file; returns its path.

    Every complete record is kept and a torn last record dropped; the trial's
    ``meta.config["recording"]`` says so (``complete``, ``torn_record_dropped``). The default
    ``trial_path`` is the recording's path with ``.parquet``.
    """
    return _convert(Path(partial_path), trial_path)


def default_trial_path(recording: Path) -> Path:
    """Where a recording's trial file goes unless told: beside it, with ``.parquet``."""
    return Path(recording).with_suffix(".parquet")


def _convert(path: Path, trial_path: Path | None) -> Path:
    out = Path(trial_path) if trial_path is not None else default_trial_path(path)
    write_trial(recording_to_trial(read_recording(path)), out)
    return out

