"""``pivot control`` (``--sim``, ``--hil``, ``--rig``): the closed loop from the command line
(``pivot bench control`` and the forecast's commands are :mod:`fusion.cli.control_bench`'s). Thin shells over :mod:`fusion.control` and :mod:`fusion.hw`; registered by
:mod:`fusion.cli.main` (the rig's calibrations are :mod:`fusion.cli.rig`'s)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from fusion.cli._args import (
    add_backend_args,
    backend,
    floats,
    object_names,
    one_thread,
    output_file,
    output_folder,
    positive,
    seed,
)
from fusion.cli._args import progress as bars
from fusion.cli.rig import device_errors
from fusion.studies.results import format_table, write_results

# The pivot angle α lies in [0°, 180°] (DESIGN.md, Estimation: the simulator stops it at either end),
# so a goal must lie strictly inside: 0 is met before the loop starts, 180 never.
GOAL_RANGE_DEG = (0.0, 180.0)
SUMMARY_COLUMNS = ["estimator", "policy", "object", "n_trials", "te_deg_mean", "te_deg_std", "fr", "overshoot",
                   "creeps_mean"]
FORECAST_COLUMNS = ["n_forecasts", "pit_area", "cov50", "cov80", "cov95"]
TRIAL_COLUMNS = ["pair", "object", "seed", "approach_deg", "goal_deg", "rest_deg", "te_deg", "failed", "creeps", "reason",
                 "forecast_mean_deg", "forecast_std_deg", "pit"]  # the printed per-trial table (--json: every field)


def _choices(enum_cls, text: str) -> list:
    values = [v.strip() for v in text.split(",") if v.strip()]
    known = [e.value for e in enum_cls]
    bad = [v for v in values if v not in known]
    if bad or not values:
        raise ValueError(f"choose from {', '.join(known)} (comma-separated), got {text!r}")
    return [enum_cls(v) for v in values]


def _probability(text: str) -> float:
    value = float(text)
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"a probability strictly between 0 and 1, got {text}")
    return value


def _goals(text: str) -> list[float]:
    """``--goal``: comma-separated angles, deg, each finite and strictly inside :data:`GOAL_RANGE_DEG`."""
    low, high = GOAL_RANGE_DEG
    try:
        values = floats(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    bad = [v for v in values if not low < v < high]  # NaN fails every comparison
    if bad or not values:
        raise argparse.ArgumentTypeError(f"goal angles lie strictly between {low:g} and {high:g} deg (the pivot's "
                                         f"range), got {text!r}")
    return values


def _setup(args: argparse.Namespace):
    """The loops' ingredients: the network and its fusion parameters, the MLP, the close pipeline,
    the rest forecast's calibration."""

    from fusion.control.close_pipeline import ClosePipeline, default_pipeline_path
    from fusion.control.rest_forecast import ForecastCalibration, default_forecast_calibration_path
    from fusion.control.risk_aware import RiskAwareParams
    from fusion.fused import FusionParams
    from fusion.learned import default_model_path, load
    from fusion.learned.checkpoint import default_mlp_path
    from fusion.studies.control import ControlSetup

    one_thread()
    path = args.model or default_model_path()
    network, info = load(path)
    mlp, _ = load(args.mlp_model or default_mlp_path())
    params = FusionParams.from_checkpoint(info) if info.fusion is not None else None
    pipeline = ClosePipeline.load(args.close_pipeline or default_pipeline_path())
    risk = RiskAwareParams(brake_above_deg_s=args.brake_above)
    if args.overshoot_risk is not None:
        risk = dataclasses.replace(risk, overshoot_risk=args.overshoot_risk)
    forecasts = None if args.gaussian_forecast else ForecastCalibration.load(
        args.forecast_calibration or default_forecast_calibration_path())
    return ControlSetup(network=network, params=params, mlp=mlp, pipeline=pipeline, risk=risk,
                        forecasts=forecasts), info, path


class _TrialSaver:
    """``--save-trials``: each closed-loop trial written as it finishes (atomically, as every trial file
    is) and the folder's manifest rewritten after it, so an interrupted run keeps every finished trial
    as a data set (``complete: false`` in the manifest until the run ends). Files are numbered by
    the trial's place in the grid, whatever order worker processes finish them in, so the same
    number is the same trial in every pair."""

    def __init__(self, folder: Path, *, config: dict) -> None:
        from fusion.data.dataset import MANIFEST_NAME

        if (folder / MANIFEST_NAME).exists() or any(folder.glob("*.parquet")):
            raise ValueError(f"{folder} already holds trials; choose another --save-trials folder (nothing was "
                             "overwritten)")
        self.folder, self.config, self.entries = folder, config, []

    def __call__(self, name: str, index: int, outcome) -> None:
        from fusion.data.dataset import ManifestEntry
        from fusion.data.trialfile import write_trial

        file, trial = f"{name.replace('/', '_')}_{index:03d}.parquet", outcome.outcome.trial
        write_trial(trial, self.folder / file)
        self.entries.append(ManifestEntry.from_trial(trial, file))
        self._write_manifest(complete=False)

    def finish(self) -> None:
        self._write_manifest(complete=True)

    def _write_manifest(self, *, complete: bool) -> None:
        from fusion.data.dataset import write_manifest

        write_manifest(self.folder, self.entries, created_by="pivot control", config={**self.config,
                                                                                      "complete": complete})


