"""Random objects for domain randomisation: ranges, seeding, the held-out exclusion, the object file,
and ``pivot simulate --random-objects`` end to end."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from fusion.cli.main import main
from fusion.data.dataset import read_manifest
from fusion.data.trialfile import read_trial
from fusion.sim.objects import ObjectSpec, Shape, load_objects, paper_objects
from fusion.sim.random_objects import (
    DEFAULT_RANGES,
    HELD_OUT_OBJECTS,
    RandomObjectRanges,
    object_distance,
    objects_toml,
    random_objects,
    random_objects_report,
    write_objects_toml,
)

PAPER = {o.name: o for o in paper_objects()}
HELD_OUT = [PAPER[n] for n in HELD_OUT_OBJECTS]
# Rounding at the draw (0.001 on friction) may move the μ_k/μ_s ratio by up to 0.0005/μ_s.
RATIO_SLACK = 0.0005 / DEFAULT_RANGES.mu_static[0] + 1e-12


def _within(value: float, lo_hi: tuple[float, float], slack: float = 0.05) -> bool:
    """Inside the range, allowing for rounding to 0.1 (sizes, mass, stiffness)."""
    return lo_hi[0] - slack <= value <= lo_hi[1] + slack


@pytest.fixture(scope="module")
def many() -> list[ObjectSpec]:
    return random_objects(n=400, seed=3)


def test_every_drawn_value_lies_in_its_documented_range(many):
    r = DEFAULT_RANGES
    for o in many:
        assert isinstance(o, ObjectSpec) and not o.taped
        assert _within(o.length_mm, r.length_mm)
        assert _within(o.mass_g, r.mass_g)
        assert r.grip_to_com_mm[0] - 0.05 <= o.grip_to_com_mm <= r.max_grip_to_com_per_length * o.length_mm + 0.05
        assert o.grip_to_com_mm <= r.grip_to_com_mm[1] + 0.05
        assert _within(o.mu_static, r.mu_static, 0.0005)
        ratio = o.mu_kinetic / o.mu_static
        assert r.mu_kinetic_per_static[0] - RATIO_SLACK <= ratio <= r.mu_kinetic_per_static[1] + RATIO_SLACK
        stiff = r.deformable_stiffness_n_per_mm if o.deformable else r.rigid_stiffness_n_per_mm
        assert o.stiffness_n_per_mm is not None and _within(o.stiffness_n_per_mm, stiff)
        if o.shape is Shape.BOX:
            assert _within(o.width_mm, r.box_width_mm) and _within(o.depth_mm, r.box_depth_mm)
            assert o.radius_mm is None
        else:
            assert _within(o.radius_mm, r.cylinder_radius_mm)
            assert o.width_mm is None and o.depth_mm is None
        assert o.thickness_mm < 85.0


def test_the_draw_covers_the_ranges_and_both_kinds_of_every_flag(many):
    """Not a degenerate sampler: each range is spread over, and each flag has both values."""
    r = DEFAULT_RANGES
    for field, lo_hi in (("length_mm", r.length_mm), ("mass_g", r.mass_g), ("mu_static", r.mu_static)):
        values = np.array([getattr(o, field) for o in many])
        span = lo_hi[1] - lo_hi[0]
        assert values.min() < lo_hi[0] + 0.1 * span and values.max() > lo_hi[1] - 0.1 * span, field
    for flag, p in (("deformable", r.p_deformable), ("textured", r.p_textured)):
        share = np.mean([getattr(o, flag) for o in many])
        assert abs(share - p) < 0.1, flag
    share_cyl = np.mean([o.shape is Shape.CYLINDER for o in many])
    assert abs(share_cyl - r.p_cylinder) < 0.1


def test_the_ranges_span_the_paper_objects():
    """Domain randomisation around the paper's objects: every paper object lies inside the ranges."""
    r = DEFAULT_RANGES
    for o in PAPER.values():
        assert _within(o.length_mm, r.length_mm, 0) and _within(o.mass_g, r.mass_g, 0), o.name
        assert _within(o.grip_to_com_mm, r.grip_to_com_mm, 0) and _within(o.mu_static, r.mu_static, 0), o.name
        assert _within(o.stiffness, r.deformable_stiffness_n_per_mm if o.deformable else r.rigid_stiffness_n_per_mm, 0)
        if o.shape is Shape.BOX:
            assert _within(o.width_mm, r.box_width_mm, 0) and _within(o.depth_mm, r.box_depth_mm, 0), o.name
        else:
            assert _within(o.radius_mm, r.cylinder_radius_mm, 0), o.name


