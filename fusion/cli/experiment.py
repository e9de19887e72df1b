"""``pivot experiment`` (one of the paper's estimation experiments, or ``paper`` for all of them)
and ``pivot sweep`` (a Ray Tune hyper-parameter sweep); registered by :mod:`fusion.cli.main`.

``experiment`` (and ``pivot smooth``) run their independent jobs through
:class:`fusion.studies.parallel.Backend`: in this process by default, in ``--workers K`` local
processes, or as Ray tasks on ``--ray ADDRESS``. ``sweep`` runs on Ray Tune, local or a cluster.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from fusion.cli._args import add_backend_args, add_ray_bind, backend, one_thread, output_file, output_folder, positive
from fusion.studies.results import format_table, write_results

PAPER = "paper"  # every experiment of the paper's estimation tables


def cmd_experiment(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from fusion.data.sequences import data_hash, load_sequences
    from fusion.learned import Preset
    from fusion.studies.experiments import Experiment, jobs, markdown, run, table
    from fusion.studies.parallel import JobsFailed

    experiments = list(Experiment) if args.name == PAPER else [Experiment(args.name)]
    which, pool = Preset(args.preset), backend(args)
    one_thread()  # this process trains when it is the only worker: as the workers do, so --workers changes no result
    seqs = load_sequences(args.data)
    names = sorted({s.object_name for s in seqs})
    n_jobs = len({j.name for e in experiments for j in jobs(e, objects=names, repeats=args.repeats)})
    bar = tqdm(total=n_jobs, desc=args.name, unit="job", disable=args.no_progress)
    try:
        results = run(experiments, seqs, args.out, which=which, repeats=args.repeats, epochs=args.epochs,
                      data_hash=data_hash(args.data), backend=pool, on_job=lambda job, cached: bar.update(),
                      finished_only=args.finished_only)
    except JobsFailed as err:
        failed = ", ".join(name for name, _ in err.failures)
        raise ValueError(f"{err} (failed: {failed}); every finished job is saved in {args.out}: run the same command "
                         "again to resume, or add --finished-only for the partial tables") from err
    finally:
        bar.close()
    if not any(results.values()):
        raise ValueError(f"no finished jobs of {args.name} in {args.out}")
    config = {"experiment": args.name, "preset": which.value, "repeats": args.repeats, "data": str(args.data),
              "data_hash": data_hash(args.data), "epochs": args.epochs or which.default_epochs,
              "workers": args.workers, "ray": args.ray}
    texts, all_rows = [], []
    for experiment, done in results.items():
        if not done:
            continue
        rows = table(experiment, done)
        texts.append(markdown(experiment, rows))
        (args.out / f"{experiment.value}.md").write_text(texts[-1] + "\n")
        write_results(args.out / f"{experiment.value}.json", f"experiment-{experiment.value}",
                      {**config, "experiment": experiment.value}, rows)
        all_rows += [{"experiment": experiment.value, **r} for r in rows]
    text = "\n\n".join(texts)
    print(text)
    if args.name == PAPER:
        (args.out / f"{PAPER}.md").write_text(text + "\n")
    if args.json or args.name == PAPER:
        write_results(args.json or args.out / f"{PAPER}.json", f"experiment-{args.name}", config, all_rows)
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from fusion.data.sequences import data_hash, load_sequences
    from fusion.learned.evaluate import SECTION_COLUMNS
    from fusion.studies.parallel import JobsFailed
    from fusion.studies.sweep import SweepConfig, sweep

    if args.ray is not None and args.workers != 1:
        raise ValueError("give --workers or --ray, not both (Tune places one trial per CPU of the cluster)")
    config = SweepConfig.from_toml(args.config, data=args.data)
    seqs = load_sequences(config.data)
    try:
        rows = sweep(config, seqs, args.out, workers=args.workers, ray_address=args.ray, ray_bind=args.ray_bind)
    except JobsFailed as err:
        raise ValueError(f"{err}; finished trials are kept in {args.out / config.name}: run the same command again "
                         "to rerun the others") from err
    print(format_table(rows, [p.name for p in config.space] + SECTION_COLUMNS))
    print(f"\nbest by {config.metric}: " + ", ".join(f"{p.name}={rows[0][p.name]}" for p in config.space))
    write_results(args.json or args.out / f"{config.name}.json", "sweep",
                  {**config.to_json_dict(), "data_hash": data_hash(config.data)}, rows)
    return 0


def add_parsers(sub) -> None:
    """Register ``experiment`` and ``sweep`` on the top-level parsers."""
    from fusion.studies.experiments import Experiment

    p = sub.add_parser("experiment", help="the paper's estimation experiments, as its tables",
                       description="Train and evaluate every job of a paper experiment, or of all of them ('paper'), "
                                   "resumable: finished jobs in --out (RESULTS/JOB.json, with seed, configs and data "
                                   "hash) are kept. Writes each table as OUT/NAME.md and OUT/NAME.json (mean ± std "
                                   "over the row's jobs, the paper's figures beside); 'paper' also writes "
                                   "OUT/paper.md and OUT/paper.json with every table.")
    p.add_argument("name", choices=[e.value for e in Experiment] + [PAPER])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--out", type=output_folder, required=True,
                   help="results folder (one JSON per job, the tables as .md/.json)")
    p.add_argument("--preset", choices=["small", "paper"], default="small")
    p.add_argument("--repeats", type=positive, default=1, help="seeds per job (the paper used 5 on the random split)")
    p.add_argument("--epochs", type=positive, help="default: 100 for the paper preset, 60 for small")
    add_backend_args(p, "the jobs")
    p.add_argument("--json", type=output_file,
                   help="also write the rows of every table run as one results JSON ('-' for "
                   "stdout; default for 'paper': OUT/paper.json)")
    p.add_argument("--finished-only", action="store_true", help="train nothing; tabulate the jobs already done")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_experiment)

    p = sub.add_parser("sweep", help="a hyper-parameter sweep with Ray Tune",
                       description="Train one trial per point of the TOML file's search space (examples/sweep.toml "
                                   "documents it), score each on a validation part of the split's training part, "
                                   "and print them best first. Resumable: the same command restores Tune's folder "
                                   "OUT/NAME and reruns only unfinished trials. Needs pip install 'pivot-fusion[ray]'.")
    p.add_argument("--config", type=Path, required=True, help="sweep TOML file")
    p.add_argument("--data", type=Path, help="data set folder (default: the file's [sweep] data)")
    p.add_argument("--out", type=output_folder, required=True, help="results folder: Tune's OUT/NAME and OUT/NAME.json")
    p.add_argument("--workers", type=positive, default=1, help="trials at a time on a Ray started here (default: 1)")
    p.add_argument("--ray", metavar="ADDRESS", help="run on this Ray cluster instead ('auto', HOST:PORT, "
                                                   "ray://HOST:10001)")
    add_ray_bind(p, "a sweep without --ray")
    p.add_argument("--json", type=output_file, help="results JSON (default: OUT/NAME.json; '-' for stdout)")
    p.set_defaults(func=cmd_sweep)
