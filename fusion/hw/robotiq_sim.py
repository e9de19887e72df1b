"""A simulated Robotiq 2F-85 on a real Modbus RTU link, for testing the driver and dry-running the rig.

:class:`SimRobotiq` is the gripper: the register map of :mod:`fusion.hw.robotiq` in front of the
simulator's jaw model (:class:`fusion.sim.gripper.SimGripper`: the manual's speeds and forces,
trapezoidal travel, the pads' press, stopping on the object at the force setting), advanced on a
clock each time the registers are touched (with a :class:`fusion.sim.realtime.RealtimeWorld`
behind it, the jaws hold the world's object, every step moves the object too, and the rig's
command and close paths come with them: hardware-in-the-loop without hardware). It runs
the activation sequence, reports object detection and can be made to report a fault.
:class:`RobotiqSimServer` serves it with pymodbus' server, RTU framing, over a serial port or TCP,
from a background thread; behind :class:`fusion.hw.link_faults.LinkFaults` its answers come late,
lost or garbled, or not at all (unplugged), on request. :class:`VirtualSerialCable` is a null-modem
cable made of two pseudo-terminals and a relay thread, so that the driver can talk to the simulated
gripper through real serial ports (socat does the same job but is not on every machine).

Like a slave on an RS-485 bus, the server stays silent for frames addressed to another device id.
"""

from __future__ import annotations

import asyncio
import dataclasses
import os
import select
import threading
import time
import tty
from collections.abc import Callable

import numpy as np
from pymodbus import FramerType
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimAction, SimData, SimDevice

from fusion.data.gripper_counts import MAX_COUNT
from fusion.hw.link_faults import LinkFaults
from fusion.hw.robotiq import (
    DEFAULT_DEVICE_ID,
    INPUT_REGISTER,
    N_REGISTERS,
    OUTPUT_REGISTER,
    R_ACT,
    R_GTO,
    ActivationState,
    FaultCode,
    FaultSeverity,
    ObjectState,
    describe_fault,
)
from fusion.sim.gripper import FORCE_RANGE_N, SPEED_RANGE_MM_S, GripperConfig, PressModel, SimGripper
from fusion.sim.realtime import RealtimeWorld

CURRENT_COUNTS_PER_N = 1.0  # the simulator's motor current: 10 mA per newton of grip force
_BLOCK_REGISTERS = 8  # the manual reserves 16 bytes on each side
_WRITE_FUNCTIONS = frozenset({6, 16, 23})
_STOP_TIMEOUT_S = 5.0


@dataclasses.dataclass(frozen=True)
class SimRobotiqConfig:
    """The simulated gripper. ``object_mm``: thickness of an object between the jaws (None: none);
    ``press_stiffness_n_per_mm``: grip force per mm of squeeze while the pads give, up to
    ``bottom_out_mm`` of squeeze (then the object is hard); ``activation_s``: how long the
    activation takes (a real 2F-85's calibration stroke takes a few seconds; here the jaws stay
    put meanwhile); ``step_s``: the jaw model's step (s).
    The servo's speed and force limit follow each command's rSP and rFR; the rest is ``servo``:
    by default the bare device, which acts on a command as soon as it arrives (a rig's software
    path in front of it belongs to the world it stands in, see :class:`RealtimeWorld`).
    """

    device_id: int = DEFAULT_DEVICE_ID
    object_mm: float | None = None
    press_stiffness_n_per_mm: float = 5.0
    bottom_out_mm: float = 6.0
    activation_s: float = 0.5
    servo: GripperConfig = GripperConfig().bare_device()
    step_s: float = 0.001
    seed: int = 0