def test_same_seed_same_objects_other_seed_other_objects_and_a_prefix_is_a_smaller_draw():
    a, b = random_objects(n=30, seed=7), random_objects(n=30, seed=7)
    assert a == b
    other = random_objects(n=30, seed=8)
    assert all(x.length_mm != y.length_mm or x.mass_g != y.mass_g for x, y in zip(a, other))
    assert random_objects(n=10, seed=7) == a[:10]
    names = [o.name for o in a + other]
    assert len(set(names)) == len(names)  # different seeds never collide by name


def test_object_distance_is_a_symmetric_normalised_distance():
    tooth, pill = PAPER["toothpaste"], PAPER["pill"]
    assert object_distance(tooth, tooth) == 0.0
    assert object_distance(tooth, pill) == pytest.approx(object_distance(pill, tooth))
    # One flag mismatch alone: 1 of 10 features (bare) or of 9 (taped) differs by one unit.
    soft = dataclasses.replace(PAPER["earbud"], textured=True)
    assert object_distance(PAPER["earbud"], soft) == pytest.approx(math.sqrt(1 / 10))
    assert object_distance(PAPER["earbud"], soft, taped=True) == pytest.approx(math.sqrt(1 / 9))
    # Taped, friction is the tape's: two objects that differ only in μ are the same.
    slippery = dataclasses.replace(tooth, mu_static=0.4, mu_kinetic=0.3)
    assert object_distance(tooth, slippery) > 0.0
    assert object_distance(tooth, slippery, taped=True) == 0.0


def test_no_random_object_is_a_near_copy_of_a_held_out_object():
    draw = random_objects_report(n=600, seed=0)
    assert draw.excluded == HELD_OUT_OBJECTS
    for o in draw.objects:
        for held in HELD_OUT:
            assert object_distance(o, held, taped=True) >= DEFAULT_RANGES.min_distance
            assert object_distance(o, held) >= DEFAULT_RANGES.min_distance
    # The exclusion is doing something: without it, the same generator puts objects inside the radius.
    free = random_objects_report(n=600, seed=0, exclude=[])
    assert free.n_rejected == 0
    near = [o for o in free.objects
            if min(object_distance(o, h, taped=True) for h in HELD_OUT) < DEFAULT_RANGES.min_distance]
    assert near
    assert draw.n_rejected > 0


def test_a_wider_exclusion_radius_is_respected_too():
    ranges = dataclasses.replace(DEFAULT_RANGES, min_distance=0.35)
    draw = random_objects_report(n=100, seed=1, ranges=ranges, exclude=[PAPER["spray1"]])
    assert draw.n_rejected > 0
    assert min(object_distance(o, PAPER["spray1"], taped=True, ranges=ranges) for o in draw.objects) >= 0.35


def test_an_impossible_exclusion_fails_with_a_message():
    ranges = dataclasses.replace(DEFAULT_RANGES, min_distance=5.0, max_tries_per_object=20)
    with pytest.raises(ValueError, match="min_distance"):
        random_objects(n=1, seed=0, ranges=ranges)


def test_inconsistent_ranges_are_refused():
    with pytest.raises(ValueError, match="cylinder_radius_mm|across the jaws"):
        RandomObjectRanges(cylinder_radius_mm=(20.0, 50.0))
    with pytest.raises(ValueError, match="mu_kinetic_per_static"):
        RandomObjectRanges(mu_kinetic_per_static=(0.8, 1.2))
    with pytest.raises(ValueError, match="low <= high"):
        RandomObjectRanges(mass_g=(100.0, 50.0))


