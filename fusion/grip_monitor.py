"""Does the grip hold the object still? The verdict both fusions take from the gripper and the pads.

Where the grip holds the object, both fusions use a zero-velocity pseudo-measurement and take α
and ω as unmoved since the frame before (:mod:`fusion.state_space`): a grasp that held the object
at the trial's start, with its command and force unchanged, cannot have let it move — unless the
pads show slip. The pads' friction estimates are the sensor's sign of slip: it updates them only
while incipient slip shows. But a grasp near its limit shows incipient slip at rest too (in the
simulator, on 37 of the 299 unseen-object trials' starting holds), and there the network reads
the incipient slip as a slide (up to 27° before anything moved), which a fusion that leaves the
object free then follows. What tells incipient slip from a slide in a grip that did not change is
the torque the pads carry: the object only starts to slide by accelerating, and the pads then carry
less than its gravity torque (in the simulator a slip in the starting hold moved the pads' torque by
4.6 N·mm or more within its first frames, where a still hold's stayed within 2.2 N·mm of its first
frame's). So in the starting hold, a frame whose pads' torque is still within the noise of the
first frame's is held, incipient slip or not; once it has left that band, or the command has
changed, the friction estimates decide alone.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from fusion.dynamics import grip_force, pad_friction_estimate
from fusion.torque import pad_torque

GRIP_FORCE_TOLERANCE = 0.05  # of the starting grip force: below, a loosening; above, its noise (±0.1 N at 3–7 N)
STILL_LABEL_DEG = 1.0  # a starting hold whose labelled α stays within this (deg) did not move: its torque is noise


class GripMonitor:
    """Does the grip hold the object still? While the command is at or above its starting position,
    the measured grip force within ``GRIP_FORCE_TOLERANCE`` of the starting one (which held the
    object) or above it, and the pads' friction estimates as they were a frame before — or, in the
    starting hold, the pads' torque within ``still_torque_nmm`` (N·mm; None: never) of the first
    frame's, as it has been on every frame since (incipient slip, not a slide: module docstring).
    A frame that says nothing new — friction not known, or the driver's repeat of the last frame
    (the same force and friction to the bit) — keeps the last frame's verdict on slip."""

    def __init__(self, still_torque_nmm: float | None = None) -> None:
        self.still_torque_nmm = still_torque_nmm
        self._start: tuple[float, float] | None = None
        self._last: tuple[float, np.ndarray] | None = None  # the last frame's force and friction estimates
        self._slipping = False
        self._first_torque = math.nan
        self._steady = still_torque_nmm is not None  # still the starting hold, its torque in band

    def update(self, *, gripper_cmd: float, normal_n: float, friction: np.ndarray | None = None,
               torque_nmm: float = math.nan) -> bool:
        """One frame's verdict; ``friction``: the pads' friction estimates
        (:func:`fusion.dynamics.pad_friction_estimate`; None or NaN: not known this frame);
        ``torque_nmm``: the pads' torque (:func:`fusion.torque.pad_torque`; NaN: not known, which
        ends the starting hold's torque test). The first frame sets the start and is not held:
        held means still since the frame before."""
        if friction is not None and np.isfinite(friction).all():
            friction = np.array(friction, dtype=float)
            if self._last is not None and normal_n != self._last[0]:  # a new frame, not a repeat
                self._slipping = bool(np.any(friction != self._last[1]))
            self._last = (normal_n, friction)
        if self._start is None:
            self._start, self._first_torque = (gripper_cmd, normal_n), torque_nmm
            return False
        cmd0, n0 = self._start
        self._steady = (self._steady and gripper_cmd == cmd0
                        and abs(torque_nmm - self._first_torque) <= self.still_torque_nmm)  # NaN: False
        return (gripper_cmd >= cmd0 and normal_n >= n0 * (1.0 - GRIP_FORCE_TOLERANCE)
                and (self._steady or not self._slipping))


def held_frames(gripper_cmd: np.ndarray, tactile: np.ndarray, still_torque_nmm: float | None = None) -> np.ndarray:
    """:class:`GripMonitor`'s verdict on each frame of a whole trial (T,; bool), from its gripper
    commands (T,) and tactile frames (T, 142), as the filter reaches them one by one."""
    monitor = GripMonitor(still_torque_nmm)
    return np.array([monitor.update(gripper_cmd=c, normal_n=n, friction=f, torque_nmm=q)
                     for c, n, f, q in zip(gripper_cmd, grip_force(tactile), pad_friction_estimate(tactile),
                                           pad_torque(tactile))], dtype=bool)


def still_hold_torque_spread(trials: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> float | None:
    """The ``still_torque_nmm`` a rig's trials say (N·mm): the largest distance of the pads' torque
    from its first frame's over the starting holds (the frames before the command first changes) of
    ``trials`` — each (gripper commands (T,), tactile frames (T, 142), labelled α (T,; deg)) — whose
    labels stay within ``STILL_LABEL_DEG`` there; None if no trial has such a hold."""
    spreads = []
    for cmd, tactile, alpha_deg in trials:
        cmd = np.asarray(cmd)
        changed = np.flatnonzero(cmd != cmd[0])
        end = int(changed[0]) if len(changed) else len(cmd)
        torque = pad_torque(np.asarray(tactile, dtype=np.float64)[:end])
        if end > 1 and np.all(np.abs(np.asarray(alpha_deg)[:end]) <= STILL_LABEL_DEG) and np.isfinite(torque).all():
            spreads.append(float(np.max(np.abs(torque - torque[0]))))
    return max(spreads) if spreads else None
