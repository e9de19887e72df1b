"""``pivot calibrate``: fit the recalibration maps of a model's network σ̂ and of its fusions'
outputs (the EKF's and the batch smoother's) on a calibration split, print the calibration before
and after, and write the recalibrated model. A thin shell over :mod:`fusion.studies.calibration`;
registered by :mod:`fusion.cli.main`. The EKF's passes are most of its time (the smoother about 40 ms
a trial, twice per trial with ``--test``); ``--workers``/``--ray`` spread the fusions' trials.

The calibration data must not be the model's training data: its training part would understate the
network's errors, and its held-out part is the model's test split (refused, with the reason). The
results JSON (kind ``calibrate``) holds :func:`fusion.studies.calibration.rows` for ``split``
``calibration`` (in-sample) and, with ``--test``, ``test``.
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

from fusion.cli._args import add_backend_args, backend, one_thread, output_file, output_folder, progress
from fusion.studies.results import format_table, write_results

METHODS = {"isotonic": "isotonic", "scaling": "variance_scaling"}  # CLI name → calibration.MapKind value
TABLE_COLUMNS = ["estimator", "stage", "section", "alpha_cov1", "alpha_cov2", "alpha_miscal_area", "alpha_nll",
                 "omega_cov1", "omega_cov2", "omega_miscal_area", "omega_nll", "alpha_abs_err_deg",
                 "omega_abs_err_deg_s"]
OUTPUT_LABELS = {"alpha": "α", "omega": "ω"}


def _calibration_trials(args: argparse.Namespace, info, path):
    """The calibration split: the trials of ``--data`` (of ``--objects``), never the model's training data."""
    from fusion.data.sequences import load_sequences

    if info.trained_on(args.data):
        raise ValueError(
            f"{args.data} is the data {path} was trained on (same data hash). Its training part would understate the "
            f"network's errors (it fitted them) and its held-out part ({info.training.get('split')}) is its test "
            "split, so neither can calibrate honestly. Calibrate on trials the model has not seen, e.g. "
            "`pivot simulate --trials 300 --seed 2 --out sim-cal`, and test on this data with --test.")
    seqs = load_sequences(args.data)
    if args.objects:
        wanted = {o.strip() for o in args.objects.split(",") if o.strip()}
        known = sorted({s.object_name for s in seqs})
        if not wanted or not wanted <= set(known):
            raise ValueError(f"--objects {sorted(wanted - set(known))} not in {args.data}; it has {known}")
        seqs = [s for s in seqs if s.object_name in wanted]
    return seqs


def _test_trials(args: argparse.Namespace, info):
    """(trials, split) of ``--test``: the model's held-out part on its training data, else all."""
    from fusion.data.sequences import data_hash, load_sequences
    if data_hash(args.test) == data_hash(args.data):
        raise ValueError(f"--test {args.test} is the calibration data; test on trials the maps were not fitted on")
    return info.test_part(args.test, load_sequences(args.test))


def _factors(recal) -> str:
    from calibration import EstimateSource

    parts = []
    for estimate in EstimateSource:
        m = recal.output_map(estimate)
        if m is not None:
            fa, fw = m.sigma_factors
            parts.append(f"{'network σ̂' if estimate is EstimateSource.NETWORK else estimate.value + ' σ'} × "
                         f"({fa:.3g}, {fw:.3g})")
    return "; ".join(parts)


def _plots(run, *, network_name: str, split: str, out_dir: Path) -> list[Path]:
    """reliability_<estimator>.png: α and ω × all/IS/DR/SS, one curve per stage."""
    from calibration.plots import reliability_figure
    from fusion.studies.calibration import OUTPUTS, pit_values, variants

    by_estimator: dict[str, dict[str, dict[str, object]]] = {}
    for variant in variants(run, network_name=network_name):
        panels = by_estimator.setdefault(variant.estimator, {})
        pits = pit_values(run, variant)
        for k, output in enumerate(OUTPUTS):  # one row of panels per output, a column per section
            for section, u in pits.items():
                panels.setdefault(f"{OUTPUT_LABELS[output[0]]} · {section}", {})[variant.stage.value] = u[:, k]
    n = len(run.seqs)
    return [reliability_figure(panels, out_dir / f"reliability_{estimator}.png",
                               title=f"{estimator}, {split} split ({n} trials): calibration curve per stage")
            for estimator, panels in by_estimator.items()]


