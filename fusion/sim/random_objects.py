"""Procedurally randomised objects, for domain randomisation of the training set.

``random_objects(n=..., seed=...)`` draws ``n`` :class:`~fusion.sim.objects.ObjectSpec` s whose
sizes, mass, grip point, friction, stiffness, shape and surface span, and slightly extend, the
ranges of the paper's ten objects (``paper_objects.toml``). The draw is sequential from one
generator, so the same seed gives the same objects and the first ``k`` of ``n`` objects are the
``k`` objects of a smaller run.

Held-out objects: a network evaluated on, say, toothpaste, shampoo and spray1 must not have been
trained on a near-copy of them. Every candidate whose :func:`object_distance` to an excluded object,
bare or compared as taped (friction left out, since tape gives every object the same surface), is
below ``RandomObjectRanges.min_distance`` (0.2) is rejected
and drawn again; the rejections are counted, not hidden (:func:`random_objects_report`).

``write_objects_toml`` writes objects as the ``[[object]]`` TOML that ``--object-file`` and
:func:`~fusion.sim.objects.load_objects` read; values are rounded at the draw (0.1 mm, 0.1 g,
0.001 friction, 0.1 N/mm), so the file round-trips exactly.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fusion.sim.objects import ObjectSpec, Shape, paper_objects

# The objects the bundled models never saw; the default exclusion set.
HELD_OUT_OBJECTS = ("toothpaste", "shampoo", "spray1")
# Gripper opening (fusion.data.gripper_counts.OPEN_WIDTH_MM) less a margin: what may go across the jaws.
_MAX_THICKNESS_MM = 80.0


@dataclasses.dataclass(frozen=True)
class RandomObjectRanges:
    """Where random objects are drawn from; ``(low, high)`` pairs, uniform unless marked log-uniform.

    Paper objects (paper_objects.toml) for comparison: length 116–217 mm; boxes width 29–68 mm and
    depth 12–40 mm; cylinders radius 18.5–27.5 mm; mass 26–135 g; grip to CoM 34–70 mm; μ_s
    0.40–0.75 with μ_k/μ_s 0.73–0.77; stiffness 30 N/mm (rigid) or 4 N/mm (deformable); 2 of 10
    deformable, 2 textured.
    """

    length_mm: tuple[float, float] = (100.0, 240.0)
    box_width_mm: tuple[float, float] = (25.0, 75.0)
    box_depth_mm: tuple[float, float] = (10.0, 45.0)  # across the jaws
    cylinder_radius_mm: tuple[float, float] = (15.0, 32.0)
    mass_g: tuple[float, float] = (20.0, 170.0)  # log-uniform
    grip_to_com_mm: tuple[float, float] = (28.0, 80.0)
    max_grip_to_com_per_length: float = 0.42  # grip to CoM at most this share of the length (objects.py: < 0.5)
    mu_static: tuple[float, float] = (0.35, 0.85)
    mu_kinetic_per_static: tuple[float, float] = (0.70, 0.80)
    rigid_stiffness_n_per_mm: tuple[float, float] = (15.0, 45.0)  # log-uniform
    deformable_stiffness_n_per_mm: tuple[float, float] = (2.5, 8.0)  # log-uniform
    p_cylinder: float = 0.5
    p_deformable: float = 0.3
    p_textured: float = 0.3
    # Rejection radius around excluded objects, in object_distance units (taped: RMS over 9 normalised
    # features). The two most alike paper objects, shampoo and spray1, lie 0.17 apart; the held-out
    # three lie 0.39–0.41 from their nearest training paper object.
    min_distance: float = 0.2
    max_tries_per_object: int = 1000

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, tuple) and not 0 < value[0] <= value[1]:
                raise ValueError(f"RandomObjectRanges.{field.name}: need 0 < low <= high, got {value}")
        for p in ("p_cylinder", "p_deformable", "p_textured"):
            if not 0.0 <= getattr(self, p) <= 1.0:
                raise ValueError(f"RandomObjectRanges.{p} must be a probability, got {getattr(self, p)}")
        if self.mu_kinetic_per_static[1] > 1.0:
            raise ValueError("RandomObjectRanges.mu_kinetic_per_static must not exceed 1 (μ_k <= μ_s)")
        if 2.0 * self.cylinder_radius_mm[1] > _MAX_THICKNESS_MM or self.box_depth_mm[1] > _MAX_THICKNESS_MM:
            raise ValueError(f"RandomObjectRanges: objects must stay under {_MAX_THICKNESS_MM} mm across the jaws")
        if not 0.0 < self.max_grip_to_com_per_length < 0.5:
            raise ValueError("RandomObjectRanges.max_grip_to_com_per_length must lie in (0, 0.5)")
        if self.grip_to_com_mm[0] >= self.max_grip_to_com_per_length * self.length_mm[0]:
            raise ValueError("RandomObjectRanges: the shortest object cannot hold the smallest grip-to-CoM distance")


DEFAULT_RANGES = RandomObjectRanges()


def _features(obj: ObjectSpec) -> np.ndarray:
    """Physical features compared by object_distance: (10,), continuous first, then 0/1 flags."""
    in_plane_mm = obj.width_mm if obj.shape is Shape.BOX else 2.0 * obj.radius_mm  # the size seen by the pads
    return np.array([
        obj.length_mm, obj.thickness_mm, in_plane_mm, math.log(obj.mass_g), obj.grip_to_com_mm, obj.mu_static,
        math.log(obj.stiffness),
        float(obj.shape is Shape.CYLINDER), float(obj.deformable), float(obj.textured),
    ])


def _feature_spans(r: RandomObjectRanges) -> np.ndarray:
    """The sampling range of each feature (flags: 1), so every feature counts on the same scale."""
    thickness = (min(r.box_depth_mm[0], 2 * r.cylinder_radius_mm[0]), max(r.box_depth_mm[1], 2 * r.cylinder_radius_mm[1]))
    in_plane = (min(r.box_width_mm[0], 2 * r.cylinder_radius_mm[0]), max(r.box_width_mm[1], 2 * r.cylinder_radius_mm[1]))
    stiff = (min(r.deformable_stiffness_n_per_mm[0], r.rigid_stiffness_n_per_mm[0]),
             max(r.deformable_stiffness_n_per_mm[1], r.rigid_stiffness_n_per_mm[1]))
    return np.array([
        r.length_mm[1] - r.length_mm[0], thickness[1] - thickness[0], in_plane[1] - in_plane[0],
        math.log(r.mass_g[1] / r.mass_g[0]), r.grip_to_com_mm[1] - r.grip_to_com_mm[0],
        r.mu_static[1] - r.mu_static[0], math.log(stiff[1] / stiff[0]), 1.0, 1.0, 1.0,
    ])


_MU_FEATURE = 5


def object_distance(a: ObjectSpec, b: ObjectSpec, *, ranges: RandomObjectRanges = DEFAULT_RANGES,
                    taped: bool = False) -> float:
    """RMS over the features of |a − b| / sampling range: 0 for the same object, about 0.5 for two random ones.

    Features: length, size across the jaws, in-plane size (box width, cylinder diameter), log mass,
    grip to CoM, μ_s, log stiffness (each divided by its sampling range), and shape, deformable,
    textured (a mismatch counts 1). ``taped``: compare the objects as taped, when their surfaces are
    the same (μ_s left out; 9 features). One flag mismatch alone gives √(1/9) ≈ 0.33, above the
    default rejection radius, so only objects of the same kind with all sizes, mass and grip close
    are rejected.
    """
    d = (_features(a) - _features(b)) / _feature_spans(ranges)
    if taped:
        d = np.delete(d, _MU_FEATURE)
    return float(np.sqrt(np.mean(d**2)))


def _near(candidate: ObjectSpec, excluded: ObjectSpec, ranges: RandomObjectRanges) -> bool:
    """Too close to an excluded object bare, or taped (every trial is taped or bare at random, and
    taped objects share one surface, so the friction cannot tell them apart then)."""
    return min(object_distance(candidate, excluded, ranges=ranges),
               object_distance(candidate, excluded, ranges=ranges, taped=True)) < ranges.min_distance


def _uniform(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(*lo_hi))


def _log_uniform(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(math.exp(rng.uniform(math.log(lo_hi[0]), math.log(lo_hi[1]))))


def _draw(rng: np.random.Generator, name: str, r: RandomObjectRanges) -> ObjectSpec:
    cylinder = bool(rng.random() < r.p_cylinder)
    deformable = bool(rng.random() < r.p_deformable)
    textured = bool(rng.random() < r.p_textured)
    length = round(_uniform(rng, r.length_mm), 1)
    # Grip to CoM: uniform in its range, capped by the length (the grip must lie on the object).
    grip_hi = min(r.grip_to_com_mm[1], r.max_grip_to_com_per_length * length)
    grip = round(_uniform(rng, (r.grip_to_com_mm[0], grip_hi)), 1)
    mu_s = round(_uniform(rng, r.mu_static), 3)
    mu_k = round(mu_s * _uniform(rng, r.mu_kinetic_per_static), 3)
    stiffness = round(_log_uniform(rng, r.deformable_stiffness_n_per_mm if deformable else r.rigid_stiffness_n_per_mm), 1)
    sizes = ({"radius_mm": round(_uniform(rng, r.cylinder_radius_mm), 1)} if cylinder else
             {"width_mm": round(_uniform(rng, r.box_width_mm), 1), "depth_mm": round(_uniform(rng, r.box_depth_mm), 1)})
    return ObjectSpec(name=name, shape=Shape.CYLINDER if cylinder else Shape.BOX, length_mm=length,
                      mass_g=round(_log_uniform(rng, r.mass_g), 1), grip_to_com_mm=grip, mu_static=mu_s,
                      mu_kinetic=mu_k, deformable=deformable, textured=textured, stiffness_n_per_mm=stiffness, **sizes)


@dataclasses.dataclass(frozen=True)
class RandomObjects:
    """A draw: the objects, what they keep away from, and how many candidates that rejected."""

    objects: list[ObjectSpec]
    seed: int
    excluded: tuple[str, ...]
    n_rejected: int
    ranges: RandomObjectRanges


def random_objects_report(*, n: int, seed: int, exclude: Sequence[ObjectSpec] | None = None,
                          ranges: RandomObjectRanges = DEFAULT_RANGES, prefix: str = "rand") -> RandomObjects:
    """``n`` random objects named ``{prefix}{seed}_{i:04d}``, none within ``ranges.min_distance`` of ``exclude``.

    ``exclude`` defaults to the paper's held-out objects (HELD_OUT_OBJECTS); pass ``[]`` for none.
    """
    if n < 0:
        raise ValueError(f"n must not be negative, got {n}")
    if exclude is None:
        library = {o.name: o for o in paper_objects()}
        exclude = [library[name] for name in HELD_OUT_OBJECTS]
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x0B1EC7]))
    objects, rejected = [], 0
    for i in range(n):
        name = f"{prefix}{seed}_{i:04d}"
        for _ in range(ranges.max_tries_per_object):
            candidate = _draw(rng, name, ranges)
            if not any(_near(candidate, e, ranges) for e in exclude):
                break
            rejected += 1
        else:
            raise ValueError(f"no random object outside min_distance {ranges.min_distance} of the excluded objects "
                             f"in {ranges.max_tries_per_object} tries; widen the ranges or shrink the distance")
        objects.append(candidate)
    return RandomObjects(objects=objects, seed=seed, excluded=tuple(e.name for e in exclude), n_rejected=rejected,
                         ranges=ranges)


def random_objects(*, n: int, seed: int, exclude: Sequence[ObjectSpec] | None = None,
                   ranges: RandomObjectRanges = DEFAULT_RANGES) -> list[ObjectSpec]:
    """``n`` seeded random objects (see random_objects_report)."""
    return random_objects_report(n=n, seed=seed, exclude=exclude, ranges=ranges).objects


_FIELD_ORDER = ("name", "shape", "length_mm", "width_mm", "depth_mm", "radius_mm", "mass_g", "grip_to_com_mm",
                "mu_static", "mu_kinetic", "stiffness_n_per_mm", "deformable", "textured")


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        if not math.isfinite(value):
            raise ValueError(f"cannot write the non-finite number {value} to an object file")
        return repr(float(value))
    text = str(value)
    if any(c in text for c in '"\\\n'):
        raise ValueError(f"object names may not hold quotes, backslashes or newlines: {text!r}")
    return f'"{text}"'


def objects_toml(objects: Sequence[ObjectSpec], *, header: str = "") -> str:
    """``[[object]]`` tables for ``objects`` (bare surface: a taped spec is refused), ``header`` as comments."""
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    for obj in objects:
        if obj.taped:
            raise ValueError(f"object {obj.name!r} is taped; write the bare object (the simulator tapes it per trial)")
        d = obj.to_json_dict()
        lines += ["", "[[object]]"] + [f"{k} = {_toml_value(d[k])}" for k in _FIELD_ORDER if k in d]
    return "\n".join(lines).lstrip("\n") + "\n"


def write_objects_toml(objects: Sequence[ObjectSpec], path: Path, *, header: str = "") -> Path:
    """Write ``objects`` as an object file that ``--object-file`` / ``load_objects`` read back unchanged."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(objects_toml(objects, header=header))
    return path


def describe_draw(draw: RandomObjects) -> str:
    """A header for the object file: how to draw the same objects again."""
    return (f"{len(draw.objects)} random objects, seed {draw.seed} (fusion.sim.random_objects)\n"
            f"kept at least {draw.ranges.min_distance} (object_distance) from: {', '.join(draw.excluded) or 'none'}; "
            f"{draw.n_rejected} candidates rejected\n"
            f"ranges: {dataclasses.asdict(draw.ranges)}")
