"""One pivot on the rig: its configuration (``rig.toml``), its devices, and the trial itself.

:func:`run_pivot` is the whole trial on any set of devices — the rig's (:func:`open_rig`) or the
simulated ones of :mod:`fusion.hw.hil`: the arm to its pose, φ0 read from the pose the arm
reports, the control loop built for it, then :class:`RigLoop` (hold, loosen, control, settle;
every fault closes the gripper). ``examples/rig.toml`` documents every key; paths in it are
relative to the file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from fusion.control.loop import ControlLoop, LoopFactory
from fusion.data.gripper_counts import DATASHEET, CountsScale
from fusion.hw.papillarray import SENSOR_TOPICS, SensorPairer, subscribe_ros1
from fusion.hw.ports import ArmPort, GripperPort, TactilePort
from fusion.hw.recorder import TrialRecorder
from fusion.hw.rig_loop import RigLoop, RigResult, WatchdogConfig
from fusion.hw.robotiq import DEFAULT_BAUDRATE, DEFAULT_DEVICE_ID, RobotiqConfig, RobotiqGripper
from fusion.hw.ur5 import UrConfig, UrRtdeArm

TCP_PREFIX = "tcp://"


class RigConfigError(ValueError):
    """A rig.toml that cannot drive the rig; the message names the file and the key."""


@dataclasses.dataclass(frozen=True)
class GripperLink:
    """``port``: a serial device (USB-RS485), or ``tcp://host:port`` for a serial-to-Ethernet bridge;
    ``speed``/``force``: the 0–255 settings every command uses; ``scale``: the rig's counts ↔ width."""

    port: str
    baudrate: int = DEFAULT_BAUDRATE
    device_id: int = DEFAULT_DEVICE_ID
    speed: int = 255  # full speed (150 mm/s): what the simulator and its bundled close pipeline assume
    force: int = 0
    scale: CountsScale = DATASHEET

    def connect(self) -> RobotiqGripper:
        config = RobotiqConfig(device_id=self.device_id, speed=self.speed, force=self.force)
        if self.port.startswith(TCP_PREFIX):
            host, _, port = self.port[len(TCP_PREFIX):].rpartition(":")
            return RobotiqGripper.over_tcp(host, int(port), config=config)
        return RobotiqGripper.over_serial(self.port, baudrate=self.baudrate, config=config)


@dataclasses.dataclass(frozen=True)
class TrialPlan:
    """One pivot: the object, where the jaws hold it and loosen to (counts), the arm's lift height
    (m, None: stay) and yaw perturbation (deg), and the loop's phases (s)."""

    object_name: str
    hold_counts: int
    loosen_counts: int
    lift_height_m: float | None = None
    yaw_deg: float = 0.0
    hold_s: float = 0.5
    control_timeout_s: float = 8.0
    settle_s: float = 2.0

    @property
    def max_s(self) -> float:
        return self.hold_s + self.control_timeout_s + self.settle_s


@dataclasses.dataclass(frozen=True)
class RigConfig:
    """Everything ``pivot control --rig`` needs, from one rig.toml."""

    gripper: GripperLink
    arm_host: str
    arm: UrConfig
    trial: TrialPlan
    sensor_topics: tuple[str, str] = SENSOR_TOPICS
    max_skew_s: float = 0.005
    close_pipeline: Path | None = None
    record_dir: Path = Path("recordings")
    watchdogs: WatchdogConfig = WatchdogConfig()

    @classmethod
    def load(cls, path: Path) -> RigConfig:
        path = Path(path)
        try:
            doc = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise RigConfigError(f"{path}: no such file; start from examples/rig.toml") from None
        except tomllib.TOMLDecodeError as err:
            raise RigConfigError(f"{path}: not valid TOML: {err}") from None
        return _parse(doc, path)


@dataclasses.dataclass(frozen=True)
class RigPorts:
    """The devices one trial talks to."""

    gripper: GripperPort
    arm: ArmPort
    sensor: TactilePort


def run_pivot(ports: RigPorts, make_loop: LoopFactory, *, goal_deg: float, plan: TrialPlan,
              watchdogs: WatchdogConfig = WatchdogConfig(), recorder: TrialRecorder | None = None,
              scale: CountsScale = DATASHEET, clock: Callable[[], float] = time.monotonic,
              sleep: Callable[[float], None] = time.sleep) -> tuple[ControlLoop, RigResult]:
    """One Angle-Goal pivot to ``goal_deg``; returns the control loop (its ticks) and how it ended."""
    if plan.lift_height_m is not None:
        ports.arm.lift_to(height_m=plan.lift_height_m)
    if plan.yaw_deg:
        ports.arm.set_yaw_perturbation(yaw_rad=math.radians(plan.yaw_deg))
    ports.arm.hold()
    loop = make_loop(ports.arm.phi0_rad(), goal_deg, plan.hold_s)
    rig = RigLoop(loop=loop, gripper=ports.gripper, sensor=ports.sensor, watchdogs=watchdogs, recorder=recorder,
                  clock=clock, sleep=sleep, scale=scale)
    return loop, rig.run(start_counts=plan.hold_counts, loosen_counts=plan.loosen_counts, hold_s=plan.hold_s,
                         settle_s=plan.settle_s, max_s=plan.max_s)


