"""Faults injected into a hardware-in-the-loop trial (:func:`fusion.hw.hil.run_hil_trial`): one
fault class per trial, struck once the world's time reaches ``FaultPlan.at_s`` — what the rig's
watchdogs (:mod:`fusion.hw.rig_loop`) are there for.

Each fault enters where it would on the rig: the Modbus link's answers (late, lost, garbled; the
gripper silent, for a while or for good) through the simulated 2F-85's :class:`LinkFaults`; the
gripper's fault register; the tactile messages (dropped, frozen, a NaN channel) before they reach
the sensor pairer; the estimator's output (a non-finite estimate or variance, the NIS gate
rejecting every frame, an exception); the loop's time (a stalled tick); and signals to the
process (SIGINT, SIGTERM).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import os
import signal
import time
from collections.abc import Callable

import numpy as np

from fusion.control.estimators import StateEstimator
from fusion.control.loop import ControlLoop, LoopFactory
from fusion.data.channels import pillar_index
from fusion.estimate import Estimate
from fusion.hw.link_faults import LinkFault, LinkFaults
from fusion.hw.robotiq import FaultCode
from fusion.hw.robotiq_sim import SimRobotiq

NAN_CHANNEL = pillar_index(0, 4, "fZ")  # the centre pillar's normal force on the first sensor
FOR_GOOD = 10**9  # requests: the gripper never answers again


class Fault(enum.Enum):
    LATE_REPLY = "late-reply"  # one answer comes after the driver gave up on it (the line deaf meanwhile)
    LOST_REPLY = "lost-reply"  # every try of one transaction goes unanswered
    GARBLED_REPLY = "garbled-reply"  # every try of one transaction is answered with a bad CRC
    GRIPPER_FAULT = "gripper-fault"  # the gripper reports a major fault (overcurrent)
    UNPLUGGED = "unplugged"  # the gripper silent for a few requests, then back
    UNPLUGGED_FOR_GOOD = "unplugged-for-good"  # the gripper never answers again
    TACTILE_DROPOUT = "tactile-dropout"  # no tactile messages any more
    FROZEN_FRAMES = "frozen-frames"  # fresh stamps, the same values
    NAN_CHANNEL = "nan-channel"  # one channel NaN for ``frames`` frames
    NON_FINITE_ESTIMATE = "non-finite-estimate"  # α NaN
    NON_FINITE_VARIANCE = "non-finite-variance"  # σ_ω NaN
    NIS_STORM = "nis-storm"  # the filter's NIS gate rejects every frame
    STALLED_TICK = "stalled-tick"  # one tick takes ``stall_s``
    EXCEPTION = "exception"  # the estimator raises
    SIGINT = "sigint"
    SIGTERM = "sigterm"


_LINK = {Fault.LATE_REPLY: LinkFault.LATE, Fault.LOST_REPLY: LinkFault.LOST, Fault.GARBLED_REPLY: LinkFault.GARBLED,
         Fault.UNPLUGGED: LinkFault.SILENT, Fault.UNPLUGGED_FOR_GOOD: LinkFault.SILENT}
_SIGNAL = {Fault.SIGINT: signal.SIGINT, Fault.SIGTERM: signal.SIGTERM}


@dataclasses.dataclass(frozen=True)
class FaultPlan:
    """``fault`` at world time ``at_s`` (s; the loop's trial time within a frame). ``requests``:
    how many Modbus requests a link fault hits (2: every try of one transaction with the driver's
    default one retry; unplugged: 4, the tick's transaction and the first close try's);
    ``late_s``: how late a late answer comes (wall s); ``frames``: how long a NaN channel lasts
    (None: for good); ``stall_s``: how long the stalled tick takes (s on the trial's clock)."""

    fault: Fault
    at_s: float = 1.0
    requests: int | None = None
    late_s: float = 0.3
    frames: int | None = None
    stall_s: float = 1.5

    @property
    def link_requests(self) -> int:
        if self.requests is not None:
            return self.requests
        return {Fault.UNPLUGGED: 4, Fault.UNPLUGGED_FOR_GOOD: FOR_GOOD, Fault.LATE_REPLY: 1}.get(self.fault, 2)


class FaultInjector:
    """One plan's fault, wired into a HIL trial: :attr:`link` behind the simulated gripper's
    server, :meth:`tactile` on every tactile frame before it becomes messages, :meth:`loop_factory`
    around the estimator; ``sleep`` is the trial's (a stall passes on its clock). After the trial,
    :attr:`device` is the simulated gripper, :attr:`struck_s` the world time the fault struck and
    :attr:`struck_frame` the number of the frame it struck on (None: it never did)."""

    def __init__(self, plan: FaultPlan, *, sleep: Callable[[float], None] = time.sleep) -> None:
        self.plan, self.sleep = plan, sleep
        self.link = LinkFaults()
        self.device: SimRobotiq | None = None
        self.struck_s: float | None = None
        self.struck_frame: int | None = None
        self._frames = 0
        self._frozen: np.ndarray | None = None
        self._nan_frames = 0

    def attach(self, device: SimRobotiq) -> None:
        self.device = device

    def tactile(self, t_s: float, values: np.ndarray) -> np.ndarray | None:
        """The frame made at world time ``t_s`` as the sensors deliver it (None: never delivered)."""
        self._frames += 1
        if self.struck_s is None and t_s >= self.plan.at_s:
            self.struck_s, self.struck_frame = t_s, self._frames - 1
            self._strike()
        if self.struck_s is None:
            return values
        fault = self.plan.fault
        if fault is Fault.TACTILE_DROPOUT:
            return None
        if fault is Fault.FROZEN_FRAMES:
            self._frozen = values if self._frozen is None else self._frozen
            return self._frozen
        if fault is Fault.NAN_CHANNEL and (self.plan.frames is None or self._nan_frames < self.plan.frames):
            self._nan_frames += 1
            values = values.copy()
            values[NAN_CHANNEL] = math.nan
        return values

    def loop_factory(self, make_loop: LoopFactory) -> LoopFactory:
        """``make_loop`` with its estimator behind this plan's estimator fault."""
        def make(phi0_rad: float, goal_deg: float, start_s: float) -> ControlLoop:
            loop = make_loop(phi0_rad, goal_deg, start_s)
            loop.estimator = _FaultyEstimator(loop.estimator, self)
            return loop

        return make

    def _strike(self) -> None:
        fault = self.plan.fault
        if fault in _LINK:
            self.link.arm(_LINK[fault], requests=self.plan.link_requests, late_s=self.plan.late_s)
        elif fault is Fault.GRIPPER_FAULT:
            self.device.inject_fault(FaultCode.OVERCURRENT)
        elif fault is Fault.STALLED_TICK:
            self.sleep(self.plan.stall_s)
        elif fault in _SIGNAL:
            os.kill(os.getpid(), _SIGNAL[fault])


class _FaultyEstimator(StateEstimator):
    """An estimator that misbehaves as the plan says once the fault has struck."""

    def __init__(self, inner: StateEstimator, injector: FaultInjector) -> None:
        self.inner, self.injector = inner, injector

    @property
    def gated(self) -> bool:
        struck = self.injector.struck_s is not None
        return self.inner.gated or (struck and self.injector.plan.fault is Fault.NIS_STORM)

    def step(self, frame: np.ndarray, *, gripper_cmd: float, oracle: tuple[float, float] | None) -> Estimate:
        estimate = self.inner.step(frame, gripper_cmd=gripper_cmd, oracle=oracle)
        fault = self.injector.plan.fault if self.injector.struck_s is not None else None
        if fault is Fault.EXCEPTION:
            raise RuntimeError("injected fault: the estimator failed")
        if fault is Fault.NON_FINITE_ESTIMATE:
            return dataclasses.replace(estimate, mean=np.r_[math.nan, estimate.mean[1:]])
        if fault is Fault.NON_FINITE_VARIANCE:
            cov = estimate.cov.copy()
            cov[1, 1] = math.nan
            return dataclasses.replace(estimate, cov=cov)
        return estimate
