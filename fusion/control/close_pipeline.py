"""The gripper's close pipeline as the stopping rule must know it, measured from recorded trials.

After a close command the grip force stays where it was for a dead time (the rig's close path,
the servo's reaction), then rises as the jaws press in (the pads' stiffness times the jaw speed)
until it reaches the gripper's force setting; the object decelerates meanwhile. The paper lumps all
of it into one delay d = 0.83 s. We measure the numbers from Angle-Goal trials (simulated, or logged on the rig) in the measured-force units
the dynamics prior uses (the pads' mean gfZ, N), never assume them in code.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from fusion.data.timing import DT_S
from fusion.data.trial import Trial
from fusion.dynamics import grip_force
from fusion.noise import MAD_TO_STD

RISE_THRESHOLD_N = 0.3  # the force has risen once it is this far above its level at the command
PRE_COMMAND_SAMPLES = 6  # the force level at the command: the median of this many samples before it
RISE_FIT_N = 1.5  # the rise rate is fitted over this much rise
PLATEAU_AFTER_S = 0.5  # the force's plateau: its median this long after the rise began, to the trial's end
REST_MARGIN_S = 0.5


@dataclasses.dataclass(frozen=True)
class ClosePipeline:
    """dead_time_s: close command → grip force rising; force_rate_n_s: its rise (N/s of measured
    force); close_to_rest_s: close command → object at rest (the paper's d, for reference and for
    the paper's controller); force_limit_n: where the force stops rising (the gripper's force
    setting, N of measured force; files from before it was measured have none: no limit);
    n_trials: how many were measured. Each is the median over the trials; the dead time and the
    rate also carry their spread from close to close (robust std: 1.4826 × MAD; files from before
    it was measured have none: 0), which the rest forecast samples."""

    dead_time_s: float
    force_rate_n_s: float
    close_to_rest_s: float
    n_trials: int = 0
    force_limit_n: float = math.inf
    dead_time_std_s: float = 0.0
    force_rate_std_n_s: float = 0.0

    def force_after_close(self, normal_now_n: float, n_steps: int, *, dead_time_s: np.ndarray | float | None = None,
                          force_rate_n_s: np.ndarray | float | None = None) -> np.ndarray:
        """Measured grip force (N) during each of the next ``n_steps`` samples (its mid-sample value)
        if the close went out now: the prior's input, held through each sample. (n_steps,) at the
        median dead time and rate; (m, n_steps) for m given dead times (s) and rates (N/s)."""
        dead = self.dead_time_s if dead_time_s is None else np.asarray(dead_time_s, dtype=float)[..., None]
        rate = self.force_rate_n_s if force_rate_n_s is None else np.asarray(force_rate_n_s, dtype=float)[..., None]
        t = (np.arange(n_steps) + 0.5) * DT_S
        rising = normal_now_n + np.clip(t - dead, 0.0, None) * np.maximum(rate, 0.0)
        return np.minimum(rising, max(self.force_limit_n, normal_now_n))

    @property
    def horizon_steps(self) -> int:
        """Samples a stopping prediction must look ahead: the measured close → rest time and
        half a second more for a fast object."""
        return int(np.ceil((self.close_to_rest_s + REST_MARGIN_S) / DT_S))

    def to_json_dict(self) -> dict[str, Any]:
        return {"kind": "close_pipeline", **dataclasses.asdict(self)}

    @classmethod
    def from_json_dict(cls, d: dict[str, Any]) -> ClosePipeline:
        if d.get("kind") != "close_pipeline":
            raise ValueError("not a close-pipeline file (its 'kind' is not 'close_pipeline'); "
                             "write one with `pivot control calibrate --data DIR --out FILE`")
        return cls(**{k: v for k, v in d.items() if k != "kind"})

    def save(self, path: Path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_json_dict(), indent=2) + "\n")
        return path

    @classmethod
    def load(cls, path: Path) -> ClosePipeline:
        try:
            return cls.from_json_dict(json.loads(Path(path).read_text()))
        except FileNotFoundError:
            raise FileNotFoundError(f"no close-pipeline file at {path}; measure one with "
                                    "`pivot control calibrate --data DIR --out FILE`") from None


def default_pipeline_path() -> Path:
    """The simulator's close pipeline, measured by ``pivot control calibrate`` and bundled."""
    return Path(__file__).with_name("sim_close_pipeline.json")


def _one(trial: Trial) -> tuple[float, float, float, float] | None:
    """(dead time, rise rate, close→rest, plateau force) of one trial, or None if it has no clean close."""
    events = trial.meta.events
    if "close_cmd_s" not in events or "rest_s" not in events:
        return None
    force = grip_force(trial.tactile)
    k0 = int(np.searchsorted(trial.t_s, events["close_cmd_s"]))
    if k0 < PRE_COMMAND_SAMPLES:
        return None
    level = float(np.median(force[k0 - PRE_COMMAND_SAMPLES:k0]))
    after = force[k0:] - level
    risen = np.flatnonzero(after > RISE_THRESHOLD_N)
    if not len(risen):
        return None
    top = np.flatnonzero(after[risen[0]:] > RISE_FIT_N)
    if not len(top) or risen[0] == 0:
        return None
    # From the last sample at the level to the first past RISE_FIT_N: a fast rise spans two samples.
    seg = np.arange(risen[0] - 1, risen[0] + top[0] + 1)
    slope, intercept = np.polyfit(seg * DT_S, after[seg], 1)
    plateau = after[risen[0] + int(PLATEAU_AFTER_S / DT_S):]
    if slope <= 0 or not len(plateau):
        return None
    # The rise began where the fitted line leaves the pre-command level.
    return (max(-intercept / slope, 0.0), float(slope), events["rest_s"] - events["close_cmd_s"],
            level + float(np.median(plateau)))


def measure(trials: Iterable[Trial]) -> ClosePipeline:
    """The median pipeline, and the spread of its dead time and rate, over the trials that have a
    close command and a rest time."""
    rows = np.array([r for r in (_one(t) for t in trials) if r is not None])
    if len(rows) < 3:
        raise ValueError(f"measuring the close pipeline needs at least 3 Angle-Goal trials with a close command "
                         f"and a rest time (events close_cmd_s, rest_s), got {len(rows)}")
    median = np.median(rows, axis=0)
    dead_std, rate_std = MAD_TO_STD * np.median(np.abs(rows[:, :2] - median[:2]), axis=0)
    dead, rate, rest, limit = median
    return ClosePipeline(dead_time_s=float(dead), force_rate_n_s=float(rate), close_to_rest_s=float(rest),
                         n_trials=len(rows), force_limit_n=float(limit), dead_time_std_s=float(dead_std),
                         force_rate_std_n_s=float(rate_std))