def _run_pairs(setup, specs, pairs, *, progress: bool, runner=None, on_trial=None, jobs=None):
    """Every pair on ``specs`` (in ``jobs``, a Backend, if given); ``on_trial(pair name, spec index,
    outcome)`` is called as each trial finishes."""
    from fusion.sim.closed_loop import simulate_closed_loop
    from fusion.studies.control import run_pair, score
    from fusion.studies.parallel import Backend

    rows, firsts, outcomes = [], [], {}
    for estimator, policy in pairs:
        name = f"{estimator.value}/{policy.value}"
        runs = run_pair(setup, specs, estimator=estimator, policy=policy, runner=runner or simulate_closed_loop,
                        backend=jobs or Backend(),
                        on_trial=None if on_trial is None else (lambda i, out, n=name: on_trial(n, i, out)),
                        progress=lambda s, n=name: bars(s, n, enabled=progress, total=len(specs)))
        outcomes[name] = runs
        rows += score(runs, estimator=estimator.value, policy=policy.value)
        firsts.append((name, runs[0].outcome.trial, runs[0].goal_deg))
    return rows, firsts, outcomes


def cmd_control(args: argparse.Namespace) -> int:
    import sys

    from fusion.control.estimators import EstimatorKind
    from fusion.control.loop import PolicyKind
    from fusion.sim.objects import load_objects, select_objects
    from fusion.studies.control import control_specs, trial_records
    from fusion.studies.plotting import plot_closed_loop

    estimators, policies = _choices(EstimatorKind, args.estimator), _choices(PolicyKind, args.policy)
    if args.inject_fault and not args.hil:
        raise ValueError("--inject-fault strikes faults into the simulated devices of --hil only")
    if not args.sim and (args.workers != 1 or args.ray is not None):
        raise ValueError("--workers and --ray run simulated trials side by side (--sim); --hil and --rig run in real "
                         "time, one trial at a time")
    if args.rig:
        return _control_rig(args, estimators, policies)
    if args.hil and EstimatorKind.ORACLE in estimators:
        raise ValueError("the oracle reads the simulator's truth, which the HIL path (like the rig) does not have; "
                         "run it with --sim")
    objects = load_objects(args.object_file) if args.object_file else select_objects(args.object)
    pairs = [(e, p) for e in estimators for p in policies]
    setup, _, path = _setup(args)
    specs = control_specs(objects, goals=args.goal, approaches=floats(args.approach), repeats=args.trials,
                          seed=args.seed)
    runner = None
    if args.hil:
        runner = _hil_runner(args)
        print(f"hardware in the loop: the rig's loop and Robotiq driver over Modbus RTU ({args.transport}), "
              "simulated devices; each trial runs in real time"
              + (f"; {args.inject_fault} injected at {args.inject_at:g} s" if args.inject_fault else ""))
    config = {"model": str(path), "mode": "hil" if args.hil else "sim", "goal_deg": args.goal,
              "approach_deg": floats(args.approach), "trials": args.trials, "seed": args.seed}
    saver = _TrialSaver(args.save_trials, config=config) if args.save_trials else None
    try:
        rows, firsts, outcomes = _run_pairs(setup, specs, pairs, progress=not args.no_progress, runner=runner,
                                            on_trial=saver, jobs=backend(args))
    except KeyboardInterrupt:
        if saver is not None:
            print(f"interrupted: the {len(saver.entries)} finished trial(s) are kept in {args.save_trials}",
                  file=sys.stderr)
        raise
    trials = trial_records(outcomes)
    print(format_table(trials, TRIAL_COLUMNS))
    print()
    print(format_table([r for r in rows if r["object"] == "all"],
                       SUMMARY_COLUMNS + (["tick_ms_p50", "tick_ms_p99", "missed_ticks"] if args.hil else [])))
    if saver is not None:
        saver.finish()
        print(f"closed-loop trials written to {args.save_trials}")
    if args.plot:
        print(f"plot written to {plot_closed_loop(firsts, args.plot)}")
    if args.json:
        write_results(args.json, "control", config, rows, trials)
    faulted = [o for runs in outcomes.values() for o in runs if o.stopped_by is not None]
    if faulted:  # a fault, unlike a missed goal, says the rig (or its stand-in) did not work: the exit code says so
        print(f"{len(faulted)} trial(s) ended by a watchdog ({', '.join(sorted({o.stopped_by for o in faulted}))}); "
              "the gripper was commanded closed", file=sys.stderr)
        return 1
    return 0


