"""Hardware in the loop: the rig's trial (RigLoop, the Robotiq driver over Modbus RTU, the sensor
pairer, φ0 from an arm pose) against the simulator's world behind simulated devices; the rig's
configuration; the counts ↔ width calibration. The closed-loop checks run on a manual clock, so
nothing here depends on the machine's speed; one trial runs in real time as a smoke run."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import signal

import numpy as np
import pytest
from conftest import HIL_LINK_TIMEOUT_S, ManualClock

pytest.importorskip("pymodbus", reason="the HIL path needs the rig extra (pymodbus)")

from fusion.cli.main import main  # noqa: E402
from fusion.control.close_pipeline import ClosePipeline, default_pipeline_path  # noqa: E402
from fusion.control.estimators import EstimatorKind  # noqa: E402
from fusion.control.loop import PolicyKind  # noqa: E402
from fusion.control.risk_aware import RiskAwareParams  # noqa: E402
from fusion.data import channels  # noqa: E402
from fusion.data.gripper_counts import MAX_COUNT, CountsScale  # noqa: E402
from fusion.fused import FusionParams  # noqa: E402
from fusion.hw.hil import HilConfig, arm_at, run_hil_trial  # noqa: E402
from fusion.hw.papillarray import TactileMessageError, frame_values, sensor_states  # noqa: E402
from fusion.hw.rig import RigConfig, RigConfigError  # noqa: E402
from fusion.hw.rig_loop import WatchdogConfig  # noqa: E402
from fusion.hw.robotiq import GripperStatus  # noqa: E402
from fusion.hw.robotiq_sim import RobotiqSimServer, SimRobotiq, SimRobotiqConfig  # noqa: E402
from fusion.learned import default_model_path, load  # noqa: E402
from fusion.sim.closed_loop import simulate_closed_loop  # noqa: E402
from fusion.sim.objects import select_objects  # noqa: E402
from fusion.studies.control import ControlSetup, control_specs  # noqa: E402

EXAMPLE = "examples/rig.toml"
PATIENT = WatchdogConfig(stale_after_s=10.0, max_late_s=10.0)  # real-time tests: the machine's load is not their subject
# How far the rig loop's commands may drift from the simulated loop's (frames): on these trials its estimate
# sees the slide begin 3 frames after the simulated loop's, and t_wait on the rig's clock can move one more.
SHIFT_FRAMES = 4
HOVER_DEG_S = 1.5  # … unless both estimates hover this close to the opening threshold ω_min meanwhile


@pytest.fixture(scope="module")
def setup() -> ControlSetup:
    from fusion.learned.threads import one_thread

    one_thread()  # as the CLI runs inference
    network, info = load(default_model_path())
    return ControlSetup(network=network, params=FusionParams.from_checkpoint(info), mlp=None,
                        pipeline=ClosePipeline.load(default_pipeline_path()))


@pytest.fixture(scope="module")
def specs():
    return control_specs(select_objects("toothpaste"), goals=[45.0], approaches=[0.0], repeats=2, seed=0)


def _manual_hil(spec, make, **kw):
    clock = ManualClock()
    hil = HilConfig(realtime=False, request_timeout_s=HIL_LINK_TIMEOUT_S, **kw)
    return run_hil_trial(spec, make, hil=hil, clock=clock, sleep=clock.sleep)


def _commands(trial) -> tuple[np.ndarray, np.ndarray]:
    """(frame index, counts) of each change of the trial's gripper command."""
    k = np.flatnonzero(np.diff(trial.gripper_cmd)) + 1
    return k, trial.gripper_cmd[k].astype(int)


def test_sensor_states_are_the_inverse_of_frame_values() -> None:
    rng = np.random.default_rng(0)
    frame = rng.normal(size=channels.N_CHANNELS)
    contact = [channels.pillar_index(s, p, "in_contact") for s in range(2) for p in range(9)]
    frame[contact] = rng.integers(0, 2, len(contact))
    msg0, msg1 = sensor_states(frame)
    np.testing.assert_allclose(frame_values(msg0, msg1), frame, rtol=0, atol=0)
    with pytest.raises(TactileMessageError, match="142 channels"):
        sensor_states(frame[:-1])