class SimRobotiq:
    """Register-level behaviour of a 2F-85 over the simulator's jaw model; thread-safe.

    ``clock`` gives seconds (monotonic); the jaws are advanced to the clock's time whenever a
    register is read or written, in steps of ``config.step_s``.
    """

    def __init__(self, config: SimRobotiqConfig = SimRobotiqConfig(), *, clock: Callable[[], float] = time.monotonic,
                 world: RealtimeWorld | None = None) -> None:
        self.config = config
        self._clock = clock
        self._t0 = clock()
        self._t = 0.0
        self._lock = threading.Lock()
        self._world = world  # with a world, its jaws are the servo and each step moves the object too
        self._step_s = config.step_s if world is None else world.dt
        self._servo = world.gripper if world is not None else SimGripper(
            config.servo, object_mm=config.object_mm or 0.0,
            press=PressModel.linear(config.press_stiffness_n_per_mm, bottom_out_mm=config.bottom_out_mm),
            start_counts=0, rng=np.random.default_rng(config.seed))
        self._output = [0] * N_REGISTERS
        self._activated = False
        self._activation_done_s = 0.0
        self._go = False
        self._request = 0
        self._fault = FaultCode.NONE
        self._delayed_go = False  # rGTO arrived during activation (fault 0x05): run it once complete

    @property
    def epoch_s(self) -> float:
        """The clock's reading at the gripper's time zero (s): device time + epoch = clock time."""
        return self._t0

    def advance_to_now(self) -> None:
        """Bring the jaws (and the world, if any) up to the clock's time."""
        with self._lock:
            self._advance()

    def inject_fault(self, code: FaultCode) -> None:
        """Report ``code`` from now on; a major fault also stops the jaws. A reset (rACT = 0) clears it."""
        with self._lock:
            self._advance()
            self._fault = FaultCode(code)

    def input_registers(self) -> list[int]:
        """The three input registers from 0x07D0 as they read now."""
        with self._lock:
            self._advance()
            s = self._servo
            activation = self._activation_state()
            status = (int(self._activated) | int(self._go) << 3 | int(activation) << 4
                      | int(self._object_state(activation)) << 6)
            current = min(MAX_COUNT, round(CURRENT_COUNTS_PER_N * s.force_n))
            return [status << 8, (int(self._fault) & 0x0F) << 8 | self._request, s.position_counts << 8 | current]

    def write_output_registers(self, offset: int, values: list[int]) -> None:
        """Registers written from 0x03E8 + ``offset``; the gripper acts on the whole command at once."""
        with self._lock:
            self._advance()
            for i, value in enumerate(values):
                if 0 <= offset + i < N_REGISTERS:
                    self._output[offset + i] = value
            self._apply()

    # -- behaviour --------------------------------------------------------------------------

    def _now(self) -> float:
        return self._clock() - self._t0

    def _advance(self) -> None:
        """Step the jaws to the clock's time (frozen while a major fault is reported)."""
        now, dt = self._now(), self._step_s
        frozen = _is_major(self._fault)
        while self._t + dt <= now:
            self._run_delayed_go()
            if self._world is not None:
                self._world.physics_step(now_s=self._t, dt=dt, jaws_move=not frozen)
            elif not frozen:
                self._servo.step(now_s=self._t, dt=dt)
            self._t += dt
        self._run_delayed_go()

    def _run_delayed_go(self) -> None:
        """A command that arrived during activation (fault 0x05) runs once activation completes."""
        if self._delayed_go and self._activation_state() is ActivationState.COMPLETE:
            self._delayed_go = False
            self._fault = FaultCode.NONE
            self._go_to()

    def _activation_state(self) -> ActivationState:
        if not self._activated:
            return ActivationState.RESET
        return ActivationState.ACTIVATING if self._t < self._activation_done_s else ActivationState.COMPLETE

    def _object_state(self, activation: ActivationState) -> ObjectState:
        s = self._servo
        if not self._go or activation is not ActivationState.COMPLETE:
            return ObjectState.MOVING
        if s.position_counts == self._request:
            return ObjectState.AT_POSITION
        if s.stalled:  # the fingers stopped on the object short of the request
            return ObjectState.CONTACT_CLOSING
        return ObjectState.MOVING

    def _apply(self) -> None:
        action = self._output[0] >> 8
        act, go = bool(action & R_ACT), bool(action & R_GTO)
        self._request = self._output[1] & 0xFF
        if not act:  # reset: clears faults, forgets activation, the jaws stop
            self._activated = self._go = self._delayed_go = False
            self._fault = FaultCode.NONE
            self._hold()
            return
        if not self._activated:  # rising edge on rACT: the activation stroke starts
            self._activated = True
            self._activation_done_s = self._t + self.config.activation_s
        if _is_major(self._fault):
            return  # a major fault ignores commands until the next reset
        self._go = go
        if not go:  # rGTO cleared: the jaws stop where they are
            self._hold()
            return
        if self._activation_state() is ActivationState.ACTIVATING:
            self._fault, self._delayed_go = FaultCode.ACTION_DELAYED, True
            return
        self._go_to()

    def _go_to(self) -> None:
        speed, force = self._output[2] >> 8, self._output[2] & 0xFF
        servo = self._servo
        servo.config = dataclasses.replace(
            servo.config, speed_mm_s=_lerp(SPEED_RANGE_MM_S, speed), force_limit_n=_lerp(FORCE_RANGE_N, force))
        if self._request != servo.command_counts:
            servo.command(self._request, now_s=self._t)

    def _hold(self) -> None:
        if self._servo.command_counts != self._servo.position_counts:
            self._servo.command(self._servo.position_counts, now_s=self._t)

    # -- the Modbus face --------------------------------------------------------------------

    def modbus_devices(self, action: SimAction | None = None) -> list[SimDevice]:
        """pymodbus devices: this gripper at its id (``action``: its register hook, by default
        :meth:`on_access`), and a silent stand-in for every other id."""
        blocks = [SimData(OUTPUT_REGISTER, count=_BLOCK_REGISTERS, datatype=DataType.REGISTERS),
                  SimData(INPUT_REGISTER, count=_BLOCK_REGISTERS, datatype=DataType.REGISTERS, readonly=True)]
        other = SimDevice(id=0, simdata=[SimData(OUTPUT_REGISTER, count=_BLOCK_REGISTERS, datatype=DataType.REGISTERS)])
        return [SimDevice(id=self.config.device_id, simdata=blocks, action=action or self.on_access), other]

    async def on_access(self, function_code: int, start_address: int, address: int, count: int,
                        registers: list[int], values: list[int] | list[bool] | None) -> None:
        """pymodbus' hook before each access: writes drive the gripper, reads get fresh inputs."""
        if values is not None and function_code in _WRITE_FUNCTIONS:
            if address < OUTPUT_REGISTER + _BLOCK_REGISTERS:
                self.write_output_registers(address - OUTPUT_REGISTER, [int(v) for v in values])
        elif address + count > INPUT_REGISTER:
            base = INPUT_REGISTER - start_address
            registers[base:base + N_REGISTERS] = self.input_registers()

    def drop_foreign_replies(self, sending: bool, packet: bytes) -> bytes:
        """pymodbus packet trace: an RTU slave answers only frames with its own id (first byte)."""
        if sending and packet and packet[0] != self.config.device_id:
            return b""
        return packet


