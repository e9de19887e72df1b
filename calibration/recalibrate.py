"""Recalibration maps: fitted on a calibration split, applied to a Gaussian estimate's σ at run time.

Fits take arrays (N, K) — N steps, one column per output (e.g. α, ω) — or (N,) for one output, and
raise ValueError on a non-finite entry. At run time ``apply(std=...)`` takes any (..., K), so one
step's (K,) works too, and maps a NaN σ (an output not predicted) to NaN. Every map serialises with
``to_json_dict`` (a ``kind`` key) and comes back through :func:`load_map`. Both kinds expose
``sigma_factors`` (σ'/σ per output), ``cdf`` (the recalibrated CDF), ``quantile`` and ``interval``
(its quantiles and central intervals). :class:`Recalibration` is a model's maps as stored in its
checkpoint: one per :class:`EstimateSource` (the network's σ̂, the EKF's output, the smoother's output).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import isotonic_regression
from scipy.special import ndtr, ndtri

from calibration._checks import gaussian_arrays

N_KNOTS = 101  # isotonic map knots: the PIT's 0, 1, …, 100th percentiles
_PHI_PLUS_1, _PHI_MINUS_1 = float(ndtr(1.0)), float(ndtr(-1.0))  # ends of the Gaussian ±1σ interval


class MapKind(enum.Enum):
    VARIANCE_SCALING = "variance_scaling"
    ISOTONIC = "isotonic"


def _columns(*, mean: ArrayLike, std: ArrayLike, truth: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Checked (N, K) columns."""
    m, s, t = gaussian_arrays(mean=mean, std=std, truth=truth, ndims=(1, 2))
    return tuple(a.reshape(a.shape[0], -1) for a in (m, s, t))


def _check_outputs(a: np.ndarray, k: int) -> None:
    if k > 1 and (a.ndim == 0 or a.shape[-1] != k):
        raise ValueError(f"expected a last axis of {k} outputs, got shape {a.shape}")


def _check_kind(d: dict[str, Any], kind: MapKind) -> None:
    if d.get("kind") != kind.value:
        raise ValueError(f"not a {kind.value!r} map: kind = {d.get('kind')!r}")


class _Intervals:
    """Central intervals from a map's ``quantile`` (shared by both kinds)."""

    def quantile(self, *, mean: ArrayLike, std: ArrayLike, level: float) -> np.ndarray:
        raise NotImplementedError

    def interval(self, *, mean: ArrayLike, std: ArrayLike, level: float) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) of the recalibrated central interval of probability ``level`` in (0, 1),
        arrays (..., K): the quantiles at (1 − level)/2 and (1 + level)/2."""
        if not 0 < level < 1:
            raise ValueError(f"level must be in (0, 1), got {level}")
        return (self.quantile(mean=mean, std=std, level=(1 - level) / 2),
                self.quantile(mean=mean, std=std, level=(1 + level) / 2))


@dataclasses.dataclass(frozen=True)
class VarianceScaling(_Intervals):
    """σ' = s·σ, one factor s per output, the same in every section. Fitted in closed form as
    s² = mean(z²), z = (truth − mean)/σ: the minimiser of the Gaussian NLL over s, which gives the
    normalised errors unit mean square (a bias counts as error, as it does for the EKF)."""

    factors: tuple[float, ...]
    kind: ClassVar[MapKind] = MapKind.VARIANCE_SCALING

    def __post_init__(self) -> None:
        if not self.factors or not all(math.isfinite(f) and f > 0 for f in self.factors):
            raise ValueError(f"factors must be finite and > 0, one per output, got {self.factors}")

    @classmethod
    def fit(cls, *, mean: ArrayLike, std: ArrayLike, truth: ArrayLike) -> VarianceScaling:
        """Factors from a calibration split's (N, K) or (N,) arrays."""
        m, s, t = _columns(mean=mean, std=std, truth=truth)
        return cls(factors=tuple(float(f) for f in np.sqrt(np.mean(((t - m) / s) ** 2, axis=0))))

    @property
    def n_outputs(self) -> int:
        return len(self.factors)

    @property
    def sigma_factors(self) -> np.ndarray:
        """σ' / σ per output, (K,): the factors (both maps expose this, for the EKF)."""
        return np.asarray(self.factors)

    def cdf(self, *, mean: ArrayLike, std: ArrayLike, x: ArrayLike) -> np.ndarray:
        """Recalibrated CDF Φ((x − μ)/(s·σ)) of arrays (..., K); the recalibrated PIT when x = truth."""
        m, s = np.asarray(mean, dtype=np.float64), self.apply(std=std)
        return ndtr((np.asarray(x, dtype=np.float64) - m) / s)

    def quantile(self, *, mean: ArrayLike, std: ArrayLike, level: float) -> np.ndarray:
        """Recalibrated quantile μ + s·σ·Φ⁻¹(level) of arrays (..., K), level in (0, 1)."""
        if not 0 < level < 1:
            raise ValueError(f"level must be in (0, 1), got {level}")
        return np.asarray(mean, dtype=np.float64) + self.apply(std=std) * float(ndtri(level))

    def apply(self, *, std: ArrayLike) -> np.ndarray:
        """Recalibrated σ', same shape as ``std`` (..., K)."""
        s = np.asarray(std, dtype=np.float64)
        _check_outputs(s, len(self.factors))
        return s * np.asarray(self.factors)

    def to_json_dict(self) -> dict[str, Any]:
        return {"kind": self.kind.value, "factors": list(self.factors)}

    @classmethod
    def from_json_dict(cls, d: dict[str, Any]) -> VarianceScaling:
        _check_kind(d, cls.kind)
        return cls(factors=tuple(float(f) for f in d["factors"]))


