"""Online fusion: the network's (α̂, ω̂) with its predicted variance as measurements of the pivot
dynamics prior, in filterpy's ExtendedKalmanFilter, one step per 60 Hz frame.

The model — state, transition, every measurement and its noise — is :mod:`fusion.state_space`'s,
which the smoother solves too. Per step: predict with the prior, then update with the network,
gated on the normalised innovation squared (NIS); while the grip holds the object still
(:class:`~fusion.grip_monitor.GripMonitor`), a zero-velocity pseudo-measurement, α and ω without the prior's process
noise (only the zero-velocity update's), and no covariance matching by the prior-fit test (a
disagreement then is the source's); the pads' torque ratio, gated on its own NIS and linearised
on the ratio's branch (:meth:`~fusion.state_space.StateSpace.torque_linearisation_angle`: past a fold of
cos(φ0 + α) where only that side explains it) and iterated where one step overshoots what its
linearisation can say (an iterated EKF update); then the soft constraints (ω ≥ 0 where the prior only
falls, α in [0, π], the torque offset within 3σ) where violated, which move the mean and leave the
covariance (applied together where, applied in turn, they undo each other). The estimate's α
variance is at most (π/2)², the most an angle in [0, π] can have, whatever the filter's own P. The
network's errors are strongly correlated in time; two treatments, both measured on training trials
rather than guessed:

* ``Correlation.INFLATION`` (default): R = diag(σ̂²) times the errors' integrated autocorrelation
  (:func:`fusion.noise.measure_inflation`): a frame carries less than a frame's worth of information.
* ``Correlation.BIAS``: each measured component gets a Gauss-Markov error state,
  z = x + b + v, b_{k+1} = ρ·b_k + w, carrying ``share`` of the network's variance; ρ and the share
  come from the errors' autocorrelation (:func:`fusion.noise.measure_bias`). The filter then still uses the
  network's fast information while the slow error is estimated, not averaged away. Measured on
  the bundled model it is more accurate but less consistent than INFLATION (README), hence not
  the default.

Out of the training range the prior can be confidently wrong (a heavy object falls where the prior's
friction holds it), and since R is inflated for the network's correlated errors, the filter would
follow the wrong prior for seconds with a covariance that does not say so (or, with a tight R, gate
the network out step after step). :class:`PriorFitMonitor` tests the prior's fit on the network's
innovations over a short window and, where it fails, inflates the state's covariance to the
disagreement, so the filter falls back toward the network, honestly uncertain (``PriorFallback``);
a frame whose torque ratio fits the prior does not count against it (then the network is wrong).
The network and the prior can also be wrong the same way (a heavy object falls fast, the network
barely moves); then only the torque ratio disagrees, and the same test on its innovations raises
P of α to that disagreement, so the ratio is let in instead of gated out. What the sources'
disagreement with the updated state shows beyond their variances is added to the estimate's α
variance (:class:`~fusion.disagreement.DisagreementFloor`, as the smoother adds it): not to the
filter's own P, whose gains it would change (measured, added to P⁻: NEES in bound 0.931 instead
of 0.948 on the unseen objects; out of range 42 % instead of 72 %, and 1.56× the network's error
on the worst object instead of 1.07×).
Everything in rad / rad/s: the network's estimate in, the fused :class:`~fusion.estimate.Estimate` out.
"""

from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from fusion.data.timing import SAMPLE_RATE_HZ
from fusion.disagreement import AGREEMENT_WINDOW_S, DisagreementFloor
from fusion.dynamics import PivotModel
from fusion.estimate import Estimate
from fusion.grip_monitor import GripMonitor
from fusion.state_space import (
    GATE_PROBABILITY,
    EkfConfig,
    Rows,
    StateSpace,
    bounded_angle_covariance,
)
from fusion.torque import TorqueReference

CONSTRAINT_SLACK_SIGMAS = 3.0  # a bound broken by more than this many of its σ after the pass is applied again
RELINEARISE_SIGMAS = 3.0  # a ratio update whose linear row misses by more at its result is iterated
MAX_RELINEARISATIONS = 20
ITERATE_TOLERANCE = 1e-9  # the state's change (rad, rad/s, ...) below which an iterate has converged


