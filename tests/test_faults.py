"""Every rig fault closes the gripper, proven by injected faults.

Each fault class (:class:`fusion.hw.faults.Fault`) is struck into a hardware-in-the-loop trial
mid-pivot, with the jaws loosened: the rig's loop, the real Robotiq driver over Modbus RTU (loopback
TCP and a pseudo-terminal serial pair) against the simulated 2F-85, the simulated sensors, the
bundled fused estimator and risk-aware policy, a recorder, all on a manual clock. Each must end
with the simulated gripper's own registers (read from the device, not through the driver) holding
the close — request echo 255, rGTO set, no fault — and its servo commanded closed within the
fault's detection time and two ticks of simulated time; the reason in the result and in the
recording; the trial failed.
"""

from __future__ import annotations

import signal

import numpy as np
import pytest
from conftest import HIL_LINK_TIMEOUT_S, ManualClock

pytest.importorskip("pymodbus", reason="the HIL path needs the rig extra (pymodbus)")

from fusion.control.close_pipeline import ClosePipeline, default_pipeline_path  # noqa: E402
from fusion.control.estimators import EstimatorKind  # noqa: E402
from fusion.control.loop import PolicyKind  # noqa: E402
from fusion.data.gripper_counts import MAX_COUNT  # noqa: E402
from fusion.data.trial import Protocol, TrialMeta  # noqa: E402
from fusion.fused import FusionParams  # noqa: E402
from fusion.hw.faults import Fault, FaultInjector, FaultPlan  # noqa: E402
from fusion.hw.hil import HilConfig, run_hil_trial  # noqa: E402
from fusion.hw.recorder import RecordKind, TrialRecorder, read_recording  # noqa: E402
from fusion.hw.rig_loop import TrialInterrupted, Watchdog, WatchdogConfig  # noqa: E402
from fusion.hw.robotiq import GripperStatus, RobotiqConfig  # noqa: E402
from fusion.learned import default_model_path, load  # noqa: E402
from fusion.sim.objects import select_objects  # noqa: E402
from fusion.studies.control import ControlSetup, control_specs  # noqa: E402

TRANSPORTS = ("tcp", "serial")
AT_S = 0.8  # after the loosening (0.5 s), well before the controller closes
TICK_S = 1.0 / 60.0
W = WatchdogConfig()
STALL_S = 1.5
LATE_S = HIL_LINK_TIMEOUT_S * (1 + RobotiqConfig.retries) + 0.3  # later than every try of one transaction (wall s)

# fault → (the watchdog that ends the trial, how long it may take to notice, s of simulated time)
CASES = {
    Fault.LATE_REPLY: (Watchdog.GRIPPER_LINK, 0.0),
    Fault.LOST_REPLY: (Watchdog.GRIPPER_LINK, 0.0),
    Fault.GARBLED_REPLY: (Watchdog.GRIPPER_LINK, 0.0),
    Fault.GRIPPER_FAULT: (Watchdog.GRIPPER_FAULT, 0.0),
    Fault.UNPLUGGED: (Watchdog.GRIPPER_LINK, 0.0),
    Fault.TACTILE_DROPOUT: (Watchdog.STALE_TACTILE, W.stale_after_s),
    Fault.FROZEN_FRAMES: (Watchdog.FROZEN_TACTILE, W.max_repeated_frames * TICK_S),
    Fault.NAN_CHANNEL: (Watchdog.NON_FINITE_TACTILE, W.max_non_finite_frames * TICK_S),
    Fault.NON_FINITE_ESTIMATE: (Watchdog.NON_FINITE_ESTIMATE, 0.0),
    Fault.NON_FINITE_VARIANCE: (Watchdog.NON_FINITE_ESTIMATE, 0.0),
    Fault.NIS_STORM: (Watchdog.INCONSISTENT_FILTER, W.max_gated_in_a_row * TICK_S),
    Fault.STALLED_TICK: (Watchdog.STALLED_TICK, STALL_S),
    Fault.EXCEPTION: (Watchdog.EXCEPTION, 0.0),
    Fault.SIGINT: (Watchdog.INTERRUPTED, 0.0),
    Fault.SIGTERM: (Watchdog.TERMINATED, 0.0),
}
BOUND_TICKS = 2  # the tick the fault is noticed in, and the next frame's sample of the servo


@pytest.fixture(scope="module")
def make_loop():
    from fusion.learned.threads import one_thread

    one_thread()  # as the CLI runs inference
    network, info = load(default_model_path())
    setup = ControlSetup(network=network, params=FusionParams.from_checkpoint(info), mlp=None,
                         pipeline=ClosePipeline.load(default_pipeline_path()))
    return setup.factory(EstimatorKind.FUSED, PolicyKind.RISK_AWARE)


