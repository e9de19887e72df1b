"""The ``pivot`` command line: the registry of command groups, each a thin shell over the package."""

from __future__ import annotations

import argparse
import sys

from fusion.cli import bench, calibrate, control, control_bench, data, experiment, learned, rig, smooth


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pivot", description="In-hand gravitational pivoting with tactile sensing.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    data.add_parsers(sub)
    learned.add_parsers(sub)
    smooth.add_parsers(sub)
    experiment.add_parsers(sub)
    benches = bench.add_parsers(sub)
    control.add_parsers(sub)
    rig.add_parsers(sub)
    calibrate.add_parsers(sub)
    control_bench.add_parsers(sub, benches)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(argv)
    args.argv = argv
    try:
        return args.func(args)
    except (ValueError, OSError, ImportError) as err:  # TrialFileError and DatasetError are ValueErrors
        print(f"pivot: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pivot: interrupted; files already written are complete", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
