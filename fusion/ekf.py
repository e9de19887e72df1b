"""Online fusion: the network's (α̂, ω̂) with its predicted variance as measurements of the pivot
dynamics prior, in filterpy's ExtendedKalmanFilter, one step per 60 Hz frame.

Per step: predict with the prior (casadi step and Jacobian), then update with the network
(R = diag(σ̂²) times ``r_inflation``), gated on the normalised innovation squared (NIS); then the
soft constraints (ω ≥ 0, α in [0, π]) as pseudo-measurements when violated, and a zero-velocity
pseudo-measurement while the grip holds the object. The network's errors are correlated in time,
so a frame carries less than one frame's worth of information: ``r_inflation`` is their integrated
autocorrelation, measured on training trials (:func:`measure_inflation`), not guessed.
State and internals in rad / rad/s; the API speaks degrees.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from fusion.dynamics import PivotModel

GATE_PROBABILITY = 0.9999
CONSTRAINT_SIGMA_RAD_S = math.radians(1.0)
MAX_INFLATION_LAG = 120


@dataclasses.dataclass(frozen=True)
class EkfConfig:
    """Filter settings. ``r_inflation`` multiplies the network's variances of α and ω (≥ 1)."""

    r_inflation: tuple[float, float] = (1.0, 1.0)
    gate_nis: float = float(chi2.ppf(GATE_PROBABILITY, 2))
    zero_velocity_sigma_deg_s: float = 0.5
    hold_samples: int = 15


@dataclasses.dataclass(frozen=True)
class FusedEstimate:
    """α (deg), ω (deg/s), their 2×2 covariance (deg, deg/s units), and the step's NIS (nan if skipped)."""

    alpha_deg: float
    omega_deg_s: float
    cov: np.ndarray
    nis: float
    gated: bool


class _PriorEkf(ExtendedKalmanFilter):
    """filterpy's EKF with the prior's nonlinear propagation (filterpy's own predict is linear)."""

    def __init__(self, model: PivotModel) -> None:
        super().__init__(dim_x=model.n, dim_z=2)
        self.model = model
        self.u = np.zeros(2)

    def predict_x(self, u=0) -> None:
        x_next, self.F = self.model.step_jacobian(self.x.ravel(), self.u)
        self.x = x_next.reshape(-1, 1)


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
    """The filter over one trial. ``step`` takes the network's estimate in degrees."""

    def __init__(self, model: PivotModel, config: EkfConfig, *, phi0_rad: float) -> None:
        self.model, self.config, self.phi0 = model, config, phi0_rad
        self.kf = _PriorEkf(model)
        self.kf.x = model.initial_state().reshape(-1, 1)
        self.kf.P = model.initial_covariance()
        self.kf.Q = model.process_noise()
        self._h = np.eye(2, model.n)
        self._hold = GripMonitor(config.hold_samples)
        self._first = True

    def step(self, *, alpha_deg: float, omega_deg_s: float, alpha_var: float, omega_var: float,
             normal_n: float, gripper_cmd: float) -> FusedEstimate:
        """One frame: predict (except on the first), update, constrain. A non-finite network
        estimate (a dropped frame) makes it a predict-only step."""
        self.kf.u = np.array([normal_n, self.phi0])
        if not self._first:
            self.kf.predict()
        self._first = False
        nis, gated = float("nan"), False
        z = np.radians([alpha_deg, omega_deg_s])
        r = np.diag(np.radians(np.sqrt([alpha_var, omega_var])) ** 2 * np.asarray(self.config.r_inflation))
        if np.isfinite(z).all() and np.isfinite(r).all():
            y = z - self._h @ self.kf.x.ravel()
            s = self._h @ self.kf.P @ self._h.T + r
            nis = float(y @ np.linalg.solve(s, y))
            gated = nis > self.config.gate_nis
            if not gated:
                self._update(z, self._h, r)
        if self._hold.update(gripper_cmd=gripper_cmd, normal_n=normal_n):
            self._pseudo(1, 0.0, math.radians(self.config.zero_velocity_sigma_deg_s))
        self._constrain()
        x, p = self.kf.x.ravel(), self.kf.P[:2, :2]
        scale = np.degrees(1.0)
        return FusedEstimate(alpha_deg=x[0] * scale, omega_deg_s=x[1] * scale, cov=p * scale**2, nis=nis, gated=gated)

    def _update(self, z: np.ndarray, h: np.ndarray, r: np.ndarray) -> None:
        self.kf.update(z.reshape(-1, 1), HJacobian=lambda x: h, Hx=lambda x: h @ x, R=r)
        self.kf.P = 0.5 * (self.kf.P + self.kf.P.T)  # keep P symmetric

    def _pseudo(self, index: int, value: float, sigma: float) -> None:
        """A scalar pseudo-measurement x[index] = value ± sigma (filterpy with a 1-row H)."""
        h = np.zeros((1, self.model.n))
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


def measure_inflation(errors: Sequence[np.ndarray], sigmas: Sequence[np.ndarray]) -> float:
    """Integrated autocorrelation 1 + 2·Σρ_k of the normalised network errors e/σ (pooled over
    trials, lags while ρ stays positive): how many frames one independent error spans."""
    z = [np.asarray(e) / np.asarray(s) for e, s in zip(errors, sigmas)]
    var = float(np.mean(np.concatenate(z) ** 2))
    total = 1.0
    for lag in range(1, MAX_INFLATION_LAG):
        pairs = [(a[:-lag] * a[lag:]) for a in z if len(a) > lag]
        if not pairs:
            break
        rho = float(np.mean(np.concatenate(pairs))) / var
        if rho <= 0:
            break
        total += 2.0 * rho
    return total

