"""The state-space model both fusions share: the EKF (:mod:`fusion.ekf`) runs it forward one
frame at a time, the smoother (:mod:`fusion.smoother`) solves it over a whole trial. One place
defines the state's layout, its transition and every measurement, so "the same model" is one
piece of code, not two kept in step.

State x = [α, ω(, κ, β)] (the prior's, :mod:`fusion.dynamics`), then two network-error states
[b_α, b_ω] with ``Correlation.BIAS``, then the torque ratio's offset b_τ when the torque is used.
All in SI (rad, rad/s, ratio units).

* Transition: the prior's step for its states (clipped where friction stops the object), each error
  state decaying by its ρ. Its Jacobian is the *unclipped* step's: at rest the clip's derivative is
  zero, which would cut ω and the gains off from every measurement (soft constraints instead).
* Measurements (rows z = h·x + v, linearised at a state), all functions of arrays (..., dim):
  the network's α̂, ω̂ (R from its σ̂: :func:`StateSpace.network_variance`), ω = 0 while the grip
  holds, the pads' torque ratio (R grows with the state's own speed), and the soft constraints
  ω ≥ 0 (a prior that only falls), α ∈ [0, π] and |b_τ| ≤ 3σ as pseudo-measurements where violated.
* Disagreement: how far each source of α (the network, the torque ratio) is from a state against
  how far it should be (:meth:`StateSpace.disagreement`); both fusions add what a window of it
  shows beyond the variances to their estimate's α variance
  (:class:`~fusion.disagreement.DisagreementFloor`).
* Outliers: a measurement whose normalised squared residual exceeds the χ² quantile of
  ``GATE_PROBABILITY`` (:func:`gate_threshold`) is left out — the EKF's NIS gate, and in the
  smoother a truncated quadratic loss at the same threshold.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from functools import lru_cache

import numpy as np
from scipy.stats import chi2

from fusion.data.timing import DT_S
from fusion.dynamics import PivotModel
from fusion.torque import TorqueNoise

GATE_PROBABILITY = 0.9999
FAST_SPEED_DEG_S = 60.0  # above this |ω| the network's R takes its fast inflation (EkfConfig.r_inflation_fast)
CONSTRAINT_SIGMA_RAD_S = math.radians(1.0)
ALPHA_CONSTRAINT_SIGMA_RAD = 0.1 * CONSTRAINT_SIGMA_RAD_S
# The torque offset b_τ (the sensors' tare and drift) stays within this many of its stationary σ.
# Unbounded, a filter that the network pulls away from the ratio's angle puts the whole disagreement
# in b_τ (0.5 in ratio units, 7σ, out of range), which makes a wrong state fit the ratio: the
# disagreement is hidden from the gate, the fit tests and the linearisation's choice of branch.
OFFSET_BOUND_SIGMAS = 3.0
OFFSET_CONSTRAINT_SIGMA = 1e-3  # the bound's pseudo-measurement σ (ratio units)
MIN_VARIANCE = 1e-12  # a variance floor where the model says "exactly" (a zero share, a fixed gain)
ALPHA_VARIANCE_BOUND = (0.5 * math.pi) ** 2  # rad²: the most an angle in [0, π] can have, half at each end


def bounded_angle_covariance(cov: np.ndarray) -> np.ndarray:
    """``cov`` (..., n, n) with α's variance at most ``ALPHA_VARIANCE_BOUND``: α lies in [0, π], so
    no honest variance of it is larger, whatever a fusion's own (the EKF's P_αα grows while nothing
    is measured and where the torque's fit test lets the ratio in; out of range σ_α reached 270°
    while the grip held the object and 580° in a fast fall). α's row and column are scaled
    together, which keeps the covariance positive semi-definite and α's correlations. Both fusions'
    estimates pass through it."""
    excess = cov[..., 0, 0] / ALPHA_VARIANCE_BOUND
    if not np.any(excess > 1.0):
        return cov
    scale = np.ones(cov.shape[:-1])
    scale[..., 0] = 1.0 / np.sqrt(np.maximum(excess, 1.0))
    return cov * (scale[..., :, None] * scale[..., None, :])


@lru_cache(maxsize=8)
def gate_threshold(rows: int) -> float:
    """The normalised squared residual beyond which a measurement of ``rows`` components is an outlier."""
    return float(chi2.ppf(GATE_PROBABILITY, rows))


class Correlation(enum.Enum):
    INFLATION = "inflation"
    BIAS = "bias"


@dataclasses.dataclass(frozen=True)
class EkfConfig:
    """The measurement model's settings, which both fusions use (the name is the checkpoint's key).
    ``r_inflation`` multiplies the network's variances of α and ω (≥ 1) in the INFLATION
    treatment, and ``r_inflation_fast`` instead of it while the state turns faster than
    ``fast_speed_deg_s`` (None: ``r_inflation`` at every speed; :func:`fusion.noise.measure_fast_inflation`);
    ``bias_rho`` (per-sample correlation) and ``bias_share`` (share of σ̂² that is correlated)
    define the BIAS treatment's error states."""

    correlation: Correlation = Correlation.INFLATION
    r_inflation: tuple[float, float] = (1.0, 1.0)
    r_inflation_fast: tuple[float, float] | None = None
    fast_speed_deg_s: float = FAST_SPEED_DEG_S
    bias_rho: tuple[float, float] = (0.0, 0.0)
    bias_share: tuple[float, float] = (0.0, 0.0)
    gate_nis: float = gate_threshold(2)
    zero_velocity_sigma_deg_s: float = 0.5
    hold_samples: int = 15  # the starting hold's frames that set the torque's reference (fusion.torque)
    still_torque_nmm: float | None = None  # a steady starting hold's torque band, N·mm (fusion.grip_monitor)
    torque: TorqueNoise | None = None  # the gravity-torque measurement's noise (None: not used)


