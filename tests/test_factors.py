"""Every factor's Jacobians against numerical differentiation of its own error."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fusion.dynamics import PivotModel, PriorParams
from fusion.factors import (
    dynamics_factor,
    measurement_factor,
    offset_factor,
    prior_factor,
    torque_factor,
    zero_velocity_factor,
)
from fusion.smoother import offset_key

PARAMS = PriorParams(kappa=50.0, beta=4.0, damping=2.0, kappa_std=10.0, beta_std=1.0, sigma_alpha=1e-3,
                     sigma_omega=0.05, sigma_kappa_step=0.5, sigma_beta_step=0.1)


def _check_jacobians(factor, values: gtsam.Values, eps: float = 1e-6) -> None:
    """Compare the factor's (whitened) linearisation with central differences of its whitened error."""
    linear = factor.linearize(values)
    a, _ = linear.jacobian()
    keys = list(factor.keys())
    dims = [values.atVector(k).size for k in keys]

    def whitened(vals):
        return factor.whitenedError(vals) if hasattr(factor, "whitenedError") else factor.unwhitenedError(vals)

    numeric = []
    for key, dim in zip(keys, dims):
        for i in range(dim):
            plus, minus = gtsam.Values(values), gtsam.Values(values)
            step = np.zeros(dim)
            step[i] = eps
            plus.update(key, values.atVector(key) + step)
            minus.update(key, values.atVector(key) - step)
            numeric.append((whitened(plus) - whitened(minus)) / (2 * eps))
    np.testing.assert_allclose(a, np.column_stack(numeric), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("augmented", [False, True])
def test_dynamics_factor_jacobians(augmented):
    model = PivotModel(PARAMS, augmented=augmented)
    values = gtsam.Values()
    x0 = model.initial_state() + np.r_[0.3, 2.0, [0.0] * (model.n - 2)]
    values.insert(0, x0)
    values.insert(1, model.step(x0, [3.0, 0.1]) + 0.01)
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(np.diag(model.process_noise())))
    _check_jacobians(dynamics_factor(model, 0, 1, [3.0, 0.1], noise), values)


def test_measurement_factor_jacobians_and_error():
    values = gtsam.Values()
    values.insert(7, np.array([0.5, 1.0, 40.0, 3.0]))
    f = measurement_factor(7, [0.4, 1.3], [0.02, 0.3], n=4)
    np.testing.assert_allclose(f.unwhitenedError(values), [0.1, -0.3])
    _check_jacobians(f, values)


def test_robust_measurement_factor_downweights_only_outliers():
    values = gtsam.Values()
    values.insert(7, np.array([0.5, 1.0]))
    near = [0.49, 1.1]  # whitened residual inside the Huber threshold: plain least squares
    _check_jacobians(measurement_factor(7, near, [0.02, 0.3], n=2, robust=True), values)
    assert measurement_factor(7, near, [0.02, 0.3], n=2, robust=True).error(values) == pytest.approx(
        measurement_factor(7, near, [0.02, 0.3], n=2).error(values))
    far = [0.1, 1.0]  # 20 σ away
    assert measurement_factor(7, far, [0.02, 0.3], n=2, robust=True).error(values) < 0.2 * measurement_factor(
        7, far, [0.02, 0.3], n=2).error(values)


def test_zero_velocity_and_prior_factors():
    values = gtsam.Values()
    values.insert(3, np.array([0.2, 0.05]))
    z = zero_velocity_factor(3, 0.01, n=2)
    np.testing.assert_allclose(z.unwhitenedError(values), [0.05])
    _check_jacobians(z, values)
    p = prior_factor(3, np.zeros(2), np.diag([1e-2, 4e-2]))
    assert p.error(values) == pytest.approx(0.5 * (0.2**2 / 1e-2 + 0.05**2 / 4e-2))


@pytest.mark.parametrize("alpha, phi0", [(0.4, 0.3), (1.2, -0.5)])
def test_torque_factor_jacobians_and_error(alpha, phi0):
    values = gtsam.Values()
    values.insert(5, np.array([alpha, 0.8, 40.0, 3.0]))
    values.insert(offset_key(5), np.array([0.03]))
    ratio = np.cos(phi0 + alpha) / np.cos(phi0) + 0.01
    f = torque_factor(5, offset_key(5), ratio, phi0, 0.05, n=4)
    np.testing.assert_allclose(f.unwhitenedError(values), [0.02])
    _check_jacobians(f, values)


def test_robust_torque_factor_gives_gross_outliers_no_weight():
    """As the EKF's gate rejects them: beyond Tukey's threshold the cost is flat, the gradient zero."""
    values = gtsam.Values()
    values.insert(5, np.array([0.4, 0.8]))
    values.insert(offset_key(5), np.array([0.0]))
    expected = np.cos(0.7) / np.cos(0.3)

    def robust(sigmas_off):
        return torque_factor(5, offset_key(5), expected - 0.05 * sigmas_off, 0.3, 0.05, n=2, robust=True)

    assert robust(6.0).error(values) == pytest.approx(robust(20.0).error(values))
    np.testing.assert_allclose(robust(6.0).linearize(values).jacobian()[0], 0.0, atol=1e-12)
    assert np.abs(robust(2.0).linearize(values).jacobian()[0]).max() > 0.1


def test_offset_factor_jacobians_and_error():
    values = gtsam.Values()
    values.insert(offset_key(3), np.array([0.05]))
    values.insert(offset_key(4), np.array([0.02]))
    f = offset_factor(offset_key(3), offset_key(4), 0.9, 0.01)
    np.testing.assert_allclose(f.unwhitenedError(values), [0.02 - 0.9 * 0.05])
    _check_jacobians(f, values)
