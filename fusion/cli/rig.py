"""``pivot rig calibrate-width`` and ``pivot measure-close``: calibrating the rig (the counts ↔
jaw opening map, the close pipeline's timing), and the device errors every rig command reports as
messages. Registered by :mod:`fusion.cli.main`."""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path

from fusion.cli._args import floats, output_file
from fusion.studies.results import format_table, write_results


@contextlib.contextmanager
def device_errors():
    """A device that cannot be reached or misbehaves ends the command with its message, not a traceback."""
    from fusion.hw.robotiq import RobotiqError
    from fusion.hw.ur5 import ArmError

    try:
        yield
    except (RobotiqError, ArmError) as err:
        raise OSError(f"{type(err).__name__}: {err}") from err


def cmd_rig_calibrate_width(args: argparse.Namespace) -> int:
    """Counts ↔ jaw opening on the rig: move to each position, measure the opening, fit the scale."""
    from fusion.data.gripper_counts import CountsScale
    from fusion.hw.rig import RigConfig

    config = RigConfig.load(args.config)
    counts = [int(v) for v in floats(args.counts)]
    given = floats(args.widths_mm) if args.widths_mm else None
    if given is not None and len(given) != len(counts):
        raise ValueError(f"--widths-mm needs one opening per position: {len(counts)} positions, {len(given)} widths")
    measured, widths = [], []
    with device_errors(), config.gripper.connect() as gripper:
        gripper.activate()
        try:
            for i, c in enumerate(counts):
                gripper.move(c)
                status = gripper.wait_until_stopped()
                measured.append(status.position)
                widths.append(given[i] if given else float(input(
                    f"jaws at {status.position} counts (asked {c}): measured opening in mm? ")))
        finally:
            gripper.close()
    scale, rms = CountsScale.fit(measured, widths)
    rows = [{"counts": c, "width_mm": w, "fit_mm": scale.width_of(c), "residual_mm": w - scale.width_of(c)}
            for c, w in zip(measured, widths)]
    print(format_table(rows))
    print(f"open width {scale.open_width_mm:.2f} mm, {scale.mm_per_count:.4f} mm/count (data sheet 85 mm, 0.33), "
          f"RMS residual {rms:.3f} mm")
    print(f"counts scale written to {scale.save(args.out)}; point [calibration] counts_scale at it in rig.toml")
    if args.json:
        write_results(args.json, "rig_calibrate_width", {"rig": str(args.config), "rms_mm": rms,
                                                          "open_width_mm": scale.open_width_mm,
                                                          "mm_per_count": scale.mm_per_count}, rows)
    return 0


def cmd_measure_close(args: argparse.Namespace) -> int:
    import json

    from fusion.control.close_pipeline import measure
    from fusion.data.dataset import iter_trials

    pipeline = measure(iter_trials(args.data))
    print(json.dumps(pipeline.to_json_dict(), indent=2))
    print(f"close pipeline written to {pipeline.save(args.out)}")
    return 0


def add_parsers(sub) -> None:
    """Register ``measure-close`` and ``rig calibrate-width`` on the top-level parsers."""
    p = sub.add_parser("measure-close", help="measure the close pipeline (dead time, force rise, close → rest)",
                       description="From Angle-Goal trials (simulated or logged on the rig): the numbers the "
                                   "risk-aware controller predicts the stop with.")
    p.add_argument("--data", type=Path, required=True, help="data set folder with Angle-Goal trials")
    p.add_argument("--out", type=output_file, required=True, help="JSON file to write")
    p.set_defaults(func=cmd_measure_close)

    rig = sub.add_parser("rig", help="rig calibration").add_subparsers(dest="rig_command", required=True)
    p = rig.add_parser("calibrate-width", help="measure the gripper's counts ↔ jaw opening map",
                       description="Moves the jaws (empty) to each position, asks for the opening measured with "
                                   "calipers (or takes --widths-mm), fits opening = open_width − mm_per_count · "
                                   "counts and writes it for rig.toml's [calibration] counts_scale. The close "
                                   "delay is the other calibration: record Angle-Goal trials, then "
                                   "`pivot measure-close --data DIR`.")
    p.add_argument("--config", type=Path, required=True, help="the rig's TOML file (its [gripper] link is used)")
    p.add_argument("--counts", default="0,50,100,150,200,230", help="positions to measure, comma-separated counts")
    p.add_argument("--widths-mm", help="the measured openings in the same order, instead of asking")
    p.add_argument("--out", type=output_file, required=True, help="JSON file to write")
    p.add_argument("--json", type=output_file, help="write the rows as results JSON ('-' for stdout)")
    p.set_defaults(func=cmd_rig_calibrate_width)
