"""Robotiq 2F-85 driver over Modbus RTU: activation, position commands, typed status and faults.

Register map (the gripper's instruction manual, section 4): the robot writes three *output*
registers from 0x03E8 and reads three *input* registers from 0x07D0, two bytes each, high byte
first::

    0x03E8  action request (rACT bit 0, rGTO bit 3, rATR bit 4) | reserved
    0x03E9  reserved | position request rPR (0 open … 255 closed)
    0x03EA  speed rSP | force rFR (0 … 255 each)

    0x07D0  gripper status (gACT bit 0, gGTO bit 3, gSTA bits 4–5, gOBJ bits 6–7) | reserved
    0x07D1  fault status (gFLT bits 0–3, controller kFLT bits 4–7) | position request echo gPR
    0x07D2  position gPO | motor current gCU (× 10 mA)

Why our own driver and not pyrobotiqgripper (which works, ECOSYSTEM.md): the pivoting loop runs at
60 Hz and needs, per tick, one non-blocking position command and one status read, both in counts
(the paper's controller opens "by one count"), with every wait bounded and a lost reply turned into
an exception instead of a stalled loop. pyrobotiqgripper's API is built around whole moves,
millimetre calibration and joystick-style real-time helpers; ours is the handful of register
operations the loop needs, with the status decoded into a frozen dataclass and each fault code
raised with the manual's meaning. One :meth:`RobotiqGripper.move` is one Modbus write
(≈ 2–3 ms at 115200 baud), one :meth:`RobotiqGripper.status` one read.

RTU frames carry no transaction id, so an answer that comes after the driver gave up on it would be
taken for the answer to the next request (and on a half-duplex bus that request may never have
been heard). After any transaction that did not complete, the driver resynchronises the link
before the next one (a new TCP connection; an emptied serial input buffer), and it refuses an
answer whose function or registers are not its request's. :meth:`RobotiqGripper.secure_close`
reads back what the gripper took, because an acknowledgement alone cannot prove it.

pymodbus client calls take ``device_id=`` (not ``slave=``); the 2F-85's factory device id is 9.
"""

from __future__ import annotations

import dataclasses
import enum
import time
from collections.abc import Callable
from typing import Any

from pymodbus import FramerType, ModbusException
from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusIOException
from pymodbus.pdu import ModbusPDU
from pymodbus.pdu.register_message import ReadInputRegistersResponse, WriteMultipleRegistersResponse

from fusion.data.gripper_counts import MAX_COUNT, width_of
from fusion.hw.robotiq_faults import FaultCode, FaultSeverity, describe_fault

OUTPUT_REGISTER = 0x03E8
INPUT_REGISTER = 0x07D0
N_REGISTERS = 3
DEFAULT_DEVICE_ID = 9
DEFAULT_BAUDRATE = 115200
CURRENT_MA_PER_COUNT = 10.0
BYTE_MAX = 0xFF

# Action request bits (byte 0 of the output registers).
R_ACT = 0x01
R_GTO = 0x08


class ActivationState(enum.IntEnum):
    """gSTA: where the activation sequence stands."""

    RESET = 0  # in reset (or automatic release); see the fault status if activated
    ACTIVATING = 1
    UNUSED = 2  # not used by the firmware
    COMPLETE = 3


class ObjectState(enum.IntEnum):
    """gOBJ: object detection, valid while gGTO = 1."""

    MOVING = 0  # fingers moving towards the requested position, no object detected
    CONTACT_OPENING = 1  # stopped by a contact while opening
    CONTACT_CLOSING = 2  # stopped by a contact while closing: an object is held
    AT_POSITION = 3  # at the requested position; no object, or the object was lost


class RobotiqError(RuntimeError):
    """Anything that stops the driver from doing what it was asked."""


class RobotiqCommError(RobotiqError):
    """The link failed or the gripper answered with a Modbus exception."""


class RobotiqTimeout(RobotiqError, TimeoutError):
    """No answer in time, or a wait (activation, motion) that did not finish in time."""


class GripperFault(RobotiqError):
    """The gripper reports a fault (gFLT ≠ 0); ``status`` is the status that carried it."""

    def __init__(self, status: GripperStatus) -> None:
        self.status = status
        self.code = status.fault_code
        self.severity, self.meaning = describe_fault(self.code)
        fix = "; reactivate the gripper (activate()) to clear it" if self.severity is FaultSeverity.MAJOR else ""
        super().__init__(f"gripper fault 0x{self.code:02X} ({self.severity.value}): {self.meaning}{fix}")


