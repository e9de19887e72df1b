"""The paper's grip controller (Algorithm 1), with the paper's parameters.

While the forward prediction α_F = α + d·ω (d the close delay) has not reached the goal:
if ω < ω_min and more than t_wait has passed since the last opening, open by one count.
Then close fully. Degrees and seconds, as in the paper's table.

The paper writes the loop condition as |α_F − goal| > ε. Read literally, a controller whose α_F
jumps past the ±ε window between two 60 Hz samples (at slip onset ω steps from 0 to tens of °/s,
so d·ω alone exceeds a 15° goal) would never close, and would open until the object dropped. The
paper's text says the gripper closes "once the object reaches the target angle", forward-predicted;
the object only falls, so we close once α_F ≥ goal − ε.
"""

from __future__ import annotations

import dataclasses
import enum


class GripAction(enum.Enum):
    """What a policy asks of the gripper this frame (the loop turns it into a position command)."""

    HOLD = "hold"  # keep the command
    OPEN_ONE = "open-one"  # one count wider
    CLOSE = "close"  # fully closed
    REOPEN = "reopen"  # back to the last opening command, after a close (creeping on)
    BRAKE = "brake"  # one count tighter while the object slides: it slows, a close's dead time later


@dataclasses.dataclass(frozen=True)
class PaperControllerParams:
    epsilon_deg: float = 1.0
    omega_min_deg_s: float = 20.0
    t_wait_s: float = 0.75
    delay_s: float = 0.83


class PaperController:
    """Algorithm 1 as a per-sample decision; ``decide`` is called once per estimate."""

    def __init__(self, *, goal_deg: float, params: PaperControllerParams = PaperControllerParams(), start_s: float) -> None:
        self.goal_deg = goal_deg
        self.params = params
        self._last_open_s = start_s

    def decide(self, *, t_s: float, alpha_deg: float, omega_deg_s: float) -> GripAction:
        p = self.params
        if alpha_deg + p.delay_s * omega_deg_s >= self.goal_deg - p.epsilon_deg:
            return GripAction.CLOSE
        if omega_deg_s < p.omega_min_deg_s and t_s - self._last_open_s > p.t_wait_s:
            self._last_open_s = t_s
            return GripAction.OPEN_ONE
        return GripAction.HOLD
