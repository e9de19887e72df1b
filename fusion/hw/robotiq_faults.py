"""The Robotiq 2F-85's fault codes (gFLT) as its instruction manual documents them: each code's
severity — a major fault needs a reset, a rising edge on rACT, before the gripper obeys any
motion again — and meaning. The driver raises them (:class:`fusion.hw.robotiq.GripperFault`);
the simulated gripper reports them."""

from __future__ import annotations

import enum


class FaultSeverity(enum.Enum):
    """The manual's fault classes; a major fault needs a reset (a rising edge on rACT)."""

    PRIORITY = "priority"
    MINOR = "minor"
    MAJOR = "major"


class FaultCode(enum.IntEnum):
    """gFLT values documented for the 2F-85."""

    NONE = 0x00
    ACTION_DELAYED = 0x05
    NOT_ACTIVATED = 0x07
    OVER_TEMPERATURE = 0x08
    NO_COMMUNICATION = 0x09
    UNDER_VOLTAGE = 0x0A
    AUTO_RELEASE_IN_PROGRESS = 0x0B
    INTERNAL = 0x0C
    ACTIVATION_FAULT = 0x0D
    OVERCURRENT = 0x0E
    AUTO_RELEASE_COMPLETED = 0x0F


_FAULTS: dict[int, tuple[FaultSeverity, str]] = {
    FaultCode.ACTION_DELAYED: (FaultSeverity.PRIORITY, "action delayed: the (re)activation must complete before the action"),
    FaultCode.NOT_ACTIVATED: (FaultSeverity.PRIORITY, "the activation bit must be set before an action"),
    FaultCode.OVER_TEMPERATURE: (FaultSeverity.MINOR, "maximum operating temperature exceeded; wait for the gripper to cool down"),
    FaultCode.NO_COMMUNICATION: (FaultSeverity.MINOR, "no communication for at least 1 second"),
    FaultCode.UNDER_VOLTAGE: (FaultSeverity.MAJOR, "under the minimum operating voltage"),
    FaultCode.AUTO_RELEASE_IN_PROGRESS: (FaultSeverity.MAJOR, "automatic release in progress"),
    FaultCode.INTERNAL: (FaultSeverity.MAJOR, "internal fault; contact Robotiq support"),
    FaultCode.ACTIVATION_FAULT: (FaultSeverity.MAJOR, "activation fault: check that nothing obstructs the fingers"),
    FaultCode.OVERCURRENT: (FaultSeverity.MAJOR, "overcurrent triggered"),
    FaultCode.AUTO_RELEASE_COMPLETED: (FaultSeverity.MAJOR, "automatic release completed"),
}


def describe_fault(code: int) -> tuple[FaultSeverity, str]:
    """(severity, the manual's meaning) of a gFLT value; undocumented codes count as major."""
    return _FAULTS.get(code, (FaultSeverity.MAJOR, f"undocumented fault code 0x{code:02X}"))