@contextlib.contextmanager
def open_rig(config: RigConfig, *, ready: Callable[[], None] = lambda: None) -> Iterator[RigPorts]:
    """Connect and activate the gripper, connect the arm, subscribe to the sensors (ROS1); call
    ``ready`` (place the object), grip it at the plan's hold position, and yield the devices. On
    leaving — normally or not — the gripper is closed (read back; a close it does not confirm
    raises) and every link released."""
    try:
        import rospy  # noqa: PLC0415 - the live sensors need ROS1; everything else here does not
    except ImportError:
        raise ImportError("the rig's PapillArray topics need ROS1 (rospy): source the ROS workspace with the "
                          "papillarray_ros_v2 driver before `pivot control --rig`") from None
    with contextlib.ExitStack() as stack:
        gripper = stack.enter_context(config.gripper.connect())
        gripper.activate()
        stack.callback(gripper.secure_close)  # raises, naming every try, if the gripper does not confirm it
        arm = stack.enter_context(UrRtdeArm(config.arm_host, config=config.arm))
        rospy.init_node("pivot_fusion", anonymous=True, disable_signals=True)
        pairer = SensorPairer(max_skew_s=config.max_skew_s)
        subscribers = subscribe_ros1(pairer, topics=config.sensor_topics)
        stack.callback(lambda: [s.unregister() for s in subscribers])
        ready()
        gripper.move(config.trial.hold_counts)
        gripper.wait_until_stopped()
        yield RigPorts(gripper=gripper, arm=arm, sensor=pairer)


_SECTIONS = {"gripper", "arm", "sensors", "trial", "calibration", "record", "watchdogs"}


def _parse(doc: dict[str, Any], path: Path) -> RigConfig:
    def table(name: str, known: set[str], required: set[str] = frozenset()) -> dict[str, Any]:
        t = doc.get(name, {})
        if not isinstance(t, dict):
            raise RigConfigError(f"{path}: [{name}] must be a table")
        unknown, missing = set(t) - known, required - set(t)
        if unknown:
            raise RigConfigError(f"{path}: [{name}] has unknown keys {sorted(unknown)}; known: {sorted(known)}")
        if missing:
            raise RigConfigError(f"{path}: [{name}] needs {sorted(missing)}")
        return t

    def relative(value: str) -> Path:
        p = Path(value)
        return p if p.is_absolute() else path.parent / p

    unknown = set(doc) - _SECTIONS
    if unknown:
        raise RigConfigError(f"{path}: unknown sections {sorted(unknown)}; known: {sorted(_SECTIONS)}")
    g = table("gripper", {"port", "baudrate", "device_id", "speed", "force"}, {"port"})
    a = table("arm", {"host", *(f.name for f in dataclasses.fields(UrConfig))}, {"host"})
    s = table("sensors", {"topics", "max_skew_s"})
    t = table("trial", {f.name for f in dataclasses.fields(TrialPlan)}, {"object_name", "hold_counts", "loosen_counts"})
    c = table("calibration", {"close_pipeline", "counts_scale"})
    r = table("record", {"dir"})
    w = table("watchdogs", {f.name for f in dataclasses.fields(WatchdogConfig)})
    try:
        scale = CountsScale.load(relative(c["counts_scale"])) if "counts_scale" in c else DATASHEET
        arm = dataclasses.replace(UrConfig(), **{k: float(v) for k, v in a.items() if k != "host"})
        plan = TrialPlan(**t)
        if not 0 <= plan.hold_counts <= 255 or not 0 <= plan.loosen_counts <= plan.hold_counts:
            raise RigConfigError(f"{path}: [trial] needs 0 ≤ loosen_counts ≤ hold_counts ≤ 255 (counts: 0 open, 255 "
                                 f"closed), got hold {plan.hold_counts}, loosen {plan.loosen_counts}")
        topics = tuple(s.get("topics", SENSOR_TOPICS))
        if len(topics) != 2:
            raise RigConfigError(f"{path}: [sensors] topics needs the two sensors' topics, got {list(topics)}")
        return RigConfig(gripper=GripperLink(scale=scale, **g), arm_host=str(a["host"]), arm=arm, trial=plan,
                         sensor_topics=topics, max_skew_s=float(s.get("max_skew_s", 0.005)),
                         close_pipeline=relative(c["close_pipeline"]) if "close_pipeline" in c else None,
                         record_dir=relative(r.get("dir", "recordings")), watchdogs=_watchdogs(w, path))
    except TypeError as err:
        raise RigConfigError(f"{path}: {err}") from None


def _watchdogs(table: dict[str, Any], path: Path) -> WatchdogConfig:
    try:
        return WatchdogConfig(**table)
    except ValueError as err:
        raise RigConfigError(f"{path}: [watchdogs] {err}") from None
