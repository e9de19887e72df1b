"""``pivot train``, ``pivot evaluate`` and ``pivot model ...``: the network's training, scoring and checkpoints."""

from __future__ import annotations

import argparse
from pathlib import Path

from fusion.cli._args import (
    add_json,
    add_overwrite,
    fusion_params,
    held_out,
    model_kinds,
    new_output,
    one_thread,
    positive,
    progress,
    recalibration,
    seed,
)
from fusion.studies.results import format_table, write_results

FUSE_CHOICES = ("none", "ekf", "smoother")
FINE_TUNE_EPOCHS = 15

def _training_record(args: argparse.Namespace, *, data_hash: str, n_train: int, n_test: int, history: list,
                     train_config) -> dict:
    from fusion.learned.checkpoint import git_commit

    return {"data_dir": str(args.data), "data_hash": data_hash, "split": args.split, "seed": args.seed,
            "preset": args.preset, "n_train": n_train, "n_test": n_test, "git_commit": git_commit(),
            "command": "pivot " + " ".join(args.argv),
            "train": train_config.to_json_dict(), "final_losses": history[-1] if history else {}}


def cmd_train(args: argparse.Namespace) -> int:
    from fusion.data.sequences import Split, data_hash, load_sequences
    from fusion.learned import ModelKind, Outputs, Preset, TrainConfig, VarianceLoss, load, preset, save, train

    new_output(args.out, overwrite=args.overwrite, source=args.init, what="--init checkpoint")
    split = Split(args.split)
    seqs = load_sequences(args.data)
    train_seqs, test_seqs = split.parts(seqs, seed=args.seed)
    which = Preset(args.preset)
    init = None
    if args.init:  # fine-tuning: the checkpoint's own architecture, fewer epochs, a smaller step
        init, init_info = load(args.init)
        model_config = init.config
        epochs = args.epochs or FINE_TUNE_EPOCHS
    else:
        model_config = preset(ModelKind(args.model), which, outputs=Outputs(args.outputs), window=args.window)
        epochs = args.epochs or which.default_epochs
    config = TrainConfig(epochs=epochs, batch_size=args.batch_size, seed=args.seed, lr=args.lr,
                         variance_loss=VarianceLoss(args.variance_loss))
    what = f"fine-tuning {args.init}" if init is not None else f"training {args.model} ({args.preset})"
    print(f"{what} on {len(train_seqs)} trials, holding out {len(test_seqs)} ({args.split})")
    model, history = train(model_config, train_seqs, config=config, progress=not args.no_progress, init=init)
    record = _training_record(args, data_hash=data_hash(args.data), n_train=len(train_seqs), n_test=len(test_seqs),
                              history=history, train_config=config)
    if init is not None:
        record["init"] = {"model": str(args.init), "training": init_info.training}
    print(f"model written to {save(model, args.out, training=record)}")
    return _report_evaluation(model, test_seqs, estimator=args.model, split=args.split, json_out=args.json,
                              config={"model": str(args.out), "data": str(args.data), "split": args.split})


