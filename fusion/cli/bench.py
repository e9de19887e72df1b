"""``pivot bench infer`` and ``pivot bench fuse``: the estimators' speed (``bench control`` is the control group's)."""

from __future__ import annotations

import argparse
from pathlib import Path

from fusion.cli._args import add_json, fusion_params, positive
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


def add_parsers(sub) -> argparse._SubParsersAction:
    """Register ``bench``; returns its subparsers for the other groups' benchmarks on the top-level parsers."""
    bench = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="bench_command", required=True, metavar="COMMAND")
    p = bench.add_parser("infer", help="streaming network latency per frame, small vs paper preset, one thread")
    p.add_argument("--frames", type=positive, default=600, help="frames timed per preset (default 600)")
    p.add_argument("--seed", type=int, default=0)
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
    return bench
