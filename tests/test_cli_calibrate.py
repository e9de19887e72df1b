"""A recalibration stored with the model and used by the EKF; the fusions' output maps (EKF and
smoother, one pipeline) fitted as by hand and undoing a known miscalibration; and `pivot calibrate`
end to end on a handful of simulated trials, read back by `pivot evaluate`, `pivot smooth` and
`pivot model fit-fusion`.

The end-to-end tests run the bundled network with its fusion less the torque measurement
(conftest's ``torque_free_model``): what they check — each map is the fit of its own fusion's
outputs, the CLI writes and reads it back — does not depend on which factors the smoother has,
and without the torque ratio's factors it is several times faster."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import math
import shutil
import zlib

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from safetensors.torch import save_file
from scipy import stats

from calibration import EstimateSource, IsotonicRecalibration, MapKind, Recalibration, VarianceScaling, nees
from calibration.metrics import SIGMA_LEVELS
from fusion.cli.calibrate import add_parsers
from fusion.cli.main import main
from fusion.data.channels import CHANNELS, N_CHANNELS
from fusion.data.sequences import TrialSequence, data_hash, load_sequences
from fusion.dynamics import PriorParams
from fusion.estimate import Estimate
from fusion.fused import FusedEstimator, FusionParams, run_fused
from fusion.learned import ModelConfig, ModelKind, build, default_model_path, load, predict, save
from fusion.learned.checkpoint import FORMAT, META_KEY, VERSION, read_info
from fusion.learned.evaluate import consistency_reference, score
from fusion.smoother import smooth
from fusion.state_space import EkfConfig
from fusion.studies.calibration import Fusion, fit, rows, run_split, smoother_fusion
from fusion.studies.parallel import Backend

PARAMS = FusionParams(prior=PriorParams(kappa=40.0, beta=3.0, damping=2.0, kappa_std=10.0, beta_std=1.0,
                                        sigma_alpha=3e-3, sigma_omega=0.2, sigma_kappa_step=0.5, sigma_beta_step=0.1),
                      ekf=EkfConfig(r_inflation=(4.0, 2.0)))
FACTORS = (0.5, 1.7)


def _network():
    torch.manual_seed(0)
    return build(ModelConfig(kind=ModelKind.RSE_LSTM, hidden=8, layers=1, dropout=0.0, head=(8,))).eval()


def _sequence(n: int = 80) -> TrialSequence:
    frames = np.random.default_rng(4).standard_normal((n, N_CHANNELS)).astype(np.float32)
    return TrialSequence(name="t", object_name="x", shape="box", frames=frames, alpha_deg=np.zeros(n),
                         omega_deg_s=np.zeros(n), gripper_cmd=np.r_[np.full(30, 200.0), np.full(n - 30, 190.0)],
                         phi0_rad=0.1)


def _with_map(params: FusionParams, sigma_map) -> FusionParams:
    return dataclasses.replace(params, recalibration=Recalibration(network=sigma_map))


def _isotonic() -> IsotonicRecalibration:
    rng = np.random.default_rng(3)
    mean, std = rng.normal(0, 1, (4000, 2)), rng.lognormal(0, 0.3, (4000, 2))
    return IsotonicRecalibration.fit(mean=mean, std=std, truth=mean + std * rng.standard_t(4, (4000, 2)) * [0.6, 2.0])


# --- the checkpoint ---------------------------------------------------------------------------

def test_checkpoint_round_trips_a_recalibration_and_an_older_one_loads_with_none(tmp_path):
    net = _network()
    recal = Recalibration(network=VarianceScaling(factors=FACTORS), ekf=_isotonic(), smoother=VarianceScaling(
        factors=(0.3, 0.2)), record={"method": "x",
                                     "fusions": {"ekf": {}, "smoother": {"lag_s": None, "robust": True}}})
    path = save(net, tmp_path / "m.safetensors", training={"split": "random"}, fusion=PARAMS.to_json_dict(),
                recalibration=json.loads(json.dumps(recal.to_json_dict())))
    model, info = load(path)
    assert Recalibration.from_json_dict(info.recalibration) == recal
    params = FusionParams.from_checkpoint(info)
    assert params.recalibration == recal and params.network_map == VarianceScaling(factors=FACTORS)
    assert dataclasses.replace(params, recalibration=None) == PARAMS
    for k, v in net.state_dict().items():
        torch.testing.assert_close(model.state_dict()[k], v)
    # a header written before the key existed
    header = {"format": FORMAT, "version": VERSION, "model": net.config.to_json_dict(), "channels": list(CHANNELS),
              "training": {}, "fusion": PARAMS.to_json_dict()}
    old = tmp_path / "old.safetensors"
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(old),
              metadata={META_KEY: json.dumps(header)})
    info = read_info(old)
    assert info.recalibration is None and FusionParams.from_checkpoint(info).network_map is None
    # a header written before the smoother had a map: the EKF's under "fused"
    older = tmp_path / "older.safetensors"
    legacy = {"network": recal.network.to_json_dict(), "fused": recal.ekf.to_json_dict(), "record": {"method": "x"}}
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(older),
              metadata={META_KEY: json.dumps({**header, "recalibration": legacy})})
    params = FusionParams.from_checkpoint(load(older)[1])
    assert params.recalibration == Recalibration(network=recal.network, ekf=recal.ekf, record={"method": "x"})
    assert params.recalibration.smoother is None and params.network_map == recal.network


def test_recalibration_needs_two_outputs_per_map():
    with pytest.raises(ValueError, match="2 outputs"):
        Recalibration(network=VarianceScaling(factors=(1.0,)))


# --- the EKF uses the map ---------------------------------------------------------------------

def test_a_scaling_map_is_the_ekf_on_scaled_sigmas_and_on_r_scaled_by_the_squared_factors():
    """Two independent references: σ̂·s fed to an unmapped filter, and R' = s²·R through r_inflation."""
    seq = _sequence()
    net = predict(_network(), seq)
    mapped = run_fused(_with_map(PARAMS, VarianceScaling(factors=FACTORS)), seq, net)
    scaled = Estimate.from_degrees(alpha_deg=net.alpha_deg, omega_deg_s=net.omega_deg_s,
                                   alpha_std_deg=net.alpha_std_deg * FACTORS[0], omega_std_deg_s=net.omega_std_deg_s * FACTORS[1])
    fed_scaled = run_fused(PARAMS, seq, scaled)
    for field in ("alpha_deg", "omega_deg_s", "alpha_std_deg", "omega_std_deg_s", "alpha_omega_cov", "nis"):
        np.testing.assert_allclose(getattr(mapped, field), getattr(fed_scaled, field), rtol=1e-9, atol=1e-12,
                                   err_msg=field)
    inflation = tuple(r * f**2 for r, f in zip(PARAMS.ekf.r_inflation, FACTORS))
    inflated = dataclasses.replace(PARAMS, ekf=dataclasses.replace(PARAMS.ekf, r_inflation=inflation))
    r_scaled = run_fused(inflated, seq, net)
    # not α's σ: the disagreement floor reads one frame's σ̂², which the map scales and r_inflation does not
    for field in ("alpha_deg", "omega_deg_s", "omega_std_deg_s", "nis"):
        np.testing.assert_allclose(getattr(mapped, field), getattr(r_scaled, field), rtol=1e-9, atol=1e-9,
                                   err_msg=field)
    plain = run_fused(PARAMS, seq, net)
    assert not np.allclose(plain.alpha_std_deg, mapped.alpha_std_deg)  # the map did change the filter
    assert np.isfinite(plain.nis).all() and plain.nis.shape == plain.alpha_deg.shape


