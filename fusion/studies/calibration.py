"""A model's recalibration end to end: fit the maps for the network's σ̂ and for each fusion's
output (the EKF's, the smoother's) on a calibration split, and compare before with after on any
split, per output, section and object.

The chain is network σ̂ → ``Recalibration.network`` → fusion (R from the mapped σ̂) → its output
covariance → ``Recalibration.output_map(fusion)``: each fusion's map is fitted on that fusion as it
runs with the network map, and the network map on the raw network (a map the model already carries
is ignored and replaced). The EKF and the smoother go through the same code (:class:`Fusion`:
which map, how to run it over a trial); the smoother is offline anyway, so it is run over the
calibration trials, as many at a time as the :class:`fusion.studies.parallel.Backend` allows. Estimates
are checked against the simulator's noise-free truth where every trial has it, else the labels
(:func:`fusion.learned.evaluate.consistency_reference`).

The stages compared (:class:`Stage`) for the network and each fusion:

* ``raw``: as the estimator reports it, no map anywhere (for a fusion only when
  :attr:`Fusion.raw`: the smoother's costs a second pass and is left out by default);
* ``input-mapped`` (fusions only): the fusion fed the mapped σ̂, with its own covariance;
* ``mapped-sigma``: the Gaussian with the map's σ' (for the network, the σ̂ the fusions are fed; for
  a fusion, its input-mapped output with its map's σ');
* ``mapped-cdf``: the map's recalibrated CDF — not Gaussian for the isotonic map; the same
  forecast as ``mapped-sigma`` for variance scaling. Its NLL, CRPS, ENCE and sharpness are NaN
  (:func:`calibration.summarize_pit`).

Imported on its own (``from fusion.studies.calibration import ...``): it runs the network and the fusions.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from calibration.metrics import by_section, pit, summarize, summarize_pit
from calibration.recalibrate import FUSIONS, EstimateSource, MapKind, Recalibration, RecalibrationMap, fit_map
from fusion.data.sequences import TrialSequence
from fusion.estimate import Estimate
from fusion.fused import FusionParams, run_fused
from fusion.learned.evaluate import ALL, consistency_reference
from fusion.learned.models import Estimator
from fusion.learned.sensor import predict
from fusion.studies.parallel import Backend

# (name, unit, mean field, std field) of the two outputs, in the maps' column order
OUTPUTS = (("alpha", "deg", "alpha_deg", "alpha_std_deg"), ("omega", "deg_s", "omega_deg_s", "omega_std_deg_s"))

Progress = Callable[..., Iterable]  # (items, desc, total=None): the items, drawn as a progress bar


def _quiet(items: Iterable, desc: str, total: int | None = None) -> Iterable:
    return items


class Stage(enum.Enum):
    RAW = "raw"
    INPUT_MAPPED = "input-mapped"
    MAPPED_SIGMA = "mapped-sigma"
    MAPPED_CDF = "mapped-cdf"


FusionRun = Callable[[FusionParams, TrialSequence, Estimate], Estimate]


@dataclasses.dataclass(frozen=True)
class Fusion:
    """One fusion of the network with the prior, as the pipeline fits and reads its map:
    ``estimate`` names its map (and its rows' estimator), ``run(params, seq, net)`` runs it over a
    trial given the network's raw predictions, mapping σ̂ by ``params.network_map`` first (a
    module-level function or a partial of one, so worker processes can run it); ``raw``: also run
    it fed the raw σ̂ (stage ``raw``, for reports only); ``settings``: what its map depends on
    beyond the checkpoint's fusion parameters, stored in the record under ``fusions``."""

    estimate: EstimateSource
    run: FusionRun
    raw: bool = True
    settings: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.estimate not in FUSIONS:
            raise ValueError(f"a fusion's map is one of {[e.value for e in FUSIONS]}, got {self.estimate.value!r}")


EKF = Fusion(EstimateSource.EKF, run_fused)


