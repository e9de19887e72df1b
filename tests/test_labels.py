"""The paper's label filter (fusion/data/labels.py) against independent references.

The Kalman filter is checked against filterpy's ``KalmanFilter`` configured straight from the paper's
table (supplementary, "Kalman filter parameters"); the rate smoothing against a hand-built
9-tap triangular window with edge replication.
"""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.signal.windows import triang

from fusion.data.labels import PAPER_LABEL_FILTER, LabelKalman, filter_angle, label_angles, smooth_rate

FS_HZ = 60.0
# The paper's table, written out here rather than taken from fusion.data.labels.
PAPER_A = np.array([[1.0, 1.0 / 60.0], [0.0, 1.0]])
PAPER_C = np.array([[1.0, 0.0]])
PAPER_Q = np.array([[3.25e-6, 6.5e-5], [6.5e-5, 1.3e-3]])
PAPER_R = 1e-5
PAPER_SIGMA0 = 1e-5
TRIANGLE_9 = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 4.0, 3.0, 2.0, 1.0]) / 25.0


def _noisy_angles(n: int = 400, seed: int = 0) -> np.ndarray:
    """A pivot-like angle (rad): held, then accelerating, then slowing to rest; camera noise R."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FS_HZ
    truth = 0.2 + 1.1 * (1.0 - np.cos(np.pi * np.clip((t - 1.0) / 3.0, 0.0, 1.0))) / 2.0
    return truth + rng.normal(0.0, np.sqrt(PAPER_R), n)


def _filterpy_states(z: np.ndarray) -> np.ndarray:
    """The paper's filter in filterpy: x0 = [z0, 0], Σ0 = 1e-5·I; then predict + update per later sample."""
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F = PAPER_A.copy()
    kf.H = PAPER_C.copy()
    kf.Q = PAPER_Q.copy()
    kf.R = np.array([[PAPER_R]])
    kf.P = PAPER_SIGMA0 * np.eye(2)
    kf.x = np.array([[z[0]], [0.0]])
    states = [kf.x.ravel().copy()]
    for zk in z[1:]:
        kf.predict()
        kf.update(np.array([[zk]]))
        states.append(kf.x.ravel().copy())
    return np.array(states)


def _reference_rate(angle_rad: np.ndarray) -> np.ndarray:
    """Backward difference × 60 (first sample 0), then the centred triangle with edge replication."""
    rate = np.diff(angle_rad, prepend=angle_rad[0]) * FS_HZ
    n = len(rate)
    out = np.zeros(n)
    for k in range(n):
        for j, w in enumerate(TRIANGLE_9):
            out[k] += w * rate[min(max(k + j - 4, 0), n - 1)]
    return out


# --- the Kalman filter ----------------------------------------------------------------------------


def test_default_parameters_are_the_papers_table():
    p = PAPER_LABEL_FILTER
    np.testing.assert_array_equal(p.a, PAPER_A)
    np.testing.assert_array_equal(p.c, PAPER_C)
    np.testing.assert_array_equal(np.array(p.q), PAPER_Q)
    assert p.r == PAPER_R
    assert p.sigma0 == PAPER_SIGMA0
    assert p.window == 9


def test_filter_angle_equals_filterpy_with_the_papers_table():
    z = _noisy_angles()
    ours = filter_angle(z)
    assert ours.shape == (len(z), 2)
    np.testing.assert_allclose(ours, _filterpy_states(z), rtol=0.0, atol=1e-9)


def test_first_state_is_the_first_measurement_at_rest_without_an_update():
    # The paper: x0 = [z0, 0] with Σ0. Folding z0 in once more (predict + update on it) would
    # shrink the covariance and change every later gain; that convention must not match.
    z = _noisy_angles(seed=1)
    ours = filter_angle(z)
    np.testing.assert_array_equal(ours[0], [z[0], 0.0])
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F, kf.H, kf.Q, kf.R = PAPER_A.copy(), PAPER_C.copy(), PAPER_Q.copy(), np.array([[PAPER_R]])
    kf.P, kf.x = PAPER_SIGMA0 * np.eye(2), np.array([[z[0]], [0.0]])
    other = []
    for zk in z:
        kf.predict()
        kf.update(np.array([[zk]]))
        other.append(kf.x.ravel().copy())
    assert np.abs(np.array(other) - ours).max() > 1e-6


