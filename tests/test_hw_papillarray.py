"""PapillArray messages → the 142-channel frame, sensor pairing, and bag import into trial files.

The message definitions are transcribed here from the driver (papillarray_ros_v2/msg), apart from
the library's copy, and bags are written with rosbags from them. Values are planted so that every
field says where it must land: a channel's value encodes the channel's own name.
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="bag import needs rosbags")

from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # noqa: E402

from fusion.data import channels  # noqa: E402
from fusion.data.dataset import ManifestEntry, read_manifest, write_manifest  # noqa: E402
from fusion.data.trialfile import read_trial  # noqa: E402
from fusion.hw.papillarray import (  # noqa: E402
    BagImportError,
    BagTopics,
    SensorPairer,
    TactileMessageError,
    frame_values,
    import_bag,
    subscribe_ros1,
)

PILLAR_MSG = """Header header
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
SENSOR_MSG = """Header header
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
GRIPPER_MSG = "uint8 gACT\nuint8 gGTO\nuint8 gSTA\nuint8 gOBJ\nuint8 gFLT\nuint8 gPR\nuint8 gPO\nuint8 gCU\n"
SENSOR_T, PILLAR_T = "papillarray_ros_v2/msg/SensorState", "papillarray_ros_v2/msg/PillarState"
GRIPPER_T, FLOAT_T = "robotiq_2f_gripper_control/msg/Robotiq2FGripper_robot_input", "std_msgs/msg/Float64"
TOPICS = BagTopics()


def _planted(sensor: int, field: str, pillar: int | None = None) -> float:
    """A value that names its channel: sensor·1000 + pillar·10 + field number (in_contact: pillar parity)."""
    if field == "in_contact":
        return float(pillar % 2)
    fields = channels.GLOBAL_FIELDS if pillar is None else channels.PILLAR_FIELDS
    return sensor * 1000.0 + (0 if pillar is None else (pillar + 1) * 10.0) + fields.index(field) + 1.0


def _expected_from_name(name: str) -> float:
    """The planted value read back from a channel's name alone (``s1_p4_dX``, ``s0_gfZ``)."""
    parts = name.split("_", 2)
    sensor = int(parts[0][1:])
    if parts[1].startswith("p") and parts[1][1:].isdigit():
        return _planted(sensor, parts[2], int(parts[1][1:]))
    return _planted(sensor, name.split("_", 1)[1])


def _message(sensor: int, *, pillar_order: list[int]) -> SimpleNamespace:
    pillars = [SimpleNamespace(id=p, slip_state=3, **{f: _planted(sensor, f, p) for f in channels.PILLAR_FIELDS})
               for p in pillar_order]
    for p in pillars:
        p.in_contact = bool(p.in_contact)
    return SimpleNamespace(pillars=pillars, is_sd_active=True, is_ref_loaded=False, is_contact=True,
                           **{f: _planted(sensor, f) for f in channels.GLOBAL_FIELDS})


def test_every_field_lands_at_the_index_of_its_channel_name():
    rng = np.random.default_rng(3)
    msgs = [_message(s, pillar_order=list(rng.permutation(channels.N_PILLARS))) for s in range(channels.N_SENSORS)]
    frame = frame_values(*msgs)
    assert frame.shape == (channels.N_CHANNELS,)
    for name in channels.CHANNELS:
        assert frame[channels.index(name)] == _expected_from_name(name), name


@pytest.mark.parametrize("ids", [list(range(8)), [0, 1, 2, 3, 4, 5, 6, 7, 7], list(range(1, 10))])
def test_a_message_without_pillars_0_to_8_once_each_is_refused(ids):
    msg = _message(0, pillar_order=list(range(9)))
    msg.pillars = msg.pillars[: len(ids)]
    for p, i in zip(msg.pillars, ids, strict=True):
        p.id = i
    with pytest.raises(TactileMessageError, match="ids 0..8"):
        frame_values(msg, _message(1, pillar_order=list(range(9))))


def _counted(sensor: int, k: int) -> SimpleNamespace:
    msg = _message(sensor, pillar_order=list(range(9)))
    msg.gfX = float(k)
    return msg