def smoother_fusion(config: Any = None, *, raw: bool = False) -> Fusion:
    """The smoother (``fusion.smoother``, gtsam) with ``config`` (default: the whole trial, robust:
    what ``pivot evaluate --fuse smoother`` runs). ``raw`` off by default: a second pass (40 ms a
    trial) buys only the before-everything row of a report."""
    from fusion.smoother import SmootherConfig, run_smoothed

    config = SmootherConfig() if config is None else config
    return Fusion(EstimateSource.SMOOTHER, functools.partial(run_smoothed, config=config), raw=raw,
                  settings=config.to_json_dict())


def default_fusions() -> tuple[Fusion, ...]:
    """The EKF (with its raw stage) and the batch smoother (without)."""
    return (EKF, smoother_fusion())


@dataclasses.dataclass(frozen=True)
class FusionOutputs:
    """One fusion's per-trial estimates on a split: fed the raw σ̂ (None: not run) and the mapped σ̂."""

    raw: tuple[Estimate, ...] | None
    input_mapped: tuple[Estimate, ...]


@dataclasses.dataclass(frozen=True)
class SplitRun:
    """One split's estimates: the network's raw predictions, and (with fusion parameters) each
    fusion's outputs fed with them (``fused``) — read with ``recalibration``'s maps."""

    seqs: tuple[TrialSequence, ...]
    recalibration: Recalibration
    network: tuple[Estimate, ...]
    fused: Mapping[EstimateSource, FusionOutputs] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class Variant:
    """One estimator at one stage: its per-trial predictions, read as Gaussians, or through
    ``cdf_map``'s recalibrated CDF when given."""

    estimator: str
    stage: Stage
    preds: tuple[Estimate, ...]
    cdf_map: RecalibrationMap | None = None


def _references(seqs: Sequence[TrialSequence]) -> tuple[str, list[np.ndarray]]:
    """(reference name, per-trial (T, 2) [α, ω] to check against)."""
    name, alpha, omega = consistency_reference(seqs)
    return name, [np.stack([a, w], axis=1) for a, w in zip(alpha, omega)]


def _stacked(pred: Estimate) -> tuple[np.ndarray, np.ndarray]:
    """(mean (T, 2), std (T, 2)) of one trial's prediction."""
    return (np.stack([getattr(pred, o[2]) for o in OUTPUTS], axis=1),
            np.stack([getattr(pred, o[3]) for o in OUTPUTS], axis=1))


def _fit(kind: MapKind, preds: Sequence[Estimate], refs: Sequence[np.ndarray], what: str) -> RecalibrationMap:
    means, stds = zip(*(_stacked(p) for p in preds))
    std = np.concatenate(stds)
    missing = [o[0] for o, col in zip(OUTPUTS, std.T) if not np.isfinite(col).any()]
    if missing:
        raise ValueError(f"the {what} predicts no σ for {', '.join(missing)} (an output ablation); recalibration "
                         "needs a variance for both α and ω")
    return fit_map(kind, mean=np.concatenate(means), std=std, truth=np.concatenate(refs))


def _run_one(item: tuple[int, TrialSequence, Estimate], *, run: FusionRun,
             params: FusionParams) -> Estimate:
    return run(params, item[1], item[2])


def _fuse(fusion: Fusion, params: FusionParams, seqs: Sequence[TrialSequence], net: Sequence[Estimate],
          network_map: RecalibrationMap | None, backend: Backend, progress: Progress,
          desc: str) -> tuple[Estimate, ...]:
    p = dataclasses.replace(params, recalibration=None if network_map is None else Recalibration(network=network_map))
    results = backend.map_unordered(_run_one, list(zip(range(len(seqs)), seqs, net)),
                                    shared={"run": fusion.run, "params": p})
    out: list[Estimate | None] = [None] * len(seqs)
    for (i, _, _), pred in progress(results, desc, total=len(seqs)):  # drawn as they arrive
        out[i] = pred
    return tuple(out)


