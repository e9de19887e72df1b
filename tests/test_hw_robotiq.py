"""The Robotiq driver end to end over real Modbus RTU byte streams, against the simulated gripper.

Two links: a pair of pseudo-terminals joined by a relay thread (the serial client and server on
real tty devices) and loopback TCP carrying RTU frames. Independent references: the instruction
manual's worked examples (frames on the wire, decoded status registers).
"""

from __future__ import annotations

import contextlib
import time

import pytest

pytest.importorskip("pymodbus", reason="the Robotiq driver needs pymodbus")
pytest.importorskip("serial", reason="the serial link needs pyserial")

from pymodbus import FramerType  # noqa: E402
from pymodbus.client import ModbusTcpClient  # noqa: E402

from fusion.data.gripper_counts import counts_of  # noqa: E402
from fusion.hw.link_faults import LinkFault, LinkFaults  # noqa: E402
from fusion.hw.robotiq import (  # noqa: E402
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
from fusion.hw.robotiq_sim import (  # noqa: E402
    CURRENT_COUNTS_PER_N,
    RobotiqSimServer,
    SimRobotiq,
    SimRobotiqConfig,
    VirtualSerialCable,
)
from fusion.sim.gripper import GripperConfig  # noqa: E402

# The bare device, as the manual describes it: moves settle in tens of ms.
BARE = GripperConfig().bare_device()
OBJECT_MM = 40.0
CONFIG = RobotiqConfig(request_timeout_s=0.1, retries=1, activation_timeout_s=5.0, motion_timeout_s=5.0, poll_s=0.005)


def _device(**overrides) -> SimRobotiq:
    return SimRobotiq(SimRobotiqConfig(**{"object_mm": OBJECT_MM, "activation_s": 0.02, "servo": BARE, **overrides}))


class Link:
    """A simulated gripper served on one transport, and drivers connected to it; everything closed at exit."""

    def __init__(self, kind: str, device: SimRobotiq, stack: contextlib.ExitStack) -> None:
        self.kind, self.device, self._stack = kind, device, stack
        self.faults = LinkFaults()
        if kind == "serial":
            self.cable = stack.enter_context(VirtualSerialCable())
            self.server = stack.enter_context(RobotiqSimServer.serial(device, self.cable.ends[1], faults=self.faults))
        else:
            self.server = stack.enter_context(RobotiqSimServer.tcp(device, faults=self.faults))

    def gripper(self, config: RobotiqConfig = CONFIG) -> RobotiqGripper:
        if self.kind == "serial":
            gripper = RobotiqGripper.over_serial(self.cable.ends[0], config=config)
        else:
            gripper = RobotiqGripper.over_tcp(*self.server.address, config=config)
        return self._stack.enter_context(gripper)


@pytest.fixture
def make_link():
    with contextlib.ExitStack() as stack:
        yield lambda kind, device=None: Link(kind, device or _device(), stack)


TRANSPORTS = ["serial", "tcp"]


# -- the register map against the manual ----------------------------------------------------


@pytest.mark.parametrize(
    ("registers", "expected"),
    [
        # "opening completed": 0xF9 = gACT, gGTO, gSTA 3, gOBJ 3; position 0x0D
        ([0xF900, 0x0000, 0x0D00], dict(activated=True, go_to=True, activation=ActivationState.COMPLETE,
                                        object=ObjectState.AT_POSITION, fault_code=0, position_request=0x00,
                                        position=0x0D, current_ma=0.0)),
        # "grasp completed": 0xB9 = gOBJ 2, echo 0xFF, position 0xBD
        ([0xB900, 0x00FF, 0xBD00], dict(object=ObjectState.CONTACT_CLOSING, position_request=0xFF, position=0xBD)),
        # "opening not completed": 0x39 = gOBJ 0, position 0xBB, current 0x10 = 160 mA
        ([0x3900, 0x0000, 0xBB10], dict(object=ObjectState.MOVING, position=0xBB, current_ma=160.0)),
        # fault byte: gFLT in the low nibble, kFLT in the high one
        ([0x1100, 0x2E00, 0x0000], dict(activation=ActivationState.ACTIVATING, go_to=False, fault_code=0x0E,
                                        controller_fault=0x2)),
    ],
)
def test_status_decodes_the_manuals_examples(registers, expected):
    status = GripperStatus.from_registers(registers)
    for name, value in expected.items():
        assert getattr(status, name) == value, name


def test_frames_on_the_wire_are_the_manuals(make_link):
    """Reset, activate, status request and a full-speed full-force close, byte for byte as in the manual."""
    link = make_link("tcp")
    sent: list[bytes] = []

    def trace(sending: bool, packet: bytes) -> bytes:
        if sending:
            sent.append(bytes(packet))
        return packet

    host, port = link.server.address
    client = ModbusTcpClient(host, port=port, framer=FramerType.RTU, timeout=0.1, retries=1, trace_packet=trace)
    with RobotiqGripper(client, config=CONFIG) as gripper:
        gripper.activate()
        gripper.close(speed=255, force=255)
    assert sent[0] == bytes.fromhex("09 10 03 E8 00 03 06 00 00 00 00 00 00 73 30")  # clear rACT
    assert bytes.fromhex("09 10 03 E8 00 03 06 01 00 00 00 00 00 72 E1") in sent  # set rACT
    assert bytes.fromhex("09 04 07 D0 00 03 B1 CE") in sent  # read the 3 status registers
    assert sent[-1] == bytes.fromhex("09 10 03 E8 00 03 06 09 00 00 FF FF FF 42 29")  # close, full speed and force


# -- behaviour end to end ---------------------------------------------------------------------


@pytest.mark.parametrize("kind", TRANSPORTS)
def test_activation_completes(make_link, kind):
    gripper = make_link(kind).gripper()
    status = gripper.activate()
    assert status.ready and status.activation is ActivationState.COMPLETE and status.fault_code == 0
    assert gripper.requested_counts == status.position_request


@pytest.mark.parametrize("kind", TRANSPORTS)
def test_open_by_one_count_moves_the_echo_by_one(make_link, kind):
    gripper = make_link(kind).gripper()
    gripper.activate()
    gripper.move(100)
    reached = gripper.wait_until_stopped()
    assert (reached.object, reached.position_request, reached.position) == (ObjectState.AT_POSITION, 100, 100)
    assert gripper.open_by(1) == 99
    assert gripper.status().position_request == 99
    assert gripper.wait_until_stopped().position == 99


@pytest.mark.parametrize("kind", TRANSPORTS)
def test_close_stops_on_the_object(make_link, kind):
    gripper = make_link(kind).gripper()
    gripper.activate()
    gripper.close()
    held = gripper.wait_until_stopped()
    assert held.object is ObjectState.CONTACT_CLOSING
    assert held.position_request == 255 and held.position < 255
    # The jaws squeeze the object by at most the force limit over the press stiffness (20 N / 5 N/mm).
    assert OBJECT_MM - 20.0 / 5.0 - 0.33 <= held.width_mm < OBJECT_MM
    assert held.current_ma > 0
    # Opening from an unreachable request would do nothing: open_by starts from the actual position.
    assert gripper.open_by(1) == held.position - 1


@pytest.mark.parametrize("kind", TRANSPORTS)
def test_an_injected_fault_raises_with_its_meaning_until_reactivation(make_link, kind):
    link = make_link(kind)
    gripper = link.gripper()
    gripper.activate()
    link.device.inject_fault(FaultCode.OVERCURRENT)
    with pytest.raises(GripperFault) as info:
        gripper.status()
    assert info.value.code == 0x0E and info.value.severity is FaultSeverity.MAJOR
    assert "overcurrent" in str(info.value)
    with pytest.raises(GripperFault):
        gripper.wait_until_stopped()
    assert gripper.activate().fault_code == 0  # the reset's rising edge on rACT clears a major fault
    gripper.status()


def _device_status(device: SimRobotiq) -> GripperStatus:
    """The simulated gripper's own registers, not what a driver last read."""
    return GripperStatus.from_registers(device.input_registers())


def _after_a_late_answer(make_link, kind):
    """(link, gripper): jaws at 200 counts, and a status read whose answer came after the driver gave up."""
    link = make_link(kind)
    gripper = link.gripper()
    gripper.activate()
    gripper.move(200)
    link.faults.arm(LinkFault.LATE, late_s=3 * CONFIG.request_timeout_s)
    with pytest.raises(RobotiqTimeout):
        gripper.status()
    return link, gripper


@pytest.mark.parametrize("kind", TRANSPORTS)
def test_an_acknowledged_close_after_a_late_answer_is_on_the_gripper(make_link, kind):
    """A status read answered after the driver gave up (the half-duplex line deaf meanwhile): the
    late answer is not taken for the next request's, so a close the driver acknowledges is one the
    gripper has; otherwise the driver says the answer was another request's."""
    link, gripper = _after_a_late_answer(make_link, kind)
    try:
        gripper.close()
    except RobotiqCommError as err:
        assert "the answer to another request" in str(err)
    else:
        assert _device_status(link.device).position_request == 255
    assert link.faults.seen[LinkFault.LATE] == 1


@pytest.mark.parametrize("kind", TRANSPORTS)
def test_secure_close_is_read_back_from_the_gripper_after_a_late_answer(make_link, kind):
    link, gripper = _after_a_late_answer(make_link, kind)
    assert gripper.secure_close().position_request == 255
    device = _device_status(link.device)
    assert (device.position_request, device.go_to, device.fault_code) == (255, True, 0)


@pytest.mark.parametrize("kind", TRANSPORTS)
def test_secure_close_reactivates_a_faulted_gripper(make_link, kind):
    """A major fault makes the 2F-85 ignore motion until a reset (rACT 0 → 1): the close resets,
    re-activates and closes, and the jaws do close on the object."""
    link = make_link(kind)
    gripper = link.gripper()
    gripper.activate()
    gripper.move(100)
    gripper.wait_until_stopped()
    link.device.inject_fault(FaultCode.OVERCURRENT)
    gripper.move(255)  # acknowledged, but a faulted gripper ignores it
    assert _device_status(link.device).position == 100
    taken = gripper.secure_close()  # during the re-activation the close waits (priority fault 0x05: action delayed)
    assert taken.fault_code in (FaultCode.NONE, FaultCode.ACTION_DELAYED) and taken.position_request == 255
    time.sleep(2 * link.device.config.activation_s)  # the device's clock is the real one
    device = _device_status(link.device)
    assert (device.position_request, device.go_to, device.fault_code, device.activated) == (255, True, 0, True)
    assert gripper.wait_until_stopped().object is ObjectState.CONTACT_CLOSING


def test_a_close_that_cannot_be_confirmed_raises_with_every_try(make_link):
    link = make_link("tcp")
    gripper = link.gripper()
    gripper.activate()
    link.server.stop()
    with pytest.raises(RobotiqError, match="not confirmed by the gripper after 2 tries") as info:
        gripper.secure_close(attempts=2)
    assert "try 1: RobotiqCommError" in str(info.value) and "try 2:" in str(info.value)


def test_the_simulated_gripper_delays_a_command_sent_during_activation():
    """Register level, on a manual clock: rGTO during activation reports 0x05, then runs once activated."""
    now = [0.0]
    device = SimRobotiq(SimRobotiqConfig(activation_s=0.5, servo=BARE), clock=lambda: now[0])
    device.write_output_registers(0, [0x0100, 0, 0])  # rACT
    device.write_output_registers(0, [0x0900, 50, 0xFF00])  # rACT | rGTO, position 50, full speed
    status = GripperStatus.from_registers(device.input_registers())
    assert status.activation is ActivationState.ACTIVATING and status.fault_code == FaultCode.ACTION_DELAYED
    now[0] = 2.0
    status = GripperStatus.from_registers(device.input_registers())
    assert status.ready and status.fault_code == 0 and status.position_request == 50
    assert status.position == 50 and status.object is ObjectState.AT_POSITION


def _manual_clock_device(**config) -> tuple[SimRobotiq, list[float]]:
    """An activated simulated gripper on a clock the test sets."""
    now = [0.0]
    device = SimRobotiq(SimRobotiqConfig(activation_s=0.01, **config), clock=lambda: now[0])
    device.write_output_registers(0, [0x0100, 0, 0])  # rACT
    now[0] = 0.05
    return device, now


def test_a_free_move_at_full_speed_takes_the_rated_speeds_time():
    """Register level, no object: 0 → 100 counts (33 mm) at rSP 255 (150 mm/s) arrives in about a
    quarter of a second, with no wait before it starts."""
    device, now = _manual_clock_device()
    device.write_output_registers(0, [0x0900, 100, 0xFF00])  # rACT | rGTO, position 100, full speed, force 0
    now[0] += 0.03
    assert 0 < GripperStatus.from_registers(device.input_registers()).position < 100  # moving already
    now[0] += 0.17
    assert GripperStatus.from_registers(device.input_registers()).object is ObjectState.MOVING
    now[0] += 0.1
    status = GripperStatus.from_registers(device.input_registers())
    assert (status.position, status.object) == (100, ObjectState.AT_POSITION)


@pytest.mark.parametrize(("force_setting", "force_n"), [(0, 20.0), (255, 235.0)])
def test_closing_on_an_object_detects_it_at_the_force_setting(force_setting, force_n):
    """A 40 mm object: the fingers stop on it (gOBJ 2) where the grip reaches the rFR setting's
    force — the pads bottom out and the object is hard, so not even 235 N crushes it to count 255 —
    and the motor current reports that force."""
    device, now = _manual_clock_device(object_mm=OBJECT_MM)
    device.write_output_registers(0, [0x0900, 255, 0xFF00 | force_setting])
    now[0] += 1.0
    status = GripperStatus.from_registers(device.input_registers())
    assert status.object is ObjectState.CONTACT_CLOSING and status.position_request == 255
    assert status.position < counts_of(OBJECT_MM - 10.0)
    assert status.current_ma == pytest.approx(10.0 * round(CURRENT_COUNTS_PER_N * force_n), abs=1e-9)


def test_activation_times_out(make_link):
    gripper = make_link("tcp", _device(activation_s=60.0)).gripper()
    with pytest.raises(RobotiqTimeout, match="activation to complete"):
        gripper.activate(timeout_s=0.1)


def test_wrong_device_id_gets_no_answer(make_link):
    """On the serial line another id is silence, as on an RS-485 bus: the driver times out."""
    gripper = make_link("serial").gripper(RobotiqConfig(device_id=5, request_timeout_s=0.05, retries=0))
    with pytest.raises(RobotiqTimeout, match="no answer from device 5"):
        gripper.activate()


def test_a_stopped_gripper_times_out_on_the_serial_line(make_link):
    link = make_link("serial")
    gripper = link.gripper()
    gripper.activate()
    link.server.stop()
    with pytest.raises(RobotiqTimeout):
        gripper.status()


def test_a_stopped_server_breaks_the_tcp_link(make_link):
    link = make_link("tcp")
    gripper = link.gripper()
    gripper.activate()
    link.server.stop()
    with pytest.raises(RobotiqCommError):
        gripper.status()


def test_commands_are_checked_before_they_are_sent(make_link):
    gripper = make_link("tcp").gripper()
    with pytest.raises(RobotiqError, match="activate"):
        gripper.move(10)
    gripper.activate()
    for bad in (256, -1, 1.5, True):
        with pytest.raises(ValueError):
            gripper.move(bad)
    with pytest.raises(ValueError):
        gripper.move(10, force=300)
    with pytest.raises(ValueError):
        gripper.open_by(-1)
