"""gtsam factors for the pivot state x = [α, ω(, κ, β)] (rad, rad/s; a gtsam Vector per step).

* ``dynamics_factor``: x_{k+1} − f(x_k, u_k) with the casadi prior's step and Jacobian;
* ``measurement_factor``: the network's (α̂, ω̂) with its own per-step noise, optionally robust (Huber);
* ``zero_velocity_factor``: ω = 0 while the grip holds the object;
* ``torque_factor``: the pads' measured torque ratio r = cos(φ0 + α)/cos φ0 + b (``fusion.torque``),
  with b the ratio's offset (a gtsam 1-vector of its own per step), optionally robust (Tukey);
* ``offset_factor``: the offset's Gauss-Markov step b_{k+1} = ρ·b_k + w;
* priors are gtsam's own ``PriorFactorVector``.

Python ``CustomFactor``s call back into Python for every evaluation (slow, but exact Jacobians).
"""

from __future__ import annotations

from collections.abc import Sequence

import gtsam
import numpy as np

from fusion.dynamics import PivotModel
from fusion.torque import torque_ratio

HUBER_K = 1.345  # the usual 95 %-efficiency Huber threshold, in whitened units
TUKEY_C = 4.685  # the usual 95 %-efficiency biweight threshold, in whitened units


def _diagonal(sigmas: Sequence[float], loss: gtsam.noiseModel.mEstimator.Base | None) -> gtsam.noiseModel.Base:
    """Independent noise of standard deviations ``sigmas``, weighted by the M-estimator ``loss`` if any."""
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=float))
    return noise if loss is None else gtsam.noiseModel.Robust.Create(loss, noise)


def dynamics_factor(model: PivotModel, key_k: int, key_next: int, u: Sequence[float],
                    noise: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    u = np.asarray(u, dtype=float)
    eye = np.eye(model.n)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        x_k, x_next = values.atVector(this.keys()[0]), values.atVector(this.keys()[1])
        predicted, f = model.step_jacobian(x_k, u)
        if jacobians is not None:
            jacobians[0] = -f
            jacobians[1] = eye
        return x_next - predicted

    return gtsam.CustomFactor(noise, [key_k, key_next], error)


def measurement_factor(key: int, z: Sequence[float], sigmas: Sequence[float], *, n: int,
                       robust: bool = False) -> gtsam.CustomFactor:
    """The network's estimate of (α, ω) (rad, rad/s) with standard deviations ``sigmas``."""
    z = np.asarray(z, dtype=float)
    h = np.eye(2, n)
    noise = _diagonal(sigmas, gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K) if robust else None)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        x = values.atVector(this.keys()[0])
        if jacobians is not None:
            jacobians[0] = h
        return x[:2] - z

    return gtsam.CustomFactor(noise, [key], error)


def zero_velocity_factor(key: int, sigma: float, *, n: int) -> gtsam.CustomFactor:
    """ω = 0 ± sigma (rad/s): the grip holds the object still."""
    h = np.zeros((1, n))
    h[0, 1] = 1.0

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        x = values.atVector(this.keys()[0])
        if jacobians is not None:
            jacobians[0] = h
        return x[1:2]

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, sigma), [key], error)


def torque_factor(state_key: int, offset_key: int, ratio: float, phi0_rad: float, sigma: float, *, n: int,
                  robust: bool = False) -> gtsam.CustomFactor:
    """The measured torque ratio (``fusion.torque.measured_ratios``) with white noise ``sigma``
    (ratio units): error cos(φ0 + α)/cos φ0 + b − r, on the state (n) and the offset b (1).

    ``robust``: Tukey's biweight, which gives no weight at all beyond ``TUKEY_C``·σ, as the EKF's
    gate rejects such a ratio. Its outliers are gross and last (a struck stop carries the object
    for the rest of the trial, a slip's onset drops the torque): Huber would keep pulling with
    bounded weight at every one of those frames."""
    d_alpha, h_offset = np.eye(1, n), np.ones((1, 1))

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        alpha, offset = values.atVector(this.keys()[0])[0], values.atVector(this.keys()[1])[0]
        value, slope = torque_ratio(float(alpha), phi0_rad)
        if jacobians is not None:
            jacobians[0] = slope * d_alpha
            jacobians[1] = h_offset
        return np.array([value + offset - ratio])

    loss = gtsam.noiseModel.mEstimator.Tukey.Create(TUKEY_C) if robust else None
    return gtsam.CustomFactor(_diagonal([sigma], loss), [state_key, offset_key], error)


def offset_factor(key_k: int, key_next: int, rho: float, sigma: float) -> gtsam.CustomFactor:
    """The torque ratio's offset decays by ``rho`` per step with process noise ``sigma`` (ratio
    units): error b_{k+1} − ρ·b_k."""
    h_k, h_next = np.array([[-rho]]), np.ones((1, 1))

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        if jacobians is not None:
            jacobians[0] = h_k
            jacobians[1] = h_next
        return values.atVector(this.keys()[1]) - rho * values.atVector(this.keys()[0])

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, sigma), [key_k, key_next], error)


def prior_factor(key: int, mean: np.ndarray, cov: np.ndarray) -> gtsam.PriorFactorVector:
    return gtsam.PriorFactorVector(key, np.asarray(mean, dtype=float), gtsam.noiseModel.Gaussian.Covariance(cov))