def test_streaming_filter_equals_the_batch_filter():
    z = _noisy_angles(seed=2)
    kf = LabelKalman()
    streamed = np.array([kf.update(float(zk)) for zk in z])
    np.testing.assert_array_equal(streamed, filter_angle(z))


def test_filter_tracks_a_constant_rate_without_bias():
    # Constant-velocity model: once the start-up transient has died out, a noise-free ramp is
    # followed exactly in angle and rate.
    rate = 1.5  # rad/s
    z = 0.1 + rate * np.arange(600) / FS_HZ
    states = filter_angle(z)
    np.testing.assert_allclose(states[-60:, 0], z[-60:], atol=1e-9)
    np.testing.assert_allclose(states[-60:, 1], rate, atol=1e-7)


# --- the rate smoothing --------------------------------------------------------------------------


def test_scipy_triangle_of_nine_is_the_hand_built_window():
    w = triang(9)
    np.testing.assert_allclose(w / w.sum(), TRIANGLE_9, rtol=0, atol=1e-15)


def test_smooth_rate_equals_the_independent_computation():
    angle = filter_angle(_noisy_angles(seed=3))[:, 0]
    np.testing.assert_allclose(smooth_rate(angle), _reference_rate(angle), rtol=0, atol=1e-9)


def test_smooth_rate_on_a_short_sequence_keeps_its_length():
    angle = np.array([0.0, 0.01, 0.03, 0.06])  # shorter than the window: every tap replicates an edge
    out = smooth_rate(angle)
    assert out.shape == angle.shape
    np.testing.assert_allclose(out, _reference_rate(angle), rtol=0, atol=1e-12)


def test_constant_velocity_ramp_gives_that_velocity_away_from_the_start():
    omega = 2.5  # rad/s
    angle = 0.3 + omega * np.arange(120) / FS_HZ
    out = smooth_rate(angle)
    # The first difference is 0 by definition; it reaches the taps of samples 0..4 only.
    np.testing.assert_allclose(out[5:], omega, rtol=1e-12)
    assert out[0] < omega  # the start really is pulled down: the check above is not vacuous


def test_smoothing_adds_no_delay():
    # An angle whose backward differences are a symmetric bump centred on sample 50: the smoothed
    # rate must peak on the same sample and stay symmetric about it (a causal filter would shift it).
    k = np.arange(101)
    bump = np.exp(-0.5 * ((k - 50) / 4.0) ** 2)
    angle = np.cumsum(bump) / FS_HZ  # diff(angle)·60 = bump[1:]
    out = smooth_rate(angle)
    assert int(np.argmax(out)) == 50
    np.testing.assert_allclose(out[50 - 20:50], out[51:51 + 20][::-1], rtol=0, atol=1e-12)
    assert out[50] < bump[50]  # smoothed, not passed through


# --- end to end ----------------------------------------------------------------------------------


def test_label_angles_are_degrees_of_the_radian_pipeline():
    z_rad = _noisy_angles(seed=4)
    alpha_deg, omega_deg_s = label_angles(np.degrees(z_rad))
    reference_angle = _filterpy_states(z_rad)[:, 0]
    np.testing.assert_allclose(alpha_deg, np.degrees(reference_angle), rtol=0, atol=1e-7)
    np.testing.assert_allclose(omega_deg_s, np.degrees(_reference_rate(reference_angle)), rtol=0, atol=1e-5)


@pytest.mark.parametrize("omega_deg_s", [30.0, 400.0])
def test_labels_of_a_noise_free_ramp_recover_its_rate(omega_deg_s):
    cam = omega_deg_s * np.arange(300) / FS_HZ
    alpha_deg, omega_lbl = label_angles(cam)
    np.testing.assert_allclose(alpha_deg[-60:], cam[-60:], atol=1e-6)
    np.testing.assert_allclose(omega_lbl[-60:], omega_deg_s, rtol=1e-6)
