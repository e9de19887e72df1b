"""The results JSON every measuring command writes, and the plain-text table it prints.

Shape (DESIGN.md, "Results JSON"): ``{"kind", "version": 1, "config": {...}, "rows": [...]}``,
one flat row per measured combination, units in the key names; a command that runs trials whose
records a script may want (the closed loop's) adds ``"trials": [...]``, one flat record a trial.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

RESULTS_VERSION = 1


def results_document(kind: str, config: dict[str, Any], rows: Sequence[dict[str, Any]],
                     trials: Sequence[dict[str, Any]] | None = None) -> dict[str, Any]:
    document = {"kind": kind, "version": RESULTS_VERSION, "config": config, "rows": list(rows)}
    return document if trials is None else {**document, "trials": list(trials)}


def write_results(path: Path, kind: str, config: dict[str, Any], rows: Sequence[dict[str, Any]],
                  trials: Sequence[dict[str, Any]] | None = None) -> None:
    """Write the results document; '-' writes to standard output."""
    text = json.dumps(results_document(kind, config, rows, trials), indent=2, default=_jsonable)
    if str(path) == "-":
        print(text)
    else:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text + "\n")


def format_table(rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None) -> str:
    """Rows as an aligned text table; floats to 3 significant decimals."""
    if not rows:
        return "(no rows)"
    columns = list(columns or dict.fromkeys(k for row in rows for k in row))
    cells = [[_cell(row.get(c)) for c in columns] for row in rows]
    numeric = [[isinstance(row.get(c), (int, float)) and not isinstance(row.get(c), bool) for c in columns] for row in rows]
    widths = [max(len(c), *(len(r[i]) for r in cells)) for i, c in enumerate(columns)]
    line = "  ".join(c.ljust(w) for c, w in zip(columns, widths))
    rule = "  ".join("-" * w for w in widths)
    body = ["  ".join(v.rjust(w) if num else v.ljust(w) for v, num, w in zip(r, nums, widths))
            for r, nums in zip(cells, numeric)]
    return "\n".join([line, rule, *body])


def _cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return f"{value:.3g}" if abs(value) < 1e-2 and value != 0 else f"{value:.3f}".rstrip("0").rstrip(".")
    return str(value)


def _jsonable(value: Any) -> Any:
    if hasattr(value, "item"):  # numpy scalars
        return value.item()
    if hasattr(value, "tolist"):
        return value.tolist()
    if hasattr(value, "value"):  # enums
        return value.value
    return str(value)
