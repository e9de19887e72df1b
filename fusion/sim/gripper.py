"""The Robotiq 2F-85 as its manual describes it, and the rig's command path in front of it.

Counts as in :mod:`fusion.data.gripper_counts`. A position command travels the rig's software path
(``command_latency_s``: the controller's process, the driver and the bus; zero for a bare device
on a Modbus line), then the gripper's own controller reacts (``reaction_s``). The jaws move with a
trapezoidal speed profile at the speed of the rSP setting (the manual: 20–150 mm/s) and press into
the object through the pads' pillars and the object's own compliance, so the grip force rises as
the jaws advance (:class:`PressModel`: soft while the pillars give, stiff once they have bottomed
out). Where the force reaches the rFR setting's force (20–235 N) the jaws stop: the gripper has
found an object. A one-count step changes the force by the press stiffness × 0.33 mm; nothing else
limits how fast it rises.

The paper gives only the whole close pipeline, ≈ 0.83 s from close command to object at rest,
while its objects start moving right after a loosening. Here a close is the command path, the
rig's close path (``close_path_s``: what the paper's close adds and does not explain; an
assumption, not derived), the gripper's reaction, the jaws pressing in at the rig's speed until
friction brakes the object, and the object's deceleration — the last three about 0.03 s at full
speed (``pivot measure-close`` measures the dead time, ``pivot sim check`` the whole).
"""

from __future__ import annotations

import dataclasses
import heapq
import math

import numpy as np

from fusion.data.gripper_counts import MAX_COUNT, counts_of, width_of

# 2F-85 data sheet: closing speed 20 … 150 mm/s and grip force 20 … 235 N over the 0 … 255 settings.
SPEED_RANGE_MM_S = (20.0, 150.0)
FORCE_RANGE_N = (20.0, 235.0)
RIGID_STIFFNESS_N_PER_MM = 400.0  # the jaws against bottomed-out pads: the fingers' structure and a hard object


@dataclasses.dataclass(frozen=True)
class GripperConfig:
    """The rig's gripper. Command path latency s (mean and spread per trial; 0 for the bare device),
    the gripper's reaction s, jaw speed mm/s and acceleration mm/s² (the rSP setting), force limit N
    (the rFR setting)."""

    command_latency_s: float = 0.1
    command_latency_jitter_s: float = 0.02
    close_path_s: float = 0.7
    close_path_jitter_s: float = 0.06
    reaction_s: float = 0.01
    speed_mm_s: float = 150.0
    accel_mm_s2: float = 4000.0
    force_limit_n: float = 20.0

    def bare_device(self) -> GripperConfig:
        """The same gripper straight on its bus, without the rig's software path in front of it."""
        return dataclasses.replace(self, command_latency_s=0.0, command_latency_jitter_s=0.0, close_path_s=0.0,
                                   close_path_jitter_s=0.0)


@dataclasses.dataclass(frozen=True)
class PressModel:
    """Grip force per jaw (N) against squeeze (mm: how far the jaws are inside the object's
    thickness), as a monotone table: the pads' pillars stiffening as more of them touch, then
    bottoming out, in series with the object's own compliance (:meth:`TactileSensorModel.press_model`).
    """

    squeeze_mm: np.ndarray  # (k,) increasing, from 0
    force_n: np.ndarray  # (k,) increasing, from 0

    @classmethod
    def linear(cls, stiffness: float, *, bottom_out_mm: float,
               object_stiffness: float = RIGID_STIFFNESS_N_PER_MM) -> PressModel:
        """``stiffness`` N/mm up to ``bottom_out_mm`` of squeeze, ``object_stiffness`` beyond (a
        generic object for the bare device)."""
        knee = stiffness * bottom_out_mm
        top = knee + object_stiffness * 100.0
        return cls(squeeze_mm=np.array([0.0, bottom_out_mm, bottom_out_mm + 100.0]), force_n=np.array([0.0, knee, top]))

    def force(self, squeeze_mm: float) -> float:
        if squeeze_mm <= 0.0:
            return 0.0
        return float(np.interp(squeeze_mm, self.squeeze_mm, self.force_n))

    def squeeze(self, force_n: float) -> float:
        """The squeeze (mm) that gives ``force_n``: the inverse of :meth:`force`."""
        return float(np.interp(force_n, self.force_n, self.squeeze_mm))

    def stiffness(self, force_n: float) -> float:
        """dF/d(squeeze) at a grip force, N/mm: the force change of a one-count step is this × 0.33 mm."""
        k = int(np.clip(np.searchsorted(self.force_n, force_n, side="right") - 1, 0, len(self.force_n) - 2))
        return float((self.force_n[k + 1] - self.force_n[k]) / (self.squeeze_mm[k + 1] - self.squeeze_mm[k]))


