"""Online fusion: the network's (α̂, ω̂) with its predicted variance as measurements of the pivot
dynamics prior, in filterpy's ExtendedKalmanFilter, one step per 60 Hz frame.

Per step: predict with the prior (casadi step and Jacobian), then update with the network,
gated on the normalised innovation squared (NIS); then the soft constraints (ω ≥ 0, α in [0, π])
as pseudo-measurements when violated, and a zero-velocity pseudo-measurement while the grip holds
the object. The network's errors are strongly correlated in time; two treatments, both measured
on training trials rather than guessed:

* ``Correlation.INFLATION`` (default): R = diag(σ̂²) times the errors' integrated autocorrelation
  (:func:`fusion.noise.measure_inflation`): a frame carries less than a frame's worth of information.
* ``Correlation.BIAS``: each measured component gets a Gauss-Markov error state,
  z = x + b + v, b_{k+1} = ρ·b_k + w, carrying ``share`` of the network's variance; ρ and the share
  come from the errors' autocorrelation (:func:`fusion.noise.measure_bias`). The filter then still uses the
  network's fast information while the slow error is estimated, not averaged away. Measured on
  the bundled model it is more accurate but less consistent than INFLATION (README), hence not
  the default.
Everything in rad / rad/s: the network's estimate in, the fused :class:`~fusion.estimate.Estimate` out.
"""

from __future__ import annotations

import dataclasses
import enum
import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from fusion.dynamics import PivotModel
from fusion.estimate import Estimate
from fusion.torque import TorqueNoise, TorqueReference, torque_ratio

GATE_PROBABILITY = 0.9999
TORQUE_GATE_NIS = float(chi2.ppf(GATE_PROBABILITY, 1))
CONSTRAINT_SIGMA_RAD_S = math.radians(1.0)


class Correlation(enum.Enum):
    INFLATION = "inflation"
    BIAS = "bias"


@dataclasses.dataclass(frozen=True)
class EkfConfig:
    """Filter settings. ``r_inflation`` multiplies the network's variances of α and ω (≥ 1) in the
    INFLATION treatment; ``bias_rho`` (per-sample correlation) and ``bias_share`` (share of σ̂² that
    is correlated) define the BIAS treatment's error states."""

    correlation: Correlation = Correlation.INFLATION
    r_inflation: tuple[float, float] = (1.0, 1.0)
    bias_rho: tuple[float, float] = (0.0, 0.0)
    bias_share: tuple[float, float] = (0.0, 0.0)
    gate_nis: float = float(chi2.ppf(GATE_PROBABILITY, 2))
    zero_velocity_sigma_deg_s: float = 0.5
    hold_samples: int = 15
    torque: TorqueNoise | None = None  # the gravity-torque update's noise (None: not used)


class _PriorEkf(ExtendedKalmanFilter):
    """filterpy's EKF with the prior's nonlinear propagation (filterpy's own predict is linear),
    and, after the prior's states, the network-error states decaying by ``rho`` per sample.

    The mean follows the prior as it is (ω clipped at 0: the object only falls); the covariance
    follows the Jacobian of the unclipped step. At rest the clip's derivative is zero, which would
    cut ω and the gains off from every measurement — ω could not rise when the object starts to
    slide, nor κ, β learn from it. ω ≥ 0 is then enforced as the soft constraint of the update."""

    def __init__(self, model: PivotModel, rho: tuple[float, ...]) -> None:
        super().__init__(dim_x=model.n + len(rho), dim_z=2)
        self.model = model
        self.unclipped = PivotModel(dataclasses.replace(model.params, falls_only=False), augmented=model.augmented)
        self.rho = np.asarray(rho)
        self.u = np.zeros(2)

    def predict_x(self, u=0) -> None:
        n = self.model.n
        x = self.x.ravel()
        x_next = self.model.step(x[:n], self.u)
        _, f = self.unclipped.step_jacobian(x[:n], self.u)
        self.F = np.eye(self.dim_x)
        self.F[:n, :n] = f
        self.F[n:, n:] = np.diag(self.rho)
        self.x = np.r_[x_next, self.rho * x[n:]].reshape(-1, 1)


