"""The simulator's world stepped from outside, one physics step at a time: what stands behind the
simulated devices in hardware-in-the-loop runs.

In data collection and in the simulated closed loop the episode drives itself, frame by frame.
Here whoever owns the jaws — :class:`fusion.hw.robotiq_sim.SimRobotiq`, advancing on a clock as
its registers are touched — calls :meth:`RealtimeWorld.physics_step`; the world moves the jaws (its
``gripper`` is the device's servo) and the object with them. At each 60 Hz frame boundary it
records the truth and the camera as collection does and makes the tactile frame as it happens;
:meth:`RealtimeWorld.frames_since` hands those frames to the simulated sensors. No protocol runs
inside: the rig's loop (:class:`fusion.hw.rig_loop.RigLoop`) holds, loosens and closes.
"""

from __future__ import annotations

import math

import numpy as np

from fusion.data.timing import DT_S, SAMPLE_RATE_HZ
from fusion.sim.config import SimConfig
from fusion.sim.episode import SimOutcome, _Episode, _finish
from fusion.sim.physics import step
from fusion.sim.protocols import TrialSpec


class RealtimeWorld(_Episode):
    """One trial's object, jaws and sensors, advanced by :meth:`physics_step` calls of ``dt`` s.

    ``dropped``: why the object was lost ('' while it is held); ``max_alpha_deg``: how far it has
    turned; ``frame_times_s``: the world time of each tactile frame made so far (s since the world's start).
    """

    def __init__(self, spec: TrialSpec, config: SimConfig = SimConfig()) -> None:
        super().__init__(spec, config)
        self.substeps = max(1, round(config.physics_hz / SAMPLE_RATE_HZ))
        self.dt = DT_S / self.substeps
        self.dropped = ""
        self.max_alpha_deg = 0.0  # the furthest the object has turned (true α, deg)
        self.frame_times_s: list[float] = []
        self._stream = self.sensor.stream()
        self._frames: list[np.ndarray] = []
        self._steps = 0
        self._accel = 0.0
        self._make_frame(0.0)

    def physics_step(self, *, now_s: float, dt: float, jaws_move: bool = True) -> None:
        """Advance jaws (unless a fault froze them) and object by ``dt`` s from ``now_s``; a frame is
        made when the step ends on a frame boundary. ``dt`` must be :attr:`dt`."""
        if not math.isclose(dt, self.dt, rel_tol=1e-9):
            raise ValueError(f"the world steps by {self.dt:.6g} s (its physics rate), got {dt:.6g} s")
        if jaws_move:
            self.gripper.step(now_s=now_s, dt=dt)
        step(self.state, self.params, normal_force=self.gripper.force_n, dt=dt)
        self._accel += self.state.accel
        self._steps += 1
        if self._steps % self.substeps == 0:  # the recorded acceleration is the frame's mean, as in collection
            self.state.accel, self._accel = self._accel / self.substeps, 0.0
            self._make_frame(self._steps * self.dt)

    def frames_since(self, index: int) -> list[tuple[float, np.ndarray]]:
        """(world time s, (142,) frame) of every frame from number ``index`` on."""
        return list(zip(self.frame_times_s[index:], self._frames[index:]))

    def frames(self) -> np.ndarray:
        return np.array(self._frames)

    def finish(self, reason: str, *, extra: dict[str, np.ndarray] | None = None) -> SimOutcome:
        """The trial as recorded so far (truth, camera labels, frames, ``extra`` series per frame)."""
        return _finish(self, reason, extra=extra)

    def _make_frame(self, t: float) -> None:
        self._record()
        self._observe()
        self._frames.append(self._stream.push(self.last_contact())[0])
        self.frame_times_s.append(t)
        self.max_alpha_deg = max(self.max_alpha_deg, math.degrees(self.state.alpha))
        if not self.dropped and self.gripper.force_n < self.f_weight:
            self.dropped = f"dropped at t={t:.2f} s: grip force {self.gripper.force_n:.2f} N cannot carry the weight"
