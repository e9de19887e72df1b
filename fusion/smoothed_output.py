"""What the smoother hands a user: its estimate of a logged trial as Parquet, and where the model
carries a map of the smoother's output (``Recalibration.smoother``, fitted by ``pivot calibrate``),
the calibrated intervals it reads off that map."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from calibration.metrics import SIGMA_LEVELS
from calibration.recalibrate import EstimateSource, Recalibration, RecalibrationMap
from fusion.data.trial import Trial
from fusion.data.trialfile import atomic_write_bytes
from fusion.estimate import Estimate
from fusion.smoother import SmootherConfig


def output_map_for(recalibration: Recalibration | None,
                   config: SmootherConfig) -> tuple[RecalibrationMap | None, str | None]:
    """(the model's map of the smoother's output, None) when it was fitted on a smoother with
    ``config``'s settings (``record["fusions"]["smoother"]``, as ``pivot calibrate`` writes it);
    else (None, why not) — why is None when the model has no smoother map at all. A map fitted on
    the batch solve does not describe a fixed-lag smoother's (wider) marginals, nor the reverse."""
    if recalibration is None or recalibration.smoother is None:
        return None, None
    fitted = recalibration.record.get("fusions", {}).get(EstimateSource.SMOOTHER.value)
    if fitted != config.to_json_dict():
        return None, f"the model's smoother map was fitted with {fitted}, this run is {config.to_json_dict()}"
    return recalibration.smoother, None


# (output, unit) of the calibrated interval columns, in the maps' column order (α, ω)
_INTERVAL_OUTPUTS = (("alpha", "deg"), ("omega", "deg_s"))


def calibrated_intervals(pred: Estimate, output_map: RecalibrationMap) -> dict[str, np.ndarray]:
    """The smoother output's calibrated central intervals of the probability of a Gaussian's ±1σ
    and ±2σ (68.27 %, 95.45 %) under ``output_map`` (``Recalibration.smoother``), per step:
    ``alpha_cal1_lo_deg``, ``alpha_cal1_hi_deg``, ``alpha_cal2_lo_deg``, …, ``omega_cal2_hi_deg_s``.
    For an isotonic map they need not be centred on the mean, nor the ±2σ one twice as wide."""
    mean = np.stack([pred.alpha_deg, pred.omega_deg_s], axis=1)
    std = np.stack([pred.alpha_std_deg, pred.omega_std_deg_s], axis=1)
    columns = {}
    for n, level in enumerate(SIGMA_LEVELS, start=1):
        lo, hi = output_map.interval(mean=mean, std=std, level=level)
        for k, (name, unit) in enumerate(_INTERVAL_OUTPUTS):
            columns[f"{name}_cal{n}_lo_{unit}"], columns[f"{name}_cal{n}_hi_{unit}"] = lo[:, k], hi[:, k]
    return columns


def write_smoothed(path: Path, trial: Trial, pred: Estimate, *, meta: dict,
                   output_map: RecalibrationMap | None = None) -> Path:
    """The smoothed estimate as Parquet: t_s, alpha_deg, omega_deg_s, alpha_var_deg2,
    omega_var_deg2_s2, alpha_omega_cov_deg2_s (deg units; the smoother's own marginal covariance),
    and with ``output_map`` (the model's smoother map) the calibrated intervals of
    :func:`calibrated_intervals`; metadata under ``pivot_fusion``."""
    columns = {
        "t_s": trial.t_s, "alpha_deg": pred.alpha_deg, "omega_deg_s": pred.omega_deg_s,
        "alpha_var_deg2": pred.alpha_std_deg**2, "omega_var_deg2_s2": pred.omega_std_deg_s**2,
        "alpha_omega_cov_deg2_s": pred.alpha_omega_cov,
    }
    if output_map is not None:
        columns.update(calibrated_intervals(pred, output_map))
    table = pa.table(columns).replace_schema_metadata(
        {b"pivot_fusion": json.dumps({"kind": "smoothed", **meta}).encode()})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, write_page_checksum=True)  # a CRC per page, as trial files carry
    path = Path(path)
    atomic_write_bytes(path, sink.getvalue().to_pybytes())
    return path
