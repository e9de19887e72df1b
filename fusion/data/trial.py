"""One recorded pivoting trial: the in-memory data model shared by the simulator, the rig and the loaders.

A trial is a 60 Hz sequence: time, the 142 tactile channels, the gripper's state, the camera angle and
the filtered labels, plus (simulated trials only) the noise-free truth, and metadata that is enough
to know where it came from. Angles are degrees and velocities °/s here, as in the files.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Any

import numpy as np

from fusion.data.channels import N_CHANNELS

SCHEMA_VERSION = 1


class Protocol(enum.Enum):
    """How the gripper was driven while the trial was recorded (paper, supplementary)."""

    ROTATE_TO_STOP = "rotate-to-stop"
    ANGLE_GOAL = "angle-goal"
    IMPORTED = "imported"  # a published-dataset CSV: the protocol is not recorded there


@dataclasses.dataclass(frozen=True)
class TrialMeta:
    """What a trial file alone must say about its origin (stored as JSON in the Parquet schema).

    ``object`` is the object spec as a plain dict (name, shape, sizes, mass, friction...),
    ``config`` the simulator or rig configuration, ``events`` times in seconds of the protocol's
    milestones (``loosen_s``, ``close_cmd_s``, ``rest_s``) where known.
    """

    object_name: str
    protocol: Protocol
    source: str  # "sim", "rig" or "csv:<file name>"
    goal_deg: float | None = None
    approach_deg: float | None = None
    perturb_deg: float | None = None
    phi0_deg: float | None = None
    taped: bool | None = None
    seed: int | None = None
    object: dict[str, Any] = dataclasses.field(default_factory=dict)
    config: dict[str, Any] = dataclasses.field(default_factory=dict)
    events: dict[str, float] = dataclasses.field(default_factory=dict)
    schema_version: int = SCHEMA_VERSION

    def to_json_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["protocol"] = self.protocol.value
        return d

    @classmethod
    def from_json_dict(cls, d: dict[str, Any]) -> TrialMeta:
        known = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: v for k, v in d.items() if k in known}
        kwargs["protocol"] = Protocol(kwargs["protocol"])
        return cls(**kwargs)


@dataclasses.dataclass(frozen=True)
class Trial:
    """A 60 Hz trial of ``n`` samples. Arrays are float64 with shape (n,) unless noted.

    tactile: (n, 142) in the order of :mod:`fusion.data.channels`.
    gripper_pos, gripper_cmd: counts (0 open 85 mm … 255 closed); width_mm: jaw opening, mm.
    alpha_cam_deg: raw camera angle relative to the first frame; alpha_deg/omega_deg_s: labels after
    the paper's label filter; alpha_true_deg/omega_true_deg_s: noise-free truth (simulator only).
    Gripper and camera fields are None where the source did not record them (published CSVs).
    """

    meta: TrialMeta
    t_s: np.ndarray
    tactile: np.ndarray
    alpha_deg: np.ndarray
    omega_deg_s: np.ndarray
    gripper_pos: np.ndarray | None = None
    gripper_cmd: np.ndarray | None = None
    width_mm: np.ndarray | None = None
    alpha_cam_deg: np.ndarray | None = None
    alpha_true_deg: np.ndarray | None = None
    omega_true_deg_s: np.ndarray | None = None
    extra: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.t_s)
        if self.tactile.shape != (n, N_CHANNELS):
            raise ValueError(f"tactile must have shape ({n}, {N_CHANNELS}), got {self.tactile.shape}")
        for name, col in self.series().items():
            if col.shape != (n,):
                raise ValueError(f"{name} must have shape ({n},), got {col.shape}")

    @property
    def n_samples(self) -> int:
        return len(self.t_s)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if self.n_samples else 0.0

    def series(self) -> dict[str, np.ndarray]:
        """The per-sample scalar columns that are present, by their file column name."""
        cols = {
            name: getattr(self, name)
            for name in SERIES_COLUMNS
            if getattr(self, name) is not None
        }
        cols.update({f"extra_{k}": v for k, v in self.extra.items()})
        return cols

    def relative_labels(self) -> tuple[np.ndarray, np.ndarray]:
        """(α, ω) labels with α taken relative to the first sample, as the paper's loader did. Its
        loader also subtracted the first ω from the whole trial; we keep ω as labelled: the label
        filter's first ω is its start-up transient (up to 19 °/s on simulated trials, 1 °/s median),
        and subtracting it would put that offset on every frame, the object at rest included."""
        return self.alpha_deg - self.alpha_deg[0], self.omega_deg_s


SERIES_COLUMNS = (
    "t_s",
    "gripper_pos",
    "gripper_cmd",
    "width_mm",
    "alpha_cam_deg",
    "alpha_deg",
    "omega_deg_s",
    "alpha_true_deg",
    "omega_true_deg_s",
)
REQUIRED_SERIES = ("t_s", "alpha_deg", "omega_deg_s")