def _hil_runner(args: argparse.Namespace):
    """run_hil_trial on the chosen transport, each trial with a fresh injector of ``--inject-fault``."""
    from fusion.hw.faults import Fault, FaultInjector, FaultPlan
    from fusion.hw.hil import HilConfig, run_hil_trial

    hil = HilConfig(transport=args.transport)
    plan = None
    if args.inject_fault:
        known = [f.value for f in Fault]
        if args.inject_fault not in known:
            raise ValueError(f"--inject-fault: choose one of {', '.join(known)}, got {args.inject_fault!r}")
        plan = FaultPlan(Fault(args.inject_fault), at_s=args.inject_at)

    def run(spec, make_loop):
        return run_hil_trial(spec, make_loop, hil=hil, faults=FaultInjector(plan) if plan else None)

    return run


def _control_rig(args: argparse.Namespace, estimators, policies) -> int:
    """One pivot on the physical rig, recorded as it happens; the trial file is written at the end."""
    import datetime
    import math

    from fusion.control.estimators import EstimatorKind
    from fusion.data.trial import Protocol, TrialMeta
    from fusion.hw.recorder import TrialRecorder
    from fusion.hw.rig import RigConfig, open_rig, run_pivot
    from fusion.hw.rig_loop import TrialInterrupted

    if len(estimators) != 1 or len(policies) != 1 or len(args.goal) != 1:
        raise ValueError("on the rig, give one --estimator, one --policy and one --goal per trial")
    if estimators[0] is EstimatorKind.ORACLE:
        raise ValueError("the rig has no ground truth for the oracle estimator; choose lstm, mlp or fused")
    if args.config is None:
        raise ValueError("--rig needs --config rig.toml (start from examples/rig.toml)")
    config = RigConfig.load(args.config)
    args.close_pipeline = args.close_pipeline or config.close_pipeline
    setup, _, path = _setup(args)
    make = setup.factory(estimators[0], policies[0])
    goal, plan = args.goal[0], config.trial
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    recording = config.record_dir / f"{stamp}_{plan.object_name}_goal{goal:g}.arrows"
    meta = TrialMeta(object_name=plan.object_name, protocol=Protocol.ANGLE_GOAL, source="rig", goal_deg=goal,
                     config={"rig": str(args.config), "model": str(path), "estimator": estimators[0].value,
                             "policy": policies[0].value})

    def ready() -> None:
        if not args.yes:
            input(f"Place the {plan.object_name} between the jaws, then press Enter to grip it at "
                  f"{plan.hold_counts} counts (Ctrl-C aborts) ")

    with device_errors(), open_rig(config, ready=ready) as ports, TrialRecorder(recording, meta=meta) as recorder:
        loop, result = run_pivot(ports, make, goal_deg=goal, plan=plan, watchdogs=config.watchdogs,
                                 recorder=recorder, scale=config.gripper.scale)
    trial_path = recorder.finish()
    last = loop.ticks[-1] if loop.ticks else None
    row = {"object": plan.object_name, "goal_deg": goal, "estimator": estimators[0].value,
           "policy": policies[0].value, "stopped_by": result.stopped_by.value if result.stopped_by else "-",
           "detail": result.detail or "-", "est_rest_deg": last.alpha_deg if last else math.nan,
           "est_rest_std_deg": last.alpha_std_deg if last else math.nan, "creeps": loop.policy.creeps,
           "n_ticks": result.n_ticks, "missed_ticks": result.missed_ticks, "tick_ms_p50": result.tick_ms_p50,
           "tick_ms_p99": result.tick_ms_p99, "trial": str(trial_path)}
    print(format_table([row]))
    if args.json:
        write_results(args.json, "control", {"model": str(path), "mode": "rig", "rig": str(args.config)}, [row])
    if result.interrupted:
        raise TrialInterrupted(result)  # the run ends, as on Ctrl-C anywhere else (exit 130)
    return 1 if result.failed else 0


def _unseen_objects(info, path) -> list[str]:
    names = info.unseen_objects()
    if names is None:
        raise ValueError(f"{path} was trained on split {info.training.get('split')!r}, not on held-out objects; "
                         "give the objects the model never saw with --objects")
    return list(names)


