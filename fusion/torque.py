"""The pads' torque as a measurement of the angle: what the gravity torque says about α.

The pads hold the object by friction, so the torque they carry about the grip axis balances its
gravity torque m·g·r·cos(φ0 + α) — exactly while they hold it still, and nearly while it slides
slowly (then the difference is the inertial term I·ω̇, small at the slow slides of a controlled
pivot). At the fast falls of a loosened grip it is not small (the ratio is off by 0.3–0.5 at
300–400 °/s), and when the slip ends the pillars keep its shear for seconds (the simulator relaxes
it over 2 s): the noise model below has neither — its σ₁·ω makes the ratio weak while the object
is fast, not after it has stopped (``tests/test_torque.py`` measures both).

Against the torque carried while held at α = 0 at the trial's start (the reference), the ratio

    τ/τ_ref = cos(φ0 + α)/cos(φ0)

no longer depends on the object's mass or grip point: an absolute angle from tactile data and φ0
alone, which the network (which sees no φ0) cannot form, and whose error does not grow with the
distance travelled; and since the object slides slowly, how the ratio changes says how fast it
turns. Its error (ratio units) is mostly one slow offset per trial (the sensors' tare and drift,
the pressure centroid's share of the weight) plus white noise that grows with the speed; the
filter carries the offset as a Gauss-Markov state, z = ratio(α) + b + v, with b's correlation ρ
and its share of the variance at rest measured as the network's are (:func:`fusion.noise.fit_ratio_noise`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from fusion.data.channels import global_index

_GTZ = [global_index(0, "gtZ"), global_index(1, "gtZ")]
MIN_COS_PHI0 = 0.2  # the reference torque vanishes near a vertical start: no ratio below this cos φ0
MIN_REFERENCE_NMM = 1.0  # a reference torque below this (N·mm) is noise: no ratio


def pad_torque(tactile: np.ndarray) -> np.ndarray:
    """Torque the object puts on the pads about the grip axis (N·mm) from tactile frames
    (..., 142): sensor 0's gtZ minus sensor 1's (sensor 1's frame is mirrored)."""
    t = np.asarray(tactile)
    return t[..., _GTZ[0]] - t[..., _GTZ[1]]


@dataclasses.dataclass(frozen=True)
class TorqueNoise:
    """The ratio's error (ratio units): std σ₀ at rest, growing by σ₁ per rad/s of speed; ``share``
    of the variance at rest is the offset b, an AR(1) with per-sample correlation ``rho``."""

    sigma_rest: float
    sigma_per_rad_s: float
    rho: float
    share: float

    @property
    def offset_variance(self) -> float:
        """The offset's stationary variance (its prior at the reference)."""
        return self.share * self.sigma_rest**2

    @property
    def offset_step_variance(self) -> float:
        """The offset's process noise per sample."""
        return (1.0 - self.rho**2) * self.offset_variance

    @property
    def still_tolerance(self) -> float:
        """How far (relative) a frame of a still grasp's torque can be from its mean: 3σ of the
        ratio's whole error at rest (:class:`TorqueReference`)."""
        return 3.0 * self.sigma_rest

    def white_variance(self, omega_rad_s: float) -> float:
        """The measurement variance R of the white part at speed ω."""
        return (1.0 - self.share) * self.sigma_rest**2 + (self.sigma_per_rad_s * omega_rad_s) ** 2

    def to_json_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json_dict(cls, d: dict[str, Any]) -> TorqueNoise:
        return cls(**d)


class TorqueReference:
    """The torque held at α = 0: the mean over a trial's first ``samples`` frames (the grip holds
    the object still before anything moves), then the measured ratio of each frame. Unless those
    frames were not still: a frame further from their mean than ``still_tolerance`` (relative, e.g.
    3σ of the ratio's error at rest) says the object moved while the reference was taken (out of
    the training range a grip at the hold width can fail to hold a heavy object, which falls
    60–100° in the hold's 0.5 s); then the reference is the first frame's alone, the one frame
    the grasp is known to have held."""

    def __init__(self, phi0_rad: float, samples: int, still_tolerance: float = math.inf) -> None:
        self.samples, self.still_tolerance = samples, still_tolerance
        self._usable = abs(math.cos(phi0_rad)) >= MIN_COS_PHI0
        self._taken: list[float] = []
        self._reference: float | None = None
        self.moved = False  # the reference's frames were not still

    def ratio(self, torque_nmm: float) -> float:
        """τ/τ_ref for this frame's pad torque; nan while the reference is being taken, for a
        non-finite frame, and for a trial without a usable reference."""
        if not (self._usable and math.isfinite(torque_nmm)):
            return float("nan")
        if self._reference is None:
            self._taken.append(torque_nmm)
            if len(self._taken) == self.samples:
                mean = sum(self._taken) / len(self._taken)
                spread = max(abs(t / mean - 1.0) for t in self._taken) if abs(mean) >= MIN_REFERENCE_NMM else 0.0
                self.moved = spread > self.still_tolerance
                self._reference = self._taken[0] if self.moved else mean
            return float("nan")
        return torque_nmm / self._reference if abs(self._reference) >= MIN_REFERENCE_NMM else float("nan")


def measured_ratios(tactile: np.ndarray, phi0_rad: float, samples: int,
                    still_tolerance: float = math.inf) -> np.ndarray:
    """The measured ratio of each frame of a logged trial (nan where there is none); ``still_tolerance``
    as :class:`TorqueReference`'s."""
    reference = TorqueReference(phi0_rad, samples, still_tolerance)
    return np.array([reference.ratio(float(t)) for t in pad_torque(tactile)])
