"""The closed loop measured, from the command line: ``pivot bench control`` (every estimator ×
policy pair on the objects the model never saw), ``pivot calibrate-forecast`` (the risk-aware
controller's rest-forecast calibration, on closed-loop trials of other objects) and ``pivot bench
risk`` (what each overshoot risk buys). Thin shells over :mod:`fusion.studies.control` and
:mod:`fusion.studies.forecast_calibration`."""

from __future__ import annotations

import argparse
import math
import time

from fusion.cli._args import add_backend_args, backend, floats, object_names, output_file, positive
from fusion.cli._args import progress as bars
from fusion.studies.results import format_table, write_results


def _training_objects(info, path) -> list[str]:
    from fusion.sim.objects import select_objects

    unseen = info.unseen_objects()
    if unseen is None:
        raise ValueError(f"{path} was not trained on a split by object: give the objects to calibrate on with "
                         "--objects (never those the controller will be scored on)")
    return [o.name for o in select_objects("all") if o.name not in unseen]


def _risks(args: argparse.Namespace) -> list[float]:
    """``--risks``, each strictly inside (0, 1), or the calibrated ones."""
    from fusion.studies.forecast_calibration import RISKS

    risks = floats(args.risks) if args.risks else list(RISKS)
    if not risks or not all(0 < r < 1 for r in risks):
        raise ValueError(f"--risks: probabilities strictly between 0 and 1, got {args.risks!r}")
    return risks


def cmd_calibrate_forecast(args: argparse.Namespace) -> int:
    from fusion.cli.control import _choices, _setup
    from fusion.control.estimators import EstimatorKind
    from fusion.sim.objects import select_objects
    from fusion.studies.forecast_calibration import calibrate_forecasts

    risks = _risks(args)
    args.gaussian_forecast = True  # the first round forecasts uncalibrated, whatever is bundled
    if args.random_objects and args.objects:
        raise ValueError("give --objects or --random-objects, not both")
    setup, info, path = _setup(args)
    if args.random_objects:
        from fusion.sim.random_objects import random_objects

        objects = random_objects(n=args.random_objects, seed=args.object_seed)  # kept away from the held-out three
    else:
        objects = select_objects(args.objects or ",".join(_training_objects(info, path)))
    start = time.perf_counter()
    calibration, rows = calibrate_forecasts(
        setup, objects, estimators=_choices(EstimatorKind, args.estimator), risks=risks,
        repeats=args.repeats, rounds=args.rounds, seed=args.seed, backend=backend(args),
        progress=lambda s, desc, n: bars(s, desc, enabled=not args.no_progress, total=n),
        fitted_on={"model": path.name, "close_pipeline": str(args.close_pipeline or "bundled"),
                   "command": "pivot " + " ".join(args.argv)})
    print(format_table(rows, ["round", "estimator", "overshoot_risk", "n_trials", "te_deg_mean", "fr", "overshoot",
                              "n_forecasts", "pit_area", "cov50", "cov80", "cov95"]))
    print(f"{time.perf_counter() - start:.0f} s; rest-forecast calibration written to {calibration.save(args.out)}")
    if args.json:
        write_results(args.json, "calibrate_forecast", calibration.fitted_on, rows)
    return 0


def _unseen_grid(args: argparse.Namespace, *, approaches=None):
    """(setup, model path, object names, specs): the control grid (``approaches``, default the
    paper's three) on ``--objects`` or the objects the model never saw, ``--repeats`` a cell."""
    from fusion.cli.control import _setup, _unseen_objects
    from fusion.sim.objects import select_objects
    from fusion.studies.control import APPROACHES_DEG, GOALS_DEG, control_specs

    setup, info, path = _setup(args)
    names = args.objects.split(",") if args.objects else _unseen_objects(info, path)
    specs = control_specs(select_objects(",".join(names)), goals=GOALS_DEG, approaches=approaches or APPROACHES_DEG,
                          repeats=args.repeats, seed=args.seed)
    return setup, path, names, specs