@dataclasses.dataclass(frozen=True)
class GripperStatus:
    """The decoded input registers. Positions in counts (0 open 85 mm … 255 closed), current in mA."""

    activated: bool  # gACT, the echo of rACT
    go_to: bool  # gGTO, the echo of rGTO
    activation: ActivationState
    object: ObjectState
    fault_code: int  # gFLT; 0 = no fault, see describe_fault
    controller_fault: int  # kFLT, the optional controller's fault nibble
    position_request: int  # gPR, the echo of the last position request received
    position: int  # gPO
    current_ma: float

    @classmethod
    def from_registers(cls, registers: list[int]) -> GripperStatus:
        """Decode the three input registers read from 0x07D0."""
        if len(registers) != N_REGISTERS:
            raise RobotiqCommError(f"expected {N_REGISTERS} input registers, got {len(registers)}")
        status_byte, fault_byte = registers[0] >> 8, registers[1] >> 8
        return cls(
            activated=bool(status_byte & 0x01),
            go_to=bool(status_byte & 0x08),
            activation=ActivationState((status_byte >> 4) & 0x03),
            object=ObjectState((status_byte >> 6) & 0x03),
            fault_code=fault_byte & 0x0F,
            controller_fault=fault_byte >> 4,
            position_request=registers[1] & 0xFF,
            position=registers[2] >> 8,
            current_ma=CURRENT_MA_PER_COUNT * (registers[2] & 0xFF),
        )

    @property
    def width_mm(self) -> float:
        """Jaw opening from the encoder position, mm."""
        return width_of(self.position)

    @property
    def ready(self) -> bool:
        """Activated and accepting position requests."""
        return self.activated and self.activation is ActivationState.COMPLETE


@dataclasses.dataclass(frozen=True)
class RobotiqConfig:
    """Link and motion settings. Times in seconds; speed and force in the gripper's 0–255 units.

    ``request_timeout_s`` bounds one Modbus transaction (``retries`` more are tried on no answer);
    the wait timeouts bound :meth:`RobotiqGripper.activate` and :meth:`RobotiqGripper.wait_until_stopped`.
    Speed 0 … 255 spans 20 … 150 mm/s and force 0 … 255 about 20 … 235 N on a 2F-85.
    """

    device_id: int = DEFAULT_DEVICE_ID
    request_timeout_s: float = 0.1
    retries: int = 1
    activation_timeout_s: float = 10.0
    motion_timeout_s: float = 5.0
    poll_s: float = 0.01
    speed: int = 255
    force: int = 0


