"""Hardware-in-the-loop without hardware: the rig's loop and drivers against simulated devices.

One HIL trial is the rig's own trial (:func:`fusion.hw.rig.run_pivot`: :class:`RigLoop` on a
monotonic clock, the Robotiq driver speaking Modbus RTU over loopback TCP or a pseudo-terminal
serial pair, the sensor pairer fed SensorState messages, φ0 from an arm's reported pose) with the
simulator behind the devices:
a :class:`RealtimeWorld` (object, physics, tactile sensor) whose jaws are the simulated 2F-85's
servo. The world runs on the clock in a thread of its own, as devices do; the loop only samples
it. Ground truth reaches nothing but the score, so the oracle estimator cannot run here.
A :class:`fusion.hw.faults.FaultInjector` strikes one fault into the trial where it would enter on
the rig; a trial that SIGINT or SIGTERM ended raises :class:`TrialInterrupted` once it is closed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from fusion.control.loop import LoopFactory
from fusion.data.trial import Protocol
from fusion.hw.faults import FaultInjector
from fusion.hw.papillarray import SensorPairer, TactileFrame, sensor_states
from fusion.hw.recorder import TrialRecorder
from fusion.hw.rig import RigPorts, TrialPlan, run_pivot
from fusion.hw.rig_loop import TrialInterrupted, WatchdogConfig
from fusion.hw.robotiq import RobotiqConfig, RobotiqGripper
from fusion.hw.robotiq_sim import (
    LinkFaults,
    RobotiqSimServer,
    SimRobotiq,
    SimRobotiqConfig,
    VirtualSerialCable,
    settings_for,
)
from fusion.hw.ur5 import SimArm, TcpPose
from fusion.sim.closed_loop import ClosedLoopOutcome, tick_series
from fusion.sim.config import SimConfig
from fusion.sim.protocols import TrialSpec
from fusion.sim.realtime import RealtimeWorld

TRANSPORTS = ("tcp", "serial")
WORLD_PERIOD_S = 0.001  # how often the world thread brings the simulation up to the clock
MOVED_DEG = 0.5  # a trial whose object never turned further than this failed, as in the simulated loop


@dataclasses.dataclass(frozen=True)
class HilConfig:
    """``transport``: 'tcp' (RTU frames over loopback TCP) or 'serial' (a pty pair, as on a USB-RS485
    adapter); ``settle_s``: how long the loop keeps recording after the controller finished (s);
    ``realtime``: the world steps on its own thread (False: only when a device is touched, for a
    manual clock); ``request_timeout_s``: how long the driver waits for one Modbus answer (wall s;
    the rig's 0.1 s by default: on a manual clock a loaded machine's slow answer is not a link
    fault, so a run there may allow more)."""

    transport: str = "tcp"
    settle_s: float = 2.0
    realtime: bool = True
    watchdogs: WatchdogConfig = WatchdogConfig()
    request_timeout_s: float = RobotiqConfig.request_timeout_s

    def __post_init__(self) -> None:
        if self.transport not in TRANSPORTS:
            raise ValueError(f"transport must be one of {', '.join(TRANSPORTS)}, got {self.transport!r}")


class SimulatedSensors:
    """The two PapillArrays of a world as the driver delivers them: each frame becomes two
    SensorState messages pushed into a :class:`SensorPairer`, stamped on the device clock.
    ``tamper(world time s, frame)`` gives the frame as delivered (None: its messages are lost)."""

    def __init__(self, device: SimRobotiq, world: RealtimeWorld, pairer: SensorPairer | None = None,
                 tamper: Callable[[float, np.ndarray], np.ndarray | None] | None = None) -> None:
        self.device, self.world = device, world
        self.pairer = pairer or SensorPairer()
        self.tamper = tamper
        self._sent = 0

    def latest(self, *, now_s: float) -> TactileFrame | None:
        self.device.advance_to_now()
        for t, frame in self.world.frames_since(self._sent):
            self._sent += 1
            frame = frame if self.tamper is None else self.tamper(t, frame)
            if frame is None:
                continue
            stamp = self.device.epoch_s + t
            msg0, msg1 = sensor_states(frame, t_us=round(stamp * 1e6))
            self.pairer.push(0, msg0, t_s=stamp)
            self.pairer.push(1, msg1, t_s=stamp)
        return self.pairer.latest(now_s=now_s)


def arm_at(phi0_rad: float) -> SimArm:
    """An arm whose reported pose tilts the object's axis (tool x) ``phi0_rad`` below horizontal."""
    return SimArm(TcpPose(0.4, 0.0, 0.3, 0.0, 0.0, 0.0).with_rotation(Rotation.from_rotvec([0.0, phi0_rad, 0.0])))