def _run(params: FusionParams | None, fusions: Sequence[Fusion], seqs: tuple[TrialSequence, ...],
         net: tuple[Estimate, ...], recal: Recalibration, backend: Backend, progress: Progress) -> SplitRun:
    if len({f.estimate for f in fusions}) != len(fusions):
        raise ValueError(f"one fusion per map, got {[f.estimate.value for f in fusions]}")
    fused = {}
    if params is not None:
        for f in fusions:
            name = f.estimate.value
            fused[f.estimate] = FusionOutputs(
                raw=_fuse(f, params, seqs, net, None, backend, progress, name) if f.raw else None,
                input_mapped=_fuse(f, params, seqs, net, recal.network, backend, progress, f"{name}, mapped σ̂"))
    return SplitRun(seqs=seqs, recalibration=recal, network=net, fused=fused)


def fit(model: Estimator, params: FusionParams | None, seqs: Sequence[TrialSequence], *, kind: MapKind,
        fusions: Sequence[Fusion] | None = None, backend: Backend = Backend(),
        record: dict[str, Any] | None = None, progress: Progress = _quiet) -> tuple[Recalibration, SplitRun]:
    """Fit the network map on ``seqs`` (a calibration split, never the network's training trials),
    then, with fusion ``params``, each of ``fusions``' maps (default :func:`default_fusions`) on that
    fusion fed with the mapped σ̂, run on ``backend``. Returns the maps (``record`` plus the method,
    trials, objects, reference and the fusions' settings) and the split's run, for reports."""
    seqs = tuple(seqs)
    fusions = default_fusions() if fusions is None else tuple(fusions)
    reference, refs = _references(seqs)
    net = tuple(predict(model, s) for s in progress(seqs, "network"))
    run = _run(params, fusions, seqs, net, Recalibration(network=_fit(kind, net, refs, "network")), backend, progress)
    full_record = {**(record or {}), "method": kind.value, "n_trials": len(seqs),
                   "objects": sorted({s.object_name for s in seqs}), "consistency_reference": reference}
    if run.fused:
        full_record["fusions"] = {f.estimate.value: dict(f.settings) for f in fusions}
    maps = {e.value: _fit(kind, out.input_mapped, refs, e.value) for e, out in run.fused.items()}
    recal = Recalibration(network=run.recalibration.network, record=full_record, **maps)
    return recal, dataclasses.replace(run, recalibration=recal)


def run_split(model: Estimator, params: FusionParams | None, recal: Recalibration, seqs: Sequence[TrialSequence], *,
              fusions: Sequence[Fusion] | None = None, backend: Backend = Backend(),
              progress: Progress = _quiet) -> SplitRun:
    """The estimates of ``seqs`` to compare before and after ``recal`` (e.g. a test split); the
    fusions (default :func:`default_fusions`) need ``params``."""
    seqs = tuple(seqs)
    fusions = default_fusions() if fusions is None else tuple(fusions)
    net = tuple(predict(model, s) for s in progress(seqs, "network"))
    return _run(params, fusions, seqs, net, recal, backend, progress)


def variants(run: SplitRun, *, network_name: str) -> list[Variant]:
    """Every (estimator, stage) the run can be read as (:class:`Stage`)."""
    recal = run.recalibration
    out = [Variant(network_name, Stage.RAW, run.network),
           Variant(network_name, Stage.MAPPED_SIGMA, tuple(p.mapped(recal.network) for p in run.network)),
           Variant(network_name, Stage.MAPPED_CDF, run.network, recal.network)]
    for estimate, fused in run.fused.items():
        name, output_map = estimate.value, recal.output_map(estimate)
        if fused.raw is not None:
            out.append(Variant(name, Stage.RAW, fused.raw))
        out.append(Variant(name, Stage.INPUT_MAPPED, fused.input_mapped))
        if output_map is not None:
            out += [Variant(name, Stage.MAPPED_SIGMA, tuple(p.mapped(output_map) for p in fused.input_mapped)),
                    Variant(name, Stage.MAPPED_CDF, fused.input_mapped, output_map)]
    return out