@pytest.mark.slow
@pytest.mark.parametrize(("estimator", "policy", "transport"), [(EstimatorKind.LSTM, PolicyKind.PAPER, "tcp"),
                                                                 (EstimatorKind.FUSED, PolicyKind.RISK_AWARE, "serial")])
def test_hil_lands_where_the_simulated_loop_does(setup, specs, estimator, policy, transport) -> None:
    """Same grasp, same controller: through the driver, Modbus and the sensor messages the loop
    sends the simulated loop's commands, each within a few frames of it, and the object rests
    within a degree of the simulated loop's. t_wait is measured on the rig's clock, a little after
    the frame's time, so an opening can come a frame early, and the next one from there; a shift
    can also let the last one-count opening in before the close or not, and with the close path
    0.7 s longer than an opening's that count acts for 0.7 s on a sliding object, so the rests are
    compared only when the command sequences agree. An opening waits for the estimate to fall below
    ω_min: where both loops' estimates hover within ``HOVER_DEG_S`` of it from one's opening to the
    other's, that hair decides the frame, and the shift can be longer."""
    make = setup.factory(estimator, policy)
    for spec in specs:
        sim, hil = simulate_closed_loop(spec, make), _manual_hil(spec, make, transport=transport)
        assert not sim.failed and not hil.failed, (sim.reason, hil.reason)
        (sim_k, sim_cmd), (hil_k, hil_cmd) = (_commands(o.outcome.trial) for o in (sim, hil))
        assert sim_cmd[-1] == hil_cmd[-1] == MAX_COUNT
        if list(sim_cmd) == list(hil_cmd):
            for a, b in zip(sim_k, hil_k):
                if abs(a - b) > SHIFT_FRAMES:  # each loop's estimate, from the first opening to its own
                    for o, own in ((sim, a), (hil, b)):
                        omega = o.outcome.trial.extra["est_omega_deg_s"][min(a, b) - 1:own]
                        assert np.abs(omega - RiskAwareParams().omega_min_deg_s).max() < HOVER_DEG_S, (a, b)
            assert abs(hil.rest_deg - sim.rest_deg) < 1.0
        else:  # one opening more or fewer just before the close, the rest of the sequence alike
            short, long_ = sorted((list(sim_cmd), list(hil_cmd)), key=len)
            assert len(long_) == len(short) + 1 and long_[:len(short) - 1] == short[:-1] and long_[-1] == short[-1]
            assert abs(int(hil_k[-1]) - int(sim_k[-1])) <= SHIFT_FRAMES  # the close
        assert hil.te_deg == pytest.approx(abs(hil.rest_deg - spec.goal_deg))
        trial = hil.outcome.trial
        assert trial.gripper_cmd[-1] == MAX_COUNT  # closed at the end
        assert len(trial.extra["est_alpha_deg"]) == len(trial.t_s)  # the estimates, one per frame
        assert hil.missed_ticks == 0  # a manual clock never runs late


def test_hil_fault_closes_the_gripper_and_fails_the_trial(setup, specs) -> None:
    """An estimator that blows up mid-pivot: the exception watchdog closes the jaws on the object."""
    make = setup.factory(EstimatorKind.FUSED, PolicyKind.RISK_AWARE)

    def failing(phi0, goal, start):
        loop = make(phi0, goal, start)
        step = loop.estimator.step

        def bad_step(frame, **kw):
            if len(loop.ticks) > 45:
                raise RuntimeError("network blew up")
            return step(frame, **kw)

        loop.estimator.step = bad_step
        return loop

    out = _manual_hil(specs[0], failing)
    assert out.failed and "exception watchdog" in out.reason and "network blew up" in out.reason
    assert out.outcome.trial.gripper_cmd[-1] == MAX_COUNT