def test_the_object_file_round_trips_through_the_loader(tmp_path, many):
    path = write_objects_toml(many[:50], tmp_path / "sub" / "random.toml", header="a header\nsecond line")
    text = path.read_text()
    assert text.startswith("# a header\n# second line\n")
    assert load_objects(path) == many[:50]
    # Paper objects (no explicit stiffness) round-trip as well.
    assert load_objects(write_objects_toml(list(PAPER.values()), tmp_path / "paper.toml")) == list(PAPER.values())


def test_the_object_file_refuses_taped_objects_and_bad_names():
    with pytest.raises(ValueError, match="taped"):
        objects_toml([PAPER["pill"].with_tape()])
    with pytest.raises(ValueError, match="quotes"):
        objects_toml([dataclasses.replace(PAPER["pill"], name='a"b')])


def test_simulate_with_random_objects_writes_valid_trials_of_them(tmp_path):
    out, objs, js = tmp_path / "D", tmp_path / "objects.toml", tmp_path / "J.json"
    args = ["simulate", "--objects", "pill", "--random-objects", "3", "--object-seed", "5", "--trials", "8",
            "--seed", "2", "--out", str(out), "--save-objects", str(objs), "--json", str(js), "--no-progress"]
    assert main(args) == 0
    saved = load_objects(objs)
    assert saved == random_objects(n=3, seed=5)
    config, entries = read_manifest(out)
    expected = {"pill", *(o.name for o in saved)}
    assert config["objects"] == ["pill", *(o.name for o in saved)]
    assert config["random_objects"]["n"] == 3 and config["random_objects"]["object_seed"] == 5
    assert config["random_objects"]["excluded"] == list(HELD_OUT_OBJECTS)
    assert len(entries) + len(config["invalid"]) == 8
    assert len(entries) >= 6
    assert {e.object_name for e in entries} <= expected and len({e.object_name for e in entries}) >= 3
    by_name = {o.name: o for o in saved}
    for e in entries:
        trial = read_trial(out / e.file)
        assert trial.meta.object_name == e.object_name
        assert trial.tactile.shape == (len(trial.t_s), 142) and np.isfinite(trial.tactile).all()
        assert np.all(np.diff(trial.t_s) > 0)
        assert trial.alpha_true_deg is not None
        assert np.all(trial.alpha_true_deg >= -1e-6) and np.all(trial.alpha_true_deg <= 180.0 + 1e-6)
        if e.object_name in by_name:  # the trial's object is the random one (grip and friction jittered per trial)
            spec, meta = by_name[e.object_name], trial.meta.object
            assert meta["shape"] == spec.shape.value and meta["length_mm"] == spec.length_mm
            assert meta["mass_g"] == spec.mass_g and meta["stiffness_n_per_mm"] == spec.stiffness_n_per_mm
    rows = json.loads(js.read_text())["rows"]
    assert sum(r["n_valid"] for r in rows) == len(entries)
    # Same seeds, same files; the saved object file reproduces the run through --object-file.
    again = tmp_path / "E"
    both = tmp_path / "both.toml"
    write_objects_toml([PAPER["pill"], *saved], both)
    assert main(["simulate", "--object-file", str(both), "--trials", "8", "--seed", "2", "--out", str(again),
                 "--no-progress"]) == 0
    _, entries_again = read_manifest(again)
    assert [e.file for e in entries_again] == [e.file for e in entries]
    for a, b in zip(entries, entries_again):
        assert np.array_equal(read_trial(out / a.file).tactile, read_trial(again / b.file).tactile)


def test_random_objects_alone_and_listed(capsys):
    assert main(["simulate", "--random-objects", "4", "--object-seed", "9", "--list-objects"]) == 0
    listed = [line.split()[0] for line in capsys.readouterr().out.splitlines()[2:] if line.strip()]
    assert listed == [o.name for o in random_objects(n=4, seed=9)]


def test_simulate_random_object_options_fail_with_messages(tmp_path, capsys):
    assert main(["simulate", "--random-objects", "2", "--random-exclude", "banana", "--list-objects"]) == 2
    assert "banana" in capsys.readouterr().err
    assert main(["simulate", "--save-objects", str(tmp_path / "x.toml"), "--list-objects"]) == 2
    assert "--random-objects" in capsys.readouterr().err
    assert main(["simulate", "--random-objects", "2", "--random-exclude", "none", "--list-objects"]) == 0