def test_pairer_pairs_nearest_within_the_skew_and_reports_age():
    pairer = SensorPairer(max_skew_s=0.002, stale_after_s=0.05)
    assert pairer.latest(now_s=0.0) is None
    for k in range(10):
        pairer.push(0, _counted(0, k), t_s=0.010 * k)
        pairer.push(1, _counted(1, k), t_s=0.010 * k + 0.0015)
    frame = pairer.latest(now_s=0.1)
    assert frame.values[channels.index("s0_gfX")] == 9 and frame.values[channels.index("s1_gfX")] == 9
    assert frame.skew_s == pytest.approx(0.0015) and frame.t_s == pytest.approx(0.09075)
    assert frame.age_s == pytest.approx(0.01) and not frame.stale
    assert pairer.latest(now_s=0.2).stale
    # Sensor 1 falls silent; sensor 0 goes on: the newest pair is still the last complete one.
    for k in range(10, 14):
        pairer.push(0, _counted(0, k), t_s=0.010 * k)
    assert pairer.latest(now_s=0.13).values[channels.index("s0_gfX")] == 9
    # Beyond the skew bound, nothing pairs.
    lone = SensorPairer(max_skew_s=0.002)
    lone.push(0, _counted(0, 0), t_s=0.0)
    lone.push(1, _counted(1, 0), t_s=0.005)
    assert lone.latest(now_s=0.01) is None
    with pytest.raises(ValueError):
        lone.push(2, _counted(0, 0), t_s=0.0)


# -- bags -----------------------------------------------------------------------------------------

T0_S, DURATION_S = 100.0, 2.0
S0_HZ, S1_LAG_S, GRIPPER_HZ, CAMERA_HZ = 500.0, 0.0004, 125.0, 60.0
JITTER_S = 5e-5  # per-message stamp jitter, so that no message falls exactly on a 60 Hz sample
BAG_DELAY_NS = 200_000  # the bag records each message 0.2 ms after its stamp
GAP_S = (100.8, 101.1)  # sensor 1 is silent
MAX_SKEW_S, STALE_S = 0.001, 0.02


def _typestore(ros2: bool):
    ts = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg(PILLAR_MSG, PILLAR_T) | get_types_from_msg(SENSOR_MSG, SENSOR_T)
                | get_types_from_msg(GRIPPER_MSG, GRIPPER_T))
    return ts


def _write_bag(path: Path, *, ros2: bool) -> dict[str, np.ndarray]:
    """Write the bag; returns each topic's message times as the importer must see them (s)."""
    rng = np.random.default_rng(11)
    ts = _typestore(ros2)
    Time, Header = ts.types["builtin_interfaces/msg/Time"], ts.types["std_msgs/msg/Header"]
    Pillar, Sensor = ts.types[PILLAR_T], ts.types[SENSOR_T]
    Gripper, Float = ts.types[GRIPPER_T], ts.types[FLOAT_T]
    serialize = ts.serialize_cdr if ros2 else ts.serialize_ros1

    def stamp(t: float):
        sec = int(t)
        return Time(sec=sec, nanosec=round((t - sec) * 1e9))

    def sensor_msg(sensor: int, k: int, t: float):
        head = dict(stamp=stamp(t), frame_id="hub_0") | ({} if ros2 else {"seq": k})
        pillars = [Pillar(header=Header(**head), id=p, slip_state=0, in_contact=bool(p % 2),
                          **{f: _planted(sensor, f, p) for f in channels.PILLAR_FIELDS if f != "in_contact"})
                   for p in range(channels.N_PILLARS)]
        fields = {f: _planted(sensor, f) for f in channels.GLOBAL_FIELDS} | {"gfX": float(k)}
        return Sensor(header=Header(**head), tus=round(t * 1e6), pillars=pillars, is_sd_active=False,
                      is_ref_loaded=False, is_contact=True, **fields)

    def jittered(rate_hz: float) -> np.ndarray:
        n = int(DURATION_S * rate_hz)
        return T0_S + np.arange(n) / rate_hz + rng.uniform(-JITTER_S, JITTER_S, n)

    records = []  # (stamp s, topic, message, type)
    seen = {topic: [] for topic in (*TOPICS.sensors, TOPICS.gripper, TOPICS.camera)}
    for k, t in enumerate(jittered(S0_HZ)):
        records.append((t, TOPICS.sensors[0], sensor_msg(0, k, t), SENSOR_T))
        t1 = t + S1_LAG_S + rng.uniform(-JITTER_S, JITTER_S)
        if not GAP_S[0] <= t1 <= GAP_S[1]:
            records.append((t1, TOPICS.sensors[1], sensor_msg(1, k, t1), SENSOR_T))
    zeros = {f: 0 for f in ("gACT", "gGTO", "gSTA", "gOBJ", "gFLT", "gCU")}
    for k, t in enumerate(jittered(GRIPPER_HZ)):
        records.append((t, TOPICS.gripper, Gripper(gPR=255 - k, gPO=k, **zeros), GRIPPER_T))
    for k, t in enumerate(jittered(CAMERA_HZ)):
        records.append((t, TOPICS.camera, Float(data=10.0 + 0.5 * k), FLOAT_T))
    records.sort(key=lambda r: r[0])
    writer = Writer2(path, version=9) if ros2 else Writer1(path)
    with writer:
        conns = {topic: writer.add_connection(topic, typ, typestore=ts) for topic, typ in {(r[1], r[3]) for r in records}}
        for t, topic, msg, typ in records:
            bag_ns = round(t * 1e9) + BAG_DELAY_NS
            writer.write(conns[topic], bag_ns, serialize(msg, typ))
            header = getattr(msg, "header", None)
            seen[topic].append(header.stamp.sec + 1e-9 * header.stamp.nanosec if header else 1e-9 * bag_ns)
    return {topic: np.array(times) for topic, times in seen.items()}