class RobotiqGripper:
    """A 2F-85 on a Modbus RTU link, through a pymodbus synchronous client.

    Commands (:meth:`move`, :meth:`open_by`, :meth:`close`) return once the gripper has acknowledged
    the write; they do not wait for the jaws. :meth:`status` raises :class:`GripperFault` when the
    gripper reports a fault, so a loop that reads the status every tick cannot miss one.
    """

    def __init__(self, client: ModbusSerialClient | ModbusTcpClient, *, config: RobotiqConfig = RobotiqConfig(),
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self._client = client
        self._clock = clock
        self._requested: int | None = None
        self._in_sync = True  # False after a transaction that did not complete: its answer may still come
        if not client.connect():
            raise RobotiqCommError(f"cannot open the Modbus link {client}; check the port or address and that nothing else holds it")

    @classmethod
    def over_serial(cls, port: str, *, baudrate: int = DEFAULT_BAUDRATE, config: RobotiqConfig = RobotiqConfig()) -> RobotiqGripper:
        """Connect through a serial port (``/dev/ttyUSB0``, or one end of a virtual cable)."""
        client = ModbusSerialClient(port, framer=FramerType.RTU, baudrate=baudrate, bytesize=8, parity="N", stopbits=1,
                                    timeout=config.request_timeout_s, retries=config.retries)
        return cls(client, config=config)

    @classmethod
    def over_tcp(cls, host: str, port: int, *, config: RobotiqConfig = RobotiqConfig()) -> RobotiqGripper:
        """Connect through a TCP bridge that carries RTU frames (a serial-to-Ethernet adapter)."""
        client = ModbusTcpClient(host, port=port, framer=FramerType.RTU, timeout=config.request_timeout_s,
                                 retries=config.retries)
        return cls(client, config=config)

    def __enter__(self) -> RobotiqGripper:
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    def disconnect(self) -> None:
        """Close the link; the gripper keeps its last command."""
        self._client.close()

    @property
    def requested_counts(self) -> int | None:
        """The last position this driver requested (counts), None before activation."""
        return self._requested

    # -- commands ---------------------------------------------------------------------------

    def activate(self, *, timeout_s: float | None = None) -> GripperStatus:
        """Reset, then activate, and wait until the gripper reports activation complete.

        The reset clears any fault (a major fault needs exactly this rising edge on rACT). The jaws
        make their calibration stroke during activation: do not activate while holding an object.
        """
        timeout_s = self.config.activation_timeout_s if timeout_s is None else timeout_s
        deadline = self._clock() + timeout_s
        self._reset(deadline=deadline, timeout_s=timeout_s)
        self._write(action=R_ACT, position=0, speed=0, force=0)
        status = self._wait(lambda s: s.ready, deadline=deadline, what="activation to complete", timeout_s=timeout_s)
        self._requested = status.position_request
        return status

    def move(self, position_counts: int, *, speed: int | None = None, force: int | None = None) -> None:
        """Request a jaw position (counts, 0 open … 255 closed); returns without waiting for the jaws.

        ``speed``/``force`` default to the config's (0–255 each).
        """
        position = _byte("position_counts", position_counts)
        speed = _byte("speed", self.config.speed if speed is None else speed)
        force = _byte("force", self.config.force if force is None else force)
        if self._requested is None:
            raise RobotiqError("the gripper is not activated by this driver; call activate() first")
        self._write(action=R_ACT | R_GTO, position=position, speed=speed, force=force)
        self._requested = position

    def open_by(self, counts: int) -> int:
        """Open ``counts`` counts from where the jaws are meant to be; returns the new request (counts).

        "Where they are meant to be" is the position request echo, or, when the jaws stopped on an
        object short of it (gOBJ = contact while closing), the actual position: opening from an
        unreachable request would not loosen the grip at all. Costs one status read and one write.
        """
        if counts < 0:
            raise ValueError(f"counts must be ≥ 0 (open_by opens), got {counts}")
        status = self.status()
        base = status.position if status.object is ObjectState.CONTACT_CLOSING else status.position_request
        target = max(0, base - counts)
        self.move(target)
        return target

    def close(self, *, speed: int | None = None, force: int | None = None) -> None:
        """Request the fully closed position; the jaws stop on the object at the force limit."""
        self.move(MAX_COUNT, speed=speed, force=force)

    def secure_close(self, *, attempts: int = 3) -> GripperStatus:
        """Close, and read back that the gripper took it (echo 255, rGTO, no fault but an action
        delayed by its activation); returns that status. A gripper that reports a fault or is not
        activated is reset and activated first: the manual's rising edge on rACT, without which a
        faulted 2F-85 obeys no motion; the close goes with the activation request and runs once
        the activation (on a real 2F-85, its calibration stroke) completes. Tries ``attempts``
        times; raises :class:`RobotiqError` with what each try met when none was confirmed."""
        failures = []
        for attempt in range(1, attempts + 1):
            try:
                status = self.read_status()
                if status.fault_code not in (FaultCode.NONE, FaultCode.ACTION_DELAYED) or not status.activated:
                    self._reset()  # the close below is then the rising edge on rACT
                self._write(action=R_ACT | R_GTO, position=MAX_COUNT, speed=self.config.speed, force=self.config.force)
                self._requested = MAX_COUNT
                status = self.read_status()
                if _takes_close(status):
                    return status
                failures.append(f"try {attempt}: the gripper reports {status}")
            except RobotiqError as err:
                failures.append(f"try {attempt}: {type(err).__name__}: {err}")
        raise RobotiqError(f"the close was not confirmed by the gripper after {attempts} tries ({'; '.join(failures)}); "
                           "close it by hand (or power it off) before touching the object")

    # -- status -----------------------------------------------------------------------------

    def status(self) -> GripperStatus:
        """Read and decode the input registers; raises :class:`GripperFault` if a fault is reported."""
        status = self.read_status()
        if status.fault_code:
            raise GripperFault(status)
        return status

    def read_status(self) -> GripperStatus:
        """Read and decode the input registers without judging them (faults included)."""
        response = self._call(self._client.read_input_registers, INPUT_REGISTER, count=N_REGISTERS,
                              what="read the status registers", answer=ReadInputRegistersResponse)
        return GripperStatus.from_registers(list(response.registers))

    def wait_until_stopped(self, *, timeout_s: float | None = None) -> GripperStatus:
        """Wait until the gripper has taken the last request (echo = request) and the jaws stopped.

        Returns that status: ``object`` says whether they reached the position or stopped on an
        object. Raises :class:`RobotiqTimeout` after ``timeout_s`` (default: the config's).
        """
        if self._requested is None:
            raise RobotiqError("nothing was requested yet; call activate() and move() first")
        timeout_s = self.config.motion_timeout_s if timeout_s is None else timeout_s
        requested = self._requested
        return self._wait(lambda s: s.position_request == requested and s.object is not ObjectState.MOVING,
                          deadline=self._clock() + timeout_s, what=f"the jaws to stop at request {requested}",
                          timeout_s=timeout_s)

    def _reset(self, *, deadline: float | None = None, timeout_s: float | None = None) -> None:
        """Clear rACT and wait until the gripper reports the reset (which clears any fault)."""
        timeout_s = self.config.activation_timeout_s if timeout_s is None else timeout_s
        deadline = self._clock() + timeout_s if deadline is None else deadline
        self._write(action=0, position=0, speed=0, force=0)
        self._wait(lambda s: not s.activated and s.activation is ActivationState.RESET, deadline=deadline,
                   what="the reset to be acknowledged", timeout_s=timeout_s, faults_allowed=True)

    # -- Modbus -----------------------------------------------------------------------------

    def _write(self, *, action: int, position: int, speed: int, force: int) -> None:
        registers = [action << 8, position, (speed << 8) | force]
        self._call(self._client.write_registers, OUTPUT_REGISTER, registers, what="write the command registers",
                   answer=WriteMultipleRegistersResponse)

    def _resync(self) -> None:
        """Drop what a late answer may have left on the link: TCP reconnects (the old connection and
        anything still coming on it are gone); a serial port empties its input buffer."""
        if isinstance(self._client, ModbusTcpClient):
            self._client.close()
        else:
            self._client.socket.reset_input_buffer()
        self._client.connect()  # a failure shows in the next transaction's error

    def _call(self, method: Callable[..., Any], *args: Any, what: str, answer: type[ModbusPDU], **kwargs: Any) -> Any:
        """One Modbus transaction; every failure becomes a RobotiqError that says what was tried.
        ``answer``: the response type this request's answer has (or its exception response)."""
        where = f"device {self.config.device_id} on {self._client}"
        if not self._in_sync and self._client.connected:
            self._resync()
        self._in_sync = False  # until the answer is in (an interruption leaves it False too)
        try:
            response = method(*args, device_id=self.config.device_id, **kwargs)
        except ModbusIOException as err:  # no (complete) answer within timeout × (1 + retries)
            raise RobotiqTimeout(
                f"no answer from {where} to {what} within {self.config.request_timeout_s} s × {1 + self.config.retries} tries "
                f"({err}); check power, wiring, baud rate and device id"
            ) from None
        except ConnectionException as err:
            raise RobotiqCommError(f"the link to {where} failed while trying to {what} ({err})") from None
        except ModbusException as err:
            raise RobotiqCommError(f"Modbus error from {where} while trying to {what} ({err})") from None
        if response.isError() and response.function_code & 0x7F == answer.function_code:
            self._in_sync = True
            raise RobotiqCommError(f"{where} refused to {what}: Modbus exception response {response}")
        if not isinstance(response, answer):
            raise RobotiqCommError(f"{where} answered the request to {what} with {response}, the answer to another "
                                   "request (a late answer to an earlier one?); the link is resynchronised before "
                                   "the next request")
        self._in_sync = True
        return response

    def _wait(self, done: Callable[[GripperStatus], bool], *, deadline: float, what: str, timeout_s: float,
              faults_allowed: bool = False) -> GripperStatus:
        """Poll the status until ``done``; faults raise unless ``faults_allowed`` (the reset clears them)."""
        while True:
            status = self.read_status()
            if status.fault_code and not faults_allowed:
                raise GripperFault(status)
            if done(status):
                return status
            if self._clock() >= deadline:
                raise RobotiqTimeout(f"timed out after {timeout_s} s waiting for {what}; last status {status}")
            time.sleep(self.config.poll_s)


def _takes_close(status: GripperStatus) -> bool:
    """The gripper has the close request and will act on it (now, or once its activation completes)."""
    return (status.position_request == MAX_COUNT and status.activated and status.go_to
            and status.fault_code in (FaultCode.NONE, FaultCode.ACTION_DELAYED))


def _byte(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= BYTE_MAX:
        raise ValueError(f"{name} must be an integer in 0..{BYTE_MAX}, got {value!r}")
    return value