def _trial_arrays(variant: Variant, refs: Sequence[np.ndarray]) -> dict[str, list[np.ndarray]]:
    """Per-trial (T, 2) mean, std, truth and PIT (the map's CDF, or Φ(z); NaN where σ is)."""
    arrays: dict[str, list[np.ndarray]] = {"mean": [], "std": [], "truth": [], "u": []}
    for pred, ref in zip(variant.preds, refs):
        mean, std = _stacked(pred)
        u = _gaussian_pit(mean, std, ref) if variant.cdf_map is None else variant.cdf_map.cdf(mean=mean, std=std, x=ref)
        for key, a in zip(("mean", "std", "truth", "u"), (mean, std, ref, u)):
            arrays[key].append(a)
    return arrays


def _gaussian_pit(mean: np.ndarray, std: np.ndarray, truth: np.ndarray) -> np.ndarray:
    ok = np.isfinite(mean) & np.isfinite(std) & np.isfinite(truth)
    u = np.full(mean.shape, np.nan)
    if ok.any():
        u[ok] = pit(mean=mean[ok], std=std[ok], truth=truth[ok])
    return u


def _metrics(variant: Variant) -> Callable[..., dict[str, Any]]:
    def metric(*, mean: np.ndarray, std: np.ndarray, truth: np.ndarray, u: np.ndarray) -> dict[str, Any]:
        row: dict[str, Any] = {}
        for k, (name, unit, _, _) in enumerate(OUTPUTS):
            if variant.cdf_map is None:
                summary = summarize(mean=mean[:, k], std=std[:, k], truth=truth[:, k], name=name, unit=unit)
            else:
                summary = summarize_pit(u[:, k], name=name, unit=unit)
            row.update(summary.to_row())
            err = np.abs(mean[:, k] - truth[:, k])
            row[f"{name}_abs_err_{unit}"] = float(np.nanmean(err)) if np.isfinite(err).any() else float("nan")
        return row

    return metric


def rows(run: SplitRun, *, network_name: str, split: str, by_object: bool = False) -> list[dict[str, Any]]:
    """Results rows {estimator, stage, split, object, section, n_trials, consistency_reference,
    alpha_* / omega_* (:meth:`calibration.CalibrationSummary.to_row`), alpha_abs_err_deg,
    omega_abs_err_deg_s}: every variant, over all steps and per section (``all``, IS, DR, SS), for
    all trials and, with ``by_object``, per object. ``*_abs_err_*`` is against the same reference."""
    reference, refs = _references(run.seqs)
    groups = {ALL: list(range(len(run.seqs)))}
    if by_object:
        for i, s in enumerate(run.seqs):
            groups.setdefault(s.object_name, []).append(i)
    out = []
    for variant in variants(run, network_name=network_name):
        arrays, metric = _trial_arrays(variant, refs), _metrics(variant)
        for name in [ALL, *sorted(k for k in groups if k != ALL)]:
            picked = {k: [v[i] for i in groups[name]] for k, v in arrays.items()}
            sections = {ALL: metric(**{k: np.concatenate(v) for k, v in picked.items()})}
            sections.update({sec.value: r for sec, r in by_section(metric, **picked).items()})
            for section, values in sections.items():
                out.append({"estimator": variant.estimator, "stage": variant.stage.value, "split": split,
                            "object": name, "section": section, "n_trials": len(groups[name]),
                            "consistency_reference": reference, **values})
    return out


def pit_values(run: SplitRun, variant: Variant) -> dict[str, np.ndarray]:
    """The variant's PIT values (N, 2) pooled over the run's trials, finite rows only, over all steps
    (``all``) and per section: the input of reliability diagrams."""
    _, refs = _references(run.seqs)
    u = _trial_arrays(variant, refs)["u"]
    pooled = {ALL: np.concatenate(u), **{sec.value: v for sec, v in by_section(lambda u: u, u=u).items()}}
    return {k: v[np.isfinite(v).all(axis=1)] for k, v in pooled.items()}
