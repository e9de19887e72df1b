"""Trials as sequences of arrays (what the network, the fusions and their studies read), and the
paper's splits.

Labels are taken relative to each trial's first sample (as the paper's loader did). A split names what is held out: ``random`` (20 % of trials),
``object:NAME[,NAME...]`` (train on the other objects), ``class:box`` / ``class:cylinder`` (test on that
class, train on the other).
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fusion.data.dataset import iter_trials, trial_paths
from fusion.data.trial import Trial
from fusion.data.trialfile import sample_count

RANDOM_TEST_SHARE = 0.2


@dataclasses.dataclass(frozen=True)
class TrialSequence:
    """One trial as arrays: frames (T, 142) float32, α (deg, relative), ω (deg/s), its object and
    class; and, where recorded, the gripper command (counts) and the initial tilt φ0 (rad) that
    the dynamics prior needs, and the noise-free truth (simulated trials: deg, deg/s, relative)
    against which consistency is measured."""

    name: str
    object_name: str
    shape: str
    frames: np.ndarray
    alpha_deg: np.ndarray
    omega_deg_s: np.ndarray
    gripper_cmd: np.ndarray | None = None
    phi0_rad: float | None = None
    alpha_true_deg: np.ndarray | None = None
    omega_true_deg_s: np.ndarray | None = None

    @classmethod
    def from_trial(cls, trial: Trial, name: str) -> TrialSequence:
        alpha, omega = trial.relative_labels()
        phi0 = None if trial.meta.phi0_deg is None else float(np.radians(trial.meta.phi0_deg))
        return cls(name=name, object_name=trial.meta.object_name, shape=str(trial.meta.object.get("shape", "")),
                   frames=trial.tactile.astype(np.float32), alpha_deg=alpha, omega_deg_s=omega,
                   gripper_cmd=trial.gripper_cmd, phi0_rad=phi0,
                   alpha_true_deg=None if trial.alpha_true_deg is None else trial.alpha_true_deg - trial.alpha_true_deg[0],
                   omega_true_deg_s=trial.omega_true_deg_s)


def load_sequences(directory: Path) -> list[TrialSequence]:
    """Every trial of a data set folder, in file-name order."""
    names = [p.name for p in trial_paths(directory)]
    return [TrialSequence.from_trial(t, n) for t, n in zip(iter_trials(directory), names)]


def data_hash(directory: Path) -> str:
    """A short hash of the data set's trial names and lengths (samples): which trials a model was trained on.

    Not of the bytes: a file's metadata records the simulator's whole configuration, so the same trials
    simulated again after a new configuration field was added differ in size, not in what they are."""
    h = hashlib.sha256()
    for p in trial_paths(directory):
        h.update(f"{p.name}:{sample_count(p)};".encode())
    return h.hexdigest()[:16]


@dataclasses.dataclass(frozen=True)
class Split:
    """Which part of a data set is held out for testing."""

    spec: str

    def __post_init__(self) -> None:
        kind, _, value = self.spec.partition(":")
        names = tuple(v for v in value.split(",") if v)
        valid = ((kind == "random" and not value) or (kind == "object" and names)
                 or (kind == "class" and value in ("box", "cylinder")))
        if not valid:
            raise ValueError(f"unknown split {self.spec!r}; use random, object:NAME[,NAME...], class:box or class:cylinder")
        object.__setattr__(self, "kind", kind)
        object.__setattr__(self, "names", names)

    kind: str = dataclasses.field(init=False)  # random, object or class
    names: tuple[str, ...] = dataclasses.field(init=False)  # the held-out objects or class

    def is_test(self, seqs: Sequence[TrialSequence], *, seed: int) -> np.ndarray:
        """Boolean mask over ``seqs``: True for the held-out trials."""
        if self.kind == "random":
            rng = np.random.default_rng(seed)
            mask = np.zeros(len(seqs), dtype=bool)
            mask[rng.permutation(len(seqs))[: max(1, round(RANDOM_TEST_SHARE * len(seqs)))]] = True
            return mask
        field = "object_name" if self.kind == "object" else "shape"
        held_out = set(self.names)
        mask = np.array([getattr(s, field) in held_out for s in seqs])
        if not mask.any():
            known = sorted({getattr(s, field) for s in seqs})
            raise ValueError(f"split {self.spec!r} holds out no trial; the data has {field} values {known}")
        if mask.all():
            raise ValueError(f"split {self.spec!r} leaves nothing to train on")
        return mask

    def parts(self, seqs: Sequence[TrialSequence], *, seed: int) -> tuple[list[TrialSequence], list[TrialSequence]]:
        """(train, test)."""
        mask = self.is_test(seqs, seed=seed)
        return [s for s, m in zip(seqs, mask) if not m], [s for s, m in zip(seqs, mask) if m]