def cmd_bench_control(args: argparse.Namespace) -> int:
    from fusion.cli.control import FORECAST_COLUMNS, SUMMARY_COLUMNS, _run_pairs
    from fusion.studies.control import (
        DEFAULT_PAIRS,
        PAPER_FINE_TUNED_LSTM,
        score_by_approach,
        trial_records,
        with_paper,
    )

    setup, path, names, specs = _unseen_grid(args, approaches=(0.0,) if args.quick else None)
    calibrated = sorted(setup.forecasts.maps) if setup.forecasts is not None else []
    print(f"{len(specs)} trials per pair on {_scored_objects(args, names)}, "
          f"{len(DEFAULT_PAIRS)} pairs; risk-aware rest forecast calibrated for: {', '.join(calibrated) or 'none'} "
          "(the others Gaussian)")
    start = time.perf_counter()
    rows, _, outcomes = _run_pairs(setup, specs, DEFAULT_PAIRS, progress=not args.no_progress, jobs=backend(args))
    overall = {(r["estimator"], r["policy"]): r for r in rows if r["object"] == "all"}
    base_lstm, base_oracle = overall[("lstm", "paper")]["te_deg_mean"], overall[("oracle", "paper")]["te_deg_mean"]
    for r in rows:
        r["te_vs_lstm_paper"] = r["te_deg_mean"] / base_lstm if r["object"] == "all" else float("nan")
        r["te_vs_oracle_paper"] = r["te_deg_mean"] / base_oracle if r["object"] == "all" else float("nan")
    rows = with_paper(rows)
    print(format_table([r for r in rows if r["object"] == "all"],
                       SUMMARY_COLUMNS + ["te_vs_lstm_paper", "te_vs_oracle_paper", "paper_te_deg", "paper_fr",
                                          "tick_ms_p50", "tick_ms_p99"]))
    forecasting = [r for r in rows if r["object"] == "all" and "n_forecasts" in r]
    if forecasting:
        print("the rest forecast at the close frame against the realised rest (PIT area 0 = calibrated; "
              "cov50/80/95: the central intervals' coverage)")
        print(format_table(forecasting, ["estimator", "policy", "overshoot", *FORECAST_COLUMNS]))
    print(f"(the paper's fine-tuned LSTM: TE {PAPER_FINE_TUNED_LSTM[0]} ± {PAPER_FINE_TUNED_LSTM[1]}°)")
    print()
    print(format_table([r for r in rows if r["object"] != "all"], SUMMARY_COLUMNS))
    by_approach = []
    for name, runs in outcomes.items():  # keyed "estimator/policy"
        estimator, policy = name.split("/")
        by_approach += score_by_approach(runs, estimator=estimator, policy=policy)
    print("\nper approach (from below the horizontal the torque ratio passes its fold):")
    print(format_table(by_approach, ["estimator", "policy", "approach_deg", *SUMMARY_COLUMNS[3:]]))
    print(f"{time.perf_counter() - start:.0f} s")
    if args.json:
        write_results(args.json, "bench_control", {"model": str(path), "objects": names, "quick": args.quick,
                                                   "repeats": args.repeats, "seed": args.seed,
                                                   "by_approach": by_approach}, rows, trial_records(outcomes))
    if args.plot:
        from fusion.studies.plotting import plot_forecast_reliability

        print(f"reliability plot written to {plot_forecast_reliability(outcomes, args.plot)}")
    return 0