def _inverse(u: float, x: np.ndarray, y: np.ndarray) -> float:
    """Smallest x' with y(x') = u, y the piecewise-linear non-decreasing map through (x, y),
    y[0] = 0 and y[-1] = 1 (flat pieces make np.interp's inverse ill-defined)."""
    j = int(np.searchsorted(y, u, side="left"))
    if j == 0:
        return float(x[0])
    return float(x[j - 1] + (u - y[j - 1]) / (y[j] - y[j - 1]) * (x[j] - x[j - 1]))


@dataclasses.dataclass(frozen=True)
class IsotonicRecalibration(_Intervals):
    """Kuleshov et al. (2018), one map per output: the recalibrated CDF is R(Φ(z)), z = (x − μ)/σ,
    with R: [0, 1] → [0, 1] the isotonic regression (``scipy.optimize.isotonic_regression``) of the
    calibration split's observed frequency P(PIT ≤ τ) on the level τ, stored as knots
    (``levels[k]``, ``frequencies[k]``) and applied by linear interpolation. The knots sit at the
    split's PIT quantiles, so each segment holds about the same share of steps: an even grid of
    levels cannot follow the pile-up of PIT values near 0 and 1 of an over-confident, heavy-tailed
    estimate. (One split's empirical frequencies are non-decreasing already; the isotonic fit
    guarantees it.)

    The EKF needs a Gaussian, so :meth:`apply` gives an equivalent σ: half the width of the
    recalibrated central 68.27 % interval, i.e. the σ whose ±1σ holds the probability a Gaussian's
    ±1σ should. R acts on z alone, so that is σ times one factor per output (:attr:`sigma_factors`).
    A biased split also shifts the recalibrated interval's centre off μ; :meth:`interval` keeps that
    shift, the equivalent σ does not.
    """

    levels: tuple[tuple[float, ...], ...]
    frequencies: tuple[tuple[float, ...], ...]
    kind: ClassVar[MapKind] = MapKind.ISOTONIC

    def __post_init__(self) -> None:
        if not self.levels or len(self.levels) != len(self.frequencies):
            raise ValueError("need levels and frequencies for each of at least one output")
        for x, y in zip(map(np.asarray, self.levels), map(np.asarray, self.frequencies)):
            if x.ndim != 1 or x.size < 2 or x[0] != 0 or x[-1] != 1 or (np.diff(x) <= 0).any():
                raise ValueError("each output's levels must increase strictly from 0 to 1")
            if y.shape != x.shape or y[0] != 0 or y[-1] != 1 or (np.diff(y) < 0).any():
                raise ValueError("each output's frequencies must be one per level, non-decreasing from 0 to 1")

    @classmethod
    def fit(cls, *, mean: ArrayLike, std: ArrayLike, truth: ArrayLike, n_knots: int = N_KNOTS) -> IsotonicRecalibration:
        """Knots at ``n_knots`` quantiles (0 … 1) of each output's PIT on a calibration split's (N, K)
        or (N,) arrays, fewer where PIT values tie."""
        if n_knots < 2:
            raise ValueError(f"n_knots must be ≥ 2, got {n_knots}")
        m, s, t = _columns(mean=mean, std=std, truth=truth)
        levels, frequencies = [], []
        for k in range(m.shape[1]):
            p = np.sort(ndtr((t[:, k] - m[:, k]) / s[:, k]))
            x = np.unique(np.concatenate([[0.0], np.quantile(p, np.linspace(0, 1, n_knots)[1:-1]), [1.0]]))
            observed = np.searchsorted(p, x, side="right") / p.size
            observed[0], observed[-1] = 0.0, 1.0  # the CDF of a continuous variable: R(0) = 0, R(1) = 1
            levels.append(tuple(float(v) for v in x))
            frequencies.append(tuple(float(f) for f in isotonic_regression(observed, increasing=True).x))
        return cls(levels=tuple(levels), frequencies=tuple(frequencies))

    @property
    def n_outputs(self) -> int:
        return len(self.levels)

    def _standard_quantiles(self, u: float) -> np.ndarray:
        """Φ⁻¹(R⁻¹(u)) per output, (K,): the standardised recalibrated quantile at level u."""
        if not 0 < u < 1:
            raise ValueError(f"level must be in (0, 1), got {u}")
        inverse = [_inverse(u, np.asarray(x), np.asarray(y)) for x, y in zip(self.levels, self.frequencies)]
        return ndtri(np.array(inverse))

    @functools.cached_property
    def sigma_factors(self) -> np.ndarray:
        """Equivalent σ / predicted σ per output, (K,)."""
        return (self._standard_quantiles(_PHI_PLUS_1) - self._standard_quantiles(_PHI_MINUS_1)) / 2

    def cdf(self, *, mean: ArrayLike, std: ArrayLike, x: ArrayLike) -> np.ndarray:
        """Recalibrated CDF R(Φ((x − μ)/σ)) of arrays (..., K); the recalibrated PIT when x = truth."""
        m, s = np.asarray(mean, dtype=np.float64), np.asarray(std, dtype=np.float64)
        u = ndtr((np.asarray(x, dtype=np.float64) - m) / s)
        _check_outputs(u, self.n_outputs)
        if self.n_outputs == 1:
            return np.interp(u, self.levels[0], self.frequencies[0])
        return np.stack([np.interp(u[..., j], x, y) for j, (x, y) in enumerate(zip(self.levels, self.frequencies))],
                        axis=-1)

    def quantile(self, *, mean: ArrayLike, std: ArrayLike, level: float) -> np.ndarray:
        """Recalibrated quantile μ + σ·Φ⁻¹(R⁻¹(level)) of arrays (..., K), level in (0, 1)."""
        m, s = np.asarray(mean, dtype=np.float64), np.asarray(std, dtype=np.float64)
        _check_outputs(s, self.n_outputs)
        return m + s * self._standard_quantiles(level)

    def apply(self, *, std: ArrayLike) -> np.ndarray:
        """Equivalent σ (see the class), same shape as ``std`` (..., K)."""
        s = np.asarray(std, dtype=np.float64)
        _check_outputs(s, self.n_outputs)
        return s * self.sigma_factors

    def to_json_dict(self) -> dict[str, Any]:
        return {"kind": self.kind.value, "levels": [list(x) for x in self.levels],
                "frequencies": [list(y) for y in self.frequencies]}

    @classmethod
    def from_json_dict(cls, d: dict[str, Any]) -> IsotonicRecalibration:
        _check_kind(d, cls.kind)
        return cls(levels=tuple(tuple(float(v) for v in x) for x in d["levels"]),
                   frequencies=tuple(tuple(float(f) for f in y) for y in d["frequencies"]))