def test_an_isotonic_map_feeds_the_ekf_its_equivalent_sigma():
    seq = _sequence()
    net = predict(_network(), seq)
    iso = _isotonic()
    mapped = run_fused(_with_map(PARAMS, iso), seq, net)
    same = run_fused(_with_map(PARAMS, VarianceScaling(factors=tuple(float(f) for f in iso.sigma_factors))), seq, net)
    np.testing.assert_array_equal(mapped.alpha_std_deg, same.alpha_std_deg)
    np.testing.assert_array_equal(mapped.omega_deg_s, same.omega_deg_s)


def test_the_online_estimator_applies_the_map_as_the_logged_run_does():
    seq = _sequence()
    network = _network()
    params = _with_map(PARAMS, VarianceScaling(factors=FACTORS))
    logged = run_fused(params, seq, predict(network, seq))
    online, plain = FusedEstimator(network, params, phi0_rad=0.1), FusedEstimator(network, PARAMS, phi0_rad=0.1)
    steps = [online.step(f, gripper_cmd=c) for f, c in zip(seq.frames, seq.gripper_cmd)]
    raw = [plain.step(f, gripper_cmd=c).network for f, c in zip(seq.frames, seq.gripper_cmd)]
    np.testing.assert_allclose([s.alpha_deg for s in steps], logged.alpha_deg, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose([s.omega_std_deg_s for s in steps], logged.omega_std_deg_s, rtol=1e-4)
    # the network estimate it returns carries the mapped variances
    for field, factor in (("alpha_std_deg", FACTORS[0]), ("omega_std_deg_s", FACTORS[1])):
        np.testing.assert_allclose([getattr(s.network, field) for s in steps], [getattr(r, field) * factor for r in raw],
                                   rtol=1e-12)


def test_a_mapped_estimate_is_diag_f_times_p_times_diag_f():
    seq = _sequence()
    fused = run_fused(PARAMS, seq, predict(_network(), seq))
    out = fused.mapped(VarianceScaling(factors=FACTORS))
    d = np.diag(FACTORS)
    for k in (0, 40, 79):
        p = np.array([[fused.alpha_std_deg[k] ** 2, fused.alpha_omega_cov[k]],
                      [fused.alpha_omega_cov[k], fused.omega_std_deg_s[k] ** 2]])
        want = d @ p @ d
        got = np.array([[out.alpha_std_deg[k] ** 2, out.alpha_omega_cov[k]],
                        [out.alpha_omega_cov[k], out.omega_std_deg_s[k] ** 2]])
        np.testing.assert_allclose(got, want, rtol=1e-12)
    assert fused.mapped(None) is fused


# --- the fusions' output maps ---------------------------------------------------------------

TRUE_SCALE = (2.5, 0.4)  # a stand-in fusion's error spread over its reported σ: α heavy-tailed (t₄), ω Gaussian
T_DOF = 4


def _miscalibrated(params: FusionParams, seq: TrialSequence, net: Estimate) -> Estimate:
    """A stand-in fusion with a known miscalibration, whatever it is fed: heteroscedastic reported σ,
    errors 2.5·σ·t₄ in α (over-confident, heavy tails) and 0.4·σ·N(0, 1) in ω (over-cautious)."""
    rng = np.random.default_rng(zlib.crc32(seq.name.encode()))
    n = len(seq.alpha_deg)
    sa, sw = rng.lognormal(0.0, 0.4, n), rng.lognormal(1.0, 0.4, n)
    return Estimate.from_degrees(alpha_deg=seq.alpha_true_deg + TRUE_SCALE[0] * sa * rng.standard_t(T_DOF, n),
                                 omega_deg_s=seq.omega_true_deg_s + TRUE_SCALE[1] * sw * rng.standard_normal(n),
                                 alpha_std_deg=sa, omega_std_deg_s=sw, alpha_omega_cov=np.zeros(n))


def _synthetic(split: str, *, n_trials: int = 40, n: int = 500) -> list[TrialSequence]:
    rng = np.random.default_rng(zlib.crc32(split.encode()))
    out = []
    for i in range(n_trials):
        omega = np.abs(rng.normal(20.0, 10.0, n))
        alpha = np.cumsum(omega) / 60
        out.append(TrialSequence(name=f"{split}-{i}", object_name="x", shape="box",
                                 frames=rng.standard_normal((n, N_CHANNELS)).astype(np.float32),
                                 alpha_deg=alpha, omega_deg_s=omega, alpha_true_deg=alpha, omega_true_deg_s=omega))
    return out


def _tol(p: float, n: int) -> float:
    """Four binomial standard errors of a share p, plus the isotonic map's knot spacing (1 %)."""
    return 4 * math.sqrt(p * (1 - p) / n) + 0.01


def test_the_smoother_map_undoes_a_known_miscalibration_on_a_fresh_split():
    """Fitted by the pipeline on one split, it must bring a fresh split's coverage to nominal, and its
    intervals must be the true error quantiles (scipy's t and normal), the reported coverages before
    it the true error distribution's."""
    stand_in = Fusion(EstimateSource.SMOOTHER, _miscalibrated, raw=False)
    recal, _ = fit(_network(), PARAMS, _synthetic("cal"), kind=MapKind.ISOTONIC, fusions=(stand_in,))
    assert recal.ekf is None and isinstance(recal.smoother, IsotonicRecalibration)
    assert recal.record["fusions"] == {"smoother": {}}
    # its intervals: at the true error distribution's quantiles, up to sampling and the knot spacing
    true_cdf = (lambda x: stats.t.cdf(x / TRUE_SCALE[0], T_DOF), lambda x: stats.norm.cdf(x / TRUE_SCALE[1]))
    n_cal = 40 * 500
    for p in SIGMA_LEVELS:
        lo, hi = recal.smoother.interval(mean=np.zeros(2), std=np.ones(2), level=p)
        for k, cdf in enumerate(true_cdf):
            assert cdf(lo[k]) == pytest.approx((1 - p) / 2, abs=_tol((1 - p) / 2, n_cal))
            assert cdf(hi[k]) == pytest.approx((1 + p) / 2, abs=_tol((1 + p) / 2, n_cal))
    for k, cdf in enumerate(true_cdf):  # the equivalent σ': ±σ' holds the Gaussian ±1σ probability
        f = recal.smoother.sigma_factors[k]
        assert cdf(f) - cdf(-f) == pytest.approx(SIGMA_LEVELS[0], abs=_tol(SIGMA_LEVELS[0], n_cal))

    test = _synthetic("test")
    run = run_split(_network(), PARAMS, recal, test, fusions=(stand_in,))
    n_steps = sum(len(s.alpha_deg) for s in test)
    row = {r["stage"]: r for r in rows(run, network_name="net", split="test")
           if r["estimator"] == "smoother" and r["section"] == "all"}
    assert set(row) == {"input-mapped", "mapped-sigma", "mapped-cdf"}
    before = {"alpha": [2 * stats.t.cdf(k / TRUE_SCALE[0], T_DOF) - 1 for k in (1, 2)],
              "omega": [2 * stats.norm.cdf(k / TRUE_SCALE[1]) - 1 for k in (1, 2)]}
    for name in ("alpha", "omega"):
        for k, p in enumerate(SIGMA_LEVELS, start=1):
            assert row["input-mapped"][f"{name}_cov{k}"] == pytest.approx(before[name][k - 1],
                                                                          abs=_tol(before[name][k - 1], n_steps))
            assert row["mapped-cdf"][f"{name}_cov{k}"] == pytest.approx(p, abs=_tol(p, n_steps))
    # a Gaussian with the equivalent σ' matches the 1σ probability but not the t's heavier tail: short at 2σ'
    want_2sigma = 2 * stats.t.cdf(2 * stats.t.ppf(SIGMA_LEVELS[0] / 2 + 0.5, T_DOF), T_DOF) - 1
    assert row["mapped-sigma"]["alpha_cov2"] == pytest.approx(want_2sigma, abs=_tol(want_2sigma, n_steps) + 0.01)

    # pivot evaluate's scoring with the map: the same coverage off the map's CDF; the Gaussian metrics off σ'
    preds = list(run.fused[EstimateSource.SMOOTHER].input_mapped)
    scored = score(preds, test, estimator="smoother", split="test", output_map=recal.smoother)[0]
    plain = score(preds, test, estimator="smoother", split="test")[0]
    assert scored["recalibration"] == "isotonic" and plain["recalibration"] == "none"
    _, alpha_ref, omega_ref = consistency_reference(test)
    f = recal.smoother.sigma_factors
    for k, (name, mean, std, ref) in enumerate((("alpha", "alpha_deg", "alpha_std_deg", alpha_ref),
                                                ("omega", "omega_deg_s", "omega_std_deg_s", omega_ref))):
        err = np.concatenate([getattr(p, mean) - r for p, r in zip(preds, ref)])
        sig = np.concatenate([getattr(p, std) for p in preds])
        for n_sigma in (1, 2):
            assert scored[f"{name}_cov{n_sigma}"] == pytest.approx(row["mapped-cdf"][f"{name}_cov{n_sigma}"], abs=1e-12)
            assert scored[f"{name}_cov{n_sigma}_sigma"] == pytest.approx(np.mean(np.abs(err) <= n_sigma * f[k] * sig))
            assert plain[f"{name}_cov{n_sigma}"] == plain[f"{name}_cov{n_sigma}_sigma"] == pytest.approx(
                np.mean(np.abs(err) <= n_sigma * sig))
    assert scored["nll"] == pytest.approx(row["mapped-sigma"]["alpha_nll"] + row["mapped-sigma"]["omega_nll"])
    cov = np.zeros((n_steps, 2, 2))
    cov[:, 0, 0] = (f[0] * np.concatenate([p.alpha_std_deg for p in preds])) ** 2
    cov[:, 1, 1] = (f[1] * np.concatenate([p.omega_std_deg_s for p in preds])) ** 2
    error = np.stack([np.concatenate([p.alpha_deg - r for p, r in zip(preds, alpha_ref)]),
                      np.concatenate([p.omega_deg_s - r for p, r in zip(preds, omega_ref)])], axis=1)
    assert scored["nees_in_bounds"] == pytest.approx(np.mean(nees(error=error, cov=cov) <= stats.chi2.ppf(0.95, 2)))
    for key in ("alpha_mae_deg_DR", "omega_mae_deg_s_SS"):
        assert scored[key] == plain[key]


@pytest.mark.slow
def test_each_fusions_map_is_the_isotonic_fit_of_that_fusion_fed_the_mapped_sigma(data, torque_free_model):
    """By hand, with the lower-level functions: the network's map, then the EKF and the batch
    smoother fed its σ̂, each fitted against the truth; the pipeline must give the same maps, and
    the same again with the smoother in two worker processes."""
    model, info = load(torque_free_model)
    params = FusionParams.from_json_dict(info.fusion)
    seqs = load_sequences(data / "cal")[:3]
    recal, run = fit(model, params, seqs, kind=MapKind.ISOTONIC)
    _, alpha_ref, omega_ref = consistency_reference(seqs)
    truth = np.concatenate([np.stack([a, w], axis=1) for a, w in zip(alpha_ref, omega_ref)])

    def fitted(preds):
        mean = np.concatenate([np.stack([p.alpha_deg, p.omega_deg_s], 1) for p in preds])
        std = np.concatenate([np.stack([p.alpha_std_deg, p.omega_std_deg_s], 1) for p in preds])
        return IsotonicRecalibration.fit(mean=mean, std=std, truth=truth)

    net = [predict(model, s) for s in seqs]
    network = fitted(net)
    ekf = fitted([run_fused(_with_map(params, network), s, p) for s, p in zip(seqs, net)])
    smoother = fitted([smooth(params, s, p.mapped(network)) for s, p in zip(seqs, net)])
    assert (recal.network, recal.ekf, recal.smoother) == (network, ekf, smoother)
    assert recal.record["fusions"] == {"ekf": {}, "smoother": {"lag_s": None, "robust": True}}
    assert set(run.fused) == {EstimateSource.EKF, EstimateSource.SMOOTHER}
    assert run.fused[EstimateSource.EKF].raw is not None and run.fused[EstimateSource.SMOOTHER].raw is None
    in_workers, _ = fit(model, params, seqs, kind=MapKind.ISOTONIC, fusions=(smoother_fusion(),),
                        backend=Backend(workers=2))
    assert in_workers.smoother == smoother and in_workers.ekf is None


# --- pivot calibrate --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def data(cal_test_data):
    """cal/ and test/: 8 simulated toothpaste and pill trials each (conftest's, shared read-only)."""
    return cal_test_data


def _calibrate(*argv: str) -> int:
    """``pivot calibrate`` through its own parser (the module registers it on ``pivot``'s)."""
    parser = argparse.ArgumentParser(prog="pivot")
    add_parsers(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["calibrate", *argv])
    args.argv = ["calibrate", *argv]
    return args.func(args)


STAGES = {("rse-lstm", "raw"), ("rse-lstm", "mapped-sigma"), ("rse-lstm", "mapped-cdf"), ("ekf", "raw"),
          ("ekf", "input-mapped"), ("ekf", "mapped-sigma"), ("ekf", "mapped-cdf"), ("smoother", "input-mapped"),
          ("smoother", "mapped-sigma"), ("smoother", "mapped-cdf")}


@pytest.fixture(scope="module")
def calibrated(data, torque_free_model, tmp_path_factory):
    """``pivot calibrate`` of a copy of the (torque-free) bundled model on the cal trials, tested on the
    test trials, with two workers: (input model, its bytes before, output model, JSON, plots folder, stdout)."""
    root = tmp_path_factory.mktemp("calibrated")
    model = shutil.copy(torque_free_model, root / "in.safetensors")
    before = model.read_bytes()
    out, js, plots = root / "out.safetensors", root / "cal.json", root / "plots"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert _calibrate("--model", str(model), "--data", str(data / "cal"), "--test", str(data / "test"),
                          "--out", str(out), "--json", str(js), "--plots", str(plots), "--workers", "2",
                          "--no-progress") == 0
    return model, before, out, js, plots, printed.getvalue()


@pytest.mark.slow
def test_calibrate_end_to_end_writes_the_model_plots_and_rows(data, calibrated):
    model, before, out, js, plots, printed = calibrated
    n_test = len(list((data / "test").glob("*.parquet")))
    assert "in-sample" in printed and f"test split: {n_test} trials" in printed and "smoother σ ×" in printed
    assert model.read_bytes() == before  # the input model is left alone
    _, info = load(out)
    recal = Recalibration.from_json_dict(info.recalibration)
    assert all(isinstance(recal.output_map(e), IsotonicRecalibration) for e in EstimateSource)
    assert set(info.recalibration) == {"network", "ekf", "smoother", "record"}
    assert recal.record["data_hash"] == data_hash(data / "cal") and recal.record["n_trials"] == 8
    assert recal.record["consistency_reference"] == "truth" and recal.record["command"].startswith("pivot calibrate")
    assert recal.record["fusions"] == {"ekf": {}, "smoother": {"lag_s": None, "robust": True}}
    assert info.fusion == read_info(model).fusion and info.training == read_info(model).training
    doc = json.loads(js.read_text())
    assert doc["kind"] == "calibrate" and doc["config"]["n_test_trials"] == n_test
    assert doc["config"]["smoother_sigma_factors"] == pytest.approx(list(recal.smoother.sigma_factors))
    rows = doc["rows"]
    assert {(r["estimator"], r["stage"]) for r in rows} == STAGES
    assert {r["split"] for r in rows} == {"calibration", "test"}
    assert {r["section"] for r in rows} == {"all", "IS", "DR", "SS"}
    assert len(rows) == 2 * len(STAGES) * 4
    row = {(r["split"], r["estimator"], r["stage"], r["section"]): r for r in rows}
    for est, unmapped in (("rse-lstm", "raw"), ("ekf", "input-mapped"), ("smoother", "input-mapped")):
        before_map, cdf = row[("calibration", est, unmapped, "all")], row[("calibration", est, "mapped-cdf", "all")]
        for out_name in ("alpha", "omega"):  # in-sample, the isotonic map is calibrated up to its knots
            assert cdf[f"{out_name}_miscal_area"] < min(0.01, before_map[f"{out_name}_miscal_area"])
            assert cdf[f"{out_name}_cov1"] == pytest.approx(0.6827, abs=0.02)
        assert math.isnan(cdf["alpha_nll"]) and not math.isnan(before_map["alpha_nll"])
    for name in ("reliability_rse-lstm.png", "reliability_ekf.png", "reliability_smoother.png"):
        assert (plots / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_evaluate_reports_each_estimator_through_its_own_map_as_calibrate_does(data, calibrated, tmp_path):
    """`pivot evaluate` on the recalibrated model: every estimator's coverage is its map's (calibrate's
    mapped-cdf rows on the same test trials), its NLL the mapped-sigma Gaussian's."""
    model, _, out, js, _, _ = calibrated
    cal = {(r["estimator"], r["stage"]): r for r in json.loads(js.read_text())["rows"]
           if r["split"] == "test" and r["section"] == "all"}
    ev = tmp_path / "ev.json"
    assert main(["evaluate", "--model", str(out), "--data", str(data / "test"), "--fuse", "none,ekf,smoother",
                 "--json", str(ev)]) == 0
    got = {r["estimator"]: r for r in json.loads(ev.read_text())["rows"] if r["object"] == "all"}
    assert set(got) == {"rse-lstm", "ekf", "smoother"}
    for est, r in got.items():
        assert r["recalibration"] == "isotonic"
        for key in ("alpha_cov1", "alpha_cov2", "omega_cov1", "omega_cov2"):
            assert r[key] == pytest.approx(cal[(est, "mapped-cdf")][key], abs=1e-12), (est, key)
            assert r[f"{key}_sigma"] == pytest.approx(cal[(est, "mapped-sigma")][key], abs=1e-12)
        gaussian = cal[(est, "mapped-sigma")]
        assert r["nll"] == pytest.approx(gaussian["alpha_nll"] + gaussian["omega_nll"])
    # the input model (the bundled one, less the torque) carries no map: its rows are the Gaussian ones, as before
    plain = tmp_path / "plain.json"
    assert main(["evaluate", "--model", str(model), "--data", str(data / "test"), "--fuse", "ekf",
                 "--json", str(plain)]) == 0
    r = next(r for r in json.loads(plain.read_text())["rows"] if r["object"] == "all")
    assert r["recalibration"] == "none" and r["alpha_cov1"] == r["alpha_cov1_sigma"]
    assert r["alpha_cov1"] == pytest.approx(cal[("ekf", "raw")]["alpha_cov1"], abs=1e-12)


@pytest.mark.slow
def test_smooth_writes_the_calibrated_intervals_of_a_matching_smoother_map(data, calibrated, tmp_path, capsys):
    _, _, out, _, _, _ = calibrated
    recal = Recalibration.from_json_dict(read_info(out).recalibration)
    trial = sorted((data / "test").glob("*.parquet"))[0]
    assert main(["smooth", str(trial), "--model", str(out), "--out", str(tmp_path / "cal")]) == 0
    table = pq.read_table(tmp_path / "cal" / f"{trial.stem}.smoothed.parquet")
    assert json.loads(table.schema.metadata[b"pivot_fusion"])["calibrated_intervals"] == "isotonic"
    col = {name: table.column(name).to_numpy() for name in table.column_names}
    mean = np.stack([col["alpha_deg"], col["omega_deg_s"]], axis=1)
    std = np.sqrt(np.stack([col["alpha_var_deg2"], col["omega_var_deg2_s2"]], axis=1))
    for n, level in ((1, 0.6827), (2, 0.9545)):
        lo, hi = recal.smoother.interval(mean=mean, std=std, level=level)
        # 1e-3 (deg, deg/s) absolute too: a bound near zero makes a relative tolerance meaningless
        np.testing.assert_allclose(col[f"alpha_cal{n}_lo_deg"], lo[:, 0], rtol=1e-3, atol=1e-3)
        np.testing.assert_allclose(col[f"omega_cal{n}_hi_deg_s"], hi[:, 1], rtol=1e-3, atol=1e-3)
        assert np.all(col[f"alpha_cal{n}_lo_deg"] <= col[f"alpha_cal{n}_hi_deg"])
    width = {n: col[f"alpha_cal{n}_hi_deg"] - col[f"alpha_cal{n}_lo_deg"] for n in (1, 2)}
    assert np.all(width[2] > width[1])
    capsys.readouterr()
    # a smoother other than the one the map was fitted on gets no calibrated columns, and says why
    assert main(["smooth", str(trial), "--model", str(out), "--out", str(tmp_path / "plain"), "--no-robust"]) == 0
    assert "no calibrated interval columns" in capsys.readouterr().out
    names = pq.read_table(tmp_path / "plain" / f"{trial.stem}.smoothed.parquet").column_names
    assert "alpha_var_deg2" in names and not any("_cal1_" in c for c in names)


@pytest.mark.slow
def test_refitting_the_fusion_drops_the_fusions_maps_and_keeps_the_networks(data, calibrated, tmp_path, capsys):
    _, _, out, _, _, _ = calibrated
    refit = tmp_path / "refit.safetensors"
    assert main(["model", "fit-fusion", str(out), "--data", str(data / "test"), "--out", str(refit)]) == 0
    assert "maps of the old EKF and smoother outputs are dropped" in capsys.readouterr().out
    old, new = (Recalibration.from_json_dict(read_info(p).recalibration) for p in (out, refit))
    assert new == old.network_only() and new.ekf is None and new.smoother is None


@pytest.mark.slow
def test_calibrate_by_scaling_without_a_test_split(data, torque_free_model, tmp_path):
    out, js = tmp_path / "out.safetensors", tmp_path / "cal.json"
    assert _calibrate("--model", str(torque_free_model), "--data", str(data / "cal"), "--out", str(out),
                      "--method", "scaling", "--objects", "pill", "--json", str(js), "--no-progress") == 0
    recal = Recalibration.from_json_dict(read_info(out).recalibration)
    assert all(isinstance(recal.output_map(e), VarianceScaling) for e in EstimateSource)
    assert recal.record["objects"] == ["pill"] and recal.record["method"] == "variance_scaling"
    rows = json.loads(js.read_text())["rows"]
    assert {r["split"] for r in rows} == {"calibration"}
    row = {(r["estimator"], r["stage"], r["section"]): r for r in rows}
    for est, unmapped in (("rse-lstm", "raw"), ("ekf", "input-mapped"), ("smoother", "input-mapped")):
        for key in ("alpha_cov1", "alpha_cov2", "omega_cov1", "omega_miscal_area"):  # its CDF: the scaled Gaussian
            assert row[(est, "mapped-cdf", "all")][key] == pytest.approx(row[(est, "mapped-sigma", "all")][key])
        for key in ("alpha_nll", "omega_nll"):  # s² = mean z² minimises the NLL over s: in-sample it can only improve
            assert row[(est, "mapped-sigma", "all")][key] <= row[(est, unmapped, "all")][key] + 1e-12


def test_calibrate_refuses_the_models_training_data_and_a_test_split_that_is_the_calibration_data(data, tmp_path):
    model, info = load(default_model_path())
    trained_here = save(model, tmp_path / "m.safetensors", fusion=info.fusion,
                        training={**info.training, "data_hash": data_hash(data / "cal")})
    with pytest.raises(ValueError, match="is the data .* was trained on"):
        _calibrate("--model", str(trained_here), "--data", str(data / "cal"), "--out", str(tmp_path / "x.safetensors"))
    with pytest.raises(ValueError, match="is the calibration data"):
        _calibrate("--data", str(data / "cal"), "--test", str(data / "cal"), "--out", str(tmp_path / "x.safetensors"))
    with pytest.raises(ValueError, match="not in"):
        _calibrate("--data", str(data / "cal"), "--objects", "magnet", "--out", str(tmp_path / "x.safetensors"))
    assert not (tmp_path / "x.safetensors").exists()


@pytest.mark.slow
def test_calibrate_may_replace_the_model_it_reads_when_out_names_it(data, torque_free_model, tmp_path, capsys):
    model = shutil.copy(torque_free_model, tmp_path / "m.safetensors")
    assert _calibrate("--model", str(model), "--data", str(data / "test"), "--objects", "pill", "--out", str(model),
                      "--no-progress") == 0
    assert "replacing the input model" in capsys.readouterr().out
    assert Recalibration.from_json_dict(read_info(model).recalibration).record["data_hash"] == data_hash(data / "test")
