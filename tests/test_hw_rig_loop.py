"""The rig's real-time loop against the simulated 2F-85 over Modbus (the real driver) and scripted
sensors: a normal trial runs to its end, and every watchdog ends the trial with the gripper
commanded closed. A manual clock stands in for time, so nothing here depends on the machine's speed."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import signal

import numpy as np
import pytest
from conftest import ManualClock

pytest.importorskip("pymodbus", reason="the Robotiq driver needs pymodbus")

from fusion.control.estimators import StateEstimator  # noqa: E402
from fusion.control.loop import ControlLoop, PaperPolicy  # noqa: E402
from fusion.data.channels import CHANNELS  # noqa: E402
from fusion.data.trial import Protocol, TrialMeta  # noqa: E402
from fusion.estimate import Estimate  # noqa: E402
from fusion.hw.link_faults import LinkFault, LinkFaults  # noqa: E402
from fusion.hw.papillarray import TactileFrame  # noqa: E402
from fusion.hw.recorder import RecordKind, TrialRecorder, read_recording  # noqa: E402
from fusion.hw.rig_loop import RigLoop, Watchdog, WatchdogConfig  # noqa: E402
from fusion.hw.robotiq import FaultCode, GripperStatus, RobotiqConfig, RobotiqGripper  # noqa: E402
from fusion.hw.robotiq_sim import RobotiqSimServer, SimRobotiq, SimRobotiqConfig  # noqa: E402

RATE = 60.0
GOAL = 30.0
NAN_CHANNEL = 5


class ScriptedSensor:
    """A fresh frame every tick (its first channel counts ticks); ``fault`` says what goes wrong
    from ``after_s`` on: 'silent' (no frame), 'frozen' (the same values, fresh stamps), 'nan'
    (channel NAN_CHANNEL NaN for ``frames`` frames), or a callable run once."""

    def __init__(self, clock: ManualClock, *, after_s: float = math.inf, fault=None, frames: int = 0) -> None:
        self.clock, self.after_s, self.fault, self.frames = clock, after_s, fault, frames
        self._frozen: np.ndarray | None = None

    def latest(self, *, now_s: float) -> TactileFrame | None:
        frame = self._make(now_s)
        if now_s >= self.after_s:
            if self.fault == "silent":
                return None
            if self.fault == "frozen":
                self._frozen = frame.values if self._frozen is None else self._frozen
                return dataclasses.replace(frame, values=self._frozen)
            if self.fault == "nan" and self.frames > 0:
                self.frames -= 1
                frame.values[NAN_CHANNEL] = math.nan
            if callable(self.fault):
                self.fault()
                self.fault = None
        return frame

    @staticmethod
    def _make(now_s: float) -> TactileFrame:
        values = np.zeros(142)
        values[0] = round(now_s * RATE)
        return TactileFrame(t_s=now_s, values=values, skew_s=0.0, age_s=0.0, stale=False)


class RampEstimator(StateEstimator):
    """α rising at 20 °/s from 1 s; from ``bad_s`` on it misbehaves as ``bad`` says."""

    def __init__(self, *, bad_s: float = math.inf, bad: str = "", clock: ManualClock | None = None) -> None:
        self.bad_s, self.bad, self.t, self.clock = bad_s, bad, 0.0, clock

    def step(self, frame, *, gripper_cmd, oracle):
        self.t = frame[0] / RATE
        if self.t >= self.bad_s:
            if self.bad == "nan":
                return Estimate(mean=np.array([math.nan, 0.0]), cov=np.eye(2))
            if self.bad == "nan-sigma-omega":
                return Estimate(mean=np.array([0.0, 0.0]), cov=np.diag([1e-4, math.nan]))
            if self.bad == "gated":
                self.gated = True
            if self.bad == "raise":
                raise RuntimeError("the network blew up")
            if self.bad == "ctrl-c":
                raise KeyboardInterrupt
            if self.bad == "sigterm":
                os.kill(os.getpid(), signal.SIGTERM)
            if self.bad == "stall":
                self.bad = ""
                self.clock.sleep(1.5)
        omega = 20.0 if self.t >= 1.0 else 0.0
        alpha = max(self.t - 1.0, 0.0) * 20.0
        return Estimate(mean=np.radians([alpha, omega]), cov=np.diag(np.radians([0.5, 1.0]) ** 2))


@pytest.fixture
def link_faults() -> LinkFaults:
    return LinkFaults()


@pytest.fixture
def rig(link_faults):
    """An activated driver on a simulated 2F-85 over loopback Modbus RTU (its answers behind
    ``link_faults``); everything closed at exit."""
    with contextlib.ExitStack() as stack:
        device = SimRobotiq(SimRobotiqConfig(object_mm=40.0, activation_s=0.02))
        server = stack.enter_context(RobotiqSimServer.tcp(device, faults=link_faults))
        gripper = stack.enter_context(RobotiqGripper.over_tcp(*server.address, config=RobotiqConfig(
            request_timeout_s=0.2, retries=1, activation_timeout_s=5.0)))
        gripper.activate()
        yield device, gripper


def _run(gripper, clock, sensor, estimator, *, recorder=None, watchdogs=WatchdogConfig()):
    loop = ControlLoop(estimator, PaperPolicy(goal_deg=GOAL, start_s=0.5))
    rig_loop = RigLoop(loop=loop, gripper=gripper, sensor=sensor, rate_hz=RATE, watchdogs=watchdogs,
                       recorder=recorder, clock=clock, sleep=clock.sleep)
    return rig_loop.run(start_counts=200, loosen_counts=190, hold_s=0.5, settle_s=0.5, max_s=6.0)


def test_a_trial_runs_to_its_end_and_records_every_tick(rig, tmp_path):
    device, gripper = rig
    clock = ManualClock()
    meta = TrialMeta(object_name="scripted", protocol=Protocol.ANGLE_GOAL, source="rig", goal_deg=GOAL)
    with TrialRecorder(tmp_path / "trial.arrows", meta=meta, clock=clock) as recorder:
        result = _run(gripper, clock, ScriptedSensor(clock), RampEstimator(), recorder=recorder)
    assert result.stopped_by is None and result.missed_ticks == 0
    # the paper's rule closes once α + 0.83·ω ≥ goal − ε: α = 29 − 16.6 at 20 °/s, i.e. t ≈ 1.62 s
    close_t = 1.0 + (GOAL - 1.0 - 0.83 * 20.0) / 20.0
    assert result.n_ticks == pytest.approx((close_t + 0.5) * RATE, abs=2)
    assert gripper.status().position_request == 255  # closed at the end
    recording = read_recording(tmp_path / "trial.arrows")
    assert recording.complete and recording.of_kind(RecordKind.FRAME).num_rows == result.n_ticks


@pytest.mark.parametrize("case,expected", [
    ("silent", Watchdog.STALE_TACTILE), ("frozen", Watchdog.FROZEN_TACTILE), ("nan", Watchdog.NON_FINITE_ESTIMATE),
    ("nan-sigma-omega", Watchdog.NON_FINITE_ESTIMATE), ("gated", Watchdog.INCONSISTENT_FILTER),
    ("raise", Watchdog.EXCEPTION), ("ctrl-c", Watchdog.INTERRUPTED), ("sigterm", Watchdog.TERMINATED),
    ("stall", Watchdog.STALLED_TICK), ("fault", Watchdog.GRIPPER_FAULT), ("late-answer", Watchdog.GRIPPER_LINK)])
def test_every_watchdog_closes_the_gripper(rig, link_faults, case, expected):
    device, gripper = rig
    clock = ManualClock()
    if case in ("silent", "frozen"):
        sensor, estimator = ScriptedSensor(clock, after_s=0.8, fault=case), RampEstimator()
    elif case == "fault":
        sensor, estimator = ScriptedSensor(clock, after_s=0.8, fault=lambda: device.inject_fault(FaultCode.OVERCURRENT)), RampEstimator()
    elif case == "late-answer":
        sensor = ScriptedSensor(clock, after_s=0.8, fault=lambda: link_faults.arm(LinkFault.LATE, late_s=0.6))
        estimator = RampEstimator()
    else:
        sensor, estimator = ScriptedSensor(clock), RampEstimator(bad_s=0.8, bad=case, clock=clock)
    previous = signal.getsignal(signal.SIGTERM)
    result = _run(gripper, clock, sensor, estimator)
    assert signal.getsignal(signal.SIGTERM) is previous  # the loop's handler is gone again
    assert result.stopped_by is expected and result.closed, result.detail
    assert result.interrupted == (case in ("ctrl-c", "sigterm"))
    assert 0.8 * RATE - 2 <= result.n_ticks <= 0.8 * RATE + WatchdogConfig().max_gated_in_a_row + 2
    # The gripper's own registers (not the driver's reading): it has the close and obeys it, fault cleared.
    status = GripperStatus.from_registers(device.input_registers())
    assert (status.position_request, status.go_to, status.fault_code in (0, FaultCode.ACTION_DELAYED)) == (255, True, True)


@pytest.mark.parametrize("frames", [WatchdogConfig().max_non_finite_frames, WatchdogConfig().max_non_finite_frames + 1])
def test_a_nan_channel_is_ridden_out_for_a_few_frames_then_stops_the_trial(rig, tmp_path, frames):
    """A few frames with a NaN channel are dropped (the estimator predicts, the recording skips
    them, as trial files refuse NaN); one more than the watchdog allows ends the trial, closed."""
    device, gripper = rig
    clock = ManualClock()
    meta = TrialMeta(object_name="scripted", protocol=Protocol.ANGLE_GOAL, source="rig", goal_deg=GOAL)
    with TrialRecorder(tmp_path / "trial.arrows", meta=meta, clock=clock) as recorder:
        result = _run(gripper, clock, ScriptedSensor(clock, after_s=0.8, fault="nan", frames=frames), RampEstimator(),
                      recorder=recorder)
    recording = read_recording(tmp_path / "trial.arrows")
    recorded = recording.of_kind(RecordKind.FRAME).num_rows
    events = recording.of_kind(RecordKind.EVENT).column("event").to_pylist()
    if frames <= WatchdogConfig().max_non_finite_frames:
        assert result.stopped_by is None and recorded == result.n_ticks - frames and events == []
    else:
        assert result.stopped_by is Watchdog.NON_FINITE_TACTILE and CHANNELS[NAN_CHANNEL] in result.detail
        # the ticks that completed: up to 0.8 s, then the NaN frames the watchdog allows (the next one stops it)
        assert result.n_ticks == round(0.8 * RATE) + frames - 1 and recorded == round(0.8 * RATE)
        assert events == ["watchdog_non-finite-tactile_s"]
    assert gripper.status().position_request == 255


def test_a_failing_first_command_still_closes(rig, link_faults):
    """The hold command is the loop's first Modbus write: unanswered on every try, the trial stops
    on the link watchdog and the close still reaches the gripper."""
    device, gripper = rig
    clock = ManualClock()
    link_faults.arm(LinkFault.LOST, requests=2)
    result = _run(gripper, clock, ScriptedSensor(clock), RampEstimator())
    assert result.stopped_by is Watchdog.GRIPPER_LINK and result.n_ticks == 0 and result.closed, result.detail
    assert "write the command registers" in result.detail
    assert GripperStatus.from_registers(device.input_registers()).position_request == 255


def test_an_unconfirmed_close_is_reported_in_the_result_and_the_recording(rig, link_faults, tmp_path):
    device, gripper = rig
    clock = ManualClock()
    meta = TrialMeta(object_name="scripted", protocol=Protocol.ANGLE_GOAL, source="rig", goal_deg=GOAL)
    with TrialRecorder(tmp_path / "trial.arrows", meta=meta, clock=clock) as recorder:
        sensor = ScriptedSensor(clock, after_s=0.8, fault=lambda: link_faults.arm(LinkFault.SILENT, requests=10**6))
        result = _run(gripper, clock, sensor, RampEstimator(), recorder=recorder)
    assert result.stopped_by is Watchdog.GRIPPER_LINK and not result.closed and result.failed
    assert "the close was not confirmed" in result.detail and f"after {WatchdogConfig().close_attempts} tries" in result.detail
    events = read_recording(tmp_path / "trial.arrows").of_kind(RecordKind.EVENT).column("event").to_pylist()
    assert events == ["watchdog_gripper-link_s", "close_unconfirmed_s"]
