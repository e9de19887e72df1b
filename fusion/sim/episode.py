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
from fusion.data.gripper_counts import MAX_COUNT, counts_of
from fusion.data.labels import LabelKalman, label_angles
from fusion.data.timing import DT_S, SAMPLE_RATE_HZ
from fusion.data.trial import Protocol, Trial, TrialMeta
from fusion.sim.camera import SideCamera
from fusion.sim.config import SimConfig
from fusion.sim.gripper import FORCE_RANGE_N, SimGripper
from fusion.sim.objects import G_M_S2, ObjectSpec
from fusion.sim.physics import PivotParams, PivotState, step
from fusion.sim.protocols import TrialSpec
from fusion.sim.tactile import ContactRecord, TactileSensorModel

TIME_JITTER_S = 0.0015
MOVED_DEG = 0.5  # the object has moved once it has turned this far from the grasp


@dataclasses.dataclass(frozen=True)
class SimOutcome:
    """A simulated trial, or why it is not a valid one (the paper filtered such sequences too)."""

    trial: Trial
    valid: bool
    reason: str = ""


class _Recorder:
    """Per-frame samples of the physical state."""

    NAMES = ("phi", "omega", "accel", "normal", "torque", "slipping", "capacity", "width", "pos", "cmd")

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def add(self, *row: float) -> None:
        self.rows.append(row)

    def columns(self) -> dict[str, np.ndarray]:
        data = np.array(self.rows, dtype=float)
        return {name: data[:, i] for i, name in enumerate(self.NAMES)}

    def last(self) -> dict[str, float]:
        """The newest sample, by name."""
        return dict(zip(self.NAMES, self.rows[-1]))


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
    episode = _Episode(spec, config)
    reason = episode.run()
    return _finish(episode, reason)


