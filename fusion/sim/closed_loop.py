"""The closed loop in the simulator: a controller with its estimator in the loop drives the jaws.

The Angle-Goal trial as the rig would run it: the same hold, loosening and physics as data
collection, but each 60 Hz tactile frame is generated as it happens (the contact depends on
what the controller did with the frames before) and goes to a :class:`ControlLoop`, whose
position commands reach the simulated gripper. The controller sees the frame, its own command
and φ0 as the arm knows it (the wrist tilt and the nominal grasp, not the grasp's jitter); the
physics' truth reaches only the oracle estimator, and the score.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from fusion.control.loop import LoopFactory, Tick
from fusion.control.paper_policy import GripAction
from fusion.control.rest_forecast import RestForecast
from fusion.control.risk_aware import RiskAwareParams
from fusion.data.gripper_counts import MAX_COUNT
from fusion.data.trial import Protocol
from fusion.sim.config import SimConfig
from fusion.sim.episode import MOVED_DEG, SimOutcome, _Episode, _finish
from fusion.sim.protocols import TrialSpec

OVERSHOOT_EPSILON_DEG = RiskAwareParams.epsilon_deg  # past goal + this is an overshoot: both controllers' ε


@dataclasses.dataclass(frozen=True)
class ClosedLoopOutcome:
    """One closed-loop pivot: the trial (with the controller's estimates as extra series), where
    the object came to rest (true α, deg) against the goal, and whether it failed (dropped,
    timed out, never settled, or the grasp could not hold it still even fully closed: ``reason``)."""

    outcome: SimOutcome
    rest_deg: float
    goal_deg: float
    failed: bool
    reason: str
    creeps: int
    brakes: int  # the policy's one-count re-closes while the object slid
    tick_s: tuple[float, ...] = ()  # the controller's time per frame (estimate + decision; on the HIL path the whole tick), s
    missed_ticks: int = 0  # ticks whose deadline passed (the HIL path's real-time loop)
    stopped_by: str | None = None  # the watchdog that ended the trial (the HIL path's rig loop): a fault, not a miss
    forecast: RestForecast | None = None  # the policy's rest forecast at its last close, where it has one

    @property
    def overshot(self) -> bool:
        """Came to rest beyond goal + ε (the controllers' tolerance): the one miss no creep can undo."""
        return self.rest_deg > self.goal_deg + OVERSHOOT_EPSILON_DEG

    @property
    def te_deg(self) -> float:
        """Target error |α at rest − goal| (deg), from the truth."""
        return abs(self.rest_deg - self.goal_deg)


class _ClosedLoopEpisode(_Episode):
    def __init__(self, spec: TrialSpec, config: SimConfig, make_loop: LoopFactory) -> None:
        super().__init__(spec, config)
        self.loop = make_loop(self.arm_phi0, spec.goal_deg, config.protocol.hold_s)
        self._stream = self.sensor.stream()
        self._frames: list[np.ndarray] = []
        self._command: int | None = None
        self._closes = False  # this frame's tick decided to close
        self.cannot_hold = ""  # why the grasp could not hold the object before control began, if it could not

    def _on_frame(self, t: float, phase: str) -> None:
        frame = self._stream.push(self.last_contact())[0]
        self._frames.append(frame)
        truth = (math.degrees(self.state.alpha), math.degrees(self.state.omega))
        self._command = self.loop.tick(t_s=t, frame=frame, gripper_cmd=self.gripper.command_counts,
                                       control=phase == "control", oracle=truth)
        self._closes = self.loop.ticks[-1].action is GripAction.CLOSE

    def frames(self) -> np.ndarray:
        return np.array(self._frames)

    def _loosen(self, t: float) -> str:
        self.events["loosen_s"] = t
        turned = math.degrees(self.state.alpha)
        if self.gripper.command_counts >= MAX_COUNT and turned > MOVED_DEG:
            self.cannot_hold = (f"{self.obj.name} slid {turned:.1f}° during the hold with the jaws fully closed "
                                f"({MAX_COUNT} counts: {self.gripper.force_n:.2f} N per jaw, the hold is set for "
                                f"{self.f_hold:.2f} N): the gripper cannot hold it still, so no controller can stop "
                                "it; try a thicker or stiffer object")
        self.gripper.command(self.angle_goal_loosen_counts(), now_s=t)
        return "control"

    def _control(self, t: float, alpha_deg: float, omega_deg_s: float) -> str:
        timed_out = t - self.events["loosen_s"] > self.config.protocol.control_timeout_s
        if self._command is not None:
            self.gripper.command(self._command, now_s=t)
        # The close command is the controller's close, whether or not the jaws were already fully closed.
        if self._closes:
            self.events["close_cmd_s"] = t
        if timed_out:
            self.gripper.command(MAX_COUNT, now_s=t)
            self.events["close_cmd_s"] = self.events["timeout_s"] = t
            return "closing"
        if not self.loop.finished:
            return "control"
        if "close_cmd_s" not in self.events:
            raise ValueError(f"the {type(self.loop.policy).__name__} finished at t={t:.3f} s without ever closing; "
                             "a policy must return GripAction.CLOSE before it sets `finished`")
        return "closing"


def tick_series(ticks: Sequence[Tick], index: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The controller's estimates as the trial's extra per-frame series. ``index``: which tick each
    frame shows, where ticks and frames are not one to one (the real-time loop); default one each."""
    ticks = list(ticks) if index is None else [ticks[i] for i in index]
    est_alpha = np.array([k.alpha_deg for k in ticks])
    predicted = np.array([k.predicted_rest_deg for k in ticks])
    spread = np.array([k.predicted_rest_std_deg for k in ticks])
    est_alpha_std = np.array([k.alpha_std_deg for k in ticks])
    extra = {
        "est_alpha_deg": est_alpha,
        "est_alpha_std_deg": est_alpha_std,
        "est_omega_deg_s": np.array([k.omega_deg_s for k in ticks]),
        # where the controller expected the object to stop (before it decides: where it is)
        "predicted_rest_deg": np.where(np.isfinite(predicted), predicted, est_alpha),
        # and how sure (where the policy has no forecast: the estimate's own σ_α)
        "predicted_rest_std_deg": np.where(np.isfinite(spread), spread, est_alpha_std),
        "action_close": np.array([k.action is GripAction.CLOSE for k in ticks], dtype=float),
    }
    network = np.array([k.network_alpha_deg for k in ticks])
    if np.isfinite(network).all():  # a fused estimator ran its network on every frame
        extra["network_alpha_deg"] = network
    return extra


def simulate_closed_loop(spec: TrialSpec, make_loop: LoopFactory, config: SimConfig = SimConfig()) -> ClosedLoopOutcome:
    """One closed-loop Angle-Goal pivot of ``spec`` (its goal, object, approach, seed)."""
    if spec.protocol is not Protocol.ANGLE_GOAL or spec.goal_deg is None:
        raise ValueError("the closed loop runs Angle-Goal trials with a goal")
    episode = _ClosedLoopEpisode(spec, config, make_loop)
    reason = episode.run()
    reason = episode.cannot_hold or reason  # the grasp's failure is the cause, whatever followed it
    if not reason and "timeout_s" in episode.events:
        reason = f"timed out after {config.protocol.control_timeout_s:.0f} s without the controller finishing"
    extra = tick_series(episode.loop.ticks)
    outcome = _finish(episode, reason, extra=extra)
    return ClosedLoopOutcome(outcome=outcome, rest_deg=float(outcome.trial.alpha_true_deg[-1]), goal_deg=spec.goal_deg,
                             failed=bool(reason), reason=reason, creeps=episode.loop.policy.creeps,
                             brakes=episode.loop.policy.brakes,
                             tick_s=tuple(episode.loop.tick_s), forecast=episode.loop.close_forecast)