def cmd_bench_risk(args: argparse.Namespace) -> int:
    from fusion.studies.forecast_calibration import RISK_TOLERANCE, chance_within, risk_sweep

    risks = _risks(args)
    setup, path, names, specs = _unseen_grid(args)
    forecast = "Gaussian" if setup.forecasts is None or "fused" not in setup.forecasts.maps else "calibrated"
    print(f"fused / risk-aware, {forecast} rest forecast, {len(specs)} trials per risk on "
          f"{_scored_objects(args, names)}")
    start = time.perf_counter()
    rows, trials = risk_sweep(setup, specs, risks=risks, backend=backend(args),
                              progress=lambda s, desc, n: bars(s, desc, enabled=not args.no_progress, total=n))
    for r in rows:
        r["overshoot_minus_risk"] = r["overshoot"] - r["overshoot_risk"]
        # the overshoot rate is over the trials that did not fail; a calibrated controller's lands this close by luck
        r["calibrated_chance_within"] = chance_within(round(r["n_trials"] * (1.0 - r["fr"])), r["overshoot_risk"])
    print(format_table(rows, ["overshoot_risk", "n_trials", "te_deg_mean", "te_deg_std", "fr", "overshoot",
                              "overshoot_minus_risk", "calibrated_chance_within", "creeps_mean", "n_forecasts",
                              "pit_area", "cov80", "cov95"]))
    every = math.prod(r["calibrated_chance_within"] for r in rows)
    print(f"a controller calibrated exactly would overshoot within ±{100 * RISK_TOLERANCE:g} points of every risk "
          f"on {100 * every:.0f} % of runs of this size")
    print(f"{time.perf_counter() - start:.0f} s")
    if args.json:
        write_results(args.json, "bench_risk", {"model": str(path), "objects": names, "forecast": forecast,
                                                "repeats": args.repeats, "seed": args.seed}, rows, trials)
    if args.plot:
        from fusion.studies.plotting import plot_risk_tradeoff

        print(f"plot written to {plot_risk_tradeoff(rows, args.plot)}")
    return 0


def _thresholds(text: str) -> list[float | None]:
    """``--brake-above``: speeds (°/s, > 0) or ``never``, comma-separated; ``never`` first for the ratios."""
    values = [None if v.strip() == "never" else float(v) for v in text.split(",")]
    if any(v is not None and not v > 0 for v in values):
        raise ValueError(f"--brake-above: speeds above 0 °/s or 'never', got {text!r}")
    return [None] + [v for v in values if v is not None]


def cmd_bench_brake(args: argparse.Namespace) -> int:
    from fusion.cli.control import _choices
    from fusion.control.estimators import EstimatorKind
    from fusion.studies.control import brake_sweep

    thresholds = _thresholds(args.brake_speeds)
    setup, path, names, specs = _unseen_grid(args)
    print(f"risk-aware, braking above each speed (°/s) and never, {len(specs)} trials each on "
          f"{_scored_objects(args, names)}")
    start = time.perf_counter()
    rows = brake_sweep(setup, specs, thresholds=thresholds, estimators=_choices(EstimatorKind, args.estimator),
                       backend=backend(args),
                       progress=lambda s, desc, n: bars(s, desc, enabled=not args.no_progress, total=n))
    for r in rows:
        r["brake_above"] = "never" if r["brake_above_deg_s"] is None else r["brake_above_deg_s"]
    columns = ["estimator", "brake_above", "n_trials", "te_deg_mean", "te_deg_std", "te_vs_unbraked", "fr",
               "overshoot", "brakes_mean", "creeps_mean"]
    print(format_table([r for r in rows if r["object"] == "all"], columns))
    print()
    print(format_table([r for r in rows if r["object"] != "all"], ["object", *columns]))
    print(f"{time.perf_counter() - start:.0f} s")
    if args.json:
        write_results(args.json, "bench_brake", {"model": str(path), "objects": names, "repeats": args.repeats,
                                                 "seed": args.seed}, rows)
    return 0


def _scored_objects(args: argparse.Namespace, names: list[str]) -> str:
    """The benchmark's objects for its header: only the default set is known to be unseen."""
    where = "the objects asked for" if args.objects else "objects the model never saw"
    return f"{where} ({', '.join(names)})"


