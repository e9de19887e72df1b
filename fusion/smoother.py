"""Offline smoothing of logged trials: the EKF's own state-space model (:mod:`fusion.state_space`)
solved over the whole trial at once (a batch solve) or with a fixed lag (what a delay of ``lag_s``
allows online), on gtsam's linear elimination.

Each iteration: the trial's residuals and Jacobians in one vectorised pass
(:class:`fusion.trial_problem.TrialProblem`), one ``JacobianFactor`` per step, gtsam's sequential
QR for the step (:mod:`fusion.linear_solve`), Gauss-Newton with a line search (:func:`_gauss_newton`).

The prior's clip (friction stops the object but never pushes it back) and its switch of friction's
direction make the problem piecewise smooth, and searched from different starts it ended on different
branches (which steps stick) and so on different optima: on 60 of the bundled model's unseen-object
trials, α within 0.1° between two starts on 30 % of them, up to 21° apart. So the search for it starts
from a smooth problem with one optimum (:func:`_regularised_optimum`): the same prior with friction
regularised (its direction tanh(ω/v), no clip) and the measurement rows and R that the network's own
trajectory makes, held, which every start reaches. The clipped problem's choices (gates, the clip's
branches, R) are made once there and held while Gauss-Newton solves the problem they define; where a
step is within ``CLIP_BLEND_RAD_S`` of the clip's boundary its two branches are blended (a state that
nearly stops counts as both), so the choices, and the optimum, move continuously with the point they
are made at rather than jumping between branches (:func:`_from_regularised`). From the network's,
the EKF's (with and without an RTS pass), iSAM2's, the fixed-lag smoother's and perturbed starts, the
batch solve lands on the same trajectory; the whitened Jacobian is badly conditioned all the same
(above 10⁶, along the gain κ). The marginal covariances come from the elimination at the solution,
and α's has the sources' disagreement with the solution added, as the EKF's has
(:class:`~fusion.disagreement.DisagreementFloor`, frame by frame along the trial).

The fixed-lag smoother keeps a window of the last ``lag_s`` of states: each new frame joins it,
one Gauss-Newton iteration relinearises and solves the window, and the oldest state leaves with
its estimate and marginal covariance, marginalised into a linear prior on the next (gtsam's
partial elimination). At the trial's end the last window is solved as the batch is, from its
smooth start, so with a lag longer than the trial it is the batch solve. We solve the window ourselves rather than
through gtsam's ``BatchFixedLagSmoother`` (which re-solves it with Python factor callbacks,
seconds a trial); its ``IncrementalFixedLagSmoother`` (iSAM2), on the same rows as Python factors
(:mod:`fusion.trial_factors`), is timed beside this one by ``pivot bench fuse``.

A model recalibrated by ``pivot calibrate`` also carries a map of the smoother's covariance
(``Recalibration.smoother``), from which :mod:`fusion.smoothed_output` reads calibrated intervals.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from fusion.data.sequences import TrialSequence
from fusion.data.timing import DT_S
from fusion.estimate import Estimate
from fusion.fused import FusionParams
from fusion.learned.models import Estimator
from fusion.learned.sensor import predict
from fusion.linear_solve import LinearPrior, marginal_covariances, marginalise_first, oldest_marginal, solve
from fusion.state_space import bounded_angle_covariance
from fusion.trial_problem import ActiveSet, Blocks, TrialProblem

MAX_ITERATIONS = 30  # linearisations of the trial (line-search points included)
FREEZE_AFTER = 4
STEP_TOLERANCE = (5e-5, 5e-4)  # converged when no α (rad) and no ω (rad/s) moves more in an accepted step
COST_TOLERANCE = 1e-6  # … or the step lowered the cost by less than this share of it
MODEL_AGREEMENT = 0.25  # a step is taken whole when the cost along it bends within this share of its linear model's
STEP_RANGE = (0.1, 2.0)  # the shares of a Gauss-Newton step a line search may take
ANDERSON_DEPTH = 2  # earlier Gauss-Newton steps a mixed step draws on (:func:`_anderson`)
REGULARISED_RAD_S = 1.0  # friction's speed scale in the smooth problem the search starts from (57 °/s)
REGULARISED_TOLERANCE = 0.1  # that problem is solved to this share of the tolerances above
CLIP_BLEND_RAD_S = 0.2  # the clip's branches blended within this speed of its boundary where they are chosen (11 °/s)


@dataclasses.dataclass(frozen=True)
class SmootherConfig:
    lag_s: float = math.inf  # longer than any trial: the full smoothing solution
    robust: bool = True  # gate outliers at the EKF's thresholds (a truncated quadratic loss)

    def to_json_dict(self) -> dict[str, Any]:
        """``lag_s`` null for the whole trial (JSON has no infinity)."""
        return {"lag_s": None if math.isinf(self.lag_s) else self.lag_s, "robust": self.robust}


@dataclasses.dataclass(frozen=True)
class Solution:
    """The smoothed trajectory: every state (T, dim) and its marginal covariance (T, dim, dim), the
    Gauss-Newton iterations it took (the last window's, for a fixed lag), whether they converged,
    the cost ½·Σ‖whitened residual‖² at the solution, and the choices it held (batch)."""

    mean: np.ndarray
    cov: np.ndarray
    iterations: int
    converged: bool
    cost: float
    choices: ActiveSet | None = None  # the batch solve's held choices


def _small(delta: np.ndarray, share: float) -> bool:
    return bool(np.all(np.abs(delta[:, :2]) <= share * np.asarray(STEP_TOLERANCE)))


def _gauss_newton(problem: TrialProblem, x: np.ndarray, start: int, prior: Callable[[np.ndarray], tuple],
                  *, gate: bool, first_gated: bool, held: ActiveSet | None = None, held_blocks: Blocks | None = None,
                  regularised_rad_s: float | None = None, tolerance_share: float = 1.0,
                  marginals: bool = True, accelerate: bool = False) -> tuple[np.ndarray, Any, int, bool, Blocks]:
    """Iterate states x (L, dim) of steps ``start`` … to convergence: (x, the Bayes net of the
    problem at x — None without ``marginals`` —, linearisations, converged, the blocks at x under
    the held choices). ``first_gated``: gate from the first iteration on; ``held``: choices to hold
    from the first, and ``held_blocks`` the linearisation at x under them where the caller has it;
    ``regularised_rad_s``: on the prior with friction regularised
    (:meth:`TrialProblem.linearise`); ``tolerance_share``: the share of the tolerances below to converge
    to; ``accelerate``: each held step first tried Anderson-mixed with the last ones (:func:`_anderson`).

    Unless ``held``, the linearisation's choices (:class:`~fusion.trial_problem.ActiveSet`: gates,
    violated constraints, the torque's R at the state's speed, the clip's branches) are re-made at every
    Gauss-Newton iterate until they repeat or for ``FREEZE_AFTER`` iterations, then held: re-made
    at every iterate they cycle (the object stopping within one step or the next, a constraint on
    and off), since the optimum of the clipped problem often sits on such a boundary, which neither
    choice contains. The smooth least-squares problem the held choices define is then solved by
    Gauss-Newton with a line search (:func:`_line_search`) until a step is below ``STEP_TOLERANCE``
    or lowers the cost by less than ``COST_TOLERANCE`` of it."""
    choices, frozen, iteration, history = held, held is not None, 1, []
    linearise = functools.partial(problem.linearise, regularised_rad_s=regularised_rad_s)
    blocks = (linearise(x, start, gate=gate and (first_gated or frozen), choices=held, prior=prior(x[0]))
              if held_blocks is None else held_blocks)

    def ended(converged: bool, bayes_net: Any = None) -> tuple[np.ndarray, Any, int, bool, Blocks]:
        if bayes_net is None and marginals:
            bayes_net = solve(blocks, prior(x[0]))[1]
        return x, bayes_net, min(iteration, MAX_ITERATIONS), converged, blocks

    while iteration < MAX_ITERATIONS:
        frozen = frozen or iteration > FREEZE_AFTER or (choices is not None and blocks.choices.same_as(choices))
        choices = blocks.choices
        delta, bayes_net = solve(blocks, prior(x[0]))
        if not frozen:
            x = x + delta
            iteration += 1
            blocks = linearise(x, start, gate=gate, prior=prior(x[0]))
            continue
        if _small(delta, tolerance_share):  # x is where the held problem's step would take it
            return ended(True, bayes_net)
        before, history = blocks.cost, [*history, (x, delta)][-(ANDERSON_DEPTH + 1):]
        mixed = _anderson(history) if accelerate else None
        held_at = functools.partial(linearise, start=start, gate=gate, choices=choices)
        tried = None if mixed is None else held_at(mixed, prior=prior(mixed[0]))
        iteration += tried is not None
        if tried is not None and tried.cost < before:  # converged only once Gauss-Newton's own step is small
            x, blocks = mixed, tried
            continue
        history = history[-1:]  # the mixed step does not lower the cost: Gauss-Newton's own, mixing anew
        step, blocks, used = _line_search(x, blocks, delta, prior(x[0])[0], MAX_ITERATIONS - iteration,
                                          lambda y: held_at(y, prior=prior(y[0])))
        iteration += used
        if step is None:  # no share of the step lowers the cost: x is as low as the held problem goes
            return ended(iteration < MAX_ITERATIONS)
        x = x + step
        if _small(step, tolerance_share) or before - blocks.cost <= tolerance_share * COST_TOLERANCE * blocks.cost:
            return ended(True)
    return ended(False)


def _anderson(history: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray | None:
    """The next iterate Anderson-mixed (type II) from the last iterates and their Gauss-Newton steps
    [(x, δ), …], oldest first; None with fewer than two. It is where the map x ↦ x + δ(x) would land
    were the steps' changes linear in x: along a weakly observed valley (the gains with the angle)
    Gauss-Newton converges linearly, each step about half the last, and the mixed step takes more of
    the way at once."""
    if len(history) < 2:
        return None
    xs, steps = (np.array([h[i].ravel() for h in history]) for i in (0, 1))
    d_x, d_step = np.diff(xs, axis=0).T, np.diff(steps, axis=0).T
    gamma = np.linalg.lstsq(d_step, steps[-1], rcond=None)[0]
    return (xs[-1] + steps[-1] - (d_x + d_step) @ gamma).reshape(history[-1][0].shape)


def _line_search(x: np.ndarray, blocks: Blocks, delta: np.ndarray, prior_a: np.ndarray, budget: int,
                 linearise: Callable[[np.ndarray], Blocks]) -> tuple[np.ndarray | None, Blocks, int]:
    """The share t·δ of the Gauss-Newton step δ of ``blocks`` (made at x, with the prior's rows
    ``prior_a`` on the first state) to take, the blocks ``linearise`` makes there, and how many
    linearisations it took (at most ``budget``); (None, ``blocks``, n) where none tried lowers the cost.

    The whole step is taken when the cost along it is the linear model's quadratic (curvature within
    ``MODEL_AGREEMENT``); else the quadratic through the cost at 0, its slope there (−2·m, m the
    model's decrease) and the cost at 1 says where along δ the cost is lowest, and that share
    (within ``STEP_RANGE``) is tried too, halved until the cost falls (down to a hundredth of the
    step). On these trials the model is often off by 2× along a weakly observed direction (the gains
    with the angle): Gauss-Newton then steps to the far side of the valley and back, every step
    accepted (measured: 26 steps in a row, each the last one reversed, at ~0.3 % of the cost each),
    where the line search lands near its floor in one."""
    cost0, model = blocks.cost, blocks.model_decrease(delta, prior_a)
    tried: list[tuple[float, Blocks]] = []
    share = 1.0
    while model > 0.0 and len(tried) < budget and share >= STEP_RANGE[0] ** 2:
        tried.append((share, linearise(x + share * delta)))
        if len(tried) > 1:
            if min(b.cost for _, b in tried) < cost0:
                break
            share = min(t for t, _ in tried) / 2.0
            continue
        curvature = tried[0][1].cost - cost0 + 2.0 * model  # of the quadratic through φ(0), φ'(0), φ(1)
        if abs(curvature / model - 1.0) <= MODEL_AGREEMENT:
            break
        share = float(np.clip(model / curvature, *STEP_RANGE)) if curvature > 0.0 else STEP_RANGE[1]
    share, best = min(tried, key=lambda t: t[1].cost, default=(0.0, blocks))
    if best.cost >= cost0:
        return None, blocks, len(tried)
    return share * delta, best, len(tried)


def _regularised_optimum(problem: TrialProblem, x: np.ndarray, start: int,
                         prior: Callable[[np.ndarray], tuple]) -> tuple[np.ndarray, int]:
    """States x (L, dim) of steps ``start`` … moved to the optimum of the smooth problem the search
    for the clipped one starts from, and the linearisations it took: the prior with friction
    regularised (:data:`REGULARISED_RAD_S`), ungated, with the rows and R the network's own
    trajectory makes, held. It has one optimum, solved to a tight tolerance, so what follows from
    it does not depend on x."""
    network = problem.initial_guess()[start:start + len(x)]
    held = problem.linearise(network, start, gate=False, regularised_rad_s=REGULARISED_RAD_S).choices
    x, _, iterations, _, _ = _gauss_newton(problem, x, start, prior, gate=False, first_gated=False, held=held,
                                           regularised_rad_s=REGULARISED_RAD_S, tolerance_share=REGULARISED_TOLERANCE,
                                           marginals=False, accelerate=True)
    return x, iterations


def _from_regularised(problem: TrialProblem, x: np.ndarray, start: int, prior: Callable[[np.ndarray], tuple],
                      *, gate: bool, first_gated: bool) -> tuple[np.ndarray, Any, int, bool, Blocks]:
    """:func:`_gauss_newton` on the clipped problem, from x through the regularised one's optimum
    (:func:`_regularised_optimum`), with the choices (gates, the clip's branches, R) made there, held;
    the linearisations count both. A prior with neither a clip nor friction's direction to regularise
    is smooth already: then from x, as :func:`_gauss_newton` makes its choices."""
    params = problem.space.model.params
    if not (params.friction_stops or params.swings):
        return _gauss_newton(problem, x, start, prior, gate=gate, first_gated=first_gated)
    x, regularised = _regularised_optimum(problem, x, start, prior)
    made = problem.linearise(x, start, gate=gate, prior=prior(x[0]), blend_rad_s=CLIP_BLEND_RAD_S)
    x, bayes_net, iterations, converged, blocks = _gauss_newton(problem, x, start, prior, gate=gate,
                                                                first_gated=first_gated, held=made.choices,
                                                                held_blocks=made)
    return x, bayes_net, regularised + iterations, converged, blocks


def solve_batch(problem: TrialProblem, start: np.ndarray | None = None, *, gate: bool = True) -> Solution:
    """Every step at once, from ``start`` (T, dim; default :meth:`TrialProblem.initial_guess`)."""
    x = problem.initial_guess() if start is None else np.array(start, dtype=float)
    x, bayes_net, iterations, converged, blocks = _from_regularised(problem, x, 0, problem.prior_rows, gate=gate,
                                                                    first_gated=False)
    return Solution(mean=x, cov=marginal_covariances(bayes_net, problem.dim), iterations=iterations,
                    converged=converged, cost=blocks.cost, choices=blocks.choices)


class FixedLagSmoother:
    """The fixed-lag smoother over a trial, one :meth:`step` per frame: each returns the states
    that left the window, (step, mean (dim,), cov (dim, dim)) — the state of ``lag_s`` ago."""

    def __init__(self, problem: TrialProblem, lag_s: float, *, gate: bool = True) -> None:
        self.problem, self.gate = problem, gate
        # a state leaves once it is lag_s older than the newest; take it one step before that
        self.lag_steps = problem.steps if math.isinf(lag_s) else max(int(round(lag_s / DT_S)) - 1, 1)
        self.start, self.x = 0, np.empty((0, problem.dim))
        self._prior: LinearPrior | None = None  # None: the trial's own initial prior

    def _prior_rows(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.problem.prior_rows(x0) if self._prior is None else self._prior.at(x0)

    def step(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """Add the next frame, relinearise and solve the window once, and let the oldest state go
        if the window is longer than the lag."""
        k = self.start + len(self.x)
        if k == 0:
            new = self.problem.initial_guess()[0]
        else:
            new = self.problem.space.predict(self.x[-1], self.problem.inputs[k - 1])
        self.x = np.vstack([self.x, new])
        blocks = self.problem.linearise(self.x, self.start, gate=self.gate)
        prior = self._prior_rows(self.x[0])
        delta, bayes_net = solve(blocks, prior, newest_first=True)
        before, self.x = self.x, self.x + delta
        if len(self.x) <= self.lag_steps:
            return []
        out = [(self.start, self.x[0].copy(), oldest_marginal(bayes_net))]
        self._prior = marginalise_first(blocks, prior, before[1])
        self.start, self.x = self.start + 1, self.x[1:]
        return out

    def finish(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """The states still in the window at the trial's end, iterated to convergence; that last
        solve's (iterations, converged, cost) are left in ``final``."""
        x, bayes_net, iterations, converged, blocks = _from_regularised(self.problem, self.x, self.start,
                                                                        self._prior_rows, gate=self.gate,
                                                                        first_gated=True)
        self.final = (iterations, converged, blocks.cost)
        cov = marginal_covariances(bayes_net, self.problem.dim)
        return [(self.start + j, x[j], cov[j]) for j in range(len(x))]


def solve_fixed_lag(problem: TrialProblem, lag_s: float, *, gate: bool = True) -> Solution:
    """Step by step with a window of ``lag_s``; each state as estimated ``lag_s`` later."""
    smoother = FixedLagSmoother(problem, lag_s, gate=gate)
    states = [s for _ in range(problem.steps) for s in smoother.step()]
    states += smoother.finish()
    iterations, converged, cost = smoother.final
    return Solution(mean=np.array([s[1] for s in states]), cov=np.array([s[2] for s in states]),
                    iterations=iterations, converged=converged, cost=cost)


def smooth(params: FusionParams, seq: TrialSequence, net: Estimate,
           config: SmootherConfig = SmootherConfig()) -> Estimate:
    """Smoothed state [α, ω(, κ, β)] with covariance for a logged trial, given the network's
    predictions of it (σ̂ as the fusion should take it: see :func:`run_smoothed`)."""
    problem = TrialProblem(params, net, seq)
    if math.isinf(config.lag_s):
        solution = solve_batch(problem, gate=config.robust)
    else:
        solution = solve_fixed_lag(problem, config.lag_s, gate=config.robust)
    if not solution.converged:
        warnings.warn(f"the smoother did not converge on trial {seq.name} in {MAX_ITERATIONS} iterations; "
                      "its estimate is the last iterate", RuntimeWarning, stacklevel=2)
    n = problem.space.model.n
    cov = solution.cov[:, :n, :n].copy()
    cov[:, 0, 0] += problem.disagreement_floor(solution.mean, cov[:, 0, 0])
    return Estimate(mean=solution.mean[:, :n], cov=bounded_angle_covariance(cov), joint=True)


def run_smoothed(params: FusionParams, seq: TrialSequence, net: Estimate,
                 config: SmootherConfig = SmootherConfig()) -> Estimate:
    """The smoother over a logged trial, given the network's raw predictions of it; σ̂ is mapped
    by ``params.network_map`` first, as :func:`fusion.fused.run_fused` does for the EKF."""
    return smooth(params, seq, net.mapped(params.network_map), config)


def smooth_network(seq: TrialSequence, *, model: Estimator, params: FusionParams,
                   config: SmootherConfig = SmootherConfig()) -> Estimate:
    """The whole offline pipeline for one trial: the network over it, its σ̂ recalibrated by the
    model's map, smoothed with the prior. Module-level so that worker processes and Ray tasks
    can run it (``pivot smooth --workers/--ray``)."""
    return run_smoothed(params, seq, predict(model, seq), config)