class _PriorEkf(ExtendedKalmanFilter):
    """filterpy's EKF with the state space's nonlinear propagation (filterpy's own predict is
    linear): the mean follows the clipped prior, the covariance the unclipped step's Jacobian."""

    def __init__(self, space: StateSpace) -> None:
        super().__init__(dim_x=space.dim, dim_z=2)
        self.space = space
        self.u = np.zeros(2)
        self.held = False  # the grip holds the object this step (:class:`~fusion.grip_monitor.GripMonitor`)

    def predict_x(self, u=0) -> None:
        x_next, self.F = self.space.transition(self.x.ravel(), self.u, self.held)
        self.x = x_next.reshape(-1, 1)


def _normalised(y: np.ndarray, s: np.ndarray) -> float:
    """yᵀ·S⁻¹·y; one row (most of the filter's) by a division, as LAPACK's solve would."""
    return float(y[0] * (y[0] / s[0, 0])) if len(y) == 1 else float(y @ np.linalg.solve(s, y))


@dataclasses.dataclass(frozen=True)
class PriorFallback:
    """The prior-fit test on the network's innovations y (m measured components per frame):
    ν = yᵀ·(H·P⁻·Hᵀ + R₁)⁻¹·y against one frame's spread R₁ (the network's own σ̂², not R, whose
    inflation is for the information in many correlated frames), which is χ²(m) where the model
    fits. The prior fails where more than half of the last ``window_samples`` frames have ν beyond
    the χ²(m) quantile of ``probability`` (a median: one outlier is the NIS gate's, not this test's),
    and then for the rest of the trial: the object does not change, and a matched filter's
    innovations look consistent while the prior's error, released, would come back. The same test
    on the torque ratio's innovations (one frame's spread: its R) tests the state against the ratio."""

    window_samples: int = round(AGREEMENT_WINDOW_S * SAMPLE_RATE_HZ)
    probability: float = GATE_PROBABILITY


class PriorFitMonitor:
    """While the prior fails its fit test (:class:`PriorFallback`), covariance matching on the
    diagonal (Mehra's innovation-based adaptive estimation): each measured component's predicted
    variance is raised to y_i² − R₁_i, the prior's error that this frame's innovation shows beyond
    the network's own spread. Then K = P⁻/(P⁻ + R) lets the network in, under the NIS gate; once
    the filter has caught up, y_i² ≤ R₁_i + P⁻_ii and nothing is added. Where the test passes, the
    filter is untouched."""

    def __init__(self, fallback: PriorFallback) -> None:
        self.half = fallback.window_samples / 2
        self._bounds = {m: float(chi2.ppf(fallback.probability, m)) for m in (1, 2)}
        self._window: collections.deque[bool] = collections.deque(maxlen=fallback.window_samples)
        self._above = 0  # frames in the window beyond the bound
        self.failing = False

    def fits(self, nis: float, rows: int = 1) -> bool:
        """Does a normalised innovation of ``rows`` components pass the test's bound?"""
        return nis <= self._bounds[rows]

    def inflation(self, *, residual: np.ndarray, prior_cov: np.ndarray, frame_var: np.ndarray,
                  confirmed: bool = False) -> np.ndarray:
        """The variance to add to each measured component (m,) this frame (zero while the prior
        fits), given its innovation (m,), H·P⁻·Hᵀ (m, m) and one frame's network variance (m,).
        ``confirmed``: an independent measurement (the torque ratio) fits the prior this frame, so a
        network that disagrees is the one in error, and the frame does not count against the prior."""
        if not self.failing:
            above = not confirmed and not self.fits(_normalised(residual, prior_cov + np.diag(frame_var)), len(residual))
            self._above += above - (self._window[0] if len(self._window) == self._window.maxlen else 0)
            self._window.append(above)
            self.failing = self._above > self.half
        if not self.failing:
            return np.zeros(len(residual))
        return np.maximum(0.0, residual**2 - frame_var - prior_cov.diagonal())