def add_parsers(sub, bench) -> None:
    """Register ``calibrate-forecast`` on the top-level parsers, ``control`` and ``risk`` under ``bench``."""
    from fusion.cli.control import _add_models

    p = sub.add_parser("calibrate-forecast", help="calibrate the risk-aware controller's rest forecast",
                       description="Runs the risk-aware controller in the simulator's closed loop on objects it will "
                                   "not be scored on (the control grid, at each --risks), and fits an isotonic map of "
                                   "the rest forecast's PIT at the frame each close went out, per estimator and risk. "
                                   "Each round after the first runs with the previous round's maps and refits on every "
                                   "round's closes. `pivot control`, `pivot bench control` and `pivot bench risk` "
                                   "take the file with --forecast-calibration.")
    p.add_argument("--out", type=output_file, required=True, help="JSON file to write (replaced if it exists)")
    p.add_argument("--estimator", default="fused",
                   help="estimators to calibrate for, comma-separated (default fused, as the bundled calibration)")
    p.add_argument("--objects", type=object_names,
                   help="comma-separated objects (default: those the model was trained on)")
    p.add_argument("--random-objects", type=positive, metavar="N",
                   help="calibrate on N random objects (fusion/sim/random_objects.py: the training range, none "
                        "near the paper's held-out objects) instead: objects the network never saw, as the ones "
                        "the controller is scored on")
    p.add_argument("--object-seed", type=int, default=0, help="--random-objects: the draw's seed (default 0)")
    p.add_argument("--risks",
                   help="overshoot risks to close at, comma-separated, one map each (default 0.05,0.1,0.2,0.3,0.5)")
    p.add_argument("--repeats", type=positive, default=1, help="trials per grid cell and risk (default 1)")
    p.add_argument("--rounds", type=positive, default=2, help="fit rounds (default 2; see --help's description)")
    p.add_argument("--json", type=output_file, help="write the rows as results JSON ('-' for stdout)")
    add_backend_args(p, "the trials")
    _add_models(p, stop=False)  # every risk of --risks; the first round on the Gaussian forecast
    p.set_defaults(func=cmd_calibrate_forecast)

    p = bench.add_parser("control", help="closed-loop TE and FR of every estimator × policy pair on unseen objects",
                         description="The paper's control experiment (approach −30/0/30°, goals 30/45/60°) on the "
                                     "objects the model never saw, every pair on the same trials, with the paper's "
                                     "figures beside; per object and per approach too.")
    p.add_argument("--quick", action="store_true", help="approach 0° only (a third of the trials)")
    _add_unseen_grid(p, plot="the rest forecast's reliability (PIT histogram, coverage against level) per risk-aware "
                             "pair")
    p.set_defaults(func=cmd_bench_control)

    p = bench.add_parser("risk", help="TE, FR and realised overshoot of the risk-aware controller at each risk",
                         description="fused / risk-aware on the paper's control grid (approach −30/0/30°, goals "
                                     "30/45/60°) on the objects the model never saw, at each overshoot risk on the "
                                     "same trials: does the risk asked for mean the overshoot rate measured?")
    p.add_argument("--risks", help="overshoot risks, comma-separated (default 0.05,0.1,0.2,0.3,0.5)")
    _add_unseen_grid(p, plot="TE, FR and overshoot against the risk asked for")
    p.set_defaults(func=cmd_bench_risk)

    p = bench.add_parser("brake", help="what braking a slide does to the risk-aware controller's TE and FR",
                         description="The risk-aware controller on the paper's control grid of the objects the model "
                                     "never saw, re-closing by one count while the object slides faster than each "
                                     "--brake-above speed (and never, for the ratio), on the same trials.")
    p.add_argument("--estimator", default="oracle,fused", help="estimators, comma-separated (default oracle,fused)")
    p.add_argument("--brake-above", dest="brake_speeds", default="10,15,20,30",
                   help="speeds to brake above, °/s, comma-separated (default 10,15,20,30; never is always run)")
    _add_unseen_grid(p, plot=None, brake=False)
    p.set_defaults(func=cmd_bench_brake, brake_above=None)  # each run's own, from --brake-above


def _add_unseen_grid(p: argparse.ArgumentParser, *, plot: str | None, brake: bool = True) -> None:
    """The options of a benchmark on the control grid of the objects the model never saw."""
    from fusion.cli.control import _add_models

    p.add_argument("--repeats", type=positive, default=1, help="trials per grid cell (and risk; default 1)")
    p.add_argument("--objects", type=object_names,
                   help="comma-separated objects (default: those the model was trained without)")
    p.add_argument("--json", type=output_file, help="write the rows as results JSON ('-' for stdout)")
    if plot is not None:
        p.add_argument("--plot", type=output_file, help=f"PNG: {plot}")
    add_backend_args(p, "the trials")
    _add_models(p, brake=brake)
