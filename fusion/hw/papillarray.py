"""PapillArray sensors: driver messages → our 142-channel frame, sensor pairing, and ROS bag import.

The sensor driver (Contactile's ``papillarray_ros_v2``) publishes one ``SensorState`` per sensor
and sample on ``/hub_0/sensor_0`` and ``/hub_0/sensor_1``: global forces and torques, the friction
estimate, the target grip force, flags, and nine ``PillarState`` (displacements, forces,
``in_contact``, slip state). :func:`frame_values` puts the fields the paper's model uses into
:mod:`fusion.data.channels` order, by name; the flags and slip states are not channels.

The two sensors publish separately, so a frame is a *pair* of messages: :class:`SensorPairer`
keeps a short history per sensor and pairs the newest messages that lie within ``max_skew_s`` of
each other, reporting how old the pair is. :func:`import_bag` replays a ROS1 or ROS2 bag of those
topics, a gripper-state topic and a camera-angle topic through the same pairer on a 60 Hz grid and
writes a trial file. ROS itself is never needed: bags are read with ``rosbags``, and only
:func:`subscribe_ros1` (the live rig) imports ``rospy``, lazily.
"""

from __future__ import annotations

import bisect
import collections
import dataclasses
import math
import threading
from collections.abc import Iterable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from fusion.data.channels import (
    GLOBAL_FIELDS,
    N_CHANNELS,
    N_PILLARS,
    N_SENSORS,
    PILLAR_FIELDS,
    global_index,
    pillar_index,
)
from fusion.data.dataset import MANIFEST_NAME, TRIAL_SUFFIX, ManifestEntry, read_manifest, write_manifest
from fusion.data.gripper_counts import width_of
from fusion.data.labels import label_angles
from fusion.data.timing import SAMPLE_RATE_HZ
from fusion.data.trial import Protocol, Trial, TrialMeta
from fusion.data.trialfile import write_trial

SENSOR_TOPICS = ("/hub_0/sensor_0", "/hub_0/sensor_1")
SENSOR_STATE_TYPE = "papillarray_ros_v2/msg/SensorState"
PILLAR_STATE_TYPE = "papillarray_ros_v2/msg/PillarState"

# The driver's message definitions (papillarray_ros_v2/msg), for bags that do not store their own.
PILLAR_STATE_MSG = """\
Header header
int32 id
float32 dX
float32 dY
float32 dZ
float32 fX
float32 fY
float32 fZ
bool in_contact
int32 slip_state
"""
SENSOR_STATE_MSG = """\
Header header
int64 tus
PillarState[] pillars
float32 gfX
float32 gfY
float32 gfZ
float32 gtX
float32 gtY
float32 gtZ
float32 friction_est
float32 target_grip_force
bool is_sd_active
bool is_ref_loaded
bool is_contact
"""


class TactileMessageError(ValueError):
    """A SensorState that does not carry the 9 pillars the channel contract needs."""


class BagImportError(ValueError):
    """A bag that cannot become a trial file; the message names the bag and the problem."""