def _is_major(code: FaultCode) -> bool:
    return code is not FaultCode.NONE and describe_fault(code)[0] is FaultSeverity.MAJOR


def settings_for(servo: GripperConfig) -> tuple[int, int]:
    """The (rSP, rFR) settings, 0–255, nearest to a jaw model's speed and force limit."""
    def setting(bounds: tuple[float, float], value: float) -> int:
        lo, hi = bounds
        return int(min(max(round((value - lo) / (hi - lo) * MAX_COUNT), 0), MAX_COUNT))

    return setting(SPEED_RANGE_MM_S, servo.speed_mm_s), setting(FORCE_RANGE_N, servo.force_limit_n)


def _lerp(bounds: tuple[float, float], setting: int) -> float:
    lo, hi = bounds
    return lo + (hi - lo) * setting / MAX_COUNT


class RobotiqSimServer:
    """A :class:`SimRobotiq` served over Modbus RTU from a background thread; a context manager.

    Start it with :meth:`serial` (a serial port, e.g. one end of a :class:`VirtualSerialCable`) or
    :meth:`tcp` (RTU frames over TCP; port 0 picks a free port, see :attr:`address`).
    """

    def __init__(self, device: SimRobotiq, make_server: Callable[[], ModbusSerialServer | ModbusTcpServer]) -> None:
        self.device = device
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="robotiq-sim", daemon=True)
        self._thread.start()
        try:
            self._server = asyncio.run_coroutine_threadsafe(self._start(make_server), self._loop).result(_STOP_TIMEOUT_S)
        except BaseException:
            self._stop_loop()
            raise

    @classmethod
    def serial(cls, device: SimRobotiq, port: str, *, baudrate: int = 115200,
               faults: LinkFaults | None = None) -> RobotiqSimServer:
        link = faults or LinkFaults()
        return cls(device, lambda: ModbusSerialServer(
            device.modbus_devices(link.wrap(device.on_access)), framer=FramerType.RTU, port=port, baudrate=baudrate,
            trace_packet=link.trace(device.drop_foreign_replies)))

    @classmethod
    def tcp(cls, device: SimRobotiq, *, host: str = "127.0.0.1", port: int = 0,
            faults: LinkFaults | None = None) -> RobotiqSimServer:
        link = faults or LinkFaults()
        return cls(device, lambda: ModbusTcpServer(
            device.modbus_devices(link.wrap(device.on_access)), framer=FramerType.RTU, address=(host, port),
            trace_packet=link.trace(device.drop_foreign_replies)))

    @staticmethod
    async def _start(make_server: Callable[[], ModbusSerialServer | ModbusTcpServer]) -> ModbusSerialServer | ModbusTcpServer:
        server = make_server()  # pymodbus servers bind to the running loop when built
        await server.serve_forever(background=True)
        return server

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) a TCP server listens on."""
        sockets = getattr(self._server.transport, "sockets", None)
        if not sockets:
            raise AttributeError("a serial server has no TCP address")
        host, port = sockets[0].getsockname()[:2]
        return host, port

    def stop(self) -> None:
        """Stop serving (the gripper goes silent) and end the thread; safe to call twice."""
        if self._thread.is_alive():
            asyncio.run_coroutine_threadsafe(self._server.shutdown(), self._loop).result(_STOP_TIMEOUT_S)
            self._stop_loop()

    def _stop_loop(self) -> None:
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(_STOP_TIMEOUT_S)
        self._loop.close()

    def __enter__(self) -> RobotiqSimServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


class VirtualSerialCable:
    """Two pseudo-terminals joined back to back: bytes written to one end's port come out of the other's.

    ``ends`` are the two device paths (``/dev/pts/N``). Each pty pair's slave side stays open for
    the cable's lifetime, so a port closed by one program does not break the relay; bytes nobody
    reads are dropped once the pty buffer is full, as on a line with nobody listening.
    """

    def __init__(self) -> None:
        self._pairs = [os.openpty(), os.openpty()]
        for master, slave in self._pairs:
            tty.setraw(slave)
            os.set_blocking(master, False)
        self.ends = tuple(os.ttyname(slave) for _, slave in self._pairs)
        self._wake_r, self._wake_w = os.pipe()
        self._thread = threading.Thread(target=self._relay, name="serial-cable", daemon=True)
        self._thread.start()

    def _relay(self) -> None:
        (a, _), (b, _) = self._pairs
        peer = {a: b, b: a}
        while True:
            ready, _, _ = select.select([a, b, self._wake_r], [], [])
            if self._wake_r in ready:
                return
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                except (BlockingIOError, OSError):
                    continue
                _write_or_drop(peer[fd], data)

    def close(self) -> None:
        """Stop the relay and close every descriptor; safe to call twice."""
        if self._thread.is_alive():
            os.write(self._wake_w, b"x")
            self._thread.join(_STOP_TIMEOUT_S)
            for fd in (self._wake_r, self._wake_w, *(fd for pair in self._pairs for fd in pair)):
                os.close(fd)

    def __enter__(self) -> VirtualSerialCable:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _write_or_drop(fd: int, data: bytes) -> None:
    while data:
        try:
            written = os.write(fd, data)
        except (BlockingIOError, OSError):
            return
        data = data[written:]
