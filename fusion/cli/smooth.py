"""``pivot smooth``: logged trials smoothed offline (network + prior in gtsam), in parallel."""

from __future__ import annotations

import argparse
from pathlib import Path

from fusion.cli._args import add_backend_args, add_json, backend, fusion_params, one_thread, output_folder
from fusion.studies.results import format_table, write_results


def cmd_smooth(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from fusion.data.sequences import TrialSequence
    from fusion.data.trialfile import read_trial
    from fusion.learned import default_model_path, load
    from fusion.learned.evaluate import SECTION_COLUMNS, score
    from fusion.smoothed_output import output_map_for, write_smoothed
    from fusion.smoother import SmootherConfig, smooth_network
    from fusion.studies.parallel import JobsFailed

    one_thread()
    stems = [p.stem for p in args.trials]
    clashes = sorted({s for s in stems if stems.count(s) > 1})
    if clashes:
        raise ValueError(f"trials {clashes} would write the same {args.out}/NAME.smoothed.parquet; give distinct names")
    pool = backend(args)
    path = args.model or default_model_path()
    model, info = load(path)
    params = fusion_params(info, path)
    config = SmootherConfig(lag_s=args.lag if args.lag is not None else float("inf"), robust=not args.no_robust)
    output_map, why_not = output_map_for(params.recalibration, config)
    if why_not:
        print(f"no calibrated interval columns: {why_not}")
    trials = {p.name: (p, read_trial(p)) for p in args.trials}
    seqs = [TrialSequence.from_trial(trial, name) for name, (_, trial) in trials.items()]
    rows = {}
    bar = tqdm(total=len(seqs), desc="smoothing", unit="trial", leave=False)
    try:  # each file is written as its trial finishes, in whatever order the workers finish them
        for seq, pred in pool.map_unordered(smooth_network, seqs, shared={"model": model, "params": params,
                                                                           "config": config}):
            trial_path, trial = trials[seq.name]
            out = write_smoothed(args.out / f"{trial_path.stem}.smoothed.parquet", trial, pred,
                                 meta={"model": str(path), "trial": str(trial_path), "lag_s": config.lag_s,
                                       "calibrated_intervals": None if output_map is None else output_map.kind.value},
                                 output_map=output_map)
            row = score([pred], [seq], estimator="smoother", split="-")[0]
            rows[seq.name] = {"trial": seq.name, "out": out.name, **{k: row[k] for k in SECTION_COLUMNS}}
            bar.update()
    except JobsFailed as err:
        raise ValueError(f"{err} (trials: {', '.join(seq.name for seq, _ in err.failures)}); the others are "
                         f"written to {args.out}") from err
    finally:
        bar.close()
    rows = [rows[name] for name in trials]  # in the order given, whatever the order of finishing
    print(format_table(rows))
    if args.json:
        write_results(args.json, "smooth", {"model": str(path), "lag_s": config.lag_s}, rows)
    return 0


def add_parsers(sub) -> None:
    """Register ``smooth`` on the top-level parsers."""
    p = sub.add_parser("smooth", help="smooth logged trials offline (network + prior, gtsam)",
                       description="Smooth each trial with the network and the dynamics prior (the EKF's model, "
                                   "solved by Gauss-Newton on gtsam's linear elimination); write per-step α, ω and covariance as TRIAL.smoothed.parquet in --out (and, "
                                   "when the model carries a smoother map fitted with the same settings, its calibrated "
                                   "±1σ/±2σ-probability intervals), and print the section MAE against the trial's "
                                   "labels.")
    p.add_argument("trials", type=Path, nargs="+")
    p.add_argument("--model", type=Path, help="checkpoint with fusion parameters (default: the bundled model)")
    p.add_argument("--out", type=output_folder, required=True)
    p.add_argument("--lag", type=float, help="fixed lag in seconds (default: the whole trial, a batch solve)")
    p.add_argument("--no-robust", action="store_true", help="no outlier gate (the EKF's NIS gate, a truncated quadratic in the smoother)")
    add_backend_args(p, "the trials")
    add_json(p, "rows")
    p.set_defaults(func=cmd_smooth)