@pytest.fixture(scope="module")
def spec():
    return control_specs(select_objects("toothpaste"), goals=[45.0], approaches=[0.0], repeats=1, seed=0)[0]


def run_faulty(make_loop, spec, plan: FaultPlan, transport: str, path):
    """One HIL trial with ``plan``'s fault: (outcome, injector, recording, TrialInterrupted or None)."""
    clock = ManualClock()
    injector = FaultInjector(plan, sleep=clock.sleep)
    meta = TrialMeta(object_name=spec.obj.name, protocol=Protocol.ANGLE_GOAL, source="hil", goal_deg=spec.goal_deg)
    interrupted = None
    with TrialRecorder(path, meta=meta, clock=clock) as recorder:
        try:
            hil = HilConfig(transport=transport, realtime=False, settle_s=0.5, request_timeout_s=HIL_LINK_TIMEOUT_S)
            outcome = run_hil_trial(spec, make_loop, hil=hil, clock=clock, sleep=clock.sleep, faults=injector,
                                    recorder=recorder)
        except TrialInterrupted as err:
            outcome, interrupted = err.outcome, err
    return outcome, injector, read_recording(path), interrupted


def device_registers(injector: FaultInjector) -> GripperStatus:
    """The simulated gripper's own input registers as they read now."""
    return GripperStatus.from_registers(injector.device.input_registers())


def closed_after_s(outcome, struck_frame: int) -> float:
    """Simulated time from the frame the fault struck on to the first frame whose servo command
    (the simulated gripper's, sampled with each frame) is the close."""
    command = outcome.outcome.trial.gripper_cmd
    assert command[struck_frame] < MAX_COUNT, "the jaws were already closed when the fault struck"
    return (np.flatnonzero(command[struck_frame:] == MAX_COUNT)[0]) * TICK_S


def watchdog_events(recording) -> list[str]:
    return [e for e in recording.of_kind(RecordKind.EVENT).column("event").to_pylist() if e.startswith("watchdog_")]


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("fault", list(CASES), ids=lambda f: f.value)
def test_every_fault_closes_the_gripper(make_loop, spec, tmp_path, fault, transport):
    expected, detect_s = CASES[fault]
    plan = FaultPlan(fault, at_s=AT_S, stall_s=STALL_S, late_s=LATE_S)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    outcome, injector, recording, interrupted = run_faulty(make_loop, spec, plan, transport, tmp_path / "t.arrows")
    assert {s: signal.getsignal(s) for s in handlers} == handlers  # the loop gave the previous handlers back
    assert injector.struck_s is not None
    device = device_registers(injector)
    assert (device.position_request, device.go_to, device.fault_code) == (MAX_COUNT, True, 0), device
    assert outcome.outcome.trial.gripper_cmd[-1] == MAX_COUNT  # the servo obeys the close
    assert closed_after_s(outcome, injector.struck_frame) <= detect_s + BOUND_TICKS * TICK_S + 1e-9
    assert outcome.failed and f"stopped by the {expected.value} watchdog" in outcome.reason
    assert watchdog_events(recording) == [f"watchdog_{expected.value}_s"]
    assert "close_unconfirmed_s" not in recording.of_kind(RecordKind.EVENT).column("event").to_pylist()
    signum = {Fault.SIGINT: signal.SIGINT, Fault.SIGTERM: signal.SIGTERM}.get(fault)
    assert (interrupted is not None) == (signum is not None)
    if interrupted is not None:
        assert interrupted.result.interrupted and interrupted.result.stopped_by is expected


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_a_gripper_unplugged_for_good_is_reported_loudly(make_loop, spec, tmp_path, transport):
    """Nothing can reach the gripper: the close is tried, reported unconfirmed in the result and the
    recording, and the trial failed — never a silent success."""
    plan = FaultPlan(Fault.UNPLUGGED_FOR_GOOD, at_s=AT_S)
    outcome, injector, recording, _ = run_faulty(make_loop, spec, plan, transport, tmp_path / "t.arrows")
    assert device_registers(injector).position_request < MAX_COUNT  # it really never got the close
    assert outcome.failed and "the close was not confirmed" in outcome.reason
    assert f"after {W.close_attempts} tries" in outcome.reason
    events = recording.of_kind(RecordKind.EVENT).column("event").to_pylist()
    assert events == [f"watchdog_{Watchdog.GRIPPER_LINK.value}_s", "close_unconfirmed_s"]

