"""The 142 tactile channels of two PapillArray sensors, in the order the paper's data set uses.

Per sensor: 8 global fields, then 9 pillars of 7 fields each; 2 × (8 + 9 × 7) = 142.
Units: forces N, displacements mm, torques N·mm, ``in_contact`` 0/1, ``friction_est`` dimensionless.
Every other module indexes channels through this one, never by a bare number.
"""

from __future__ import annotations

N_SENSORS = 2
N_PILLARS = 9
GLOBAL_FIELDS = ("gfX", "gfY", "gfZ", "gtX", "gtY", "gtZ", "friction_est", "target_grip_force")
PILLAR_FIELDS = ("dX", "dY", "dZ", "fX", "fY", "fZ", "in_contact")
PER_SENSOR = len(GLOBAL_FIELDS) + N_PILLARS * len(PILLAR_FIELDS)


def _names() -> tuple[str, ...]:
    names = []
    for s in range(N_SENSORS):
        names += [f"s{s}_{f}" for f in GLOBAL_FIELDS]
        for p in range(N_PILLARS):
            names += [f"s{s}_p{p}_{f}" for f in PILLAR_FIELDS]
    return tuple(names)


CHANNELS: tuple[str, ...] = _names()
N_CHANNELS = len(CHANNELS)
_INDEX = {name: i for i, name in enumerate(CHANNELS)}


def global_index(sensor: int, field: str) -> int:
    """Column of a sensor's global field, e.g. ``global_index(0, "gfZ")``."""
    return sensor * PER_SENSOR + GLOBAL_FIELDS.index(field)


def pillar_index(sensor: int, pillar: int, field: str) -> int:
    """Column of one pillar's field, e.g. ``pillar_index(1, 4, "fZ")``."""
    if not 0 <= pillar < N_PILLARS:
        raise ValueError(f"pillar must be in 0..{N_PILLARS - 1}, got {pillar}")
    return sensor * PER_SENSOR + len(GLOBAL_FIELDS) + pillar * len(PILLAR_FIELDS) + PILLAR_FIELDS.index(field)


def index(name: str) -> int:
    """Column of a channel by its name (``s0_gfZ``, ``s1_p4_dX``)."""
    try:
        return _INDEX[name]
    except KeyError:
        raise KeyError(f"unknown tactile channel {name!r}; names look like 's0_gfZ' or 's1_p4_dX'") from None


assert N_CHANNELS == 142