class SimGripper:
    """The jaws of one trial around an object ``object_mm`` thick (0: none), pressed as ``press``."""

    def __init__(self, config: GripperConfig, *, object_mm: float, press: PressModel, start_counts: int,
                 rng: np.random.Generator) -> None:
        self.config = config
        self._object_mm = object_mm
        self.press = press
        jitter = rng.standard_normal(2)
        self.latency_s = max(0.0, config.command_latency_s + config.command_latency_jitter_s * jitter[0]) + config.reaction_s
        self.close_latency_s = self.latency_s + max(0.0, config.close_path_s + config.close_path_jitter_s * jitter[1])
        self.command_counts = start_counts
        self._target_mm = width_of(start_counts)
        self.width_mm = self._target_mm
        self._speed = 0.0
        self._sent = 0
        self._pending: list[tuple[float, int, int]] = []  # (arrival s, order, counts), a heap
        self._stop: tuple[float, float] = (math.nan, 0.0)  # (force limit N, the width it is reached at mm)

    @property
    def squeeze_mm(self) -> float:
        return self._object_mm - self.width_mm if self._object_mm > 0 else 0.0

    @property
    def force_n(self) -> float:
        """Grip force of each jaw on the object, N."""
        return self.press.force(self.squeeze_mm) if self._object_mm > 0 else 0.0

    @property
    def stalled(self) -> bool:
        """The jaws stopped on the object short of their target (the force limit holds them)."""
        return self._target_mm < self.width_mm and self.force_n >= self.config.force_limit_n * (1 - 1e-9)

    @property
    def position_counts(self) -> int:
        return int(round(min(max(counts_of(self.width_mm), 0.0), MAX_COUNT)))

    def _stop_width(self) -> float:
        """The width (mm) at which the grip reaches the force limit: the jaws cannot pass it."""
        limit = self.config.force_limit_n
        if self._stop[0] != limit:  # the limit follows the rFR setting of the last command
            self._stop = (limit, self._object_mm - self.press.squeeze(limit))
        return self._stop[1]

    def command(self, counts: int, *, now_s: float) -> None:
        """Ask for a position; the servo acts on it ``latency_s`` later (path and reaction), a
        closing one ``close_latency_s`` later."""
        counts = int(min(max(counts, 0), MAX_COUNT))
        delay = self.close_latency_s if counts > self.command_counts else self.latency_s
        self.command_counts = counts
        heapq.heappush(self._pending, (now_s + delay, self._sent, counts))
        self._sent += 1

    def step(self, *, now_s: float, dt: float) -> None:
        while self._pending and self._pending[0][0] <= now_s:  # in order of arrival at the servo
            self._target_mm = width_of(heapq.heappop(self._pending)[2])
        target = max(self._target_mm, self._stop_width()) if self._object_mm > 0 else self._target_mm
        gap = target - self.width_mm
        # Trapezoidal profile: the speed that still lets the jaws stop at the target.
        wanted = math.copysign(min(self.config.speed_mm_s, math.sqrt(2 * self.config.accel_mm_s2 * abs(gap))), gap)
        dv = self.config.accel_mm_s2 * dt
        self._speed = min(max(wanted, self._speed - dv), self._speed + dv)
        move = self._speed * dt
        if abs(move) >= abs(gap) and (move < 0) == (gap < 0):
            self.width_mm, self._speed = target, 0.0
        else:
            self.width_mm += move
