"""``pivot bench infer``, ``fuse`` and ``out-of-range``: the estimators' speed and reach (``bench
control`` and ``bench risk`` are :mod:`fusion.cli.control_bench`'s)."""

from __future__ import annotations

import argparse
from pathlib import Path

from fusion.cli._args import add_json, add_run, fusion_params, positive, seed
from fusion.studies.results import format_table, write_results


def cmd_bench_infer(args: argparse.Namespace) -> int:
    from fusion.studies.bench import bench_infer

    rows = bench_infer(n_frames=args.frames, seed=args.seed)
    print(format_table(rows))
    if args.json:
        write_results(args.json, "bench-infer", {"frames": args.frames, "threads": 1}, rows)
    return 0


def cmd_bench_fuse(args: argparse.Namespace) -> int:
    from fusion.data.sequences import load_sequences
    from fusion.learned import default_model_path, load
    from fusion.studies.bench import bench_fuse

    path = args.model or default_model_path()
    model, info = load(path)
    seqs = load_sequences(args.data)[: args.trials]
    rows = bench_fuse(model, fusion_params(info, path), seqs, lag_s=args.lag)
    print(format_table(rows))
    if args.json:
        write_results(args.json, "bench-fuse", {"model": str(path), "data": str(args.data), "trials": len(seqs),
                                                "lag_s": args.lag}, rows)
    return 0


def cmd_bench_out_of_range(args: argparse.Namespace) -> int:
    import dataclasses

    from fusion.cli._args import progress
    from fusion.learned import default_model_path, load
    from fusion.studies.out_of_range import OUT_OF_RANGE, VARIANTS, compare, draw_objects, simulate, summary

    path = args.model or default_model_path()
    model, info = load(path)
    params = fusion_params(info, path)
    objects = draw_objects(n=args.objects, seed=args.object_seed)
    seqs, counts = simulate(objects, trials_per_object=args.trials_per_object, seed=args.seed, workers=args.workers,
                            progress=not args.no_progress)
    rows = compare(model, params, seqs, progress=lambda items, desc: progress(items, desc, enabled=not args.no_progress))
    worst = sorted((r for r in rows if r["object"] != "all"),
                   key=lambda r: -max(r["ekf_ratio_DR"], r["ekf_ratio_SS"]))[: args.worst]
    print(format_table(worst))
    summaries = [summary(rows, name) for name in VARIANTS]
    print()
    print(format_table(summaries))
    print(f"\n{len(seqs)} trials of {len(objects)} objects scored ({counts['n_invalid']} invalid, "
          f"{counts['n_too_short']} too short for the sections, of {counts['n_simulated']})")
    if args.json:
        config = {"model": str(path), "objects": args.objects, "object_seed": args.object_seed,
                  "trials_per_object": args.trials_per_object, "seed": args.seed, **counts,
                  "ranges": dataclasses.asdict(OUT_OF_RANGE), "summary": summaries}
        write_results(args.json, "bench-out-of-range", config, rows)
    return 0


def add_parsers(sub) -> argparse._SubParsersAction:
    """Register ``bench``; returns its subparsers for the other groups' benchmarks on the top-level parsers."""
    bench = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="bench_command", required=True, metavar="COMMAND")
    p = bench.add_parser("infer", help="streaming network latency per frame, small vs paper preset, one thread")
    p.add_argument("--frames", type=positive, default=600, help="frames timed per preset (default 600)")
    p.add_argument("--seed", type=seed, default=0)
    add_json(p, "rows")
    p.set_defaults(func=cmd_bench_infer)
    p = bench.add_parser("fuse", help="per-tick latency of network + EKF, smoother trials/s and fixed-lag latency per "
                                      "step, on real trials, one thread")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--model", type=Path, help="checkpoint with fusion parameters (default: the bundled model)")
    p.add_argument("--trials", type=positive, default=10, help="trials to time (default 10)")
    p.add_argument("--lag", type=float, default=1.0, help="the fixed-lag smoother's lag in seconds (default 1)")
    add_json(p, "rows")
    p.set_defaults(func=cmd_bench_fuse)
    p = bench.add_parser("out-of-range", help="network vs EKF (as it runs; without the disagreement floor; without "
                                              "the prior-fit fallback too) on random objects outside the training "
                                              "range (fusion/studies/out_of_range.py)")
    p.add_argument("--model", type=Path, help="checkpoint with fusion parameters (default: the bundled model)")
    p.add_argument("--objects", type=positive, default=100,
                   help="random out-of-range objects (default 100), each held with the gripper force it needs")
    p.add_argument("--object-seed", type=seed, default=0, help="seed of the objects (default 0)")
    p.add_argument("--trials-per-object", type=positive, default=4,
                   help="trials per object, the two protocols in turn (default 4)")
    p.add_argument("--worst", type=positive, default=10, help="objects printed, worst EKF/network ratio first (default 10)")
    add_run(p)
    add_json(p, "per-object rows (and the summary in its config)")
    p.set_defaults(func=cmd_bench_out_of_range)
    return bench