def run_hil_trial(spec: TrialSpec, make_loop: LoopFactory, *, config: SimConfig = SimConfig(),
                  hil: HilConfig = HilConfig(), clock: Callable[[], float] = time.monotonic,
                  sleep: Callable[[float], None] = time.sleep, faults: FaultInjector | None = None,
                  recorder: TrialRecorder | None = None) -> ClosedLoopOutcome:
    """One Angle-Goal pivot of ``spec`` through the rig's loop and drivers; scored from the truth
    as :func:`fusion.sim.closed_loop.simulate_closed_loop` scores, with the loop's whole tick
    (sensor read, estimate, decision, Modbus write and status read) as its tick time. ``faults``
    strikes one fault; ``recorder`` records the loop as on the rig. Raises
    :class:`TrialInterrupted` (with the outcome) when SIGINT or SIGTERM ended the trial."""
    if spec.protocol is not Protocol.ANGLE_GOAL or spec.goal_deg is None:
        raise ValueError("the HIL loop runs Angle-Goal trials with a goal")
    p = config.protocol
    world = RealtimeWorld(spec, config)
    # The gripper is activated before the object goes in: no activation stroke inside the trial.
    device = SimRobotiq(SimRobotiqConfig(activation_s=0.0), clock=clock, world=world)
    if faults is not None:
        faults.attach(device)
        make_loop = faults.loop_factory(make_loop)
    speed, force = settings_for(config.gripper)  # the driver asks for the simulator's jaw speed and force
    plan = TrialPlan(object_name=spec.obj.name, hold_counts=world.gripper.command_counts,
                     loosen_counts=world.angle_goal_loosen_counts(), hold_s=p.hold_s,
                     control_timeout_s=p.control_timeout_s, settle_s=hil.settle_s)
    link = faults.link if faults is not None else None
    driver = RobotiqConfig(speed=speed, force=force, request_timeout_s=hil.request_timeout_s)
    with _gripper_link(device, hil.transport, driver, link) as gripper:
        gripper.activate()
        sensor = SimulatedSensors(device, world, tamper=faults.tactile if faults is not None else None)
        ports = RigPorts(gripper=gripper, arm=arm_at(world.arm_phi0), sensor=sensor)
        with _world_thread(device, enabled=hil.realtime):
            loop, result = run_pivot(ports, make_loop, goal_deg=spec.goal_deg, plan=plan, watchdogs=hil.watchdogs,
                                     recorder=recorder, clock=clock, sleep=sleep)
        if result.failed:
            sleep(hil.settle_s)  # a watchdog closed the jaws: the world goes on until the object settles
        device.advance_to_now()
    reason = world.dropped
    if not reason and result.stopped_by is not None:
        reason = f"stopped by the {result.stopped_by.value} watchdog: {result.detail}"
    if not reason and not result.closed:
        reason = result.detail
    if not reason and not loop.finished:
        reason = f"timed out after {p.control_timeout_s:.0f} s without the controller finishing"
    if not reason and world.max_alpha_deg < MOVED_DEG:
        reason = "did not rotate after loosening"
    if not reason and abs(math.degrees(world.state.omega)) > p.rest_omega_deg_s:
        reason = f"still moving {math.degrees(world.state.omega):.1f} °/s when the loop ended"
    # Each frame shows the newest tick at or before it (the loop's times on the world's clock).
    tick_times = result.started_s - device.epoch_s + np.array([k.t_s for k in loop.ticks])
    index = np.clip(np.searchsorted(tick_times, world.frame_times_s, side="right") - 1, 0, None)
    outcome = world.finish(reason, extra=tick_series(loop.ticks, index))
    closed_loop = ClosedLoopOutcome(outcome=outcome, rest_deg=float(outcome.trial.alpha_true_deg[-1]),
                                    goal_deg=spec.goal_deg, failed=bool(reason), reason=reason, creeps=loop.policy.creeps,
                                    brakes=loop.policy.brakes,
                                    tick_s=result.tick_s, missed_ticks=result.missed_ticks,
                                    stopped_by=None if result.stopped_by is None else result.stopped_by.value,
                                    forecast=loop.close_forecast)
    if result.interrupted:
        raise TrialInterrupted(result, outcome=closed_loop)
    return closed_loop


@contextlib.contextmanager
def _gripper_link(device: SimRobotiq, transport: str, driver: RobotiqConfig,
                  faults: LinkFaults | None) -> Iterator[RobotiqGripper]:
    """The real driver connected to ``device`` served over Modbus RTU (its answers behind ``faults``)."""
    with contextlib.ExitStack() as stack:
        if transport == "serial":
            cable = stack.enter_context(VirtualSerialCable())
            stack.enter_context(RobotiqSimServer.serial(device, cable.ends[0], faults=faults))
            gripper = RobotiqGripper.over_serial(cable.ends[1], config=driver)
        else:
            server = stack.enter_context(RobotiqSimServer.tcp(device, faults=faults))
            gripper = RobotiqGripper.over_tcp(*server.address, config=driver)
        with gripper:
            yield gripper


@contextlib.contextmanager
def _world_thread(device: SimRobotiq, *, enabled: bool) -> Iterator[None]:
    """Step the world on the clock from a thread of its own while the loop runs."""
    if not enabled:
        yield
        return
    stop = threading.Event()

    def run() -> None:
        while not stop.wait(WORLD_PERIOD_S):
            device.advance_to_now()

    thread = threading.Thread(target=run, name="hil-world", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()