@dataclasses.dataclass(frozen=True)
class Rows:
    """Measurement rows linearised at a state: z − h(x) ≈ h·δ + v. Shapes (..., m, dim) for ``h``
    and (..., m) for the rest; ``active`` False where a row does not apply (not measured, a
    constraint not violated), and such a row's other entries are finite and meaningless."""

    h: np.ndarray
    residual: np.ndarray
    variance: np.ndarray
    active: np.ndarray


class StateSpace:
    """The layout, transition and measurements for one trial's initial tilt ``phi0_rad``."""

    def __init__(self, model: PivotModel, config: EkfConfig, *, phi0_rad: float) -> None:
        self.model, self.config, self.phi0 = model, config, phi0_rad
        self.unclipped = PivotModel(dataclasses.replace(model.params, friction_stops=False), augmented=model.augmented)
        self.bias = config.correlation is Correlation.BIAS
        rho = list(config.bias_rho) if self.bias else []
        self.offset = None if config.torque is None else model.n + len(rho)  # index of b_τ
        self.offset_limit = (math.inf if config.torque is None  # the bound on |b_τ| (ratio units)
                             else OFFSET_BOUND_SIGMAS * math.sqrt(config.torque.offset_variance))
        if config.torque is not None:
            rho.append(config.torque.rho)
        self.rho = np.asarray(rho, dtype=float)
        self.dim = model.n + len(rho)
        # the NIS gates by the number of rows measured: the network's (both components at
        # ``gate_nis``, one alone at the same probability) and the torque ratio's
        self.network_gates = {2: config.gate_nis, 1: float(chi2.ppf(chi2.cdf(config.gate_nis, 2), 1))}
        self.torque_gates = {1: gate_threshold(1)}
        self.h_network = np.eye(2, self.dim)
        if self.bias:
            self.h_network[:, model.n:model.n + 2] = np.eye(2)  # z = [α, ω] + b + v
        # the network's R factors (network_variance, each step): per component, slow and fast
        self._r_factor = (1.0 - np.asarray(config.bias_share)) if self.bias else np.asarray(config.r_inflation)
        self._r_factor_fast = (None if self.bias or config.r_inflation_fast is None
                               else np.asarray(config.r_inflation_fast))
        self._fast_rad_s = math.radians(config.fast_speed_deg_s)

    # --- the prior and the transition -------------------------------------------------------

    def initial_mean(self) -> np.ndarray:
        return np.r_[self.model.initial_state(), np.zeros(self.dim - self.model.n)]

    def initial_covariance(self, network_sigma: np.ndarray | None = None) -> np.ndarray:
        """P₀; the error states' block is their stationary variance share·σ̂² at the first σ̂
        (rad, rad/s; None: not yet known, zero)."""
        n, p = self.model.n, np.zeros((self.dim, self.dim))
        p[:n, :n] = self.model.initial_covariance()
        if self.bias and network_sigma is not None:
            p[n:n + 2, n:n + 2] = np.diag(np.asarray(self.config.bias_share) * network_sigma**2)
        if self.offset is not None:
            p[self.offset, self.offset] = self.config.torque.offset_variance
        return p

    def process_variance(self, network_sigma: np.ndarray, still: np.ndarray | bool = False) -> np.ndarray:
        """The diagonal of Q per sample (..., dim) given the network's last σ̂ (..., 2): the prior's
        noise, the error states' (1 − ρ²)·share·σ̂², the torque offset's step. Where ``still``
        (...,: the grip holds the object, :class:`fusion.grip_monitor.GripMonitor`) α and ω move by no more
        than the zero-velocity update allows (its σ for ω, that over a sample for α), not by the
        prior's error: the object has not moved since the last sample."""
        sigma = np.asarray(network_sigma, dtype=float)
        q = np.diag(self.model.process_noise()) * np.ones((*sigma.shape[:-1], self.model.n))
        held = math.radians(self.config.zero_velocity_sigma_deg_s) ** 2 * np.array([DT_S**2, 1.0])
        q[..., :2] = np.where(np.asarray(still)[..., None], held, q[..., :2])
        parts = [q]
        if self.bias:
            rho, share = np.asarray(self.config.bias_rho), np.asarray(self.config.bias_share)
            parts.append((1.0 - rho**2) * share * sigma**2)
        if self.offset is not None:
            parts.append(np.full((*sigma.shape[:-1], 1), self.config.torque.offset_step_variance))
        return np.concatenate(parts, axis=-1)

    def transition(self, x: np.ndarray, u: np.ndarray, held: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(x_{k+1}, F) from x (dim,) and u = [N, φ0]: the clipped mean, the unclipped Jacobian, in
        one casadi call (the unclipped step and its Jacobian; the clip in numpy, as the prior's).
        ``held`` (the grip holds the object): friction's branch of the clip, mean and Jacobian — the
        object stays, and says nothing of the gains that an unclipped reversal would."""
        n = self.model.n
        free, f_free = self.unclipped.step_jacobian(x[:n], u)
        if self.model.params.friction_stops:
            d = float(self.model.direction(x[:n], u))  # the clip keeps ω from crossing zero, α from turning back
            free[0], free[1] = x[0] + d * max(d * (free[0] - x[0]), 0.0), d * max(d * free[1], 0.0)
            if held:
                free[0], free[1] = x[0], 0.0
                f_free = f_free.copy()
                f_free[0], f_free[1] = np.eye(1, n), 0.0
        f = np.zeros((self.dim, self.dim))
        f[:n, :n] = f_free
        f[n:, n:] = np.diag(self.rho)
        return np.r_[free, self.rho * x[n:]], f

    def predict(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """x_{k+1} (dim,) from x (dim,) and u: :meth:`transition`'s mean alone, in one casadi call."""
        n = self.model.n
        return np.r_[self.model.step(x[:n], u), self.rho * x[n:]]

    def transition_each(self, x: np.ndarray, u: np.ndarray, stuck: np.ndarray | None = None,
                        held: np.ndarray | None = None, direction: np.ndarray | None = None, *,
                        regularised_rad_s: float | None = None, blend_rad_s: float | None = None) -> tuple[np.ndarray, ...]:
        """The prior's clipped step from each of T states (T, dim) with its input (T, 2), and its exact Jacobian
        on a branch: friction against ``direction`` (T,: ±1; None: each state's own) and the clip's ``stuck`` (T,
        2), the weight of its branch that holds α (column 0: α_{k+1} = α_k) and ω (column 1: ω_{k+1} = 0)
        against the free step (1 or True: held; 0 or False: free); None: held where it is at x (the unclipped
        step turns α back against the direction, or ω through zero), and on every step ``held`` (T,) marks
        (the grip holds the object: friction's branch). ``blend_rad_s`` (b): where the choice is made, the
        weight ramps from 0 to 1 across the clip's boundary instead of jumping, over ω_{k+1} ∈ [b, −b]
        (α_{k+1} − α_k over b·dt), so that a state within b of stopping gets a weight that moves with it.
        With ``regularised_rad_s`` (v), the step with friction regularised at that speed scale instead
        (:meth:`PivotModel.regularised_step_jacobian_each`: no direction, no clip), held only where ``held``.
        Returns (x_{k+1}, F, stuck, direction) (one casadi call)."""
        n, held = self.model.n, np.zeros(len(x), bool) if held is None else np.asarray(held, bool)
        if regularised_rad_s is not None:
            free, f_free = self.model.regularised_step_jacobian_each(x[:, :n], u, regularised_rad_s)
            d, stuck = np.ones(len(x)), np.repeat(held[:, None], 2, axis=1)
        else:
            d = self.model.direction(x[:, :n], u) if direction is None else np.asarray(direction, dtype=float)
            free, f_free = self.unclipped.step_jacobian_each(x[:, :n], u, d)
        if stuck is None:
            margin = np.stack([d * (free[:, 0] - x[:, 0]), d * free[:, 1]], axis=1)  # < 0: the clip holds
            stuck = (margin < 0.0 if blend_rad_s is None
                     else np.clip(0.5 - margin / (2.0 * blend_rad_s * np.array([DT_S, 1.0])), 0.0, 1.0))
            stuck = np.where(held[:, None], True, stuck)
        stuck = stuck * self.model.params.friction_stops
        x_next = np.concatenate([free, self.rho * x[:, n:]], axis=1)
        f = np.zeros((len(x), self.dim, self.dim))
        f[:, :n, :n] = f_free
        f[:, np.arange(n, self.dim), np.arange(n, self.dim)] = self.rho
        w = np.asarray(stuck, dtype=float)  # exact on either branch: w·held + (1 − w)·free
        x_next[:, 0] = w[:, 0] * x[:, 0] + (1.0 - w[:, 0]) * x_next[:, 0]
        f[:, 0] = w[:, :1] * np.eye(1, self.dim) + (1.0 - w[:, :1]) * f[:, 0]
        x_next[:, 1] *= 1.0 - w[:, 1]
        f[:, 1] *= 1.0 - w[:, 1:]
        return x_next, f, stuck, d

    # --- the measurements -------------------------------------------------------------------

    def network_variance(self, variance: np.ndarray, omega: np.ndarray) -> np.ndarray:
        """R's diagonal (..., 2) from the network's σ̂² (..., 2) at states turning at ``omega``
        (..., rad/s): times the measured integrated autocorrelation, the fast one above
        ``fast_speed_deg_s`` (INFLATION), or its white share (BIAS; the rest is the error states')."""
        if self._r_factor_fast is None:
            return variance * self._r_factor
        fast = np.abs(np.asarray(omega)) > self._fast_rad_s
        return variance * np.where(fast[..., None], self._r_factor_fast, self._r_factor)

    def network(self, x: np.ndarray, z: np.ndarray, variance: np.ndarray) -> Rows:
        """The network's (α̂, ω̂) (..., 2) with its σ̂² (..., 2), R at the state's own speed; a
        component is measured where both are finite."""
        active = np.isfinite(z) & np.isfinite(variance)
        residual = np.where(active, z, 0.0) - x @ self.h_network.T
        r = np.where(active, self.network_variance(np.where(active, variance, 1.0), x[..., 1]), 1.0)
        return Rows(np.broadcast_to(self.h_network, (*z.shape, self.dim)), residual, r, active)

    def zero_velocity(self, x: np.ndarray, holding: np.ndarray) -> Rows:
        """ω = 0 (one row) where ``holding`` (...,): the grip holds the object still."""
        h = np.zeros((*np.shape(holding), 1, self.dim))
        h[..., 0, 1] = 1.0
        sigma = math.radians(self.config.zero_velocity_sigma_deg_s)
        return Rows(h, -x[..., 1:2], np.full(np.shape(holding) + (1,), sigma**2), np.asarray(holding)[..., None])

    def torque(self, x: np.ndarray, ratio: np.ndarray, at_alpha: np.ndarray | None = None) -> Rows:
        """The measured torque ratio (...,) (:mod:`fusion.torque`): z = cos(φ0 + α)/cos φ0 + b_τ + v,
        with R at the state's own speed (one row; inactive without the torque or a ratio),
        linearised at the state, or in α at ``at_alpha`` (rad; the filter's choice of the ratio's
        branch, :meth:`torque_linearisation_angle`)."""
        ratio = np.asarray(ratio, dtype=float)
        h = np.zeros((*ratio.shape, 1, self.dim))
        if self.offset is None:
            zeros = np.zeros(ratio.shape + (1,))
            return Rows(h, zeros, zeros + 1.0, np.zeros(ratio.shape + (1,), bool))
        c = math.cos(self.phi0)
        alpha, omega, offset = x[..., 0], x[..., 1], x[..., self.offset]
        at = alpha if at_alpha is None else at_alpha
        h[..., 0, 0] = -np.sin(self.phi0 + at) / c
        h[..., 0, self.offset] = 1.0
        active = np.isfinite(ratio)
        residual = np.where(active, ratio, 0.0) - self.predicted_ratio(at, offset) - h[..., 0, 0] * (alpha - at)
        return Rows(h, residual[..., None], self.config.torque.white_variance(omega)[..., None], active[..., None])

    def predicted_ratio(self, alpha: np.ndarray, offset: np.ndarray) -> np.ndarray:
        """The torque ratio the state says, h = cos(φ0 + α)/cos φ0 + b_τ (α in rad)."""
        return np.cos(self.phi0 + alpha) / math.cos(self.phi0) + offset

    def torque_linearisation_angle(self, alpha: float, ratio: float) -> float:
        """Where the filter linearises the measured ratio for a state at ``alpha`` (rad): at
        ``alpha``, unless every angle in [0, π] that explains the ratio (exactly, or an end of the
        range to within 3σ of its error at rest) lies beyond a fold of the ratio (its maximum at
        α = −φ0, its minimum at π − φ0) from it, or to one side of a state on a fold — then at the
        nearest such angle. From φ0 < 0 a state left short of the first fold by a lagging network
        reads a ratio below 1 as α < 0; from φ0 > 0 the inertial torque of an object swinging back
        can read near the minimum, and a state pushed past it reads the recovery as α rising to π.
        On a fold (no angle in [0, π] would move the ratio by σ₀ to first order; φ0 = 0 starts on
        one) the ratio has no gradient: a state no network moves (out of its input envelope) would
        stay there whatever the ratio said. Angles on both sides: the state's side is kept."""
        phi0, cos_phi0 = self.phi0, math.cos(self.phi0)
        exact = [] if abs(ratio * cos_phi0) > 1.0 else [  # a ratio beyond the extremes has no angle
            float(a) for a in self.ratio_angles(np.asarray(ratio)) if 0.0 <= a <= math.pi]
        explaining = exact + [end for end in (0.0, math.pi) if abs(math.cos(phi0 + end) / cos_phi0 - ratio)
                              <= 3.0 * self.config.torque.sigma_rest]
        on_fold = abs(math.sin(phi0 + alpha)) * math.pi < self.config.torque.sigma_rest * cos_phi0
        if on_fold and exact and (min(explaining) > alpha or max(explaining) < alpha):
            return min(explaining, key=lambda a: abs(a - alpha))
        branch = self._ratio_branch(alpha)
        beyond = [a for a in explaining if self._ratio_branch(a) != branch]
        if not beyond or len(beyond) < len(explaining):
            return alpha
        return min(beyond, key=lambda a: abs(a - alpha))

    def ratio_angles(self, ratio: np.ndarray) -> np.ndarray:
        """(3, ...) rad: the angles whose ratio cos(φ0 + α)/cos φ0 is ``ratio`` (...,), one on each of
        the three branches that meet [0, π] (a ratio beyond the extremes: the nearer fold's)."""
        spread = np.arccos(np.clip(ratio * math.cos(self.phi0), -1.0, 1.0))
        return np.stack([-self.phi0 - spread, -self.phi0 + spread, 2.0 * math.pi - self.phi0 - spread])

    def _ratio_branch(self, alpha: float) -> int:
        """Which monotone branch of cos(φ0 + α) ``alpha`` (rad) is on: the folds are at φ0 + α = kπ."""
        return math.floor((alpha + self.phi0) / math.pi)

    def disagreement(self, x: np.ndarray, p_alpha: np.ndarray, z_alpha: np.ndarray, var_alpha: np.ndarray,
                     ratio: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """How far each source of α is from a state, and how far it is expected to be: the squared
        gaps and their variances (rad², each (..., 2): the network, the torque ratio; NaN where a
        source did not measure). The network's (α̂_net − α)² against σ̂² + P_αα (one frame's σ̂², not
        R, whose inflation is for many correlated frames); the ratio's (α_τ − α)² against
        R_τ/s² + P_αα, where α_τ is the angle nearest α whose ratio is the measured one (the nearer
        fold where none is), R_τ the ratio's whole variance at the state's speed (its offset's
        stationary share and the white part: the ratio as a source of its own, not through the
        filter's estimate of its offset) and s its slope there. Both fusions add what the recent
        ones show beyond their variances to P_αα (:class:`~fusion.disagreement.DisagreementFloor`)."""
        alpha = x[..., 0]
        net = np.isfinite(z_alpha) & np.isfinite(var_alpha)
        gap2 = [np.where(net, (z_alpha - alpha) ** 2, np.nan)]
        variance = [np.where(net, var_alpha + p_alpha, np.nan)]
        if self.offset is None:
            gap2.append(np.full_like(gap2[0], np.nan))
            variance.append(np.full_like(gap2[0], np.nan))
        else:
            measured = np.isfinite(ratio)
            gap2.append(np.where(measured, np.min(np.abs(self.ratio_angles(np.nan_to_num(ratio)) - alpha), axis=0) ** 2,
                                 np.nan))
            slope = np.maximum(np.abs(np.sin(self.phi0 + alpha) / math.cos(self.phi0)), 1e-6)
            noise = self.config.torque
            ratio_var = (noise.offset_variance + noise.white_variance(x[..., 1])) / slope**2
            variance.append(np.where(measured, ratio_var + p_alpha, np.nan))
        return np.stack(gap2, axis=-1), np.stack(variance, axis=-1)

    def constraints(self, x: np.ndarray) -> Rows:
        """The soft constraints ω ≥ 0 (row 0: ω = 0; a prior that does not swing), α ∈ [0, π] (row 1: α
        at its nearer bound) and, with the torque, |b_τ| ≤ ``OFFSET_BOUND_SIGMAS``·σ (row 2: b_τ at its
        nearer bound), active where violated."""
        alpha, omega = x[..., 0], x[..., 1]
        h = np.zeros((*alpha.shape, 3, self.dim))
        h[..., 0, 1] = h[..., 1, 0] = 1.0
        bound = np.where(alpha < 0.5 * math.pi, 0.0, math.pi)
        offset, limit = (np.zeros_like(alpha) if self.offset is None else x[..., self.offset]), self.offset_limit
        if self.offset is not None:
            h[..., 2, self.offset] = 1.0
        residual = np.stack([-omega, bound - alpha, np.clip(offset, -limit, limit) - offset], axis=-1)
        sigmas = np.array([CONSTRAINT_SIGMA_RAD_S, ALPHA_CONSTRAINT_SIGMA_RAD, OFFSET_CONSTRAINT_SIGMA])
        variance = np.broadcast_to(sigmas**2, residual.shape)
        return Rows(h, residual, variance, self.violated(x))

    def violated(self, x: np.ndarray) -> np.ndarray:
        """Which of :meth:`constraints`' rows are active at x (..., dim): (..., 3) bool."""
        alpha, omega = x[..., 0], x[..., 1]
        offset = np.zeros_like(alpha) if self.offset is None else x[..., self.offset]
        return np.stack([(omega < 0.0) & (not self.model.params.swings), (alpha < 0.0) | (alpha > math.pi),
                         np.abs(offset) > self.offset_limit], axis=-1)