def _add_models(p: argparse.ArgumentParser, *, stop: bool = True, brake: bool = True) -> None:
    """The loops' ingredients (``_setup``'s), and with ``stop`` how the risk-aware policy stops
    (with ``brake``, whether it brakes: ``--brake-above``)."""
    p.add_argument("--model", type=Path, help="recurrent network with fusion parameters (default: the bundled model)")
    p.add_argument("--mlp-model", type=Path, help="window MLP for --estimator mlp (default: the bundled one)")
    p.add_argument("--close-pipeline", type=Path,
                   help="close pipeline JSON from `pivot measure-close` (default: the simulator's, bundled)")
    p.add_argument("--seed", type=seed, default=0, help="same seed, same trials (default: 0)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    if not stop:
        p.set_defaults(overshoot_risk=None, forecast_calibration=None, gaussian_forecast=False, brake_above=None)
        return
    p.add_argument("--overshoot-risk", type=_probability,
                   help="risk-aware: the chance of coming to rest beyond goal + ε it accepts (default 0.5: "
                        "the TE / FR / overshoot trade-off in README, `pivot bench risk`)")
    p.add_argument("--forecast-calibration", type=Path,
                   help="rest-forecast calibration from `pivot calibrate-forecast` (default: the bundled one, "
                        "fitted for the bundled models in the simulator)")
    p.add_argument("--gaussian-forecast", action="store_true",
                   help="risk-aware: stop on the uncalibrated Gaussian rest forecast instead")
    if brake:
        p.add_argument("--brake-above", type=float, metavar="DEG_S",
                       help="risk-aware: re-close by one count to slow a slide faster than this, while the close "
                            "is more than a dead time away (default: never; what it does: `pivot bench brake`)")


def add_parsers(sub) -> None:
    """Register ``control`` on the top-level parsers."""
    p = sub.add_parser("control", help="run the grip controller in a closed loop",
                       description="Pivot to a goal angle with an estimator and a policy in the loop. The controller "
                                   "sees only tactile frames, its gripper command and φ0; the truth only scores. "
                                   "Comma-separated --estimator/--policy lists run every pair on the same trials.")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--sim", action="store_true", help="in the simulator")
    mode.add_argument("--hil", action="store_true",
                      help="hardware in the loop without hardware: the rig's real-time loop and Robotiq driver over "
                           "Modbus RTU, talking to the simulated gripper and sensors (real time)")
    mode.add_argument("--rig", action="store_true", help="on the physical rig (needs --config, the rig extra and ROS1)")
    p.add_argument("--transport", choices=("tcp", "serial"), default="tcp",
                   help="--hil: Modbus RTU over loopback TCP or over a pseudo-terminal serial pair (default tcp)")
    p.add_argument("--inject-fault", metavar="FAULT",
                   help="--hil: strike this fault into every trial and watch the watchdogs close the gripper "
                        "(late-reply, nan-channel, stalled-tick, sigterm, …; a wrong name lists them all)")
    p.add_argument("--inject-at", type=float, default=1.0,
                   help="--inject-fault: when it strikes, s from the trial's start (default 1.0: the jaws loosened)")
    p.add_argument("--config", type=Path, help="--rig: the rig's TOML file (see examples/rig.toml)")
    p.add_argument("--yes", action="store_true", help="--rig: do not wait for Enter before gripping the object")
    p.add_argument("--object", type=object_names, default="toothpaste",
                   help="object name(s), comma-separated (default: toothpaste)")
    p.add_argument("--object-file", type=Path, help="TOML file of [[object]] tables instead of --object")
    p.add_argument("--goal", type=_goals, required=True,
                   help=f"goal angle(s), deg, comma-separated, strictly between {GOAL_RANGE_DEG[0]:g} and "
                        f"{GOAL_RANGE_DEG[1]:g}")
    p.add_argument("--approach", default="0",
                   help="approach angle(s), deg, comma-separated (default 0; a negative first one as --approach=-30,0)")
    p.add_argument("--estimator", default="fused", help="oracle, lstm, mlp, fused (comma-separated; default fused)")
    p.add_argument("--policy", default="risk-aware", help="paper, risk-aware (comma-separated; default risk-aware)")
    p.add_argument("--trials", type=positive, default=1,
                   help="trials per object × approach × goal and pair (default 1)")
    p.add_argument("--plot", type=output_file,
                   help="PNG: α truth / estimate ± 2σ / raw network, gripper, close commands")
    p.add_argument("--save-trials", type=output_folder, help="folder to write the closed-loop trial files to")
    p.add_argument("--json", type=output_file, help="write the rows as results JSON ('-' for stdout)")
    add_backend_args(p, "--sim trials")
    _add_models(p)
    p.set_defaults(func=cmd_control)