def _report_evaluation(model, seqs, *, estimator: str, split: str, json_out, config: dict,
                       fusion_params=None, fuse: tuple[str, ...] = ("none",), recalibration=None) -> int:
    from calibration import EstimateSource
    from fusion.learned.evaluate import SECTION_COLUMNS, predict, score

    net = [predict(model, s) for s in seqs]  # once: the fusions take the network's predictions
    rows = []
    for how in fuse:  # each as the model reports it: through its map of that output when it carries one
        if how == "none":
            preds, name, estimate = net, estimator, EstimateSource.NETWORK
        elif how == "ekf":
            from fusion.fused import run_fused

            preds = [run_fused(fusion_params, s, p) for s, p in zip(progress(seqs, "EKF"), net)]
            name, estimate = how, EstimateSource.EKF
        else:
            from fusion.smoother import run_smoothed

            preds = [run_smoothed(fusion_params, s, p) for s, p in zip(progress(seqs, "smoothing"), net)]
            name, estimate = how, EstimateSource.SMOOTHER
        output_map = None if recalibration is None else recalibration.output_map(estimate)
        rows += score(preds, seqs, estimator=name, split=split, output_map=output_map)
    columns = ["estimator", "object", "n_trials", *SECTION_COLUMNS, "alpha_cov1", "alpha_cov2", "omega_cov1",
               "omega_cov2", "nll"] + (["nees_in_bounds"] if any("nees_in_bounds" in r for r in rows) else [])
    columns += ["recalibration"] if recalibration is not None else []
    print(format_table(rows, columns))
    if json_out:
        write_results(json_out, "evaluate", config, rows)
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from fusion.data.sequences import load_sequences
    from fusion.learned import default_model_path, load

    one_thread()
    fuse = tuple(dict.fromkeys(f.strip() for f in args.fuse.split(",")))
    unknown = [f for f in fuse if f not in FUSE_CHOICES]
    if unknown:
        raise ValueError(f"--fuse takes {', '.join(FUSE_CHOICES)} (comma-separated), got {unknown}")
    path = args.model or default_model_path()
    model, info = load(path)
    params = fusion_params(info, path) if set(fuse) - {"none"} else None
    test, split = held_out(args, info, load_sequences(args.data))
    return _report_evaluation(model, test, estimator=model.config.kind.value, split=split, json_out=args.json,
                              config={"model": str(path), "data": str(args.data), "split": split, "fuse": list(fuse)},
                              fusion_params=params, fuse=fuse, recalibration=recalibration(info))


def cmd_model_fit_fusion(args: argparse.Namespace) -> int:
    import json

    from fusion.data.sequences import load_sequences
    from fusion.fused import TIE_STANDARD_ERRORS, fit
    from fusion.learned import load, save
    from fusion.state_space import Correlation

    one_thread()
    model, info = load(args.model)
    seqs = load_sequences(args.data)
    own = info.own_parts(args.data, seqs, args.split)
    if own is not None:
        seqs = own[0]
        whose = "the model's own training part" if args.split is None else "the training part"
        print(f"fitting on {whose} of split {own[2]} ({len(seqs)} trials)")
    else:
        print(f"fitting on all {len(seqs)} trials of {args.data} (not the model's training data)")
    found = fit(model, seqs, correlation=Correlation(args.correlation), torque=args.torque,
                progress=lambda items, desc: progress(items, desc, enabled=not args.no_progress, unit="candidate"))
    params = found.params
    recal = None
    if info.recalibration is not None:  # the network's map still holds; the fusions' described the old fusion
        from calibration import Recalibration

        recal = Recalibration.from_json_dict(info.recalibration).network_only().to_json_dict()
        print("kept the model's recalibration of the network's σ; its maps of the old EKF and smoother outputs are "
              "dropped")
    out = save(model, args.out or args.model, training=info.training, fusion=params.to_json_dict(),
               recalibration=recal)
    shown = params.to_json_dict()
    if "input_envelope" in shown:  # 2 × 142 bounds: `pivot model info` has them
        shown["input_envelope"] = f"each channel's range over the {len(seqs)} trials, widened by the network's input σ"
    print(json.dumps(shown, indent=2))
    print("the process-noise candidates on the fit trials (the lowest α DR + SS whose NEES stays in bound;"
          f" the widest — larger torque σ₁, larger scale, then no fast inflation — whose paired per-trial gap"
          f" to it is within {TIE_STANDARD_ERRORS:g} standard errors wins; the last row is the choice without"
          " the fast inflation, where one was measured):")
    print(format_table(found.candidates))
    if args.json:
        write_results(args.json, "fit-fusion", {"model": str(args.model), "data": str(args.data), "split": args.split,
                                                "torque": args.torque, "fusion": shown}, found.candidates)
    print(f"fusion parameters written to {out}")
    return 0


def cmd_model_info(args: argparse.Namespace) -> int:
    import json

    from fusion.learned.checkpoint import read_info

    info = read_info(args.model)
    print(json.dumps({"model": info.config.to_json_dict(), "n_channels": len(info.channels), "training": info.training},
                     indent=2))
    return 0


