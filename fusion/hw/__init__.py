"""The real rig's devices, and stand-ins that speak the same protocols.

* :mod:`fusion.hw.ports`: the device roles (gripper, arm, tactile sensors) that the rig and its
  stand-ins both play.
* :mod:`fusion.hw.robotiq`: our Robotiq 2F-85 driver over Modbus RTU (pymodbus);
  :mod:`fusion.hw.robotiq_sim`: a simulated 2F-85 behind a real Modbus server, and a virtual
  serial cable to reach it through serial ports; :mod:`fusion.hw.link_faults`: its answers late,
  lost or garbled, or none at all, on request; :mod:`fusion.hw.robotiq_faults`: the manual's fault codes.
* :mod:`fusion.hw.ur5`: the arm (:class:`Arm`, the arm role's common part), a simulated arm, and the
  UR5 through ur_rtde.
* :mod:`fusion.hw.papillarray`: PapillArray driver messages → the 142-channel frame, pairing of the
  two sensors in time, and ROS bag import into trial files.
* :mod:`fusion.hw.recorder`: the crash-safe trial recorder and recovery of crashed recordings.
* :mod:`fusion.hw.rig_loop`: the real-time loop (control loop at the sensor rate, deadline
  accounting) and its watchdogs, each of which closes the gripper and reads the close back.
* :mod:`fusion.hw.hil`: the rig's trial against simulated devices; :mod:`fusion.hw.faults`: one
  fault of each class struck into such a trial where it would enter on the rig.

ROS and ur_rtde are optional and imported only where they are used.
"""

from fusion.hw.link_faults import LinkFault, LinkFaults
from fusion.hw.papillarray import (
    BagImportError,
    BagTopics,
    SensorPairer,
    TactileFrame,
    frame_values,
    import_bag,
    subscribe_ros1,
)
from fusion.hw.ports import ArmPort, GripperPort, TactilePort
from fusion.hw.recorder import Recording, RecordingError, RecordKind, TrialRecorder, read_recording, recover
from fusion.hw.rig_loop import RigLoop, RigResult, TrialInterrupted, Watchdog, WatchdogConfig
from fusion.hw.robotiq import (
    ActivationState,
    FaultCode,
    FaultSeverity,
    GripperFault,
    GripperStatus,
    ObjectState,
    RobotiqCommError,
    RobotiqConfig,
    RobotiqError,
    RobotiqGripper,
    RobotiqTimeout,
)
from fusion.hw.robotiq_sim import (
    RobotiqSimServer,
    SimRobotiq,
    SimRobotiqConfig,
    VirtualSerialCable,
)
from fusion.hw.ur5 import Arm, ArmConnectError, ArmError, ArmTimeout, SimArm, TcpPose, UrConfig, UrRtdeArm, tilt_rad

__all__ = [
    "ActivationState", "Arm", "ArmConnectError", "ArmPort", "GripperPort", "TactilePort", "ArmError", "ArmTimeout", "BagImportError", "BagTopics", "FaultCode",
    "FaultSeverity", "GripperFault", "LinkFault", "LinkFaults", "RigLoop", "RigResult", "Watchdog", "WatchdogConfig", "GripperStatus", "ObjectState", "RecordKind", "Recording", "RecordingError",
    "RobotiqCommError", "RobotiqConfig", "RobotiqError", "RobotiqGripper", "RobotiqSimServer", "RobotiqTimeout",
    "SensorPairer", "SimArm", "SimRobotiq", "SimRobotiqConfig", "TactileFrame", "TcpPose", "TrialInterrupted", "TrialRecorder", "UrConfig",
    "UrRtdeArm", "VirtualSerialCable", "frame_values", "import_bag", "read_recording", "recover", "subscribe_ros1",
    "tilt_rad",
]
