"""``pivot simulate``, ``pivot sim check``, ``pivot dataset ...`` and ``pivot plot``: making, importing and looking at data sets."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from fusion.cli._args import (
    add_json,
    add_objects,
    add_overwrite,
    add_run,
    add_sim_settings,
    column,
    new_output,
    objects,
    output_file,
    positive,
    seed,
)
from fusion.data.trial import Protocol
from fusion.studies.results import format_table, write_results

PROTOCOL_CHOICES = {"rotate-to-stop": [Protocol.ROTATE_TO_STOP], "angle-goal": [Protocol.ANGLE_GOAL],
                    "both": [Protocol.ROTATE_TO_STOP, Protocol.ANGLE_GOAL]}


def _simulate_objects(args: argparse.Namespace):
    """The objects ``pivot simulate`` runs: ``--objects``/``--object-file`` plus ``--random-objects N``.

    With random objects and neither names nor a file (``--objects all``), the random objects alone.
    """
    from fusion.sim.objects import load_objects, paper_objects, select_objects
    from fusion.sim.random_objects import HELD_OUT_OBJECTS, describe_draw, random_objects_report, write_objects_toml

    if not args.random_objects:
        if args.save_objects:
            raise ValueError("--save-objects writes the random objects; give --random-objects N")
        return objects(args), None
    extra = load_objects(args.object_file) if args.object_file else []
    chosen = [] if args.objects == "all" and not extra else select_objects(args.objects, extra=extra)
    library = {o.name: o for o in (*paper_objects(), *extra)}
    spec = ",".join(HELD_OUT_OBJECTS) if args.random_exclude is None else args.random_exclude
    names = [n.strip().lower() for n in spec.split(",") if n.strip()]
    if names == ["none"]:
        names = []
    unknown = [n for n in names if n not in library]
    if unknown:
        raise ValueError(f"--random-exclude: unknown object(s) {unknown}; known: {', '.join(library)}")
    draw = random_objects_report(n=args.random_objects, seed=args.object_seed, exclude=[library[n] for n in names])
    clash = sorted({o.name for o in draw.objects} & {o.name for o in chosen})
    if clash:
        raise ValueError(f"random object names {clash} are already taken by the chosen objects")
    if args.save_objects:
        write_objects_toml(draw.objects, args.save_objects, header=describe_draw(draw))
    return [*chosen, *draw.objects], draw


def cmd_simulate(args: argparse.Namespace) -> int:
    from fusion.sim import SimConfig, collect, paper_grid, sampled_trials
    from fusion.sim.objects import describe

    objects, draw = _simulate_objects(args)
    if args.list_objects:
        print(format_table([describe(o) for o in objects]))
        return 0
    if args.out is None:
        raise ValueError("--out DIR is required (where the trial files and manifest go)")
    protocols = PROTOCOL_CHOICES[args.protocol]
    config = SimConfig().with_settings(args.set)
    if args.paper_grid:
        specs = paper_grid(objects, protocols, seed=args.seed)
    else:
        specs = sampled_trials(objects, protocols, n_trials=args.trials, seed=args.seed)
    run_config = {"seed": args.seed, "objects": [o.name for o in objects], "protocols": [p.value for p in protocols],
                  "paper_grid": args.paper_grid, "n_requested": len(specs), "set": args.set}
    if draw is not None:
        run_config["random_objects"] = {"n": len(draw.objects), "object_seed": draw.seed, "excluded": list(draw.excluded),
                                        "min_distance": draw.ranges.min_distance, "n_rejected": draw.n_rejected}
    start = time.perf_counter()
    report = collect(specs, args.out, config=config, workers=args.workers, progress=not args.no_progress,
                     run_config=run_config, overwrite=args.overwrite)
    elapsed = time.perf_counter() - start
    rows = report.rows()
    print(format_table(rows))
    print(f"\n{len(report.entries)} valid, {len(report.invalid)} invalid trials in {elapsed:.1f} s "
          f"({len(specs) / elapsed:.1f} trials/s) -> {args.out}")
    if args.json:
        write_results(args.json, "simulate", {**run_config, "elapsed_s": elapsed, "out": str(args.out)}, rows)
    return 0


def cmd_sim_check(args: argparse.Namespace) -> int:
    from fusion.sim import SimConfig
    from fusion.sim.check import run_check

    config = SimConfig().with_settings(args.set)
    rows = run_check(objects(args), n_trials=args.trials, seed=args.seed, workers=args.workers, config=config,
                     progress=not args.no_progress, whole_grid=args.paper_grid, controlled_repeats=args.controlled_repeats)
    print(format_table(rows, ["metric", "object", "value", "target"]))
    if args.json:
        write_results(args.json, "sim-check", {"trials": args.trials, "paper_grid": args.paper_grid, "seed": args.seed,
                                               "objects": args.objects, "controlled_repeats": args.controlled_repeats,
                                               "set": args.set, "sim_config": config.to_json_dict()}, rows)
    return 0


def cmd_dataset_import(args: argparse.Namespace) -> int:
    from fusion.data.csv_import import import_csv

    written = import_csv(args.src, args.out, angle_column=args.angle_column, omega_column=args.omega_column,
                         object_name=args.object)
    print(f"imported {len(written)} trial(s) into {args.out}")
    return 0


def cmd_dataset_info(args: argparse.Namespace) -> int:
    from fusion.data.dataset import summarize

    rows = summarize(args.dir)
    print(format_table(rows))
    if args.json:
        write_results(args.json, "dataset-info", {"dir": str(args.dir)}, rows)
    return 0


def cmd_dataset_import_bag(args: argparse.Namespace) -> int:
    from fusion.hw.papillarray import BagTopics, import_bag

    topics = BagTopics(**{k: v for k, v in (("gripper", args.gripper_topic), ("camera", args.camera_topic)) if v})
    for bag in args.bags:
        print(f"imported {bag} -> {import_bag(bag, args.out, topics=topics)}")
    return 0


def cmd_dataset_recover(args: argparse.Namespace) -> int:
    from fusion.hw.recorder import default_trial_path, recover

    out = new_output(args.out or default_trial_path(args.partial), overwrite=args.overwrite, source=args.partial,
                     what="recording")
    print(f"recovered {args.partial} -> {recover(args.partial, trial_path=out)}")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from fusion.data.trialfile import read_trial
    from fusion.studies.plotting import plot_trial

    out = args.out or Path(args.trial).with_suffix(".png")
    print(f"plot written to {plot_trial(read_trial(args.trial), out)}")
    return 0


def add_parsers(sub) -> None:
    """Register ``simulate``, ``sim``, ``dataset`` and ``plot`` on the top-level parsers."""
    p = sub.add_parser("simulate", help="simulate trials into a data set folder",
                       description="Simulate pivoting trials (Parquet files plus manifest.json) with the paper's protocols.")
    p.add_argument("--out", type=Path, help="output folder")
    add_objects(p)
    p.add_argument("--protocol", choices=sorted(PROTOCOL_CHOICES), default="both", help="(default: both)")
    how_many = p.add_mutually_exclusive_group()
    how_many.add_argument("--trials", type=positive, default=40, help="total trials, spread over objects and protocols (default: 40)")
    how_many.add_argument("--paper-grid", action="store_true", help="the paper's whole collection grid instead")
    p.add_argument("--list-objects", action="store_true", help="print the object library and exit")
    p.add_argument("--random-objects", type=positive, metavar="N",
                   help="add N procedurally randomised objects (fusion/sim/random_objects.py) to those chosen by "
                        "--objects/--object-file; with --objects all and no file, the random objects alone")
    p.add_argument("--object-seed", type=seed, default=0, help="seed of the random objects (default: 0)")
    p.add_argument("--random-exclude",
                   help="keep random objects away from these objects (no near-copies; 'none' for no exclusion; "
                        "default: the paper's held-out objects, which the bundled models never saw)")
    p.add_argument("--save-objects", type=output_file, metavar="FILE",
                   help="write the random objects as an object file (readable by --object-file)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the data set in --out: delete the trials its manifest lists and the manifest, nothing else")
    add_sim_settings(p)
    add_json(p, "counts")
    add_run(p)
    p.set_defaults(func=cmd_simulate)

    sim = sub.add_parser("sim", help="simulator tools").add_subparsers(dest="sim_command", required=True, metavar="COMMAND")
    p = sim.add_parser("check", help="measure the simulator against the paper's magnitudes",
                       description="Simulate a fresh data set and the paper's controller with the true angle on its "
                                   "controller grid, and compare peak speeds, the close delay, section lengths, the "
                                   "Oracle's target error and single-frame observability with the paper.")
    add_objects(p)
    p.add_argument("--trials", type=positive, default=300, help="data-set trials to measure on (default: 300)")
    p.add_argument("--paper-grid", action="store_true",
                   help="measure on the paper's whole collection grid instead (valid counts against its 595 / 971)")
    p.add_argument("--controlled-repeats", type=positive, default=2,
                   help="runs of the controller grid per object (default: 2; 18 pivots an object)")
    add_sim_settings(p)
    add_json(p, "rows")
    add_run(p)
    p.set_defaults(func=cmd_sim_check)

    ds = sub.add_parser("dataset", help="data set tools").add_subparsers(dest="dataset_command", required=True, metavar="COMMAND")
    p = ds.add_parser("import-csv", help="import the published data set's CSV files",
                      description="One CSV per trial: a header row (the column numbers 0..148 or names), then "
                                  "the 142 tactile channels and 7 label columns per row (angle 5th from the end, "
                                  "angular velocity last).")
    p.add_argument("src", type=Path, help="a CSV file or a folder of them")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--angle-column", type=column, default=-5, help="angle column: index or header name (default: -5)")
    p.add_argument("--omega-column", type=column, default=-1, help="angular velocity column (default: -1)")
    p.add_argument("--object", help="object name for every file (default: the file name up to its first '_')")
    p.set_defaults(func=cmd_dataset_import)
    p = ds.add_parser("info", help="counts, durations and label ranges of a data set")
    p.add_argument("dir", type=Path)
    add_json(p, "rows")
    p.set_defaults(func=cmd_dataset_info)
    p = ds.add_parser("import-bag", help="ROS bags of the PapillArray, gripper and camera topics -> trial files",
                      description="ROS1 .bag files or ROS2 bag folders (rosbags, no ROS needed) of /hub_0/sensor_0, "
                                  "/hub_0/sensor_1, the gripper's input registers and the camera angle, on a 60 Hz grid.")
    p.add_argument("bags", type=Path, nargs="+")
    p.add_argument("--out", type=Path, required=True, help="data set folder (its manifest is updated if it has one)")
    p.add_argument("--gripper-topic", help="default /Robotiq2FGripperRobotInput")
    p.add_argument("--camera-topic", help="default /pivot/alpha_cam_deg (a message whose data is the angle in deg)")
    p.set_defaults(func=cmd_dataset_import_bag)
    p = ds.add_parser("recover", help="turn a crashed recording (Arrow IPC stream) into a trial file",
                      description="Every complete record is kept, a torn last record dropped.")
    p.add_argument("partial", type=Path, help="the recording the rig's loop was writing")
    p.add_argument("--out", type=Path, help="trial file to write (default: beside it, .parquet)")
    add_overwrite(p, "the trial file")
    p.set_defaults(func=cmd_dataset_recover)

    p = sub.add_parser("plot", help="plot one trial file (α, ω, gripper, tactile; sections shaded)")
    p.add_argument("trial", type=Path)
    p.add_argument("--out", type=output_file, help="PNG to write (default: beside the trial)")
    p.set_defaults(func=cmd_plot)
