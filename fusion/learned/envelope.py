"""The range of tactile inputs a network was trained on, and the frames beyond it.

A network's σ̂ is calibrated on frames like its training ones. Out of the training range (heavier
objects held with many times the grip force, softer pads) its inputs leave that range — on 83 % of
the frames of the out-of-range benchmark's objects, against 0.1 % of the unseen in-range objects'
— and its estimate there is confidently wrong (measured: error 22° at a σ̂ of 0.8°, median over the
steps where the fused NEES left its bound at rest). The fusions do not take the network's estimate of a
frame beyond the envelope: no calibration speaks for it. (A fusion with the torque measurement
has one: the ratio places the object there; without it the prior alone would, see
:func:`fusion.fused.fit`.) The envelope is each channel's
[min, max] over the training frames, widened by ``MARGIN_STD`` of the network's input standard
deviation (that channel's): without it 10 % of the unseen in-range objects' frames were outside.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from fusion.data.channels import N_CHANNELS
from fusion.estimate import Estimate

MARGIN_STD = 1.0  # the envelope reaches this many of the network's input σ beyond the training extremes


@dataclasses.dataclass(frozen=True, eq=False)
class InputEnvelope:
    """Per-channel bounds (raw units, (N_CHANNELS,) each) of the frames a network was trained on."""

    low: np.ndarray
    high: np.ndarray

    def __post_init__(self) -> None:
        for name in ("low", "high"):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != (N_CHANNELS,):
                raise ValueError(f"an input envelope's {name} has one bound per channel ({N_CHANNELS}), "
                                 f"got {value.shape}")
            object.__setattr__(self, name, value)

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, InputEnvelope) and np.array_equal(self.low, other.low)
                and np.array_equal(self.high, other.high))

    __hash__ = None  # mutable arrays inside

    @classmethod
    def of(cls, frames: Sequence[np.ndarray], input_std: np.ndarray) -> InputEnvelope:
        """The envelope of trials' frames (each (T, N_CHANNELS)), widened by ``MARGIN_STD`` of each
        channel's ``input_std`` (the network's normalisation)."""
        stacked = np.concatenate([np.asarray(f, dtype=float) for f in frames])
        margin = MARGIN_STD * np.asarray(input_std, dtype=float)
        return cls(low=stacked.min(axis=0) - margin, high=stacked.max(axis=0) + margin)

    def outside(self, frames: np.ndarray) -> np.ndarray:
        """Whether each frame ((T, N_CHANNELS) → (T,), or one (N_CHANNELS,) → ()) has a channel
        beyond the envelope."""
        frames = np.asarray(frames, dtype=float)
        return np.any((frames < self.low) | (frames > self.high), axis=-1)

    def withheld(self, net: Estimate, frames: np.ndarray) -> Estimate:
        """``net`` (one frame's or a trial's) without its estimate of the frames beyond the envelope:
        mean NaN there, which both fusions read as not measured."""
        out = self.outside(frames)
        if not np.any(out):
            return net
        return dataclasses.replace(net, mean=np.where(out[..., None], np.nan, net.mean))

    def to_json_dict(self) -> dict[str, Any]:
        return {"low": self.low.tolist(), "high": self.high.tolist()}

    @classmethod
    def from_json_dict(cls, d: dict[str, Any]) -> InputEnvelope:
        return cls(low=np.asarray(d["low"], dtype=float), high=np.asarray(d["high"], dtype=float))
