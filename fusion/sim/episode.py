"""Simulate one trial: physics, gripper and protocol at the physics rate, frames at 60 Hz.

The protocol sees what the rig's collection script saw (the camera's causally filtered angle for
Angle-Goal, whether the object moves for Rotate-To-Stop); the physics state is recorded as truth,
turned into tactile frames by the sensor model, and into labels by the camera and label filter.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from fusion.control import GripAction, PaperController
from fusion.labels import LabelKalman, label_angles
from fusion.sim import camera
from fusion.sim.config import SimConfig
from fusion.sim.gripper import MAX_COUNT, SimGripper, counts_of
from fusion.sim.objects import G_M_S2, ObjectSpec
from fusion.sim.physics import PivotParams, PivotState, step
from fusion.sim.protocols import TrialSpec
from fusion.sim.tactile import ContactRecord, TactileSensorModel
from fusion.timing import DT_S, SAMPLE_RATE_HZ
from fusion.trial import Protocol, Trial, TrialMeta

TIME_JITTER_S = 0.0015


@dataclasses.dataclass(frozen=True)
class SimOutcome:
    """A simulated trial, or why it is not a valid one (the paper filtered such sequences too)."""

    trial: Trial
    valid: bool
    reason: str = ""


class _Recorder:
    """Per-frame samples of the physical state."""

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def add(self, *row: float) -> None:
        self.rows.append(row)

    def columns(self) -> dict[str, np.ndarray]:
        names = ("phi", "omega", "accel", "normal", "torque", "slipping", "capacity", "width", "pos", "cmd")
        data = np.array(self.rows, dtype=float)
        return {name: data[:, i] for i, name in enumerate(names)}


def _jittered(obj: ObjectSpec, spec: TrialSpec, config: SimConfig, rng: np.random.Generator) -> ObjectSpec:
    """The object as grasped this time: tape, a slightly different grip point and surface."""
    p = config.protocol
    base = obj.with_tape() if spec.taped else obj
    scale = 1.0 + p.friction_jitter * rng.standard_normal()
    grip = np.clip(base.grip_to_com_mm + p.grip_point_jitter_mm * rng.standard_normal(), 5.0, base.length_mm / 2 - 1.0)
    return dataclasses.replace(base, mu_static=base.mu_static * scale, mu_kinetic=base.mu_kinetic * scale,
                               grip_to_com_mm=float(grip))


def simulate_trial(spec: TrialSpec, config: SimConfig = SimConfig()) -> SimOutcome:
    """Run one trial of ``spec`` under ``config``; deterministic in ``spec.seed``."""
    rng = np.random.default_rng(spec.seed)
    p = config.protocol
    obj = _jittered(spec.obj, spec, config, rng)
    wrist = math.radians(p.tilt_per_perturb * spec.perturb_deg)
    phi0 = wrist + math.radians(p.tilt_per_approach * spec.approach_deg + p.grasp_jitter_deg * rng.standard_normal())
    sensor = TactileSensorModel(obj, config.tactile, rng)

    f_horizontal = obj.gravity_torque_max_nm / (2.0 * obj.mu_static * sensor.friction_radius_m(obj.gravity_torque_max_nm * 100))
    f_hold = min(p.hold_margin * f_horizontal, config.gripper.force_limit_n)
    params = PivotParams.for_object(obj, friction_radius_m=sensor.friction_radius_m(f_hold))
    stiffness = sensor.press_stiffness_n_per_mm(f_hold)

    def counts_for(force_n: float, *, round_up: bool) -> int:
        c = counts_of(obj.thickness_mm - force_n / stiffness)
        return int(min(max(math.ceil(c) if round_up else math.floor(c), 0), MAX_COUNT))

    hold_counts = counts_for(f_hold, round_up=True)
    f_weight = obj.mass_kg * G_M_S2 / (2.0 * obj.mu_static)  # below this the object slides out
    gripper = SimGripper(config.gripper, object_mm=obj.thickness_mm, press_stiffness=stiffness,
                         start_counts=hold_counts, rng=rng)
    state = PivotState(phi=phi0, phi0=phi0)
    cam_filter = LabelKalman()
    controller: PaperController | None = None
    substeps = max(1, round(config.physics_hz / SAMPLE_RATE_HZ))
    dt = DT_S / substeps
    rec = _Recorder()
    rest_omega = math.radians(p.rest_omega_deg_s)
    events: dict[str, float] = {}
    phase, moved_frame, still_run, reason = "hold", None, 0, ""
    frame = 0
    max_frames = int((p.hold_s + p.start_timeout_s + p.control_timeout_s + 4.0 + p.settle_s) * SAMPLE_RATE_HZ)

    while frame < max_frames:
        t = frame * DT_S
        # -- protocol decisions at the frame rate, on what the rig would know --------------------
        if phase == "hold" and t >= p.hold_s:
            events["loosen_s"] = t
            if spec.protocol is Protocol.ROTATE_TO_STOP:
                share = rng.uniform(*p.rts_open_range)
                keep = p.weight_margin * f_weight  # the experimenter never opens so far the object drops
                gripper.command(counts_for(max(share * f_horizontal, keep), round_up=False), now_s=t)
                phase = "rotate"
            else:
                loosen = p.ag_loosen_margin * params.holding_force(phi0)
                gripper.command(counts_for(min(loosen, f_hold), round_up=True), now_s=t)
                controller = PaperController(goal_deg=spec.goal_deg, start_s=t)
                phase = "control"
        elif phase == "control":
            alpha_cam = cam_filter_state[0]
            action = controller.decide(t_s=t, alpha_deg=alpha_cam, omega_deg_s=cam_filter_state[1])
            timed_out = t - events["loosen_s"] > p.control_timeout_s
            if action is GripAction.CLOSE or timed_out:
                gripper.command(MAX_COUNT, now_s=t)
                events["close_cmd_s"] = t
                still_run = 0
                if timed_out:
                    events["timeout_s"] = t
                phase = "closing"
            elif action is GripAction.OPEN_ONE:
                gripper.command(gripper.command_counts - 1, now_s=t)
        # -- physics between frames ----------------------------------------------------------------
        slipped, accel_sum = False, 0.0
        for i in range(substeps):
            gripper.step(now_s=t + i * dt, dt=dt)
            step(state, params, normal_force=gripper.force_n, dt=dt)
            slipped |= not state.stuck
            accel_sum += state.accel
        n_force = gripper.force_n
        if n_force < f_weight:
            reason = f"dropped at t={t:.2f} s: grip force {n_force:.2f} N cannot carry the weight"
            break
        capacity = 2.0 * params.mu_static * n_force * params.friction_radius
        tau_g = params.gravity_torque * math.cos(state.phi)
        rec.add(state.phi, state.omega, accel_sum / substeps, n_force, state.torque, slipped,
                abs(tau_g) / capacity if capacity > 0 else 10.0, gripper.width_mm,
                gripper.position_counts, gripper.command_counts)
        frame += 1
        # -- what the camera (for the controller) and the experimenter see ------------------------
        z = math.degrees(state.alpha) + config.camera.noise_deg * rng.standard_normal()
        a, w = cam_filter.update(math.radians(z))
        cam_filter_state = (math.degrees(a), math.degrees(w))
        if moved_frame is None and state.alpha > math.radians(0.5):
            moved_frame = frame
        moving = abs(state.omega) > rest_omega
        still_run = 0 if moving or phase == "closing" and t < events["close_cmd_s"] + gripper.latency_s else still_run + 1
        if phase == "rotate" and moved_frame is None and t - events["loosen_s"] > p.start_timeout_s:
            reason = "did not rotate after loosening"
            break
        if phase in ("rotate", "closing") and moved_frame is not None and still_run >= p.rest_frames:
            rest_frame = frame - still_run
            events["rest_s"] = rest_frame * DT_S
            settle_end = rest_frame + int(round(p.settle_s * SAMPLE_RATE_HZ))
            phase = "settle"
            end_frame = settle_end
        if phase == "settle" and frame >= end_frame:
            break
    else:
        reason = "did not come to rest in time"

    if phase != "settle" and not reason:
        reason = "did not come to rest in time"
    return _finish(spec, config, obj, rec, events, phi0, wrist, sensor, rng, reason)


def _finish(spec: TrialSpec, config: SimConfig, obj: ObjectSpec, rec: _Recorder, events: dict[str, float],
            phi0: float, wrist: float, sensor: TactileSensorModel, rng: np.random.Generator, reason: str) -> SimOutcome:
    c = rec.columns()
    n = len(c["phi"])
    phi, omega, accel = c["phi"], c["omega"], c["accel"]
    r = obj.grip_to_com_m
    # Force the object puts on the pads: m·(g − p̈), p the centre of mass about the grip (world frame).
    p_ddot = r * accel[:, None] * np.stack([-np.sin(phi), -np.cos(phi)], 1) + r * omega[:, None] ** 2 * np.stack(
        [-np.cos(phi), np.sin(phi)], 1)
    load_world = obj.mass_kg * (np.array([0.0, -G_M_S2]) - p_ddot)
    cw, sw = math.cos(wrist), math.sin(wrist)
    load_sensor = load_world @ np.array([[cw, -sw], [sw, cw]])  # rotate world → sensor by −ψ
    frames = sensor.frames(ContactRecord(
        normal_n=c["normal"], torque_nm=c["torque"], load_n=load_sensor, omega_rad_s=omega,
        slipping=c["slipping"].astype(bool), capacity_ratio=c["capacity"],
    ))
    alpha_true = np.degrees(phi - phi0)
    alpha_cam = camera.observe(alpha_true, config.camera, rng)
    alpha_lbl, omega_lbl = label_angles(alpha_cam)
    t_s = np.arange(n) * DT_S + rng.uniform(-TIME_JITTER_S, TIME_JITTER_S, n)
    t_s[0] = 0.0
    meta = TrialMeta(
        object_name=obj.name, protocol=spec.protocol, source="sim", goal_deg=spec.goal_deg,
        approach_deg=spec.approach_deg, perturb_deg=spec.perturb_deg, phi0_deg=math.degrees(phi0),
        taped=spec.taped, seed=spec.seed, object=obj.to_json_dict(), config=config.to_json_dict(),
        events={k: round(v, 6) for k, v in events.items()},
    )
    trial = Trial(
        meta=meta, t_s=t_s, tactile=frames, alpha_deg=alpha_lbl, omega_deg_s=omega_lbl,
        gripper_pos=c["pos"], gripper_cmd=c["cmd"], width_mm=c["width"], alpha_cam_deg=alpha_cam,
        alpha_true_deg=alpha_true, omega_true_deg_s=np.degrees(omega),
    )
    return SimOutcome(trial=trial, valid=not reason, reason=reason)
