"""``pivot calibrate-forecast``, ``pivot bench risk`` and ``pivot bench brake`` end to end on a few
closed-loop trials: the file written, read back by the controller, and the rows each command promises."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fusion.cli.main import main
from fusion.control.rest_forecast import ForecastCalibration
from fusion.studies.forecast_calibration import chance_within


@pytest.mark.slow
def test_calibrate_forecast_then_bench_risk_with_it(tmp_path, capsys):
    out, rows = tmp_path / "forecast.json", tmp_path / "rows.json"
    assert main(["calibrate-forecast", "--estimator", "oracle", "--objects", "pill,magnet", "--risks", "0.3",
                 "--rounds", "1", "--out", str(out), "--json", str(rows), "--no-progress"]) == 0
    calibration = ForecastCalibration.load(out)
    assert set(calibration.maps) == {"oracle"} and set(calibration.maps["oracle"]) == {0.3}
    assert calibration.fitted_on["objects"] == ["pill", "magnet"] and "calibrate-forecast" in calibration.fitted_on["command"]
    (row,) = json.loads(rows.read_text())["rows"]
    assert row["round"] == 1 and row["n_trials"] == 18 and row["n_forecasts"] >= 10
    bench = tmp_path / "risk.json"
    assert main(["bench", "risk", "--objects", "toothpaste", "--risks", "0.3,0.5", "--forecast-calibration", str(out),
                 "--json", str(bench), "--plot", str(tmp_path / "risk.png"), "--no-progress"]) == 0
    header = capsys.readouterr().out
    assert "trials per risk on the objects asked for (toothpaste)" in header and "never saw" not in header
    result = json.loads(bench.read_text())
    assert result["config"]["forecast"] == "Gaussian"  # calibrated for the oracle only: fused forecasts Gaussian
    assert [r["overshoot_risk"] for r in result["rows"]] == [0.3, 0.5]
    assert all(0 <= r["overshoot"] <= 1 and r["n_trials"] == 9 for r in result["rows"])
    for r in result["rows"]:  # how far luck alone moves a calibrated controller's rate on this many closes
        assert r["calibrated_chance_within"] == chance_within(round(9 * (1 - r["fr"])), r["overshoot_risk"])
        # every trial's record, its risk beside it: the row's rates come back from them
        trials = [t for t in result["trials"] if t["overshoot_risk"] == r["overshoot_risk"]]
        kept = [t for t in trials if not t["failed"]]
        assert len(trials) == 9 and all(t["pair"] == "fused/risk-aware" for t in trials)
        assert sum(t["failed"] for t in trials) / 9 == pytest.approx(r["fr"])
        assert sum(t["overshot"] for t in kept) / len(kept) == pytest.approx(r["overshoot"])
        assert np.mean([t["te_deg"] for t in kept]) == pytest.approx(r["te_deg_mean"])
    assert "would overshoot within ±5 points of every risk on" in header
    assert (tmp_path / "risk.png").stat().st_size > 0


def test_the_chance_a_calibrated_rate_lands_within_the_tolerance_is_the_binomials():
    """Four closes at risk 0.5 land within ±0.25 unless all or none overshoot: 14 of 16 outcomes; and
    at the benchmark's sizes it matches drawn runs of a controller calibrated exactly."""
    assert chance_within(4, 0.5, 0.25) == pytest.approx(14 / 16)
    rng = np.random.default_rng(0)
    for n, risk in ((76, 0.5), (52, 0.05), (162, 0.3)):
        drawn = rng.binomial(n, risk, size=200_000) / n
        assert chance_within(n, risk) == pytest.approx(np.mean(np.abs(drawn - risk) <= 0.05 + 1e-12), abs=0.005)
    assert math.isnan(chance_within(0, 0.3))


def test_bench_brake_runs_never_and_each_speed_on_the_same_trials(tmp_path, capsys):
    bench = tmp_path / "brake.json"
    assert main(["bench", "brake", "--objects", "spray1", "--estimator", "oracle", "--brake-above", "15",
                 "--json", str(bench), "--no-progress"]) == 0
    rows = [r for r in json.loads(bench.read_text())["rows"] if r["object"] == "all"]
    assert [r["brake_above_deg_s"] for r in rows] == [None, 15.0] and all(r["n_trials"] == 9 for r in rows)
    never, braked = rows
    assert never["brakes_mean"] == 0 and never["te_vs_unbraked"] == 1.0
    assert braked["brakes_mean"] > 0 and braked["te_vs_unbraked"] == pytest.approx(braked["te_deg_mean"] / never["te_deg_mean"])
    assert main(["bench", "brake", "--brake-above", "15,-3"]) == 2
    assert "speeds above 0 °/s or 'never'" in capsys.readouterr().err


def test_calibrate_forecast_refuses_what_it_cannot_do(tmp_path, capsys):
    out = str(tmp_path / "f.json")
    assert main(["calibrate-forecast", "--out", out, "--risks", "0.3,1.5"]) == 2
    assert "strictly between 0 and 1" in capsys.readouterr().err
    assert main(["calibrate-forecast", "--out", out, "--objects", "pill", "--random-objects", "3"]) == 2
    assert "not both" in capsys.readouterr().err
    assert main(["control", "--hil", "--goal", "30", "--workers", "2"]) == 2
    assert "--workers and --ray run simulated trials" in capsys.readouterr().err