class GripMonitor:
    """Is the grip holding the object still? The command is at or above its starting position and
    the measured grip force at least the starting one (which held the object), for ``hold_samples``."""

    def __init__(self, hold_samples: int) -> None:
        self.hold_samples = hold_samples
        self._start: tuple[float, float] | None = None
        self._run = 0

    def update(self, *, gripper_cmd: float, normal_n: float) -> bool:
        if self._start is None:
            self._start = (gripper_cmd, normal_n)
        cmd0, n0 = self._start
        self._run = self._run + 1 if gripper_cmd >= cmd0 and normal_n >= n0 else 0
        return self._run >= self.hold_samples


class PivotEkf:
    """The filter over one trial, one :meth:`step` per frame."""

    def __init__(self, model: PivotModel, config: EkfConfig, *, phi0_rad: float) -> None:
        self.model, self.config, self.phi0 = model, config, phi0_rad
        self._bias = config.correlation is Correlation.BIAS
        rho = config.bias_rho if self._bias else ()
        self._offset = None if config.torque is None else model.n + len(rho)  # the torque ratio's offset state
        if config.torque is not None:
            rho = (*rho, config.torque.rho)
        self.kf = _PriorEkf(model, rho)
        self.dim = self.kf.dim_x
        self.kf.x = np.zeros((self.dim, 1))
        self.kf.x[: model.n, 0] = model.initial_state()
        self.kf.P = np.zeros((self.dim, self.dim))
        self.kf.P[: model.n, : model.n] = model.initial_covariance()
        self.kf.Q = np.zeros((self.dim, self.dim))
        self.kf.Q[: model.n, : model.n] = model.process_noise()
        if config.torque is not None:  # unobserved (and uncorrelated) until the reference is taken
            i = self._offset
            self.kf.Q[i, i], self.kf.P[i, i] = config.torque.offset_step_variance, config.torque.offset_variance
        self._h = np.eye(2, self.dim)
        if self._bias:
            self._h[:, model.n:model.n + 2] = np.eye(2)  # z = [α, ω] + b + v
        self._sigma = None  # the network's last finite σ̂ (rad, rad/s)
        self._hold = GripMonitor(config.hold_samples)
        self._reference = TorqueReference(phi0_rad, config.hold_samples)
        self._first = True
        # an update of α or ω alone is gated at the same probability as gate_nis is for both
        self._one_component_gate = float(chi2.ppf(chi2.cdf(config.gate_nis, 2), 1))

    def step(self, network: Estimate | None, *, normal_n: float, gripper_cmd: float,
             torque_nmm: float = float("nan")) -> Estimate:
        """One frame: predict (except on the first), update with the network's estimate of it,
        constrain. The update uses the components the network measured (finite mean and variance:
        an α-only network updates α alone); none (``network`` None, a dropped frame) makes it a
        predict-only step. ``torque_nmm``: the pads' torque (:func:`fusion.torque.pad_torque`), for
        the gravity-torque update when configured. Returns the prior's whole state [α, ω(, κ, β)]
        and its covariance, with the step's NIS (NaN if no update) and the network estimate."""
        self.kf.u = np.array([normal_n, self.phi0])
        z, var = (np.full(2, np.nan), np.full(2, np.nan)) if network is None else (network.mean[:2], network.cov.diagonal()[:2])
        sigma = np.sqrt(var)
        measured = np.isfinite(z) & np.isfinite(sigma)
        if measured.any():
            self._sigma = np.where(measured, sigma, np.nan if self._sigma is None else self._sigma)
        if self._bias and self._sigma is not None:
            self._set_bias_noise(np.nan_to_num(self._sigma))
        if not self._first:
            self.kf.predict()
        self._first = False
        nis, gated = float("nan"), False
        if self._bias:
            r = np.diag((1.0 - np.asarray(self.config.bias_share)) * sigma**2)
        else:
            r = np.diag(sigma**2 * np.asarray(self.config.r_inflation))
        if measured.any():
            h, r, z = self._h[measured], r[np.ix_(measured, measured)], z[measured]
            y = z - h @ self.kf.x.ravel()
            s = h @ self.kf.P @ h.T + r
            nis = float(y @ np.linalg.solve(s, y))
            gated = nis > (self.config.gate_nis if measured.all() else self._one_component_gate)
            if not gated:
                self._update(z, h, r)
        if self._hold.update(gripper_cmd=gripper_cmd, normal_n=normal_n):
            self._pseudo(1, 0.0, math.radians(self.config.zero_velocity_sigma_deg_s))
        ratio = self._reference.ratio(torque_nmm)
        if self._offset is not None and math.isfinite(ratio):
            self._gravity_torque(ratio, self.config.torque)
        self._constrain()
        n = self.model.n
        return Estimate(mean=self.kf.x.ravel()[:n].copy(), cov=self.kf.P[:n, :n].copy(), nis=nis, gated=gated,
                        joint=True, network=network)

    def _gravity_torque(self, ratio: float, noise: TorqueNoise) -> None:
        """The measured torque ratio (:mod:`fusion.torque`) as a measurement of α and the ratio's
        offset b, z = ratio(α) + b + v, linearised at the estimate, gated on its own NIS: a slip's
        onset, a taped object or a struck stop carries torque the model has not got."""
        i = self._offset
        x = self.kf.x.ravel()
        value, slope = torque_ratio(float(x[0]), self.phi0)
        h = np.zeros((1, self.dim))
        h[0, 0], h[0, i] = slope, 1.0
        r = noise.white_variance(float(x[1]))
        expected = value + x[i]
        s = float((h @ self.kf.P @ h.T)[0, 0]) + r
        if (ratio - expected) ** 2 / s > TORQUE_GATE_NIS:
            return
        self.kf.update(np.array([[ratio]]), HJacobian=lambda _: h, Hx=lambda _: np.array([[expected]]),
                       R=np.array([[r]]))
        self.kf.P = 0.5 * (self.kf.P + self.kf.P.T)

    def _set_bias_noise(self, sigma: np.ndarray) -> None:
        """Error states follow the network's current σ̂: stationary variance share·σ̂²."""
        n, share, rho = self.model.n, np.asarray(self.config.bias_share), np.asarray(self.config.bias_rho)
        block = slice(n, n + 2)
        self.kf.Q[block, block] = np.diag((1.0 - rho**2) * share * sigma**2)
        if self._first:
            self.kf.P[block, block] = np.diag(share * sigma**2)

    def _update(self, z: np.ndarray, h: np.ndarray, r: np.ndarray) -> None:
        self.kf.update(z.reshape(-1, 1), HJacobian=lambda x: h, Hx=lambda x: h @ x, R=r)
        self.kf.P = 0.5 * (self.kf.P + self.kf.P.T)  # keep P symmetric

    def _pseudo(self, index: int, value: float, sigma: float) -> None:
        """A scalar pseudo-measurement x[index] = value ± sigma (filterpy with a 1-row H)."""
        h = np.zeros((1, self.dim))
        h[0, index] = 1.0
        self._update(np.array([value]), h, np.array([[sigma**2]]))

    def _constrain(self) -> None:
        """Soft constraints: the object only falls (ω ≥ 0), and α stays in [0, π]."""
        x = self.kf.x.ravel()
        if x[1] < 0.0:
            self._pseudo(1, 0.0, CONSTRAINT_SIGMA_RAD_S)
        if x[0] < 0.0:
            self._pseudo(0, 0.0, CONSTRAINT_SIGMA_RAD_S * 0.1)
        elif x[0] > math.pi:
            self._pseudo(0, math.pi, CONSTRAINT_SIGMA_RAD_S * 0.1)