@pytest.fixture(scope="module", params=["ros1", "ros2"])
def bag(request, tmp_path_factory):
    ros2 = request.param == "ros2"
    path = tmp_path_factory.mktemp(request.param) / ("trial_007" if ros2 else "trial_007.bag")
    return path, _write_bag(path, ros2=ros2)


def _newest(times: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.searchsorted(times, t, side="right") - 1


def test_a_bag_becomes_a_valid_trial_file(bag, tmp_path):
    path, times = bag
    out = import_bag(path, tmp_path, max_skew_s=MAX_SKEW_S, stale_after_s=STALE_S)
    assert out == tmp_path / "trial_007.parquet"
    trial = read_trial(out)
    info = trial.meta.config["bag_import"]
    assert trial.meta.source == f"bag:{path.name}" and info["samples"] == trial.n_samples

    # The 60 Hz grid over the span every topic covers.
    start = max(ts[0] for ts in times.values())
    end = min(ts[-1] for ts in times.values())
    grid = start + np.arange(math.floor((end - start) * 60.0 + 1e-9) + 1) / 60.0
    s0, s1 = times[TOPICS.sensors[0]], times[TOPICS.sensors[1]]
    # A sample's pair is the newest round whose sensor-1 message (always the later one) has arrived;
    # s1 keeps its round number k in gfX, and s1's k-th message is s0's (k + rounds lost in the gap)-th.
    s1_rounds = np.array([k for k, t in enumerate(s0) if not GAP_S[0] <= t + S1_LAG_S <= GAP_S[1]])
    pair_round = s1_rounds[_newest(s1, grid)]
    fresh = grid - s0[pair_round] <= STALE_S
    assert info["dropped_samples"] == (~fresh).sum() > 0
    np.testing.assert_allclose(trial.t_s, grid[fresh] - start, atol=1e-9)
    t_abs = grid[fresh]
    np.testing.assert_array_equal(trial.tactile[:, channels.index("s0_gfX")], pair_round[fresh])
    np.testing.assert_array_equal(trial.tactile[:, channels.index("s1_gfX")], pair_round[fresh])
    for name in channels.CHANNELS:
        if not name.endswith("_gfX"):
            assert (trial.tactile[:, channels.index(name)] == np.float32(_expected_from_name(name))).all(), name
    # The gripper's and the camera's newest messages at or before each sample.
    gpo = _newest(times[TOPICS.gripper], t_abs).astype(float)
    np.testing.assert_array_equal(trial.gripper_pos, gpo)
    np.testing.assert_array_equal(trial.gripper_cmd, 255 - gpo)
    np.testing.assert_allclose(trial.width_mm, 85.0 - 0.33 * gpo)
    cam = 10.0 + 0.5 * _newest(times[TOPICS.camera], t_abs)
    np.testing.assert_allclose(trial.alpha_cam_deg, cam - cam[0])


def test_import_adds_the_trial_to_an_existing_manifest(bag, tmp_path):
    other = ManifestEntry(file="other.parquet", object_name="pill", protocol="imported", n_samples=10, duration_s=1.0)
    write_manifest(tmp_path, [other], config={"note": "kept"}, created_by="test")
    import_bag(bag[0], tmp_path, max_skew_s=MAX_SKEW_S, stale_after_s=STALE_S)
    config, entries = read_manifest(tmp_path)
    assert config == {"note": "kept"} and [e.file for e in entries] == ["other.parquet", "trial_007.parquet"]


def test_a_missing_topic_or_bag_is_named(bag, tmp_path):
    with pytest.raises(BagImportError, match="/no/such/topic"):
        import_bag(bag[0], tmp_path, topics=BagTopics(camera="/no/such/topic"))
    with pytest.raises(BagImportError, match="no such bag"):
        import_bag(tmp_path / "absent.bag", tmp_path)


def test_live_subscription_explains_that_it_needs_ros():
    try:
        import rospy  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="import_bag"):
            subscribe_ros1(SensorPairer())
    else:
        pytest.skip("ROS is installed here")


def test_pivot_dataset_import_bag_cli(bag, tmp_path, capsys):
    from fusion.cli.main import main

    assert main(["dataset", "import-bag", str(bag[0]), "--out", str(tmp_path)]) == 0
    assert read_trial(tmp_path / "trial_007.parquet").n_samples > 0
    assert main(["dataset", "import-bag", str(tmp_path / "absent.bag"), "--out", str(tmp_path)]) == 2
    assert "no such bag" in capsys.readouterr().err
