"""What the command groups share: argument types and flags, the job backend, one-thread inference,
progress bars, and the model's own held-out part."""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def column(text: str) -> int | str:
    """A CSV column by 0-based position (negative counts from the end) or by header name."""
    try:
        return int(text)
    except ValueError:
        return text


def positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def seed(text: str) -> int:
    """A random seed: numpy's generators take non-negative integers only."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"a seed is a non-negative integer, got {value}")
    return value


def object_names(text: str) -> str:
    """'all' or comma-separated object names: at least one name (an empty list has nothing to run)."""
    if not any(name.strip() for name in text.split(",")):
        raise argparse.ArgumentTypeError(f"no object named in {text!r}; give 'all' or comma-separated names "
                                         "(pivot simulate --list-objects)")
    return text


def output_file(text: str) -> Path:
    """A file the command writes ('-': standard output), refused now if it cannot be written, not at
    the end of a run whose results would then be lost. Missing folders are made when it is written."""
    path = Path(text)
    if text != "-":
        if path.is_dir():
            raise argparse.ArgumentTypeError(f"{path} is a folder; give a file name")
        _check_writable(path)
    return path


def output_folder(text: str) -> Path:
    """A folder the command writes into (made if missing), refused now if it cannot be written."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{path} is a file, not a folder")
    _check_writable(path)
    return path


def _check_writable(path: Path) -> None:
    if path.exists():
        if not os.access(path, os.W_OK | (os.X_OK if path.is_dir() else 0)):
            raise argparse.ArgumentTypeError(f"cannot write {path}: permission denied")
        return
    parent = next(p for p in path.absolute().parents if p.exists())  # the nearest folder that exists
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"cannot write {path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"cannot write {path}: no permission to create files in {parent}")


def add_objects(p: argparse.ArgumentParser) -> None:
    p.add_argument("--objects", type=object_names, default="all", help="'all' or comma-separated names (default: all)")
    p.add_argument("--object-file", type=Path, help="TOML file of [[object]] tables (see fusion/sim/objects.py)")


def add_json(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--json", type=output_file, help=f"write the {what} as results JSON ('-' for stdout)")


def add_sim_settings(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="change one simulator setting, e.g. --set gripper.close_path_s=0.3 (repeatable; "
                        "sections: friction, gripper, tactile, camera, protocol; the trials record the whole setting)")


def add_run(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=seed, default=0, help="same seed, same result (default: 0)")
    p.add_argument("--workers", type=positive, default=1, help="processes to simulate with (default: 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def model_kinds():
    from fusion.learned.config import ModelKind

    return list(ModelKind)


def objects(args: argparse.Namespace):
    from fusion.sim.objects import load_objects, select_objects

    extra = load_objects(args.object_file) if args.object_file else []
    return select_objects(args.objects, extra=extra)


def progress(items, desc: str, *, enabled: bool = True, unit: str = "trial", total: int | None = None):
    """A progress bar over ``items``, gone when done; ``enabled=False`` (``--no-progress``): none.
    Without ``total`` the items are listed first (to count them); with it, a generator is drawn
    as it yields (work done as the bar moves)."""
    from tqdm import tqdm

    return tqdm(list(items) if total is None else items, desc=desc, unit=unit, leave=False, disable=not enabled,
                total=total)


def held_out(args: argparse.Namespace, info, seqs):
    """(test trials, split name): ``--split``'s held-out part, the model's own on its training data, else all."""
    test, split = info.test_part(args.data, seqs, args.split)
    if args.split is None and split != "all":
        print(f"this is the model's training data: evaluating its held-out part ({split}, "
              f"seed {info.training.get('seed', 0)})")
    return test, split


def fusion_params(info, path):
    from fusion.fused import FusionParams

    if info.fusion is None:
        raise ValueError(f"{path} has no fusion parameters yet; run `pivot model fit-fusion {path} --data DIR` "
                         "on its training data")
    return FusionParams.from_checkpoint(info)


def recalibration(info):
    """The checkpoint's recalibration maps (``pivot calibrate``), or None."""
    from calibration import Recalibration

    return None if info.recalibration is None else Recalibration.from_json_dict(info.recalibration)


def add_overwrite(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--overwrite", action="store_true", help=f"replace {what} if it exists (never the input itself)")


def new_output(path: Path, *, overwrite: bool, source: Path | None = None, what: str = "input") -> Path:
    """``path``, checked before any work is done: never the input file ``source`` (``what`` names it),
    and not a file that exists unless ``--overwrite`` was given."""
    path = Path(path)
    if source is not None and (path.resolve() == Path(source).resolve()
                               or (path.exists() and Path(source).exists() and path.samefile(source))):
        raise ValueError(f"{path} is the {what} itself; writing there would destroy it, so choose another --out")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} already exists; pass --overwrite to replace it, or choose another --out")
    return path


def floats(text: str) -> list[float]:
    """Comma-separated numbers (empty items skipped)."""
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"expected comma-separated numbers, got {text!r}") from None


def one_thread() -> None:
    """This command's torch on one thread (:mod:`fusion.learned.threads` says why)."""
    from fusion.learned.threads import one_thread

    one_thread()


def add_backend_args(p: argparse.ArgumentParser, what: str) -> None:
    """``--workers`` and ``--ray``: where the command's independent ``what`` run."""
    p.add_argument("--workers", type=positive, default=1,
                   help=f"local processes to run {what} in, torch on one thread each (default: 1, this process)")
    p.add_argument("--ray", metavar="ADDRESS", help=f"run {what} as Ray tasks on this cluster ('auto', HOST:PORT, "
                   "ray://HOST:10001, or 'local' to start one here); needs pip install 'pivot-fusion[ray]'")
    add_ray_bind(p, "--ray local")


def add_ray_bind(p: argparse.ArgumentParser, started: str) -> None:
    """``--ray-bind``: the address a Ray started here (``started`` says when) listens on."""
    from fusion.studies.parallel import LOOPBACK

    p.add_argument("--ray-bind", metavar="HOST", default=LOOPBACK,
                   help=f"where the Ray started by {started} listens (default {LOOPBACK}: this machine only); this "
                        "machine's network address lets other machines reach it, and run code on it")


def backend(args: argparse.Namespace):
    """The :class:`Backend` that ``--workers``/``--ray`` name."""
    from fusion.studies.parallel import Backend

    if args.ray is not None and args.workers != 1:
        raise ValueError("give --workers or --ray, not both (Ray places one task per CPU of the cluster)")
    return Backend(workers=args.workers, ray_address=args.ray, ray_bind=args.ray_bind)