RecalibrationMap = VarianceScaling | IsotonicRecalibration
_MAP_TYPES: dict[MapKind, type[RecalibrationMap]] = {m.kind: m for m in (VarianceScaling, IsotonicRecalibration)}


def fit_map(kind: MapKind, *, mean: ArrayLike, std: ArrayLike, truth: ArrayLike) -> RecalibrationMap:
    """A map of ``kind`` fitted on a calibration split's (N, K) or (N,) arrays (each kind's ``fit`` defaults)."""
    return _MAP_TYPES[kind].fit(mean=mean, std=std, truth=truth)


def load_map(d: dict[str, Any]) -> RecalibrationMap:
    """The map a ``to_json_dict`` wrote, chosen by its ``kind``."""
    try:
        kind = MapKind(d.get("kind"))
    except ValueError:
        raise ValueError(f"unknown recalibration map kind {d.get('kind')!r}; "
                         f"known: {[k.value for k in MapKind]}") from None
    return _MAP_TYPES[kind].from_json_dict(d)


class EstimateSource(enum.Enum):
    """Whose Gaussian (α, ω) a :class:`Recalibration` map reads: the network's σ̂, or the output
    covariance of one of the fusions of the network with the dynamics prior (the EKF online, the
    smoother offline). The values are the ``estimator`` names of the results rows (the network's
    row is named by its model kind)."""

    NETWORK = "network"
    EKF = "ekf"
    SMOOTHER = "smoother"


