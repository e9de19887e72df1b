"""The paper's ground-truth label pipeline, shared by the simulator and the rig's recorder.

Camera angle → Kalman filter (the paper's table: constant-velocity model at 60 Hz, applied to the
angle in radians) → ω as the finite difference of the filtered angle → non-causal triangular
window of 9 samples. The paper found the filter's own velocity state lags inconsistently, hence
the differentiation. ``LabelKalman`` is the same filter run causally, one sample at a time, for
protocols that need the camera angle online (Angle-Goal data collection).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.signal.windows import triang

from fusion.data.timing import SAMPLE_RATE_HZ


@dataclasses.dataclass(frozen=True)
class LabelFilterParams:
    """The paper's supplementary table. Units: rad, rad/s; A's dt is one 60 Hz sample."""

    dt_s: float = 1.0 / SAMPLE_RATE_HZ
    q: tuple[tuple[float, float], tuple[float, float]] = ((3.25e-6, 6.5e-5), (6.5e-5, 1.3e-3))
    r: float = 1e-5
    sigma0: float = 1e-5
    window: int = 9

    @property
    def a(self) -> np.ndarray:
        return np.array([[1.0, self.dt_s], [0.0, 1.0]])

    @property
    def c(self) -> np.ndarray:
        return np.array([[1.0, 0.0]])


PAPER_LABEL_FILTER = LabelFilterParams()


class LabelKalman:
    """The paper's angle filter, one measurement at a time (x = [angle, rate], rad and rad/s).

    Initialised with x0 = [z0, 0], Σ0 = sigma0·I on the first measurement. Scalar arithmetic on
    the 2×2 covariance: this runs inside the simulator's Angle-Goal loop.
    """

    def __init__(self, params: LabelFilterParams = PAPER_LABEL_FILTER) -> None:
        self.params = params
        self.x: tuple[float, float] | None = None
        self._p = (params.sigma0, 0.0, params.sigma0)  # (p00, p01, p11)

    def update(self, z_rad: float) -> tuple[float, float]:
        """Fold in one camera angle (rad); returns the filtered (angle rad, rate rad/s)."""
        if self.x is None:
            self.x = (z_rad, 0.0)
        else:
            dt = self.params.dt_s
            (q00, q01), (_, q11) = self.params.q
            a0, w = self.x[0] + dt * self.x[1], self.x[1]
            p00, p01, p11 = self._p
            # P⁻ = A P Aᵀ + Q with A = [[1, dt], [0, 1]]
            p00, p01, p11 = p00 + 2 * dt * p01 + dt * dt * p11 + q00, p01 + dt * p11 + q01, p11 + q11
            s = p00 + self.params.r
            k0, k1 = p00 / s, p01 / s
            innovation = z_rad - a0
            self.x = (a0 + k0 * innovation, w + k1 * innovation)
            # P = (I − K C) P⁻
            self._p = ((1 - k0) * p00, (1 - k0) * p01, p11 - k1 * p01)
        return self.x


def filter_angle(z_rad: np.ndarray, params: LabelFilterParams = PAPER_LABEL_FILTER) -> np.ndarray:
    """Kalman-filter a whole sequence of camera angles (rad); returns (n, 2) states [angle, rate]."""
    kf = LabelKalman(params)
    return np.array([kf.update(float(z)) for z in z_rad]).reshape(-1, 2)


def smooth_rate(angle_rad: np.ndarray, params: LabelFilterParams = PAPER_LABEL_FILTER) -> np.ndarray:
    """ω (rad/s) from a filtered angle: backward difference, then a centred triangular window.

    The first sample's difference is 0 (the trial starts at rest); the window's ends repeat the
    edge values instead of padding with zeros.
    """
    rate = np.diff(angle_rad, prepend=angle_rad[:1]) / params.dt_s
    kernel = triang(params.window)
    kernel /= kernel.sum()
    half = params.window // 2
    return np.convolve(np.pad(rate, half, mode="edge"), kernel, mode="valid")


def label_angles(alpha_cam_deg: np.ndarray, params: LabelFilterParams = PAPER_LABEL_FILTER) -> tuple[np.ndarray, np.ndarray]:
    """Labels (α deg, ω deg/s) from raw camera angles (deg), the paper's pipeline end to end."""
    angle = filter_angle(np.radians(alpha_cam_deg), params)[:, 0]
    return np.degrees(angle), np.degrees(smooth_rate(angle, params))