def test_hil_in_real_time(setup, specs) -> None:
    """The real clock, the world on its own thread: the pivot completes and every tick is timed.
    The watchdogs' time bounds are widened: under the suite's load a tick once ended 222 ms late,
    and the machine's load is not this test's subject (the watchdogs have their own tests, on a
    manual clock and with injected stalls)."""
    hil = HilConfig(watchdogs=PATIENT, request_timeout_s=HIL_LINK_TIMEOUT_S)
    out = run_hil_trial(specs[0], setup.factory(EstimatorKind.LSTM, PolicyKind.PAPER), hil=hil)
    assert not out.failed, out.reason
    assert len(out.tick_s) > 60 and all(t > 0 for t in out.tick_s)
    assert math.isfinite(out.rest_deg)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_in_a_hil_trial_ends_the_run_closed_and_non_zero(monkeypatch, capsys, signum) -> None:
    """Ctrl-C (or SIGTERM) mid-trial: that trial closes the gripper and the run does not go on to
    the next one; the command exits non-zero. (The world settles for no time, to keep it short.)"""
    from fusion.hw import hil

    monkeypatch.setattr(hil, "HilConfig", functools.partial(HilConfig, settle_s=0.0))
    sensors = []
    latest = hil.SimulatedSensors.latest

    def interrupted_on_the_tenth_tick(self, *, now_s):
        if self not in sensors:
            sensors.append(self)
        self.ticks = getattr(self, "ticks", 0) + 1
        if self is sensors[0] and self.ticks == 10:
            os.kill(os.getpid(), signum)
        return latest(self, now_s=now_s)

    monkeypatch.setattr(hil.SimulatedSensors, "latest", interrupted_on_the_tenth_tick)
    rc = main(["control", "--hil", "--goal", "45", "--trials", "2", "--estimator", "lstm", "--policy", "paper",
               "--no-progress"])
    assert rc == 130 and "interrupted" in capsys.readouterr().err
    assert len(sensors) == 1  # the second trial never started
    device = GripperStatus.from_registers(sensors[0].device.input_registers())
    assert (device.position_request, device.go_to) == (MAX_COUNT, True)


def test_arm_pose_reports_its_phi0() -> None:
    assert arm_at(0.3).phi0_rad() == pytest.approx(0.3, abs=1e-12)


def test_counts_scale_fit_recovers_a_known_scale() -> None:
    truth = CountsScale(open_width_mm=86.2, mm_per_count=0.341)
    counts = np.array([0, 40, 90, 150, 200, 240])
    noise = np.array([0.05, -0.03, 0.02, -0.04, 0.01, -0.01])
    widths = np.array([truth.width_of(c) for c in counts]) + noise
    scale, rms = CountsScale.fit(counts, widths)
    design = np.stack([np.ones_like(counts), -counts], axis=1).astype(float)  # width = a − b·counts
    (a, b), *_ = np.linalg.lstsq(design, widths, rcond=None)
    assert scale.open_width_mm == pytest.approx(a, abs=1e-9) and scale.mm_per_count == pytest.approx(b, abs=1e-12)
    assert rms == pytest.approx(np.sqrt(np.mean((widths - design @ [a, b]) ** 2)), abs=1e-12)
    assert scale.counts_of(scale.width_of(123.0)) == pytest.approx(123.0)
    with pytest.raises(ValueError, match="two or more"):
        CountsScale.fit([10, 10], [80.0, 80.0])
    with pytest.raises(ValueError, match="grows with counts"):
        CountsScale.fit([0, 100], [50.0, 80.0])


def test_example_rig_toml_loads(tmp_path) -> None:
    config = RigConfig.load(EXAMPLE)
    assert config.gripper.port == "/dev/ttyUSB0" and config.trial.hold_counts == 230
    assert config.record_dir.name == "recordings" and config.record_dir.parent.name == "examples"
    assert config.trial.max_s == pytest.approx(0.5 + 8.0 + 2.0)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda d: d.replace('[record]', '[recrod]'), "unknown sections"),
    (lambda d: d.replace('device_id = 9', 'devce_id = 9'), "unknown keys"),
    (lambda d: d.replace('host = "192.168.1.10"', ''), "needs"),
    (lambda d: d.replace('loosen_counts = 226', 'loosen_counts = 240'), "loosen_counts"),
    (lambda d: d.replace('# counts_scale = "rig_counts_scale.json"', 'counts_scale = "nope.json"'), "calibrate-width"),
    (lambda d: d + "\n[[", "not valid TOML"),
    (lambda d: d.replace('close_attempts = 3', 'close_attempts = 0'), r"\[watchdogs\] watchdog bounds must be positive.*close_attempts = 0"),
])
def test_bad_rig_toml_is_refused_with_what_to_fix(tmp_path, edit, message) -> None:
    path = tmp_path / "rig.toml"
    path.write_text(edit(open(EXAMPLE).read()))
    with pytest.raises((RigConfigError, FileNotFoundError), match=message):
        RigConfig.load(path)