def cmd_model_import(args: argparse.Namespace) -> int:
    from fusion.learned import import_paper

    out = new_output(args.out, overwrite=args.overwrite, source=args.state_dict, what="state_dict")
    print(f"model written to {import_paper(args.state_dict, out)}")
    return 0


def add_parsers(sub) -> None:
    """Register ``train``, ``evaluate`` and ``model`` on the top-level parsers."""
    p = sub.add_parser("train", help="train a tactile estimator", description="Train as the paper did (Adam, L1 + L2 on "
                       "the scaled means, crop-to-shortest batches) plus a Gaussian NLL for the variance head; then "
                       "evaluate on the held-out part of the split.")
    p.add_argument("--data", type=Path, required=True, help="data set folder")
    p.add_argument("--model", choices=[k.value for k in model_kinds()], default="rse-lstm")
    p.add_argument("--split", default="random", help="held-out part: random | object:NAME[,NAME...] | class:box | class:cylinder")
    p.add_argument("--preset", choices=["small", "paper"], default="small")
    p.add_argument("--outputs", choices=["both", "alpha", "omega"], default="both",
                   help="which means are trained (the other is derived); default both")
    p.add_argument("--window", type=positive, default=15, help="window MLP: frames per input (default 15)")
    p.add_argument("--epochs", type=positive, help="default: 100 for the paper preset, 60 for small")
    p.add_argument("--batch-size", type=positive, default=16)
    p.add_argument("--variance-loss", choices=["nll", "beta-nll"], default="nll")
    p.add_argument("--lr", type=float, default=5e-4, help="Adam step size (default 5e-4; fine-tuning: try 1e-4)")
    p.add_argument("--init", type=Path, help="fine-tune this checkpoint (its architecture; --model/--preset are "
                   f"ignored; default {FINE_TUNE_EPOCHS} epochs)")
    p.add_argument("--out", type=Path, required=True, help="checkpoint to write (.safetensors)")
    add_overwrite(p, "the checkpoint")
    add_json(p, "held-out evaluation")
    p.add_argument("--seed", type=seed, default=0, help="weights, batches and the random split (default: 0)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="section MAE, coverage and NLL of a model on a data set")
    p.add_argument("--model", type=Path, help="checkpoint (default: the bundled model)")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--split", help="evaluate this split's held-out part (default: the model's own split on its "
                                   "training data, else every trial)")
    p.add_argument("--fuse", default="none", help="none, ekf, smoother, or several side by side, e.g. "
                                                  "'none,ekf,smoother' (default: none)")
    add_json(p, "rows")
    p.set_defaults(func=cmd_evaluate)

    model = sub.add_parser("model", help="checkpoint tools").add_subparsers(dest="model_command", required=True, metavar="COMMAND")
    p = model.add_parser("info", help="print a checkpoint's configuration and training record")
    p.add_argument("model", type=Path)
    p.set_defaults(func=cmd_model_info)
    p = model.add_parser("fit-fusion", help="identify the dynamics prior and the EKF's R inflation for a model",
                         description="Fit the fusion constants on the model's training part (--split's, or the "
                                     "model's own on its training data) and store them in the checkpoint's header.")
    p.add_argument("model", type=Path)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--split", help="fit on this split's training part, e.g. object:toothpaste,shampoo,spray1 (default: "
                                   "the model's own split on its training data, else every trial)")
    p.add_argument("--out", type=Path, help="write a new checkpoint instead of updating MODEL")
    p.add_argument("--correlation", choices=["inflation", "bias"], default="inflation",
                   help="how the EKF treats the network's time-correlated errors (default: inflation)")
    p.add_argument("--torque", action="store_true",
                   help="also fuse the pads' torque as a measurement of the angle (fusion.torque; EKF and smoother)")
    add_json(p, "process-noise candidates (the fitted parameters in its config)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_model_fit_fusion)
    p = model.add_parser("import-paper", help="convert the paper's RegressionLSTM state_dict into a checkpoint")
    p.add_argument("state_dict", type=Path)
    p.add_argument("--out", type=Path, required=True)
    add_overwrite(p, "the checkpoint")
    p.set_defaults(func=cmd_model_import)
