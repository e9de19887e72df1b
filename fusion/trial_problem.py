"""One logged trial as a least-squares problem over its states: the state space of
:mod:`fusion.state_space` (the EKF's own model) with every frame's measurements, linearised at a
trajectory in one vectorised pass (one casadi call for the T steps' unclipped step and Jacobian,
numpy for the clip's branches and the rows), whitened, ready for gtsam's linear elimination
(:mod:`fusion.linear_solve`).

The cost is Σ‖x_{k+1} − f(x_k)‖²_Q + Σ‖z − h(x)‖²_R over the trial, plus the prior at the start.
Per step there is one block of rows: the dynamics from the step before (the prior's clipped
step, as in the EKF, with the exact Jacobian of the clip's branch it takes) and that frame's
measurement rows (the network, ω = 0 while the grip holds, the torque ratio with R at the
state's own speed, the soft constraints where violated). With ``gate`` a measurement whose
normalised squared residual exceeds the EKF's gate is dropped (a truncated quadratic at the
gate's threshold). Which branch, which rows and which R: an :class:`ActiveSet`, made at the
trajectory or held fixed by the caller.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from fusion.data.sequences import TrialSequence
from fusion.disagreement import DisagreementFloor
from fusion.dynamics import PivotModel, grip_force
from fusion.estimate import Estimate
from fusion.fused import FusionParams
from fusion.grip_monitor import held_frames
from fusion.state_space import MIN_VARIANCE, Rows, StateSpace
from fusion.torque import measured_ratios


@dataclasses.dataclass(frozen=True)
class ActiveSet:
    """The choices a linearisation makes at a trajectory, which the smoother holds fixed while it
    iterates: which measurement rows apply (L, 7: the gates, the violated constraints), their
    variances (L, 7: the torque's R at the state's speed), and the prior's branch per step: the
    clip's (L, 2: the weight of its branch holding α, ω; between 0 and 1 where blended) and the
    direction friction acts against (L,: ±1) (see :meth:`fusion.state_space.StateSpace.transition_each`)."""

    active: np.ndarray
    variance: np.ndarray
    stuck: np.ndarray
    direction: np.ndarray

    def same_as(self, other: ActiveSet) -> bool:
        """The same rows and branches (the variances aside)."""
        return bool(np.array_equal(self.active, other.active) and np.array_equal(self.stuck, other.stuck)
                    and np.array_equal(self.direction, other.direction))


@dataclasses.dataclass(frozen=True)
class Blocks:
    """Whitened rows of steps ``start`` … ``start + L − 1``: ‖a_prev·δ_{k−1} + a_cur·δ_k − b‖² per
    step (L, m, dim; the first step's dynamics rows are zero), the initial prior's rows when the
    slice starts the trial, and the :class:`ActiveSet` it was made with."""

    start: int
    a_prev: np.ndarray
    a_cur: np.ndarray
    b: np.ndarray
    choices: ActiveSet
    prior_cost: float = 0.0  # ½‖b‖² of the prior on the first state, when given to linearise

    def first_rows(self, prior: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(A, b) on the first state: ``prior``'s rows (A, b) and the first step's measurement rows
        (it has no dynamics rows)."""
        dim = self.a_cur.shape[2]
        return np.vstack([prior[0], self.a_cur[0, dim:]]), np.concatenate([prior[1], self.b[0, dim:]])

    def model_decrease(self, delta: np.ndarray, prior_a: np.ndarray) -> float:
        """½‖A·δ‖² for a step δ (L, dim) with the prior's rows ``prior_a`` on the first state: what
        the linear model says the least-squares step δ lowers the cost by (its slope along δ is
        −2× that, as Aᵀ(b − Aδ) = 0 there)."""
        a_delta = np.einsum("kmd,kd->km", self.a_cur, delta)
        a_delta[1:] += np.einsum("kmd,kd->km", self.a_prev[1:], delta[:-1])
        return 0.5 * float(np.sum(a_delta**2) + np.sum((prior_a @ delta[0]) ** 2))

    @property
    def cost(self) -> float:
        """½·Σ of the whitened residuals squared: the problem's cost at the linearisation point."""
        return 0.5 * float(np.sum(self.b**2)) + self.prior_cost


class TrialProblem:
    """The trial's inputs and measurements, fixed once (the network's, less the frames beyond its
    input envelope, as the EKF: :meth:`~fusion.fused.FusionParams.withheld`); :meth:`linearise` at any trajectory."""

    def __init__(self, params: FusionParams, net: Estimate, seq: TrialSequence) -> None:
        if seq.phi0_rad is None or seq.gripper_cmd is None:
            raise ValueError(f"trial {seq.name} lacks φ0 or the gripper command; the smoother needs both")
        self.space = StateSpace(PivotModel(params.prior, augmented=params.augmented), params.ekf, phi0_rad=seq.phi0_rad)
        frames = seq.frames.astype(np.float64)
        net = params.withheld(net, frames)
        force = grip_force(frames)
        self.steps = len(force)
        self.inputs = np.stack([force, np.full(self.steps, seq.phi0_rad)], axis=1)
        self.z = np.asarray(net.mean[:, :2], dtype=float)
        self.variance = np.asarray(net.cov.diagonal(axis1=1, axis2=2)[:, :2], dtype=float)
        self.holding = held_frames(seq.gripper_cmd, frames, params.ekf.still_torque_nmm)
        self.ratio = (measured_ratios(frames, seq.phi0_rad, params.ekf.hold_samples, params.ekf.torque.still_tolerance)
                      if params.ekf.torque is not None
                      else np.full(self.steps, np.nan))
        sigma = _last_known(np.sqrt(np.where(np.isfinite(self.z), self.variance, np.nan)))
        self.process_sigma = np.sqrt(np.maximum(self.space.process_variance(np.nan_to_num(sigma), self.holding),
                                                MIN_VARIANCE))
        p0 = self.space.initial_covariance(np.nan_to_num(sigma[0]) if np.isfinite(sigma[0]).any() else None)
        self.prior_sigma = np.sqrt(np.maximum(p0.diagonal(), MIN_VARIANCE))

    @property
    def dim(self) -> int:
        return self.space.dim

    @functools.cached_property
    def rows_per_step(self) -> int:
        """Rows of one step's block: the dynamics' (or the initial prior's) and the measurements'."""
        return self.dim + self.measurement_rows(self.initial_guess()[:1], 0, gate=False).h.shape[1]

    def initial_guess(self) -> np.ndarray:
        """(T, dim): the network's α̂ (in [0, π]) and ω̂ (≥ 0 where the prior only falls), carried over
        frames without one; the
        prior's gains; the error states and the offset zero."""
        x = np.tile(self.space.initial_mean(), (self.steps, 1))
        z = np.nan_to_num(_last_known(self.z), nan=0.0)
        x[:, 0] = np.clip(z[:, 0], 0.0, math.pi)
        x[:, 1] = z[:, 1] if self.space.model.params.swings else np.maximum(z[:, 1], 0.0)
        return x

    def prior_rows(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The initial prior's whitened rows (A, b) at the first state x0."""
        return np.diag(1.0 / self.prior_sigma), -(x0 - self.space.initial_mean()) / self.prior_sigma

    def disagreement_floor(self, mean: np.ndarray, alpha_var: np.ndarray) -> np.ndarray:
        """(T,) rad²: what the sources' recent disagreement with a trajectory (T, dim) of α variances
        (T,) adds to α's — the EKF's floor (:class:`~fusion.disagreement.DisagreementFloor`), frame by frame."""
        floor = DisagreementFloor()
        gap2, variance = self.space.disagreement(mean, alpha_var, self.z[:, 0], self.variance[:, 0], self.ratio)
        return np.array([floor.add(g, v) for g, v in zip(gap2, variance)])

    def measurement_rows(self, x: np.ndarray, start: int, *, gate: bool) -> Rows:
        """Every measurement row of steps ``start`` … at states x (L, dim), stacked (L, 7, ...)."""
        steps = slice(start, start + len(x))
        network, torque = self.space.network(x, self.z[steps], self.variance[steps]), self.space.torque(x, self.ratio[steps])
        if gate:
            network, torque = _gated(network, self.space.network_gates), _gated(torque, self.space.torque_gates)
        parts = (network, self.space.zero_velocity(x, self.holding[steps]), torque, self.space.constraints(x))
        return Rows(*(np.concatenate([getattr(p, f.name) for p in parts], axis=1) for f in dataclasses.fields(Rows)))

    def linearise(self, x: np.ndarray, start: int = 0, *, gate: bool, choices: ActiveSet | None = None,
                  prior: tuple[np.ndarray, np.ndarray] | None = None, regularised_rad_s: float | None = None,
                  blend_rad_s: float | None = None) -> Blocks:
        """The whitened rows of steps ``start`` … ``start + len(x) − 1`` at states x (L, dim);
        ``choices`` fixes the rows, their variances and the prior's branches (else chosen at x);
        ``prior`` (A, b) on the first state counts in the cost; ``regularised_rad_s``: the prior's step
        with friction regularised at that speed scale (smooth: no branches to choose); ``blend_rad_s``:
        the clip's branches chosen at x blended within that speed of its boundary
        (:meth:`~fusion.state_space.StateSpace.transition_each`)."""
        length, dim = x.shape
        a_prev, a_cur, b = (np.zeros((length, dim, dim)), np.zeros((length, dim, dim)), np.zeros((length, dim)))
        stuck = np.zeros((length, 2))  # the clip's weight on the step into each state (none into the first)
        direction = np.ones(length)
        if length > 1:
            q = self.process_sigma[start + 1:start + length]
            predicted, f, stuck[1:], direction[1:] = self.space.transition_each(
                x[:-1], self.inputs[start:start + length - 1], None if choices is None else choices.stuck[1:],
                self.holding[start + 1:start + length], None if choices is None else choices.direction[1:],
                regularised_rad_s=regularised_rad_s, blend_rad_s=blend_rad_s)
            a_prev[1:] = -f / q[:, :, None]
            a_cur[1:] = np.eye(dim) / q[:, :, None]
            b[1:] = -(x[1:] - predicted) / q
        rows = self.measurement_rows(x, start, gate=gate)
        if choices is not None:
            rows = dataclasses.replace(rows, active=choices.active, variance=choices.variance)
        weight = rows.active / np.sqrt(rows.variance)
        a_meas = rows.h * weight[..., None]
        return Blocks(start=start, a_prev=np.concatenate([a_prev, np.zeros_like(a_meas)], axis=1),
                      a_cur=np.concatenate([a_cur, a_meas], axis=1),
                      b=np.concatenate([b, rows.residual * weight], axis=1),
                      choices=ActiveSet(active=rows.active, variance=rows.variance, stuck=stuck, direction=direction),
                      prior_cost=0.0 if prior is None else 0.5 * float(np.sum(prior[1] ** 2)))


def _gated(rows: Rows, gates: dict[int, float]) -> Rows:
    """``rows`` without the steps whose active rows' normalised squared residual exceeds the gate for that many rows."""
    count = rows.active.sum(axis=-1)
    nis = np.sum(np.where(rows.active, rows.residual**2 / rows.variance, 0.0), axis=-1)
    threshold = np.array([gates.get(int(c), np.inf) for c in range(rows.active.shape[-1] + 1)])[count]
    return dataclasses.replace(rows, active=rows.active & (nis <= threshold)[..., None])


def _last_known(values: np.ndarray) -> np.ndarray:
    """Each row's values carried forward over the rows where they are NaN (NaN before the first)."""
    index = np.where(np.isfinite(values), np.arange(len(values))[:, None], 0)
    np.maximum.accumulate(index, axis=0, out=index)
    return values[index, np.arange(values.shape[1])]
