"""The trial's least-squares problem (:class:`fusion.trial_problem.TrialProblem`) as gtsam nonlinear
factors, for gtsam's own nonlinear solvers: Levenberg–Marquardt on the whole graph (the reference
the vectorised smoother is tested against) and the incremental fixed-lag smoother (iSAM2,
measured in ``pivot bench fuse``). One ``CustomFactor`` per step on the states k−1 and k (the
first on state 0 alone, with the initial prior): the same whitened rows, evaluated through a
Python callback at every linearisation — exact, and slow. States are keyed by step index.
"""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np

from fusion.data.timing import DT_S
from fusion.trial_problem import ActiveSet, TrialProblem


def _held(choices: ActiveSet | None, steps: slice) -> ActiveSet | None:
    return None if choices is None else ActiveSet(*(getattr(choices, f.name)[steps]
                                                   for f in dataclasses.fields(ActiveSet)))


def step_factor(problem: TrialProblem, k: int, choices: ActiveSet | None = None) -> gtsam.CustomFactor:
    """Step k's rows — the dynamics from step k−1 and frame k's measurements, or for k = 0 the
    initial prior and frame 0's — with ``choices`` (the trial's, :class:`ActiveSet`) held, or made
    at each evaluation (None). Gated at the EKF's thresholds."""
    held = _held(choices, slice(max(k - 1, 0), k + 1))

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        if k == 0:
            x = values.atVector(0)[None, :]
            a, b = problem.linearise(x, 0, gate=True, choices=held).first_rows(problem.prior_rows(x[0]))
            if jacobians is not None:
                jacobians[0] = a
            return -b
        x = np.stack([values.atVector(k - 1), values.atVector(k)])
        blocks = problem.linearise(x, k - 1, gate=True, choices=held)
        if jacobians is not None:
            jacobians[0], jacobians[1] = blocks.a_prev[1], blocks.a_cur[1]
        return -blocks.b[1]

    keys = [0] if k == 0 else [k - 1, k]
    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(problem.rows_per_step), keys, error)


def trial_graph(problem: TrialProblem, choices: ActiveSet | None = None) -> gtsam.NonlinearFactorGraph:
    """Every step's factor (:func:`step_factor`)."""
    graph = gtsam.NonlinearFactorGraph()
    for k in range(problem.steps):
        graph.add(step_factor(problem, k, choices))
    return graph


def values_of(x: np.ndarray) -> gtsam.Values:
    """States (T, dim) as gtsam Values keyed by step."""
    values = gtsam.Values()
    for k, state in enumerate(x):
        values.insert(k, np.asarray(state, dtype=float))
    return values


class Isam2FixedLag:
    """gtsam's ``IncrementalFixedLagSmoother`` (iSAM2) over the trial's :func:`step_factor` factors
    (choices made at each evaluation), with :class:`fusion.smoother.FixedLagSmoother`'s interface
    for comparison: :meth:`step` per frame returns the states that leave the lag, (step, mean,
    None: no covariance), :meth:`finish` the rest."""

    def __init__(self, problem: TrialProblem, lag_s: float) -> None:
        self.problem, self.k = problem, 0
        self.lag_steps = max(int(round(lag_s / DT_S)) - 1, 1)
        self.smoother = gtsam.IncrementalFixedLagSmoother(lag_s, gtsam.ISAM2Params())
        self._last: np.ndarray | None = None

    def step(self) -> list[tuple[int, np.ndarray, None]]:
        """Add the next frame's factor and state (predicted from the last estimate) and update."""
        k, problem = self.k, self.problem
        factors, values, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), gtsam.FixedLagSmootherKeyTimestampMap()
        factors.add(step_factor(problem, k))
        values.insert(k, problem.initial_guess()[0] if k == 0 else problem.space.predict(self._last, problem.inputs[k - 1]))
        stamps.insert((k, k * DT_S))
        self.smoother.update(factors, values, stamps)
        estimate = self.smoother.calculateEstimate()
        self._last = estimate.atVector(k)
        self.k += 1
        done = k - self.lag_steps
        return [(done, estimate.atVector(done), None)] if done >= 0 else []

    def finish(self) -> list[tuple[int, np.ndarray, None]]:
        """The states still within the lag at the trial's end."""
        estimate = self.smoother.calculateEstimate()
        return [(j, estimate.atVector(j), None) for j in range(max(self.k - self.lag_steps, 0), self.k)]
