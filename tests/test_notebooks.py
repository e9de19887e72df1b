"""The notebooks (jupytext percent files) execute headless — jupytext.read + nbclient with the
python3 kernel — on a few simulated trials, and render their figures; a broken notebook fails here.

filter_consistency, the one that runs the batch smoother (fitting its map on the calibration trials,
then on a test trial), reads conftest's ``torque_free_model`` (the bundled model less the torque
measurement, several times faster to smooth); the other two read the bundled model, as by default."""

from __future__ import annotations

from pathlib import Path

import jupytext
import pytest
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.py"))
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def data(cal_test_data):
    """cal/ and test/: 8 simulated toothpaste and pill trials each (conftest's, shared read-only)."""
    return cal_test_data


def test_there_are_the_three_notebooks():
    assert {p.stem for p in NOTEBOOKS} == {"network_calibration", "filter_consistency", "risk_tradeoff"}


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_executes_and_renders_its_figures(path, data, torque_free_model, tmp_path, monkeypatch):
    env = {"PIVOT_CAL_DATA": data / "cal", "PIVOT_TEST_DATA": data / "test", "PIVOT_NB_TRIALS": 4,
           "PIVOT_NB_SMOOTHER_TRIALS": 1, "PIVOT_NB_RISKS": "0.05,0.3", "PIVOT_NB_GOALS": 45, "PIVOT_NB_REPEATS": 1,
           "PIVOT_NB_OBJECTS": "toothpaste", "PIVOT_NB_OUT": tmp_path}
    for key, value in env.items():
        monkeypatch.setenv(key, str(value))
    if path.stem == "filter_consistency":  # the smoother's notebook; its subject is not the torque
        monkeypatch.setenv("PIVOT_MODEL", str(torque_free_model))
    else:
        monkeypatch.delenv("PIVOT_MODEL", raising=False)
    nb = jupytext.read(path)
    NotebookClient(nb, kernel_name="python3", timeout=300, resources={"metadata": {"path": str(ROOT)}}).execute()
    figures = sorted((tmp_path / path.stem).glob("*.png"))
    assert figures, f"{path.name} rendered no figure"
    assert all(f.read_bytes()[:8] == PNG for f in figures)