class _Episode:
    """One trial's world (object, jaws, sensor, camera) and the protocol driving it."""

    def __init__(self, spec: TrialSpec, config: SimConfig) -> None:
        self.spec, self.config = spec, config
        self.rng = rng = np.random.default_rng(spec.seed)
        p = config.protocol
        self.obj = obj = _jittered(spec.obj, spec, config, rng)
        self.wrist = math.radians(p.tilt_per_perturb * spec.perturb_deg)
        grasp = math.radians(p.tilt_per_approach * spec.approach_deg + p.grasp_jitter_deg * rng.standard_normal())
        self.phi0 = self.wrist + grasp
        self.sensor = TactileSensorModel(obj, config.tactile, rng)
        # The experimenter sets the widths by hand per object (the paper: "manually chosen"), so
        # they follow the object as listed, not this grasp's friction and grip point.
        self.nominal = spec.obj.with_tape() if spec.taped else spec.obj
        # F_h: the per-jaw force that just holds the object horizontal; the hold width grips above it.
        gripper = config.gripper
        self.f_horizontal = self._force_to_hold(gripper.force_limit_n)
        needed = p.hold_margin * self.f_horizontal
        if p.force_per_object and needed > gripper.force_limit_n:
            gripper = dataclasses.replace(gripper, force_limit_n=min(needed, FORCE_RANGE_N[1]))
            self.f_horizontal = self._force_to_hold(gripper.force_limit_n)
        self.f_hold = min(p.hold_margin * self.f_horizontal, gripper.force_limit_n)
        self.f_weight = obj.mass_kg * G_M_S2 / (2.0 * obj.mu_static)  # below this it slides out
        rho = self.sensor.friction_radius_m(self.f_hold)
        self.params = PivotParams.for_object(obj, friction_radius_m=rho, friction=config.friction.for_grasp(rng))
        self.press = self.sensor.press_model()
        self.gripper = SimGripper(gripper, object_mm=obj.thickness_mm, press=self.press,
                                  start_counts=self._counts_for(self.f_hold), rng=rng)
        self.state = PivotState(phi=self.phi0, phi0=self.phi0,
                                torque=self.params.gravity_torque * math.cos(self.phi0))  # held still
        self.camera = SideCamera(config.camera, rng)
        self.camera_filter = LabelKalman()
        self.controller: PaperController | None = None
        self.rec = _Recorder()
        self.cam_deg: list[float] = []
        self.events: dict[str, float] = {}

    @property
    def arm_phi0(self) -> float:
        """φ0 as the arm knows it (rad): the wrist tilt and the nominal grasp, not the grasp's jitter."""
        p = self.config.protocol
        return self.wrist + math.radians(p.tilt_per_approach * self.spec.approach_deg)

    def angle_goal_loosen_counts(self) -> int:
        """Where the Angle-Goal protocol loosens the jaws to (counts): near holding at φ0, for the
        object as listed at the arm's φ0. This grasp's friction and grip point differ, so some
        grasps hold there (the controller opens on) and some slip at once."""
        nominal = PivotParams.for_object(self.nominal, friction_radius_m=self.params.friction_radius,
                                         friction=self.config.friction)
        loosen = self.config.protocol.ag_loosen_margin * nominal.holding_force(self.arm_phi0)
        return self._counts_for(min(loosen, self.f_hold))

    def last_contact(self) -> ContactRecord:
        """The contact record of the newest recorded sample (what the pads feel now)."""
        last = self.rec.last()
        return self.contact(*(np.array([last[k]]) for k in ("phi", "omega", "accel", "normal", "torque",
                                                            "slipping", "capacity")))

    def _force_to_hold(self, force_limit_n: float) -> float:
        """F_h (N per jaw): the force that just holds the listed object horizontal, with the pads' friction
        radius at the force limit ``force_limit_n`` (N)."""
        rho = self.sensor.friction_radius_m(force_limit_n)
        return self.nominal.gravity_torque_max_nm / (2.0 * self.nominal.mu_static * rho)

    def _counts_for(self, force_n: float) -> int:
        """The widest jaw position (counts) that still grips with at least ``force_n``."""
        c = counts_of(self.obj.thickness_mm - self.press.squeeze(force_n))
        return int(min(max(math.ceil(c), 0), MAX_COUNT))

    def run(self) -> str:
        """Simulate to the end of the protocol; returns why the trial is invalid, or ''."""
        p = self.config.protocol
        substeps = max(1, round(self.config.physics_hz / SAMPLE_RATE_HZ))
        rest_omega = math.radians(p.rest_omega_deg_s)
        phase, moved, still, end_frame = "hold", False, 0, None
        max_frames = int((p.hold_s + p.start_timeout_s + p.control_timeout_s + 4.0 + p.settle_s) * SAMPLE_RATE_HZ)
        for frame in range(max_frames):
            t = frame * DT_S
            self._record()
            alpha_cam, omega_cam = self._observe()
            self._on_frame(t, phase)
            if phase == "hold" and t >= p.hold_s:
                phase = self._loosen(t)
            elif phase == "control":
                phase = self._control(t, alpha_cam, omega_cam)
            if self.gripper.force_n < self.f_weight:
                return f"dropped at t={t:.2f} s: grip force {self.gripper.force_n:.2f} N cannot carry the weight"
            # The experimenter waits for rest: `still` counts frames slower than rest_omega, once the
            # object has moved (and, after a close command, once the jaws can have acted).
            moved |= self.state.alpha > math.radians(MOVED_DEG)
            acting = phase != "closing" or t >= self.events["close_cmd_s"] + self.gripper.close_latency_s
            still = still + 1 if abs(self.state.omega) <= rest_omega and acting else 0
            if phase == "rotate" and not moved and t - self.events["loosen_s"] > p.start_timeout_s:
                return "did not rotate after loosening"
            if phase in ("rotate", "closing") and moved and still >= p.rest_frames:
                rest_frame = frame + 1 - still
                self.events["rest_s"] = rest_frame * DT_S
                end_frame = rest_frame + int(round(p.settle_s * SAMPLE_RATE_HZ))
                phase = "settle"
            if phase == "settle" and frame + 1 >= end_frame:
                return ""
            self._advance(t, substeps)
        return "did not come to rest in time"

    def _record(self) -> None:
        s, g = self.state, self.gripper
        n = g.force_n
        capacity = 2.0 * self.params.mu_static * n * self.params.friction_radius
        tau_g = self.params.gravity_torque * math.cos(s.phi)
        ratio = abs(tau_g) / capacity if capacity > 0 else 10.0
        self.rec.add(s.phi, s.omega, s.accel, n, s.torque, not s.stuck, ratio, g.width_mm, g.position_counts,
                     g.command_counts)

    def _on_frame(self, t: float, phase: str) -> None:
        """Called once per frame after recording it, before the protocol acts (the closed loop's hook)."""

    def frames(self) -> np.ndarray:
        """The trial's (n, 142) tactile frames, from the recorded contact."""
        c = self.rec.columns()
        return self.sensor.frames(self.contact(c["phi"], c["omega"], c["accel"], c["normal"], c["torque"],
                                               c["slipping"], c["capacity"]))

    def contact(self, phi, omega, accel, normal, torque, slipping, capacity) -> ContactRecord:
        """The contact record of physics samples (arrays (n,)): what the pads feel."""
        phi, omega, accel = (np.asarray(v, dtype=float) for v in (phi, omega, accel))
        r = self.obj.grip_to_com_m
        # Force the object puts on the pads: m·(g − p̈), p the centre of mass about the grip (world frame).
        p_ddot = r * accel[:, None] * np.stack([-np.sin(phi), -np.cos(phi)], 1) + r * omega[:, None] ** 2 * np.stack(
            [-np.cos(phi), np.sin(phi)], 1)
        load_world = self.obj.mass_kg * (np.array([0.0, -G_M_S2]) - p_ddot)
        cw, sw = math.cos(self.wrist), math.sin(self.wrist)
        load_sensor = load_world @ np.array([[cw, -sw], [sw, cw]])  # rotate world → sensor by −ψ
        return ContactRecord(normal_n=np.asarray(normal, dtype=float), torque_nm=np.asarray(torque, dtype=float),
                             load_n=load_sensor, omega_rad_s=omega, slipping=np.asarray(slipping).astype(bool),
                             capacity_ratio=np.asarray(capacity, dtype=float))

    def _observe(self) -> tuple[float, float]:
        """The camera frame, and the causally filtered (α deg, ω deg/s) a collection script would see."""
        self.cam_deg.append(self.camera.measure(math.degrees(self.state.alpha)))
        angle, rate = self.camera_filter.update(math.radians(self.cam_deg[-1] - self.cam_deg[0]))
        return math.degrees(angle), math.degrees(rate)

    def _loosen(self, t: float) -> str:
        p = self.config.protocol
        self.events["loosen_s"] = t
        if self.spec.protocol is Protocol.ROTATE_TO_STOP:
            share = self.rng.uniform(*p.rts_open_range)
            keep = p.weight_margin * self.f_weight  # the experimenter never opens so far it drops
            self.gripper.command(self._counts_for(max(share * self.f_horizontal, keep)), now_s=t)
            return "rotate"
        self.gripper.command(self.angle_goal_loosen_counts(), now_s=t)
        self.controller = PaperController(goal_deg=self.spec.goal_deg, start_s=t)
        return "control"

    def _control(self, t: float, alpha_deg: float, omega_deg_s: float) -> str:
        action = self.controller.decide(t_s=t, alpha_deg=alpha_deg, omega_deg_s=omega_deg_s)
        timed_out = t - self.events["loosen_s"] > self.config.protocol.control_timeout_s
        if action is GripAction.CLOSE or timed_out:
            self.gripper.command(MAX_COUNT, now_s=t)
            self.events["close_cmd_s"] = t
            if timed_out:
                self.events["timeout_s"] = t
            return "closing"
        if action is GripAction.OPEN_ONE:
            self.gripper.command(self.gripper.command_counts - 1, now_s=t)
        return "control"

    def _advance(self, t: float, substeps: int) -> None:
        """Physics and jaws from t to t + one frame; the recorded acceleration is the frame's mean."""
        dt = DT_S / substeps
        accel = 0.0
        for i in range(substeps):
            self.gripper.step(now_s=t + i * dt, dt=dt)
            step(self.state, self.params, normal_force=self.gripper.force_n, dt=dt)
            accel += self.state.accel
        self.state.accel = accel / substeps


