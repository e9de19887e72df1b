"""The paper's two collection protocols and their parameter sets (supplementary material).

Rotate-To-Stop: open a fixed amount, wait until the object rests. Angle-Goal: the paper's
controller with the camera angle drives the object to a goal. Each object is collected bare and
with masking tape; the paper ran every Angle-Goal combination twice.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

from fusion.data.trial import Protocol
from fusion.sim.objects import ObjectSpec

RTS_APPROACH_DEG = (-30.0, -15.0, 0.0, 15.0, 30.0)
RTS_PERTURB_DEG = (-45.0, 0.0, 15.0, 30.0, 45.0, 60.0)
AG_APPROACH_DEG = (-15.0, 0.0)
AG_PERTURB_DEG = (0.0, 30.0, 45.0, 60.0)
AG_GOALS_DEG = (15.0, 30.0, 45.0)
AG_REPEATS = 2
EXPERIMENT_APPROACH_DEG = (-30.0, 0.0, 30.0)
EXPERIMENT_PERTURB_DEG = (0.0,)
EXPERIMENT_GOALS_DEG = (30.0, 45.0, 60.0)


@dataclasses.dataclass(frozen=True)
class TrialSpec:
    """One trial to simulate; ``seed`` alone fixes every random draw inside it."""

    obj: ObjectSpec
    protocol: Protocol
    approach_deg: float
    perturb_deg: float
    taped: bool
    seed: int
    goal_deg: float | None = None


def _cells(protocol: Protocol) -> list[tuple[float, float, float | None]]:
    if protocol is Protocol.ROTATE_TO_STOP:
        return [(a, p, None) for a, p in itertools.product(RTS_APPROACH_DEG, RTS_PERTURB_DEG)]
    return [(a, p, g) for a, p, g in itertools.product(AG_APPROACH_DEG, AG_PERTURB_DEG, AG_GOALS_DEG)]


def paper_grid(objects: list[ObjectSpec], protocols: list[Protocol], *, seed: int) -> list[TrialSpec]:
    """Every combination the paper collected: objects × tape × cells (Angle-Goal twice)."""
    combos = []
    for obj, protocol, taped in itertools.product(objects, protocols, (False, True)):
        repeats = AG_REPEATS if protocol is Protocol.ANGLE_GOAL else 1
        combos += [(obj, protocol, taped, cell) for cell in _cells(protocol) for _ in range(repeats)]
    seeds = _trial_seeds(seed, len(combos))
    return [
        TrialSpec(obj=o, protocol=p, approach_deg=a, perturb_deg=q, goal_deg=g, taped=t, seed=s)
        for (o, p, t, (a, q, g)), s in zip(combos, seeds)
    ]


def experiment_grid(objects: list[ObjectSpec], *, seed: int) -> list[TrialSpec]:
    """The paper's controller experiments: approach × perturbation × goal per object, bare surface."""
    cells = list(itertools.product(objects, EXPERIMENT_APPROACH_DEG, EXPERIMENT_PERTURB_DEG, EXPERIMENT_GOALS_DEG))
    return [
        TrialSpec(obj=o, protocol=Protocol.ANGLE_GOAL, approach_deg=a, perturb_deg=q, goal_deg=g, taped=False, seed=s)
        for (o, a, q, g), s in zip(cells, _trial_seeds(seed, len(cells)))
    ]


def sampled_trials(objects: list[ObjectSpec], protocols: list[Protocol], *, n_trials: int, seed: int) -> list[TrialSpec]:
    """``n_trials`` in all, spread round-robin over objects × protocols, each a random grid cell and tape."""
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(2)[1])
    pairs = list(itertools.product(objects, protocols))
    seeds = _trial_seeds(seed, n_trials)
    specs = []
    for i in range(n_trials):
        obj, protocol = pairs[i % len(pairs)]
        cells = _cells(protocol)
        a, q, g = cells[rng.integers(len(cells))]
        specs.append(TrialSpec(obj=obj, protocol=protocol, approach_deg=a, perturb_deg=q, goal_deg=g,
                               taped=bool(rng.integers(2)), seed=seeds[i]))
    return specs


def _trial_seeds(seed: int, n: int) -> list[int]:
    children = np.random.SeedSequence(seed).spawn(2)[0].spawn(n)
    return [int(c.generate_state(1, dtype=np.uint64)[0]) for c in children]