def test_calibrate_width_over_modbus(tmp_path, capsys) -> None:
    """`pivot rig calibrate-width` against the simulated 2F-85 through a TCP bridge address in rig.toml."""
    device = SimRobotiq(SimRobotiqConfig(activation_s=0.0))
    with RobotiqSimServer.tcp(device) as server:
        host, port = server.address
        rig = tmp_path / "rig.toml"
        rig.write_text(open(EXAMPLE).read().replace('"/dev/ttyUSB0"', f'"tcp://{host}:{port}"'))
        out = tmp_path / "scale.json"
        widths = [85.1, 68.6, 52.2, 35.4]
        assert main(["rig", "calibrate-width", "--config", str(rig), "--counts", "0,50,100,150",
                     "--widths-mm", ",".join(map(str, widths)), "--out", str(out), "--json", str(tmp_path / "r.json")]) == 0
    scale = CountsScale.load(out)
    expected, _ = CountsScale.fit([0, 50, 100, 150], widths)
    assert dataclasses.asdict(scale) == pytest.approx(dataclasses.asdict(expected))
    result = json.loads((tmp_path / "r.json").read_text())
    assert [r["counts"] for r in result["rows"]] == [0, 50, 100, 150]  # the jaws reached each position
    assert "counts_scale" in capsys.readouterr().out


@pytest.mark.parametrize(("argv", "message"), [
    (["--hil", "--estimator", "oracle"], "oracle reads the simulator's truth"),
    (["--rig", "--estimator", "fused"], "--config rig.toml"),
    (["--rig", "--estimator", "fused,lstm", "--config", EXAMPLE], "one --estimator"),
    (["--rig", "--estimator", "oracle", "--config", EXAMPLE], "no ground truth"),
])
def test_control_refuses_what_cannot_run(capsys, argv, message) -> None:
    assert main(["control", "--goal", "45", *argv]) != 0
    assert message in capsys.readouterr().err


def test_calibrate_width_without_a_gripper_says_so(tmp_path, capsys) -> None:
    """Nothing listening at the configured bridge: one line naming the link, not a traceback."""
    rig = tmp_path / "rig.toml"
    rig.write_text(open(EXAMPLE).read().replace('"/dev/ttyUSB0"', '"tcp://127.0.0.1:1"'))
    assert main(["rig", "calibrate-width", "--config", str(rig), "--widths-mm", "85,68,52,35,19,9",
                 "--out", str(tmp_path / "scale.json")]) == 2
    err = capsys.readouterr().err
    assert "RobotiqCommError" in err and "check the port" in err
    assert not (tmp_path / "scale.json").exists()


def test_inject_fault_shows_the_watchdog_closing_the_gripper(monkeypatch, capsys) -> None:
    """`control --hil --inject-fault`: the trial is stopped by the fault's watchdog, reported failed,
    and the run's exit code says a trial ended on a fault. (The time bounds are widened, as in
    :func:`test_hil_in_real_time`: a late tick under the suite's load is not the fault injected.)"""
    from fusion.hw import hil

    monkeypatch.setattr(hil, "HilConfig", functools.partial(HilConfig, settle_s=0.0, watchdogs=PATIENT))
    assert main(["control", "--hil", "--goal", "45", "--estimator", "fused", "--policy", "paper", "--no-progress",
                 "--inject-fault", "nan-channel", "--inject-at", "0.6"]) == 1
    captured = capsys.readouterr()
    assert "nan-channel injected at 0.6 s" in captured.out
    assert "stopped by the non-finite-tactile watchdog" in captured.out
    assert "1 trial(s) ended by a watchdog (non-finite-tactile)" in captured.err


@pytest.mark.parametrize(("argv", "message"), [
    (["--hil", "--inject-fault", "gremlins"], "choose one of late-reply, lost-reply"),
    (["--sim", "--inject-fault", "nan-channel"], "--hil only"),
])
def test_inject_fault_refuses_what_it_cannot_do(capsys, argv, message) -> None:
    assert main(["control", "--goal", "45", "--estimator", "lstm", *argv]) == 2
    assert message in capsys.readouterr().err