class PivotEkf:
    """The filter over one trial, one :meth:`step` per frame."""

    def __init__(self, model: PivotModel, config: EkfConfig, *, phi0_rad: float,
                 fallback: PriorFallback | None = PriorFallback(), floor: bool = True) -> None:
        """``fallback``: the fit tests and covariance matching (:class:`PriorFitMonitor`) on the
        network's innovations and on the torque ratio's; None: both off. ``floor``: the estimate's α
        variance has the disagreement floor added (False: the filter's own P, which the process
        noise's fit judges)."""
        self.model, self.config, self.phi0 = model, config, phi0_rad
        self.space = StateSpace(model, config, phi0_rad=phi0_rad)
        self.kf = _PriorEkf(self.space)
        self.dim = self.space.dim
        self.kf.x = self.space.initial_mean().reshape(-1, 1)
        self.kf.P = self.space.initial_covariance()
        self._sigma = None  # the network's last finite σ̂ (rad, rad/s)
        self._hold = GripMonitor(config.still_torque_nmm)
        self._reference = TorqueReference(phi0_rad, config.hold_samples,
                                          math.inf if config.torque is None else config.torque.still_tolerance)
        self._first = True
        self._q_pending = True  # Q not yet set
        self._still: bool | None = None  # whether Q is the held object's (no α, ω noise)
        self._fit = None if fallback is None else PriorFitMonitor(fallback)  # on the network's innovations
        self._torque_fit = None if fallback is None else PriorFitMonitor(fallback)  # on the torque ratio's
        self._floor = DisagreementFloor() if floor else None

    def step(self, network: Estimate | None, *, normal_n: float, gripper_cmd: float,
             torque_nmm: float = float("nan"), friction: np.ndarray | None = None) -> Estimate:
        """One frame: predict (except on the first), update with the network's estimate of it,
        constrain. The update uses the components the network measured (finite mean and variance:
        an α-only network updates α alone); none (``network`` None, a dropped frame) makes it a
        predict-only step. ``torque_nmm``: the pads' torque (:func:`fusion.torque.pad_torque`), for
        the gravity-torque update when configured and the grip monitor's starting hold; ``friction``:
        the pads' friction estimates (:class:`GripMonitor`: a frame where they change is not held,
        unless in a steady starting hold; None: not known). Returns the
        prior's whole state [α, ω(, κ, β)] and its covariance (α's with the disagreement floor),
        with the step's NIS (NaN if no update) and the network estimate."""
        self.kf.u = np.array([normal_n, self.phi0])
        z, var = (np.full(2, np.nan), np.full(2, np.nan)) if network is None else (network.mean[:2], network.cov.diagonal()[:2])
        measured = np.isfinite(z) & np.isfinite(var)
        if measured.any():
            sigma = np.sqrt(var)
            self._sigma = np.where(measured, sigma, np.nan if self._sigma is None else self._sigma)
        holding = self._hold.update(gripper_cmd=gripper_cmd, normal_n=normal_n, friction=friction,
                                    torque_nmm=torque_nmm)
        if self._first:
            self.kf.P = self.space.initial_covariance(self._known_sigma())
        else:
            if self.space.bias or self._q_pending or holding != self._still:  # σ̂ matters only to error states
                known = self._known_sigma()
                self.kf.Q = np.diag(self.space.process_variance(np.zeros(2) if known is None else known, holding))
                self._q_pending, self._still = False, holding
            self.kf.held = holding
            self.kf.predict()
        self._first = False
        rows = self.space.network(self._x(), z, var)
        ratio = self._reference.ratio(torque_nmm)
        if self._fit is not None and not holding:  # held, the object is still: a disagreement is the source's
            self._match_covariance(rows, var, ratio)
        nis, gated = self._update_gated(rows, self.space.network_gates)
        if holding:
            self._update(self.space.zero_velocity(self._x(), np.array(True)))
        torque = self._torque(ratio)
        if self._torque_fit is not None and torque.active.any() and not holding:
            self._match_torque_covariance(torque)
        if torque.active.any():  # the prior kept for an iterated update (:meth:`_iterate_torque`)
            prior = self._x().copy(), self.kf.P.copy()
            if not self._update_gated(torque, self.space.torque_gates)[1]:
                self._iterate_torque(torque, ratio, *prior)
        self._constrain()
        n = self.model.n
        x, cov = self._x(), self.kf.P[:n, :n].copy()
        if self._floor is not None:
            cov[0, 0] += self._floor.add(*self.space.disagreement(x, cov[0, 0], z[0], var[0], np.array(ratio)))
        return Estimate(mean=x[:n].copy(), cov=bounded_angle_covariance(cov), nis=nis, gated=gated, joint=True,
                        network=network)

    def _x(self) -> np.ndarray:
        return self.kf.x.ravel()

    def _known_sigma(self) -> np.ndarray | None:
        """The network's last σ̂ per component (0 where never measured; None: no frame measured yet)."""
        return None if self._sigma is None else np.nan_to_num(self._sigma)

    def _match_covariance(self, rows: Rows, var: np.ndarray, ratio: float) -> None:
        """Raise P⁻ of α, ω while the prior fails its fit test on the network (:class:`PriorFitMonitor`).
        One frame's network variance: σ̂² with INFLATION; with BIAS, R's white share (the
        correlated share is the error states', already in H·P⁻·Hᵀ). A frame whose torque ratio
        fits the prior does not count against it."""
        active = rows.active
        if not active.any():
            return
        h = rows.h[active]
        frame_var = rows.variance[active] if self.space.bias else var[active]
        torque = self._torque(ratio)
        confirmed = bool(torque.active.any()) and self._fit.fits(self._nis(torque))
        extra = self._fit.inflation(residual=rows.residual[active], prior_cov=h @ self.kf.P @ h.T, frame_var=frame_var,
                                    confirmed=confirmed)
        index = np.flatnonzero(active)  # α, ω are the state's first two entries, as the rows' first two
        self.kf.P[index, index] += extra

    def _match_torque_covariance(self, torque: Rows) -> None:
        """Raise P⁻ of α while the torque ratio (an active row) fails the same fit test on its own
        innovations: the network and the prior can be wrong the same way (out of range a heavy object
        falls 100° in 0.4 s while the network's α̂ barely moves and the prior's friction holds it),
        and a state that far off gates out the one measurement that does not depend on the object,
        the ratio's geometry. The ratio's excess over its spread, y² − R − H·P⁻·Hᵀ, becomes α's
        through the ratio's slope at the linearisation point, at most the whole range π² a frame:
        this P lets the ratio in, and may grow past what an angle can have (the estimate's
        covariance is bounded instead, :func:`~fusion.state_space.bounded_angle_covariance`)."""
        h = torque.h[0]
        extra = self._torque_fit.inflation(residual=torque.residual[0:1], prior_cov=np.atleast_2d(h @ self.kf.P @ h),
                                           frame_var=torque.variance[0:1])[0]
        slope = h[0]  # ∂ratio/∂α; zero at a fold, where the ratio says nothing of α
        if extra > 0.0 and slope != 0.0:
            self.kf.P[0, 0] += min(extra / slope**2, math.pi**2)

    def _iterate_torque(self, torque: Rows, ratio: float, x0: np.ndarray, p0: np.ndarray) -> None:
        """Where the ratio's update (``torque``, linearised at x0) stepped so far that its linear row
        misses the ratio at the new state by more than ``RELINEARISE_SIGMAS`` of its σ (near a fold
        of cos(φ0 + α); out of range a step of −200° from 145°), redo it as an iterated EKF from
        (x0, P0): Gauss-Newton on the update's cost, relinearised at each iterate on the ratio's
        branch, at most ``MAX_RELINEARISATIONS`` times. R stays the prior's: an iterate's ω can be
        far off (−1277 °/s there), and R grows with ω. Where the branch's linearisation angle is not
        the state's, the row does not change with the iterate, and the update stands."""
        r, x = torque.variance[0], self._x()
        miss = ratio - self.space.predicted_ratio(x[0], x[self.space.offset])  # z − h(x) at the new state
        if abs(miss - (torque.residual[0] - torque.h[0] @ (x - x0))) <= RELINEARISE_SIGMAS * math.sqrt(r):
            return
        updated, xi = x.copy(), x.copy()
        for _ in range(MAX_RELINEARISATIONS):
            rows = self._torque(ratio)
            h = rows.h[0]
            gain = p0 @ h / (h @ p0 @ h + r)
            step = x0 + gain * (rows.residual[0] - h @ (x0 - xi))
            converged = np.max(np.abs(step - xi)) < ITERATE_TOLERANCE
            xi = step
            self.kf.x = xi.reshape(-1, 1)
            if converged:
                break
        if np.max(np.abs(xi - updated)) < ITERATE_TOLERANCE:
            self.kf.x = updated.reshape(-1, 1)  # the row did not move: keep filterpy's update
            return
        self.kf.P = p0 - np.outer(gain, h @ p0)
        self.kf.P = 0.5 * (self.kf.P + self.kf.P.T)

    def _torque(self, ratio: float) -> Rows:
        """The torque ratio's row at the current state, on the branch the measured ratio itself says
        (b_τ's spread is in σ₀): a state left short of the fold pushes b_τ to its bound, and the
        ratio less that would be explained on the state's side and keep it there."""
        x = self._x()
        if self.space.offset is None or not math.isfinite(ratio):
            return self.space.torque(x, np.array(ratio))
        at = self.space.torque_linearisation_angle(x[0], ratio)
        return self.space.torque(x, np.array(ratio), at_alpha=at)

    def _nis(self, rows: Rows) -> float:
        """The normalised innovation squared of ``rows``' active ones at the current P (some must be)."""
        active = rows.active
        h, y = rows.h[active], rows.residual[active]
        return _normalised(y, h @ self.kf.P @ h.T + np.diag(rows.variance[active]))

    def _update_gated(self, rows: Rows, gates: dict[int, float]) -> tuple[float, bool]:
        """Update with ``rows``' active ones unless their NIS exceeds the gate for that many rows;
        (NIS, gated), NaN and False when none is active."""
        active = rows.active
        if not active.any():
            return float("nan"), False
        nis = self._nis(rows)
        gated = nis > gates[int(active.sum())]
        if not gated:
            self._apply(rows.h[active], rows.residual[active], np.diag(rows.variance[active]))
        return nis, gated

    def _update(self, rows: Rows) -> None:
        """Update with every active row (a pseudo-measurement: never gated)."""
        if rows.active.any():
            self._apply(rows.h[rows.active], rows.residual[rows.active], np.diag(rows.variance[rows.active]))

    def _constrain(self) -> None:
        """The soft constraints (ω ≥ 0 first, where the prior does not swing), each checked at the
        state the one before left. They move the mean, not the covariance: a bound the prior or a
        measurement pushed the state past says where the object cannot be, not how sure the filter
        is of where it is (a bound taken as a measurement of σ 0.006° left the filter certain, and
        gating every measurement after). A later bound can move the state back past an earlier one
        through their correlation (out of range, the α bound moved b_τ past its bound, whose row
        moved α back to −1351°); then the bounds still broken by more than
        ``CONSTRAINT_SLACK_SIGMAS`` of their σ are applied together with those already applied,
        which hold where they are, until none is (at most one round per bound)."""
        if not self.space.violated(self._x()).any():
            return
        rows = self.space.constraints(self._x())
        for row in range(len(rows.active)):
            if row and rows.active[:row].any():  # an earlier update moved the state: check it again
                rows = self.space.constraints(self._x())
            if rows.active[row]:
                self._move(rows.h[row:row + 1], rows.residual[row:row + 1], rows.variance[row:row + 1])
        held = np.zeros(len(rows.active), dtype=bool)
        for _ in range(len(held)):
            rows = self.space.constraints(self._x())
            broken = rows.active & (np.abs(rows.residual) > CONSTRAINT_SLACK_SIGMAS * np.sqrt(rows.variance))
            if not broken.any():
                return
            held |= broken
            self._move(rows.h[held], np.where(broken, rows.residual, 0.0)[held], rows.variance[held])

    def _move(self, h: np.ndarray, residual: np.ndarray, variance: np.ndarray) -> None:
        """Update the mean with constraint rows, leaving the covariance as it was (:meth:`_constrain`)."""
        covariance = self.kf.P.copy()
        self._apply(h, residual, np.diag(variance))
        self.kf.P = covariance

    def _apply(self, h: np.ndarray, residual: np.ndarray, r: np.ndarray) -> None:
        """filterpy's update with rows linearised at the current state: z − h(x) = ``residual``."""
        x = self.kf.x
        z = (h @ x).ravel() + residual
        self.kf.update(z.reshape(-1, 1), HJacobian=lambda _: h, Hx=lambda state: h @ state, R=r)
        self.kf.P = 0.5 * (self.kf.P + self.kf.P.T)  # keep P symmetric