def cmd_calibrate(args: argparse.Namespace) -> int:

    from calibration import EstimateSource, MapKind
    from fusion.data.sequences import data_hash
    from fusion.fused import FusionParams
    from fusion.learned import default_model_path, load, save
    from fusion.learned.checkpoint import git_commit
    from fusion.studies.calibration import fit, rows, run_split

    one_thread()
    kind = MapKind(METHODS[args.method])
    path = args.model or default_model_path()
    model, info = load(path)
    seqs = _calibration_trials(args, info, path)
    test = _test_trials(args, info) if args.test else None
    # the maps are fitted on the raw network and the fusions as fitted, whatever map the model carries now
    params = FusionParams.from_json_dict(info.fusion) if info.fusion is not None else None
    if params is None:
        print(f"{path} has no fusion parameters: fitting the network's map only (run `pivot model fit-fusion` first "
              "for the EKF's and the smoother's)")
    if info.recalibration is not None:
        print(f"replacing the model's recalibration ({info.recalibration.get('record', {}).get('method', '?')}, "
              f"fitted on {info.recalibration.get('record', {}).get('data_dir', '?')})")
    bars = functools.partial(progress, enabled=not args.no_progress)
    pool = backend(args)
    network_name = model.config.kind.value
    argv = getattr(args, "argv", None)
    record = {"data_dir": str(args.data), "data_hash": data_hash(args.data), "model": str(path),
              "git_commit": git_commit(), "command": "pivot " + " ".join(argv) if argv else "pivot calibrate"}
    print(f"fitting {args.method} maps on {len(seqs)} calibration trials of {args.data}")
    recal, cal_run = fit(model, params, seqs, kind=kind, record=record, backend=pool, progress=bars)
    print(f"σ factors (α, ω): {_factors(recal)}"
          + (" (isotonic: the equivalent σ; the calibrated forecast is the map's CDF, stage mapped-cdf)"
             if kind is MapKind.ISOTONIC else ""))
    result_rows = rows(cal_run, network_name=network_name, split="calibration")
    print("\ncalibration split (in-sample: the maps were fitted on these trials)")
    print(format_table([r for r in result_rows if r["section"] == "all"], TABLE_COLUMNS))
    shown, shown_split = cal_run, "calibration"
    if test is not None:
        test_seqs, test_split = test
        shown = run_split(model, params, recal, test_seqs, backend=pool, progress=bars)
        shown_split = "test"
        test_rows = rows(shown, network_name=network_name, split="test")
        result_rows += test_rows
        print(f"\ntest split: {len(test_seqs)} trials of {args.test} ({test_split}), per section")
        print(format_table(test_rows, TABLE_COLUMNS))
    out = save(model, args.out, training=info.training, fusion=info.fusion, recalibration=recal.to_json_dict())
    print(f"\nrecalibrated model written to {out}" + (" (replacing the input model)"
                                                     if Path(out).resolve() == Path(path).resolve() else ""))
    if args.plots:
        for p in _plots(shown, network_name=network_name, split=shown_split, out_dir=args.plots):
            print(f"reliability diagram written to {p}")
    if args.json:
        config = {"model": str(path), "out": str(out), "data": str(args.data), "method": args.method,
                  "objects": recal.record["objects"], "n_calibration_trials": len(seqs),
                  "test": None if test is None else str(args.test), "test_split": None if test is None else test[1],
                  "n_test_trials": None if test is None else len(test[0]),
                  **{f"{e.value}_sigma_factors": None if (m := recal.output_map(e)) is None
                     else [float(f) for f in m.sigma_factors] for e in EstimateSource},
                  "fusions": recal.record.get("fusions", {})}
        write_results(args.json, "calibrate", config, result_rows)
    return 0


def add_parsers(sub) -> None:
    """Register ``calibrate`` on the top-level parsers."""
    p = sub.add_parser(
        "calibrate", help="fit and store recalibration maps for a model's σ̂ and its EKF's and smoother's outputs",
        description="Fit a recalibration map for the network's predicted σ (α, ω) on a calibration split, then one "
                    "each for the EKF's and the (batch) smoother's output as they run with the mapped σ̂; print the "
                    "calibration before and after per output and section (on the calibration split, in-sample, and "
                    "on --test); write the model with the maps (header key `recalibration`) to --out, which the EKF "
                    "and the smoother then use, and `pivot evaluate` reports with. The calibration data must not be "
                    "the model's training data.")
    p.add_argument("--model", type=Path, help="checkpoint to recalibrate (default: the bundled model); it is only "
                                              "overwritten when --out names it")
    p.add_argument("--data", type=Path, required=True, help="calibration trials (not the model's training data)")
    p.add_argument("--out", type=output_file, required=True, help="recalibrated checkpoint to write")
    p.add_argument("--method", choices=list(METHODS), default="isotonic",
                   help="isotonic: Kuleshov's isotonic map of the CDF (default); scaling: one σ factor per output")
    p.add_argument("--test", type=Path, help="test trials for before/after (the model's training data: its "
                                             "held-out part)")
    p.add_argument("--objects", help="calibrate on these objects' trials only (comma-separated; default all)")
    p.add_argument("--plots", type=output_folder, help="folder for reliability-diagram PNGs (of --test if given)")
    p.add_argument("--json", type=output_file, help="write the rows as results JSON ('-' for stdout)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_backend_args(p, "the EKF's and the smoother's trials")
    p.set_defaults(func=cmd_calibrate)
