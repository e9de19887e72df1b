"""The 2F-85's position scale, shared by the simulator, the rig's driver and the controllers:
counts run 0 (open, 85 mm) … 255 (closed), 0.33 mm each — the data sheet's scale, which
:class:`CountsScale` replaces with a rig's own measurement (``pivot rig calibrate-width``)."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

OPEN_WIDTH_MM = 85.0
MM_PER_COUNT = 0.33
MAX_COUNT = 255


@dataclasses.dataclass(frozen=True)
class CountsScale:
    """A linear counts ↔ jaw opening map: ``width = open_width_mm − mm_per_count · counts``."""

    open_width_mm: float = OPEN_WIDTH_MM
    mm_per_count: float = MM_PER_COUNT

    def width_of(self, counts: float) -> float:
        """Jaw opening (mm) for a position in counts."""
        return self.open_width_mm - self.mm_per_count * counts

    def counts_of(self, width_mm: float) -> float:
        """Position in counts (fractional) of a jaw opening in mm."""
        return (self.open_width_mm - width_mm) / self.mm_per_count

    @classmethod
    def fit(cls, counts: Sequence[float], widths_mm: Sequence[float]) -> tuple[CountsScale, float]:
        """The least-squares scale through measured (position counts, opening mm) pairs, and its
        RMS residual (mm). Needs two distinct positions at least; the opening must shrink with counts."""
        c, w = np.asarray(counts, dtype=float), np.asarray(widths_mm, dtype=float)
        if c.shape != w.shape or len(np.unique(c)) < 2:
            raise ValueError(f"need openings measured at two or more different positions, got {len(c)} counts and "
                             f"{len(w)} widths")
        slope, intercept = np.polyfit(c, w, 1)
        if slope >= 0:
            raise ValueError(f"the measured opening grows with counts ({slope:+.3f} mm/count); check the pairs' order")
        scale = cls(open_width_mm=float(intercept), mm_per_count=float(-slope))
        residual = w - np.array([scale.width_of(v) for v in c])
        return scale, float(np.sqrt(np.mean(residual**2)))

    def save(self, path: Path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(dataclasses.asdict(self), indent=2) + "\n")
        return path

    @classmethod
    def load(cls, path: Path) -> CountsScale:
        try:
            d = json.loads(Path(path).read_text())
            return cls(open_width_mm=float(d["open_width_mm"]), mm_per_count=float(d["mm_per_count"]))
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: no such counts scale; measure one with `pivot rig calibrate-width`") from None
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{path}: not a counts scale (needs open_width_mm and mm_per_count): {err}") from None


DATASHEET = CountsScale()


def width_of(counts: float) -> float:
    """Jaw opening (mm) for a position in counts, on the data sheet's scale."""
    return DATASHEET.width_of(counts)


def counts_of(width_mm: float) -> float:
    """Position in counts (fractional) of a jaw opening in mm, on the data sheet's scale."""
    return DATASHEET.counts_of(width_mm)