def sensor_values(msg: Any) -> np.ndarray:
    """One sensor's channels, shape (71,), in :mod:`fusion.data.channels` order (sensor 0's slots).

    ``msg`` is any object with the SensorState fields: a rospy message, a message deserialized by
    rosbags, or a stand-in. Pillars are placed by their ``id`` (0..8), each exactly once.
    """
    frame = np.empty(N_CHANNELS // N_SENSORS)
    for field in GLOBAL_FIELDS:
        frame[global_index(0, field)] = getattr(msg, field)
    pillars = list(msg.pillars)
    ids = sorted(int(p.id) for p in pillars)
    if ids != list(range(N_PILLARS)):
        raise TactileMessageError(f"a SensorState needs pillars with ids 0..{N_PILLARS - 1} once each, got ids {ids}")
    for p in pillars:
        for field in PILLAR_FIELDS:
            frame[pillar_index(0, int(p.id), field)] = float(getattr(p, field))  # in_contact: bool → 0/1
    return frame


def frame_values(msg0: Any, msg1: Any) -> np.ndarray:
    """The 142-channel frame of sensor 0's and sensor 1's messages, shape (142,)."""
    return np.concatenate([sensor_values(msg0), sensor_values(msg1)])


def sensor_states(frame: np.ndarray, *, t_us: int = 0) -> tuple[SimpleNamespace, SimpleNamespace]:
    """The two SensorState messages that :func:`frame_values` turns into ``frame`` (142,): what the
    driver would publish for it (flags set as in contact; slip states 0), for the simulated sensors."""
    frame = np.asarray(frame, dtype=float)
    if frame.shape != (N_CHANNELS,):
        raise TactileMessageError(f"a frame has {N_CHANNELS} channels, got shape {frame.shape}")
    messages = []
    for s in range(N_SENSORS):
        pillars = [SimpleNamespace(id=p, slip_state=0, **{
            f: bool(frame[pillar_index(s, p, f)] > 0.5) if f == "in_contact" else float(frame[pillar_index(s, p, f)])
            for f in PILLAR_FIELDS}) for p in range(N_PILLARS)]
        messages.append(SimpleNamespace(tus=t_us, pillars=pillars, is_sd_active=True, is_ref_loaded=True,
                                        is_contact=any(p.in_contact for p in pillars),
                                        **{f: float(frame[global_index(s, f)]) for f in GLOBAL_FIELDS}))
    return messages[0], messages[1]


@dataclasses.dataclass(frozen=True)
class TactileFrame:
    """A paired frame. ``t_s``: mean of the two messages' times; ``skew_s``: their difference;
    ``age_s``: how old the older message was when the frame was asked for; ``stale``: older than
    the pairer's bound. ``values``: (142,) in channel order."""

    t_s: float
    values: np.ndarray
    skew_s: float
    age_s: float
    stale: bool


class SensorPairer:
    """Pairs the two sensors' messages nearest in time; thread-safe (driver callbacks push).

    ``max_skew_s``: the largest time difference of a pair; ``stale_after_s``: a frame older than
    this is marked stale; ``history``: messages kept per sensor (at the sensors' 1 kHz, 64 is 64 ms).
    """

    def __init__(self, *, max_skew_s: float = 0.005, stale_after_s: float = 0.05, history: int = 64) -> None:
        self.max_skew_s, self.stale_after_s = max_skew_s, stale_after_s
        self._buffers: list[collections.deque[tuple[float, Any]]] = [collections.deque(maxlen=history) for _ in range(N_SENSORS)]
        self._lock = threading.Lock()

    def push(self, sensor: int, msg: Any, *, t_s: float) -> None:
        """Add sensor ``sensor``'s (0 or 1) message stamped ``t_s`` (s); messages arrive in time order."""
        if sensor not in range(N_SENSORS):
            raise ValueError(f"sensor must be 0 or 1, got {sensor}")
        with self._lock:
            self._buffers[sensor].append((float(t_s), msg))

    def latest(self, *, now_s: float) -> TactileFrame | None:
        """The newest pair within ``max_skew_s``, or None if there is none (a sensor is silent)."""
        with self._lock:
            first, second = (list(b) for b in self._buffers)
        if not first or not second:
            return None
        times = [t for t, _ in second]
        for t0, msg0 in reversed(first):
            i = bisect.bisect_left(times, t0)
            j = min((k for k in (i - 1, i) if 0 <= k < len(times)), key=lambda k: abs(times[k] - t0))
            t1, msg1 = second[j]
            if abs(t1 - t0) <= self.max_skew_s:
                age = now_s - min(t0, t1)
                return TactileFrame(t_s=(t0 + t1) / 2, values=frame_values(msg0, msg1), skew_s=abs(t1 - t0),
                                    age_s=age, stale=age > self.stale_after_s)
        return None


def subscribe_ros1(pairer: SensorPairer, *, topics: tuple[str, str] = SENSOR_TOPICS) -> list[Any]:
    """Feed ``pairer`` from the live driver topics (ROS1, inside a node); returns the subscribers."""
    try:
        import rospy  # noqa: PLC0415 - ROS is optional, needed only on the live rig
        from papillarray_ros_v2.msg import SensorState  # noqa: PLC0415
    except ImportError as err:
        raise ImportError(
            f"subscribing to the PapillArray topics needs ROS1 (rospy) and the papillarray_ros_v2 messages ({err}); "
            "source the ROS workspace, or record a bag and use import_bag"
        ) from None
    return [
        rospy.Subscriber(topic, SensorState, lambda msg, s=s: pairer.push(s, msg, t_s=msg.header.stamp.to_sec()),
                         queue_size=100)
        for s, topic in enumerate(topics)
    ]


@dataclasses.dataclass(frozen=True)
class BagTopics:
    """Topics :func:`import_bag` reads. The gripper topic carries the Robotiq driver's input
    registers (``robotiq_2f_gripper_control/Robotiq2FGripper_robot_input``: gPO, gPR, …); the camera
    topic a message whose ``data`` is the side camera's raw object angle in degrees."""

    sensors: tuple[str, str] = SENSOR_TOPICS
    gripper: str = "/Robotiq2FGripperRobotInput"
    camera: str = "/pivot/alpha_cam_deg"


def import_bag(
    bag_path: Path,
    out_dir: Path,
    *,
    meta: TrialMeta | None = None,
    topics: BagTopics = BagTopics(),
    rate_hz: float = SAMPLE_RATE_HZ,
    max_skew_s: float = 0.005,
    stale_after_s: float = 0.05,
) -> Path:
    """Turn one ROS1 (``.bag``) or ROS2 (folder) bag into the trial file ``out_dir/<bag name>.parquet``.

    On a ``rate_hz`` grid over the span every topic covers, each sample takes the sensors' newest
    pair (:class:`SensorPairer`, by header stamps), and the gripper's and camera's newest message
    at or before it (by the time the bag recorded them). Samples without a fresh pair are dropped
    and counted. Labels come from the camera angle through the paper's label filter. ``meta``
    describes the trial (object, protocol…; default: object "unknown", protocol "imported"); the
    import settings and counts are added to its ``config["bag_import"]``. If ``out_dir`` has a
    manifest, the trial is added to it. Returns the written path.
    """
    bag_path, out_dir = Path(bag_path), Path(out_dir)
    streams = _read_streams(bag_path, topics)
    trial = _bag_trial(bag_path, streams, meta=meta, topics=topics, rate_hz=rate_hz,
                       max_skew_s=max_skew_s, stale_after_s=stale_after_s)
    out = out_dir / f"{bag_path.stem}{TRIAL_SUFFIX}"
    write_trial(trial, out)
    if (out_dir / MANIFEST_NAME).exists():
        config, entries = read_manifest(out_dir)
        entries = [e for e in entries if e.file != out.name] + [ManifestEntry.from_trial(trial, out.name)]
        write_manifest(out_dir, entries, config=config, created_by="fusion.hw.papillarray.import_bag")
    return out


def _read_streams(bag_path: Path, topics: BagTopics) -> dict[str, list[tuple[float, Any]]]:
    """Each wanted topic's (time s, message), in time order."""
    from rosbags.highlevel import AnyReader, AnyReaderError  # noqa: PLC0415 - only imports need rosbags
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # noqa: PLC0415

    if not bag_path.exists():
        raise BagImportError(f"{bag_path}: no such bag (a ROS1 bag is a .bag file, a ROS2 bag a folder)")
    typestore = get_typestore(Stores.ROS1_NOETIC if bag_path.suffix == ".bag" else Stores.ROS2_HUMBLE)
    typestore.register(get_types_from_msg(PILLAR_STATE_MSG, PILLAR_STATE_TYPE)
                       | get_types_from_msg(SENSOR_STATE_MSG, SENSOR_STATE_TYPE))
    wanted = (*topics.sensors, topics.gripper, topics.camera)
    streams: dict[str, list[tuple[float, Any]]] = {t: [] for t in wanted}
    try:
        with AnyReader([bag_path], default_typestore=typestore) as reader:
            missing = [t for t in wanted if t not in reader.topics]
            if missing:
                raise BagImportError(
                    f"{bag_path}: has no topic {missing[0]!r} (the bag has {sorted(reader.topics)}); "
                    "name the bag's topics with BagTopics(...)"
                )
            connections = [c for c in reader.connections if c.topic in streams]
            for connection, stamp_ns, raw in reader.messages(connections=connections):
                msg = reader.deserialize(raw, connection.msgtype)
                streams[connection.topic].append((_message_time_s(msg, stamp_ns), msg))
    except AnyReaderError as err:
        raise BagImportError(f"{bag_path}: cannot be read as a ROS bag ({err})") from None
    for stream in streams.values():
        stream.sort(key=lambda item: item[0])
    return streams


def _message_time_s(msg: Any, bag_ns: int) -> float:
    """The message's header stamp if it has a set one, else the time the bag recorded it."""
    stamp = getattr(getattr(msg, "header", None), "stamp", None)
    if stamp is not None and (stamp.sec or stamp.nanosec):
        return stamp.sec + 1e-9 * stamp.nanosec
    return 1e-9 * bag_ns


def _bag_trial(bag_path: Path, streams: dict[str, list[tuple[float, Any]]], *, meta: TrialMeta | None,
               topics: BagTopics, rate_hz: float, max_skew_s: float, stale_after_s: float) -> Trial:
    wanted = (*topics.sensors, topics.gripper, topics.camera)
    empty = [t for t in wanted if not streams[t]]
    if empty:
        raise BagImportError(f"{bag_path}: topic {empty[0]!r} has no messages")
    start = max(streams[t][0][0] for t in wanted)
    end = min(streams[t][-1][0] for t in wanted)
    n_ticks = math.floor((end - start) * rate_hz + 1e-9) + 1 if end >= start else 0
    pairer = SensorPairer(max_skew_s=max_skew_s, stale_after_s=stale_after_s)
    sensor_events = _merged(streams[topics.sensors[0]], streams[topics.sensors[1]])
    cursor = {"sensors": 0, "gripper": 0, "camera": 0}
    rows: list[tuple[float, np.ndarray, float, float, float]] = []
    dropped = 0
    for k in range(n_ticks):
        t = start + k / rate_hz
        while cursor["sensors"] < len(sensor_events) and sensor_events[cursor["sensors"]][0] <= t:
            t_msg, sensor, msg = sensor_events[cursor["sensors"]]
            pairer.push(sensor, msg, t_s=t_msg)
            cursor["sensors"] += 1
        frame = pairer.latest(now_s=t)
        if frame is None or frame.stale:
            dropped += 1
            continue
        gripper = _latest_at(streams[topics.gripper], t, cursor, "gripper")
        camera = _latest_at(streams[topics.camera], t, cursor, "camera")
        rows.append((t - start, frame.values, float(gripper.gPO), float(gripper.gPR), float(camera.data)))
    if not rows:
        raise BagImportError(
            f"{bag_path}: no sample has a sensor pair within {max_skew_s} s that is fresher than {stale_after_s} s "
            f"({n_ticks} samples over the common span); check the sensor topics and the bounds"
        )
    t_s = np.array([r[0] for r in rows])
    gripper_pos = np.array([r[2] for r in rows])
    alpha_cam = np.array([r[4] for r in rows])
    alpha_cam = alpha_cam - alpha_cam[0]
    alpha, omega = label_angles(alpha_cam)
    settings = {"bag": bag_path.name, "topics": dataclasses.asdict(topics), "rate_hz": rate_hz,
                "max_skew_s": max_skew_s, "stale_after_s": stale_after_s, "samples": len(rows), "dropped_samples": dropped}
    meta = meta or TrialMeta(object_name="unknown", protocol=Protocol.IMPORTED, source=f"bag:{bag_path.name}")
    meta = dataclasses.replace(meta, config={**meta.config, "bag_import": settings})
    return Trial(meta=meta, t_s=t_s, tactile=np.stack([r[1] for r in rows]), alpha_deg=alpha, omega_deg_s=omega,
                 gripper_pos=gripper_pos, gripper_cmd=np.array([r[3] for r in rows]), width_mm=width_of(gripper_pos),
                 alpha_cam_deg=alpha_cam)


def _merged(first: Iterable[tuple[float, Any]], second: Iterable[tuple[float, Any]]) -> list[tuple[float, int, Any]]:
    events = [(t, 0, m) for t, m in first] + [(t, 1, m) for t, m in second]
    events.sort(key=lambda e: (e[0], e[1]))
    return events


def _latest_at(stream: list[tuple[float, Any]], t: float, cursor: dict[str, int], key: str) -> Any:
    """The stream's newest message at or before ``t``; ``cursor[key]`` moves forward with ``t``."""
    i = cursor[key]
    while i + 1 < len(stream) and stream[i + 1][0] <= t:
        i += 1
    cursor[key] = i
    return stream[i][1]
