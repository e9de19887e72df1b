"""The device roles of one pivot trial: what the rig's loop and trial need of a gripper, an arm
and the tactile sensors. The real drivers (``RobotiqGripper``, ``UrRtdeArm``, ``SensorPairer``) and
their stand-ins (the simulated 2F-85 behind a real Modbus server, ``SimArm``, the simulator's
sensors in hardware-in-the-loop) each play one, so the same loop runs on either.
"""

from __future__ import annotations

from typing import Protocol

from fusion.hw.papillarray import TactileFrame
from fusion.hw.robotiq import GripperStatus


class GripperPort(Protocol):
    """Position commands in counts (0 open … 255 closed), a close read back from the gripper
    (retried ``attempts`` times, raising when it cannot be confirmed) and the status registers."""

    def move(self, position_counts: int) -> None: ...

    def secure_close(self, *, attempts: int) -> GripperStatus: ...

    def status(self) -> GripperStatus: ...


class ArmPort(Protocol):
    """Place the grasp before a trial (heights in m, angles in rad) and hold still during it."""

    def lift_to(self, *, height_m: float) -> None: ...

    def set_yaw_perturbation(self, *, yaw_rad: float) -> None: ...

    def hold(self) -> None: ...

    def phi0_rad(self) -> float: ...


class TactilePort(Protocol):
    """The newest paired frame of both sensors, or None before the first."""

    def latest(self, *, now_s: float) -> TactileFrame | None: ...
