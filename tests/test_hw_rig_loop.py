"""The rig's real-time loop against the simulated 2F-85 over Modbus (the real driver) and scripted
sensors: a normal trial runs to its end, and every watchdog ends the trial with the gripper
commanded closed. A manual clock stands in for time, so nothing here depends on the machine's speed."""

from __future__ import annotations

import contextlib
import math

import numpy as np
import pytest
from conftest import ManualClock

pytest.importorskip("pymodbus", reason="the Robotiq driver needs pymodbus")

from fusion.control.estimators import StateEstimator  # noqa: E402
from fusion.control.loop import ControlLoop, PaperPolicy  # noqa: E402
from fusion.data.trial import Protocol, TrialMeta  # noqa: E402
from fusion.estimate import Estimate  # noqa: E402
from fusion.hw.papillarray import TactileFrame  # noqa: E402
from fusion.hw.recorder import RecordKind, TrialRecorder, read_recording  # noqa: E402
from fusion.hw.rig_loop import RigLoop, Watchdog, WatchdogConfig  # noqa: E402
from fusion.hw.robotiq import FaultCode, RobotiqConfig, RobotiqGripper  # noqa: E402
from fusion.hw.robotiq_sim import RobotiqSimServer, SimRobotiq, SimRobotiqConfig  # noqa: E402

RATE = 60.0
GOAL = 30.0


class ScriptedSensor:
    """A fresh frame every tick (its first channel counts ticks); ``fault`` maps a time to what goes
    wrong from then on: 'silent' (no frame), 'frozen' (the same frame), or a callable run once."""

    def __init__(self, clock: ManualClock, *, after_s: float = math.inf, fault=None) -> None:
        self.clock, self.after_s, self.fault = clock, after_s, fault
        self._frozen: TactileFrame | None = None

    def latest(self, *, now_s: float) -> TactileFrame | None:
        if now_s >= self.after_s:
            if self.fault == "silent":
                return None
            if self.fault == "frozen":
                self._frozen = self._frozen or self._make(now_s)
                return self._frozen
            if callable(self.fault):
                self.fault()
                self.fault = None
        return self._make(now_s)

    @staticmethod
    def _make(now_s: float) -> TactileFrame:
        values = np.zeros(142)
        values[0] = round(now_s * RATE)
        return TactileFrame(t_s=now_s, values=values, skew_s=0.0, age_s=0.0, stale=False)


class RampEstimator(StateEstimator):
    """α rising at 20 °/s from 1 s; from ``bad_s`` on it misbehaves as ``bad`` says."""

    def __init__(self, *, bad_s: float = math.inf, bad: str = "") -> None:
        self.bad_s, self.bad, self.t = bad_s, bad, 0.0

    def step(self, frame, *, gripper_cmd, oracle):
        self.t = frame[0] / RATE
        if self.t >= self.bad_s:
            if self.bad == "nan":
                return Estimate(mean=np.array([math.nan, 0.0]), cov=np.eye(2))
            if self.bad == "gated":
                self.gated = True
            if self.bad == "raise":
                raise RuntimeError("the network blew up")
            if self.bad == "ctrl-c":
                raise KeyboardInterrupt
        omega = 20.0 if self.t >= 1.0 else 0.0
        alpha = max(self.t - 1.0, 0.0) * 20.0
        return Estimate(mean=np.radians([alpha, omega]), cov=np.diag(np.radians([0.5, 1.0]) ** 2))


@pytest.fixture
def rig():
    """An activated driver on a simulated 2F-85 over loopback Modbus RTU; everything closed at exit."""
    with contextlib.ExitStack() as stack:
        device = SimRobotiq(SimRobotiqConfig(object_mm=40.0, activation_s=0.02))
        server = stack.enter_context(RobotiqSimServer.tcp(device))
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
    ("gated", Watchdog.INCONSISTENT_FILTER), ("raise", Watchdog.EXCEPTION), ("ctrl-c", Watchdog.INTERRUPTED),
    ("fault", Watchdog.GRIPPER_FAULT)])
def test_every_watchdog_closes_the_gripper(rig, case, expected):
    device, gripper = rig
    clock = ManualClock()
    if case in ("silent", "frozen"):
        sensor, estimator = ScriptedSensor(clock, after_s=0.8, fault=case), RampEstimator()
    elif case == "fault":
        sensor, estimator = ScriptedSensor(clock, after_s=0.8, fault=lambda: device.inject_fault(FaultCode.OVERCURRENT)), RampEstimator()
    else:
        sensor, estimator = ScriptedSensor(clock), RampEstimator(bad_s=0.8, bad=case)
    result = _run(gripper, clock, sensor, estimator)
    assert result.stopped_by is expected, result.detail
    assert 0.8 * RATE - 2 <= result.n_ticks <= 0.8 * RATE + WatchdogConfig().max_gated_in_a_row + 2
    if case != "fault":
        assert gripper.status().position_request == 255
    else:
        assert device.input_registers()[1] & 0xFF == 255  # the close request reached the faulted gripper
