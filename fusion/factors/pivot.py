"""gtsam factors for the pivot state x = [α, ω(, κ, β)] (rad, rad/s; a gtsam Vector per step).

* ``dynamics_factor``: x_{k+1} − f(x_k, u_k) with the casadi prior's step and Jacobian;
* ``measurement_factor``: the network's (α̂, ω̂) with its own per-step noise, optionally robust (Huber);
* ``zero_velocity_factor``: ω = 0 while the grip holds the object;
* priors are gtsam's own ``PriorFactorVector``.

Python ``CustomFactor``s call back into Python for every evaluation (slow, but exact Jacobians).
"""

from __future__ import annotations

from collections.abc import Sequence

import gtsam
import numpy as np

from fusion.dynamics import PivotModel

HUBER_K = 1.345  # the usual 95 %-efficiency Huber threshold, in whitened units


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
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=float))
    if robust:
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K), noise)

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


def prior_factor(key: int, mean: np.ndarray, cov: np.ndarray) -> gtsam.PriorFactorVector:
    return gtsam.PriorFactorVector(key, np.asarray(mean, dtype=float), gtsam.noiseModel.Gaussian.Covariance(cov))
