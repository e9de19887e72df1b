"""Sample rate and the paper's trial sections (Initial State, Dynamic Range, Steady State).

IS = the first 30 samples (the 0.5 s hold), SS = the last 60 samples (the 1 s hold), DR = the rest:
how the paper's own evaluation cut every trial, kept as the default so numbers stay comparable.
"""

from __future__ import annotations

import enum

SAMPLE_RATE_HZ = 60.0
DT_S = 1.0 / SAMPLE_RATE_HZ
IS_SAMPLES = 30
SS_SAMPLES = 60


class Section(enum.Enum):
    IS = "IS"
    DR = "DR"
    SS = "SS"


def section_slices(n_samples: int) -> dict[Section, slice]:
    """Index ranges of IS, DR and SS for a trial of ``n_samples`` samples."""
    if n_samples < IS_SAMPLES + SS_SAMPLES + 1:
        raise ValueError(
            f"a trial needs more than {IS_SAMPLES + SS_SAMPLES} samples to have all three sections, got {n_samples}"
        )
    return {
        Section.IS: slice(0, IS_SAMPLES),
        Section.DR: slice(IS_SAMPLES, n_samples - SS_SAMPLES),
        Section.SS: slice(n_samples - SS_SAMPLES, n_samples),
    }