FUSIONS = (EstimateSource.EKF, EstimateSource.SMOOTHER)
# header keys that older checkpoints used: the EKF's map was the only fused one, ``fused``
_LEGACY_KEYS = {EstimateSource.EKF: "fused"}


@dataclasses.dataclass(frozen=True)
class Recalibration:
    """A model's recalibration, as ``pivot calibrate`` stores it (checkpoint header key
    ``recalibration``): one map per :class:`EstimateSource`, each acting on the two outputs (α, ω).

    ``network`` maps the network's σ̂: the EKF and the smoother build their measurement noise from
    the mapped σ̂ (``sigma_factors``, so R' = diag(f)·R·diag(f)), and the network's reported σ is the
    mapped one. ``ekf`` and ``smoother`` map each fusion's output covariance, fitted on that fusion
    as it runs with ``network`` (None: not fitted, e.g. a model without fusion parameters, or a
    checkpoint from before the smoother had one). A fusion's own covariance is left as it is (the
    EKF's recursion needs it), so its map is for reading calibrated intervals off it
    (:meth:`output_map` ``.cdf`` / ``.interval``), or its Gaussian equivalent (``recalibrated``).
    ``record``: on what and how they were fitted (data folder and hash, trials, objects, method,
    reference, command, and under ``fusions`` each fusion's settings, e.g. the smoother's lag).
    """

    network: RecalibrationMap
    ekf: RecalibrationMap | None = None
    smoother: RecalibrationMap | None = None
    record: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        for estimate in EstimateSource:
            m = self.output_map(estimate)
            if m is not None and m.n_outputs != 2:
                raise ValueError(f"the {estimate.value} map must have 2 outputs (α, ω), got {m.n_outputs}")

    def output_map(self, estimate: EstimateSource) -> RecalibrationMap | None:
        """The map of ``estimate``'s output (None: not fitted)."""
        return getattr(self, estimate.value)

    def network_only(self) -> Recalibration:
        """The network's map alone: the fusions' maps describe one fusion's outputs and go stale
        when it is re-fitted (``pivot model fit-fusion``)."""
        return dataclasses.replace(self, **{e.value: None for e in FUSIONS})

    def to_json_dict(self) -> dict[str, Any]:
        maps = {e.value: None if (m := self.output_map(e)) is None else m.to_json_dict() for e in EstimateSource}
        return {**maps, "record": dict(self.record)}

    @classmethod
    def from_json_dict(cls, d: dict[str, Any]) -> Recalibration:
        """Also reads the older header, whose EKF map is under ``fused`` and that has no smoother map."""
        maps = {}
        for e in EstimateSource:
            value = d.get(e.value, d.get(_LEGACY_KEYS.get(e, e.value)))
            maps[e.value] = None if value is None else load_map(value)
        if maps["network"] is None:
            raise ValueError("a recalibration needs the network's map (key 'network')")
        return cls(**maps, record=dict(d.get("record") or {}))