def _finish(ep: _Episode, reason: str, *, extra: dict[str, np.ndarray] | None = None) -> SimOutcome:
    """Turn the recorded physics into a Trial: tactile frames, camera angles, labels, metadata
    (and ``extra`` per-frame series, e.g. a controller's estimates)."""
    spec, config, obj, rng = ep.spec, ep.config, ep.obj, ep.rng
    c = ep.rec.columns()
    n = len(c["phi"])
    phi, omega = c["phi"], c["omega"]
    frames = ep.frames()
    alpha_true = np.degrees(phi - ep.phi0)
    alpha_cam = np.array(ep.cam_deg) - ep.cam_deg[0]
    alpha_lbl, omega_lbl = label_angles(alpha_cam)
    t_s = np.arange(n) * DT_S + rng.uniform(-TIME_JITTER_S, TIME_JITTER_S, n)
    t_s[0] = 0.0
    meta = TrialMeta(
        object_name=obj.name, protocol=spec.protocol, source="sim", goal_deg=spec.goal_deg,
        approach_deg=spec.approach_deg, perturb_deg=spec.perturb_deg, phi0_deg=math.degrees(ep.phi0),
        taped=spec.taped, seed=spec.seed, object=obj.to_json_dict(),
        config=dataclasses.replace(config, gripper=ep.gripper.config).to_json_dict(),  # its force setting
        events={k: round(v, 6) for k, v in ep.events.items()},
    )
    trial = Trial(
        meta=meta, t_s=t_s, tactile=frames, alpha_deg=alpha_lbl, omega_deg_s=omega_lbl,
        gripper_pos=c["pos"], gripper_cmd=c["cmd"], width_mm=c["width"], alpha_cam_deg=alpha_cam,
        alpha_true_deg=alpha_true, omega_true_deg_s=np.degrees(omega), extra=dict(extra or {}),
    )
    return SimOutcome(trial=trial, valid=not reason, reason=reason)
