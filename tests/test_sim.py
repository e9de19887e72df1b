"""The simulator end to end: determinism, tactile channel structure, trial sanity, the paper's grids,
the object library and its TOML files, and the gripper servo.

Nothing here pins a tuned number (peak speeds, the close delay, noise levels): where a bound is
needed it is derived from the configuration the trial was simulated with, or from geometry.
How well the simulator reproduces the paper's magnitudes is ``pivot sim check``'s job.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_trials_equal

from fusion.data.channels import CHANNELS, N_CHANNELS, N_PILLARS, N_SENSORS, global_index, pillar_index
from fusion.data.gripper_counts import MAX_COUNT, MM_PER_COUNT, OPEN_WIDTH_MM, counts_of, width_of
from fusion.data.timing import DT_S, IS_SAMPLES, SAMPLE_RATE_HZ, SS_SAMPLES
from fusion.data.trial import Protocol, TrialMeta
from fusion.data.trialfile import read_trial, write_trial
from fusion.sim import (
    SimConfig,
    collect,
    experiment_grid,
    load_objects,
    paper_grid,
    paper_objects,
    sampled_trials,
    select_objects,
    simulate_trial,
)
from fusion.sim.gripper import RIGID_STIFFNESS_N_PER_MM, GripperConfig, PressModel, SimGripper
from fusion.sim.objects import G_M_S2, ObjectSpec, Shape
from fusion.sim.protocols import TrialSpec
from fusion.sim.tactile import PILLAR_XY_MM, PITCH_MM, TactileConfig

RTS, AG = Protocol.ROTATE_TO_STOP, Protocol.ANGLE_GOAL
NOISE_FREE = SimConfig(tactile=dataclasses.replace(TactileConfig(), white=0.0, tare=0.0, drift_per_sqrt_s=0.0,
                                                   repeat_prob=0.0))
# The paper's object table (supplementary "Object Details"): name, class, sizes (mm), mass (g),
# 3D-printed, deformable. Boxes are length × width × depth; cylinders diameter × height (the
# paper's "radius" column cannot fit an 85 mm gripper, see paper_objects.toml).
PAPER_TABLE = [
    ("toothpaste", "box", (167, 58, 12), 52, False, True),
    ("earbud", "box", (134, 51, 29), 27, False, False),
    ("breadboard", "box", (167, 58, 12), 84, False, False),
    ("magnet", "box", (181, 68, 40), 29, False, False),
    ("deodorant", "cylinder", (49, 210), 50, False, False),
    ("spray2", "cylinder", (41, 158), 135, False, True),
    ("shampoo", "cylinder", (50, 157), 96, True, False),
    ("spray1", "cylinder", (37, 142), 46, True, False),
    ("pill", "cylinder", (55, 116), 26, False, False),
    ("toothbrush", "box", (217, 29, 21), 33, False, False),
]
PAPER_NAMES = [row[0] for row in PAPER_TABLE]


def _col(trial, name: str) -> np.ndarray:
    return trial.tactile[:, CHANNELS.index(name)]


def _pillars(trial, sensor: int, field: str) -> np.ndarray:
    """(n, 9) of one field over a sensor's pillars."""
    return np.stack([trial.tactile[:, pillar_index(sensor, p, field)] for p in range(N_PILLARS)], axis=1)


def _glob(trial, sensor: int, field: str) -> np.ndarray:
    return trial.tactile[:, global_index(sensor, field)]


@pytest.fixture(scope="module")
def objects():
    return paper_objects()


@pytest.fixture(scope="module")
def few_specs(objects):
    """Five trials of each protocol over different objects."""
    return (sampled_trials(objects[::2], [RTS], n_trials=5, seed=21)
            + sampled_trials(objects[1::2], [AG], n_trials=5, seed=22))


@pytest.fixture(scope="module")
def few_trials(few_specs):
    outcomes = [(spec, simulate_trial(spec)) for spec in few_specs]
    valid = [(spec, o.trial) for spec, o in outcomes if o.valid]
    assert len(valid) >= 8, [o.reason for _, o in outcomes if not o.valid]
    assert {spec.protocol for spec, _ in valid} == {RTS, AG}
    return valid


@pytest.fixture(scope="module")
def noise_free_trials(objects):
    specs = (sampled_trials(objects, [RTS], n_trials=4, seed=31) + sampled_trials(objects, [AG], n_trials=4, seed=32))
    return [(spec, simulate_trial(spec, NOISE_FREE).trial) for spec in specs]


# --- (a) determinism -----------------------------------------------------------------------------


def test_same_spec_gives_the_same_trial(few_specs):
    for spec in (few_specs[0], few_specs[-1]):
        first, second = simulate_trial(spec), simulate_trial(spec)
        assert first.valid == second.valid and first.reason == second.reason
        assert_trials_equal(first.trial, second.trial)


def test_different_seeds_give_different_trials(few_specs):
    spec = few_specs[0]
    a = simulate_trial(spec).trial
    b = simulate_trial(dataclasses.replace(spec, seed=spec.seed + 1)).trial
    n = min(a.n_samples, b.n_samples)
    assert not np.array_equal(a.tactile[:n], b.tactile[:n])
    assert not np.array_equal(a.alpha_cam_deg[:n], b.alpha_cam_deg[:n])


def test_sampled_trials_depend_only_on_the_seed(objects):
    a = sampled_trials(objects, [RTS, AG], n_trials=12, seed=5)
    assert a == sampled_trials(objects, [RTS, AG], n_trials=12, seed=5)
    assert a != sampled_trials(objects, [RTS, AG], n_trials=12, seed=6)
    assert paper_grid(objects[:2], [RTS], seed=5) == paper_grid(objects[:2], [RTS], seed=5)


def test_collect_writes_identical_files_with_one_or_two_workers(tmp_path, objects):
    specs = sampled_trials(objects[:3], [RTS, AG], n_trials=4, seed=9)
    for workers in (1, 2):
        report = collect(specs, tmp_path / f"w{workers}", config=SimConfig(), workers=workers, progress=False,
                         run_config={"seed": 9})
        assert len(report.entries) + len(report.invalid) == len(specs)
    one = sorted(p.name for p in (tmp_path / "w1").iterdir())
    two = sorted(p.name for p in (tmp_path / "w2").iterdir())
    assert one == two
    assert "manifest.json" in one and any(name.endswith(".parquet") for name in one)
    for name in one:
        assert (tmp_path / "w1" / name).read_bytes() == (tmp_path / "w2" / name).read_bytes(), name


def test_collect_refuses_an_existing_data_set_unless_told(tmp_path, objects):
    specs = sampled_trials(objects[:1], [RTS], n_trials=1, seed=3)
    collect(specs, tmp_path, config=SimConfig(), progress=False, run_config={})
    with pytest.raises(FileExistsError, match="--overwrite"):
        collect(specs, tmp_path, config=SimConfig(), progress=False, run_config={})
    collect(specs, tmp_path, config=SimConfig(), progress=False, run_config={}, overwrite=True)


# --- (b) the tactile frame's structure --------------------------------------------------------------


def test_frames_have_the_142_channels_and_binary_contact_flags(few_trials):
    threshold = TactileConfig().contact_threshold_n
    for _, trial in few_trials:
        assert trial.tactile.shape == (trial.n_samples, N_CHANNELS) == (trial.n_samples, 142)
        assert np.isfinite(trial.tactile).all()
        flags = _pillars(trial, 0, "in_contact"), _pillars(trial, 1, "in_contact")
        for s, f in enumerate(flags):
            assert set(np.unique(f)) <= {0.0, 1.0}
            # The flag is the sensor's own threshold on the (noisy) normal force it reports.
            np.testing.assert_array_equal(f, _pillars(trial, s, "fZ") > threshold)
        assert max(f.sum() for f in flags) > 0  # the object is in contact at least somewhere


def test_global_normal_force_is_the_pillar_sum_within_the_noise(few_trials):
    # Noise is independent per channel: white, a per-trial tare and a random-walk drift, each scaled
    # by the field's noise scale. gfZ − ΣfZ is then a sum of 10 independent channels' noise.
    cfg = TactileConfig()
    scale = dict(cfg.noise_scale)
    signal_over_bound = []
    for _, trial in few_trials:
        var_per_unit = cfg.white**2 + cfg.tare**2 + cfg.drift_per_sqrt_s**2 * trial.duration_s
        sigma = math.sqrt((scale["gfZ"] ** 2 + N_PILLARS * scale["fZ"] ** 2) * var_per_unit)
        for s in range(N_SENSORS):
            deviation = _glob(trial, s, "gfZ") - _pillars(trial, s, "fZ").sum(axis=1)
            assert np.abs(deviation).max() <= 6.0 * sigma
            signal_over_bound.append(_glob(trial, s, "gfZ").max() / (6.0 * sigma))
    assert max(signal_over_bound) > 3.0  # the bound is tight enough to mean something


def test_noise_free_globals_are_sums_and_moments_of_the_pillars(noise_free_trials):
    cfg = NOISE_FREE.tactile
    for _, trial in noise_free_trials:
        for s in range(N_SENSORS):
            x = PILLAR_XY_MM[:, 0] * (-1.0 if s == 1 else 1.0)  # sensor 1 faces sensor 0: x mirrored
            y = PILLAR_XY_MM[:, 1]
            fx, fy, fz = (_pillars(trial, s, f) for f in ("fX", "fY", "fZ"))
            np.testing.assert_allclose(_glob(trial, s, "gfX"), fx.sum(axis=1), rtol=0, atol=1e-9)
            np.testing.assert_allclose(_glob(trial, s, "gfY"), fy.sum(axis=1), rtol=0, atol=1e-9)
            np.testing.assert_allclose(_glob(trial, s, "gfZ"), fz.sum(axis=1), rtol=0, atol=1e-9)
            # Moments of the pillar forces about the pad centre, r × F with r = (x, y, 0):
            np.testing.assert_allclose(_glob(trial, s, "gtX"), fz @ y, rtol=0, atol=1e-9)
            np.testing.assert_allclose(_glob(trial, s, "gtY"), -(fz @ x), rtol=0, atol=1e-9)
            np.testing.assert_allclose(_glob(trial, s, "gtZ"), (x * fy - y * fx).sum(axis=1), rtol=0, atol=1e-9)
            np.testing.assert_allclose(_pillars(trial, s, "dZ"), fz / cfg.pillar_kz_n_per_mm, rtol=0, atol=1e-12)
            for d, f in (("dX", fx), ("dY", fy)):
                np.testing.assert_allclose(_pillars(trial, s, d), np.clip(f / cfg.pillar_kt_n_per_mm,
                                           -cfg.pillar_travel_mm, cfg.pillar_travel_mm), rtol=0, atol=1e-12)
            np.testing.assert_array_equal(_pillars(trial, s, "in_contact"), fz > cfg.contact_threshold_n)
            assert (fz >= 0).all()
        # Both jaws press on the object with the same normal force.
        np.testing.assert_allclose(_glob(trial, 0, "gfZ"), _glob(trial, 1, "gfZ"), rtol=0, atol=1e-9)


def test_noise_free_pads_carry_the_gravity_torque_while_held(noise_free_trials):
    # In the Initial State the object is held still, so the two pads together transmit exactly the
    # gravity torque m·g·r_c·cos φ0 about the grip axis (sensor 1 is mirrored: its gtZ has the
    # opposite sign). What the pillar moment sum adds beyond that torque is the weight, shared by
    # the pads, acting at each pad's centre of pressure c: at most m·g·max|c|, with c measured from
    # the pillars' own normal forces.
    for _, trial in noise_free_trials:
        obj = trial.meta.object  # the object as grasped in this trial
        weight_n = obj["mass_g"] / 1000.0 * G_M_S2
        torque_nmm = weight_n * obj["grip_to_com_mm"] * math.cos(math.radians(trial.meta.phi0_deg))
        cop_mm = 0.0
        for s in range(N_SENSORS):
            fz = _pillars(trial, s, "fZ")[:IS_SAMPLES]
            c = fz @ PILLAR_XY_MM / fz.sum(axis=1, keepdims=True)
            cop_mm = max(cop_mm, float(np.hypot(c[:, 0], c[:, 1]).max()))
        assert cop_mm < PITCH_MM  # the pressure centre lies well inside the pad
        carried = (_glob(trial, 0, "gtZ") - _glob(trial, 1, "gtZ"))[:IS_SAMPLES]
        assert np.abs(np.abs(carried) - torque_nmm).max() <= weight_n * cop_mm + 1e-9


# --- (c) trial sanity ------------------------------------------------------------------------------


def test_trials_start_held_and_end_at_rest(few_trials):
    protocol = SimConfig().protocol
    for spec, trial in few_trials:
        alpha, omega = trial.alpha_true_deg, trial.omega_true_deg_s
        assert alpha.min() >= 0.0 and alpha.max() <= 180.0
        assert np.all(alpha[:IS_SAMPLES] == 0.0) and np.all(omega[:IS_SAMPLES] == 0.0)
        assert alpha.max() > 1.0  # it pivoted
        assert np.abs(omega[-SS_SAMPLES:]).max() <= protocol.rest_omega_deg_s
        assert trial.n_samples > IS_SAMPLES + SS_SAMPLES
        ev = trial.meta.events
        assert ev["loosen_s"] == pytest.approx(protocol.hold_s, abs=DT_S / 2)
        # The steady state is the settle hold that begins when the object comes to rest.
        assert ev["rest_s"] == pytest.approx((trial.n_samples - protocol.settle_s * SAMPLE_RATE_HZ) * DT_S, abs=1e-6)
        if spec.protocol is AG:
            assert ev["loosen_s"] < ev["close_cmd_s"] < ev["rest_s"]
            assert trial.gripper_cmd[-1] == MAX_COUNT  # Angle-Goal ends by closing fully


def test_trial_series_are_consistent(few_trials):
    for spec, trial in few_trials:
        t = trial.t_s
        assert t[0] == 0.0 and np.all(np.diff(t) > 0)
        assert np.mean(np.diff(t)) == pytest.approx(DT_S, rel=0.01)
        for name, series in trial.series().items():
            assert np.isfinite(series).all(), name
        assert trial.alpha_cam_deg[0] == 0.0  # camera angle relative to the first frame
        pos = trial.gripper_pos
        assert np.all((pos >= 0) & (pos <= MAX_COUNT)) and np.all(pos == np.round(pos))
        # The recorded position is the jaw opening in whole counts.
        assert np.abs(trial.width_mm - width_of(pos)).max() <= MM_PER_COUNT / 2 + 1e-9
        m = trial.meta
        assert (m.object_name, m.protocol, m.seed, m.taped, m.goal_deg, m.source) == (
            spec.obj.name, spec.protocol, spec.seed, spec.taped, spec.goal_deg, "sim")
        assert (m.approach_deg, m.perturb_deg) == (spec.approach_deg, spec.perturb_deg)
        assert m.config == SimConfig().to_json_dict()


def test_labels_follow_the_truth(few_trials):
    # The labels come from a noisy camera through the paper's filter; they must still track the
    # truth to within a few degrees once the object has settled (loose: no tuning pinned here).
    for _, trial in few_trials:
        err = np.abs(trial.alpha_deg[-SS_SAMPLES // 2:] - trial.alpha_true_deg[-SS_SAMPLES // 2:])
        assert np.median(err) < 3.0


def _json_normalised(trial):
    """The trial with its metadata as JSON gives it back (tuples become lists)."""
    meta = TrialMeta.from_json_dict(json.loads(json.dumps(trial.meta.to_json_dict())))
    return dataclasses.replace(trial, meta=meta)


def test_simulated_trials_round_trip_through_trial_files(tmp_path, few_trials):
    for i, (_, trial) in enumerate(few_trials[:4]):
        path = tmp_path / f"{i}.parquet"
        write_trial(trial, path)
        back = read_trial(path)
        assert_trials_equal(back, _json_normalised(trial))
        # The stored configuration is enough to rebuild the simulator that made the trial.
        assert back.meta.config == json.loads(json.dumps(SimConfig().to_json_dict()))


def test_simulated_trial_read_back_equals_the_trial_exactly(tmp_path, few_trials):
    _, trial = few_trials[0]
    write_trial(trial, tmp_path / "t.parquet")
    assert_trials_equal(read_trial(tmp_path / "t.parquet"), trial)


# --- (d) the paper's grids -------------------------------------------------------------------------


def test_paper_grid_has_the_papers_counts_per_object(objects):
    chosen = objects[:3]
    specs = paper_grid(chosen, [RTS, AG], seed=0)
    per = Counter((s.obj.name, s.protocol) for s in specs)
    for obj in chosen:
        assert per[obj.name, RTS] == 2 * 5 * 6  # bare and taped × approaches × perturbations
        assert per[obj.name, AG] == 2 * (2 * 4 * 3) * 2  # bare and taped × cells × twice
    assert len(specs) == len(chosen) * (60 + 96)
    assert len({s.seed for s in specs}) == len(specs)


def test_paper_grid_cells_are_the_papers(objects):
    specs = paper_grid(objects[:1], [RTS, AG], seed=1)
    rts = Counter((s.approach_deg, s.perturb_deg, s.taped) for s in specs if s.protocol is RTS)
    assert set(rts) == set(itertools.product((-30.0, -15.0, 0.0, 15.0, 30.0), (-45.0, 0.0, 15.0, 30.0, 45.0, 60.0),
                                             (False, True)))
    assert set(rts.values()) == {1}
    assert all(s.goal_deg is None for s in specs if s.protocol is RTS)
    ag = Counter((s.approach_deg, s.perturb_deg, s.goal_deg, s.taped) for s in specs if s.protocol is AG)
    assert set(ag) == set(itertools.product((-15.0, 0.0), (0.0, 30.0, 45.0, 60.0), (15.0, 30.0, 45.0), (False, True)))
    assert set(ag.values()) == {2}


def test_experiment_grid_is_the_papers_controller_grid(objects):
    specs = experiment_grid(objects[:2], seed=0)
    assert len(specs) == 2 * 3 * 3
    assert all(s.protocol is AG and not s.taped and s.perturb_deg == 0.0 for s in specs)
    assert len({s.seed for s in specs}) == len(specs)
    for obj in objects[:2]:
        cells = {(s.approach_deg, s.goal_deg) for s in specs if s.obj.name == obj.name}
        assert cells == set(itertools.product((-30.0, 0.0, 30.0), (30.0, 45.0, 60.0)))


@pytest.mark.parametrize("n_trials", [1, 7, 20, 23])
def test_sampled_trials_spread_round_robin(objects, n_trials):
    chosen = objects[:5]
    specs = sampled_trials(chosen, [RTS, AG], n_trials=n_trials, seed=4)
    assert len(specs) == n_trials
    pairs = list(itertools.product([o.name for o in chosen], [RTS, AG]))
    assert [(s.obj.name, s.protocol) for s in specs] == [pairs[i % len(pairs)] for i in range(n_trials)]
    counts = Counter((s.obj.name, s.protocol) for s in specs)
    assert max(counts.values()) - min(counts[p] for p in pairs) <= 1
    grid = {(s.protocol, s.approach_deg, s.perturb_deg, s.goal_deg) for s in paper_grid(chosen[:1], [RTS, AG], seed=0)}
    assert all((s.protocol, s.approach_deg, s.perturb_deg, s.goal_deg) in grid for s in specs)
    assert len({s.seed for s in specs}) == n_trials


# --- (e) objects ---------------------------------------------------------------------------------


def test_the_papers_ten_objects_in_order(objects):
    assert [o.name for o in objects] == PAPER_NAMES


@pytest.mark.parametrize("row", PAPER_TABLE, ids=PAPER_NAMES)
def test_paper_objects_match_the_papers_table(objects, row):
    name, shape, size, mass, printed, deformable = row
    obj = {o.name: o for o in objects}[name]
    assert obj.shape is Shape(shape)
    assert obj.mass_g == mass
    if obj.shape is Shape.BOX:
        assert (obj.length_mm, obj.width_mm, obj.depth_mm) == size
    else:
        assert (2 * obj.radius_mm, obj.length_mm) == size
    assert (obj.textured, obj.deformable) == (printed, deformable)
    assert obj.thickness_mm < OPEN_WIDTH_MM
    assert obj.mu_kinetic <= obj.mu_static
    assert 0 < obj.grip_to_com_mm < obj.length_mm / 2


USER_TOML = """
[[object]]
name = "mybox"
shape = "box"
length_mm = 150
width_mm = 50
depth_mm = 20
mass_g = 60
grip_to_com_mm = 45
mu_static = 0.5
mu_kinetic = 0.38
deformable = false
textured = false

[[object]]
name = "mycan"
shape = "cylinder"
length_mm = 120
radius_mm = 30
mass_g = 200
grip_to_com_mm = 30
mu_static = 0.6
mu_kinetic = 0.5
stiffness_n_per_mm = 12.5
deformable = true
textured = true
"""


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "objects.toml"
    path.write_text(text)
    return path


def test_user_toml_with_a_box_and_a_cylinder_loads(tmp_path):
    box, can = load_objects(_write(tmp_path, USER_TOML))
    assert (box.name, box.shape, box.depth_mm, box.thickness_mm) == ("mybox", Shape.BOX, 20, 20)
    assert (can.name, can.shape, can.radius_mm, can.thickness_mm) == ("mycan", Shape.CYLINDER, 30, 60)
    assert can.stiffness == 12.5 and can.deformable and can.textured
    assert box.stiffness > 0 and box.stiffness_n_per_mm is None
    # Moments of inertia about the grip axis: centroidal (box: m(L²+W²)/12; cylinder across its
    # axis: m(3R²+L²)/12) plus m·r_c² (parallel axes).
    assert box.inertia_kg_m2 == pytest.approx(0.060 * (0.150**2 + 0.050**2) / 12 + 0.060 * 0.045**2, rel=1e-12)
    assert can.inertia_kg_m2 == pytest.approx(0.200 * (3 * 0.030**2 + 0.120**2) / 12 + 0.200 * 0.030**2, rel=1e-12)
    assert box.gravity_torque_max_nm == pytest.approx(0.060 * G_M_S2 * 0.045, rel=1e-12)
    taped = box.with_tape()
    assert taped.taped and taped.mu_static != box.mu_static
    assert taped.mu_kinetic <= taped.mu_static
    assert dataclasses.replace(taped, mu_static=box.mu_static, mu_kinetic=box.mu_kinetic, taped=False) == box


def test_user_objects_simulate(tmp_path):
    box, can = load_objects(_write(tmp_path, USER_TOML))
    for obj in (box, can):
        spec = sampled_trials([obj], [RTS], n_trials=1, seed=2)[0]
        outcome = simulate_trial(spec)
        assert outcome.trial.meta.object_name == obj.name
        assert outcome.trial.tactile.shape[1] == N_CHANNELS


def _mutated(old: str, new: str) -> str:
    assert old in USER_TOML
    return USER_TOML.replace(old, new, 1)


@pytest.mark.parametrize(("text", "problem"), [
    (_mutated("textured = false", "textured = false\ncolour = \"red\""), "unknown field.*colour"),
    (_mutated("mass_g = 60\n", ""), "missing field.*mass_g"),
    (_mutated('shape = "box"', 'shape = "sphere"'), "shape must be 'box' or 'cylinder'.*sphere"),
    (_mutated("depth_mm = 20\n", ""), "box needs width_mm and depth_mm"),
    (_mutated("depth_mm = 20", "depth_mm = 90"), "85 mm"),
    (_mutated("mu_kinetic = 0.38", "mu_kinetic = 0.7"), "mu_kinetic .* must not exceed mu_static"),
    (_mutated("grip_to_com_mm = 45", "grip_to_com_mm = 80"), "grip_to_com_mm must be less than half"),
    (_mutated("mass_g = 60", "mass_g = -60"), "mass_g must be positive"),
])
def test_bad_user_objects_are_refused_naming_the_object_and_problem(tmp_path, text, problem):
    with pytest.raises(ValueError, match=problem) as info:
        load_objects(_write(tmp_path, text))
    assert "'mybox'" in str(info.value)


def test_bad_object_files_are_refused_naming_the_file(tmp_path):
    for text, problem in [
        (USER_TOML.replace('name = "mycan"', 'name = "mybox"'), "names must be unique"),
        ("[[thing]]\nname = 'x'\n", "no \\[\\[object\\]\\] tables"),
        ("[[object]\nname = ", "not valid TOML"),
    ]:
        path = _write(tmp_path, text)
        with pytest.raises(ValueError, match=problem) as info:
            load_objects(path)
        assert str(path) in str(info.value)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_objects(tmp_path / "nope.toml")


def test_wrongly_typed_field_is_refused_with_a_message(tmp_path):
    with pytest.raises(ValueError, match="mybox.*mass_g"):
        load_objects(_write(tmp_path, _mutated("mass_g = 60", 'mass_g = "60"')))


@pytest.mark.parametrize(("old", "new", "where"), [
    ("depth_mm = 20", "depth_mm = 0", "'mybox'.*depth_mm"),
    ("width_mm = 50", "width_mm = -5", "'mybox'.*width_mm"),
    ("radius_mm = 30", "radius_mm = -30", "'mycan'.*radius_mm"),
    ("stiffness_n_per_mm = 12.5", "stiffness_n_per_mm = 0", "'mycan'.*stiffness_n_per_mm"),
])
def test_non_positive_sizes_are_refused(tmp_path, old, new, where):
    with pytest.raises(ValueError, match=where):
        load_objects(_write(tmp_path, _mutated(old, new)))


def test_select_objects_resolves_names_and_lists_the_known_ones_on_error(tmp_path):
    assert [o.name for o in select_objects("all")] == PAPER_NAMES
    assert [o.name for o in select_objects(" Pill ,toothpaste")] == ["pill", "toothpaste"]
    extra = load_objects(_write(tmp_path, USER_TOML))
    assert [o.name for o in select_objects("all", extra=extra)] == ["mybox", "mycan"]
    assert [o.name for o in select_objects("mycan,magnet", extra=extra)] == ["mycan", "magnet"]
    with pytest.raises(ValueError, match="unknown object 'banana'") as info:
        select_objects("pill,banana")
    assert all(name in str(info.value) for name in PAPER_NAMES)


def test_object_spec_refuses_a_cylinder_without_radius():
    with pytest.raises(ValueError, match="'rod'.*needs radius_mm"):
        ObjectSpec(name="rod", shape=Shape.CYLINDER, length_mm=100, mass_g=10, grip_to_com_mm=20,
                   mu_static=0.5, mu_kinetic=0.4)


# --- (f) the gripper -------------------------------------------------------------------------------


def _gripper(*, object_mm: float = 30.0, stiffness: float = 5.0, start_counts: int = 0, seed: int = 0,
             config: GripperConfig = GripperConfig(), bottom_out_mm: float = 6.0) -> SimGripper:
    return SimGripper(config, object_mm=object_mm, press=PressModel.linear(stiffness, bottom_out_mm=bottom_out_mm),
                      start_counts=start_counts, rng=np.random.default_rng(seed))


def _drive(g: SimGripper, *, seconds: float, dt: float = 1.0 / 1200.0, start_s: float = 0.0):
    times = start_s + np.arange(int(round(seconds / dt))) * dt
    widths, forces = [], []
    for t in times:
        g.step(now_s=float(t), dt=dt)
        widths.append(g.width_mm)
        forces.append(g.force_n)
    return times, np.array(widths), np.array(forces)


def test_one_count_is_a_third_of_a_millimetre_and_conversions_round_trip():
    counts = np.arange(MAX_COUNT + 1)
    widths = np.array([width_of(c) for c in counts])
    assert widths[0] == OPEN_WIDTH_MM == 85.0
    np.testing.assert_allclose(np.diff(widths), -0.33, rtol=1e-12)
    np.testing.assert_allclose([counts_of(w) for w in widths], counts, atol=1e-9)
    for w in (0.85, 12.3, 47.0, 85.0):
        assert width_of(counts_of(w)) == pytest.approx(w, abs=1e-12)
    g = _gripper(object_mm=0.0, start_counts=100)
    assert g.width_mm == pytest.approx(width_of(100)) and g.position_counts == 100


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_an_opening_command_acts_only_after_its_latency(seed):
    start = int(math.ceil(counts_of(29.0)))  # pressing a 30 mm object
    g = _gripper(start_counts=start, seed=seed)
    w0 = g.width_mm
    t_cmd = 0.2
    _drive(g, seconds=t_cmd)
    g.command(start - 30, now_s=t_cmd)
    times, widths, _ = _drive(g, seconds=1.5, start_s=t_cmd)
    before = times < t_cmd + g.latency_s - 1e-12
    assert before.any() and np.all(widths[before] == w0)
    first_move = times[np.argmax(widths != w0)]
    assert t_cmd + g.latency_s - 1e-12 <= first_move <= t_cmd + g.latency_s + 2.5 / 1200.0
    assert widths[-1] == pytest.approx(width_of(start - 30), abs=1e-9)  # and it gets there
    assert g.position_counts == start - 30


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_closing_command_waits_for_the_rigs_close_path(seed):
    start = int(math.ceil(counts_of(29.0)))
    g = _gripper(start_counts=start, seed=seed)
    assert g.close_latency_s > g.latency_s
    w0 = g.width_mm
    g.command(MAX_COUNT, now_s=0.0)
    times, widths, _ = _drive(g, seconds=g.close_latency_s + 0.3)
    before = times < g.close_latency_s - 1e-12
    assert np.all(widths[before] == w0)
    assert widths[-1] < w0


def test_the_bare_device_acts_at_once_and_moves_at_its_rated_speed():
    # The manual's 2F-85 with no rig in front of it: a command acts after the gripper's own
    # reaction; a free 0 → 100-count move at full speed (150 mm/s) takes the trapezoid's time.
    config = GripperConfig().bare_device()
    g = _gripper(object_mm=0.0, start_counts=0, config=config)
    assert g.latency_s == g.close_latency_s == config.reaction_s
    g.command(100, now_s=0.0)
    times, widths, _ = _drive(g, seconds=1.0)
    arrived = times[np.argmax(np.isclose(widths, width_of(100), atol=1e-9))]
    travel, v, a = width_of(0) - width_of(100), config.speed_mm_s, config.accel_mm_s2
    expected = config.reaction_s + travel / v + v / a  # cruise plus the ramps' lost time
    assert arrived == pytest.approx(expected, abs=0.01)  # the jaw model's 1200 Hz steps
    assert arrived < 0.3


@pytest.mark.parametrize("protocol", [RTS, AG])
def test_a_force_set_per_object_holds_what_the_20_n_setting_drops(objects, protocol):
    """A magnet ten times as heavy, gripped near its end, falls out of the 20 N setting's hold; with
    the force set per object (protocol.force_per_object) the hold holds it, the trial pivots and records
    the force setting it was made with, and an object the 20 N setting holds gets the very same trial
    either way."""
    magnet = next(o for o in objects if o.name == "magnet")
    heavy = dataclasses.replace(magnet, name="heavy magnet", mass_g=300.0, grip_to_com_mm=80.0)
    per_object = SimConfig(protocol=dataclasses.replace(SimConfig().protocol, force_per_object=True))

    def trial(obj, config):
        spec = TrialSpec(obj=obj, protocol=protocol, approach_deg=0.0, perturb_deg=0.0, taped=False, seed=3,
                         goal_deg=45.0 if protocol is AG else None)
        outcome = simulate_trial(spec, config)
        assert outcome.valid, outcome.reason
        return outcome.trial

    assert trial(heavy, SimConfig()).alpha_true_deg[IS_SAMPLES - 1] > 45.0  # fell during the 0.5 s hold
    held = trial(heavy, per_object)
    assert np.all(held.alpha_true_deg[:IS_SAMPLES] == 0.0) and held.alpha_true_deg.max() > 30.0
    assert held.meta.config["gripper"]["force_limit_n"] > SimConfig().gripper.force_limit_n  # the setting it held with
    light, light_per_object = trial(magnet, SimConfig()), trial(magnet, per_object)
    assert light_per_object.meta.config["gripper"] == light.meta.config["gripper"]
    np.testing.assert_array_equal(light.tactile, light_per_object.tactile)
    np.testing.assert_array_equal(light.alpha_true_deg, light_per_object.alpha_true_deg)


def test_closing_stalls_at_the_force_limit():
    config = GripperConfig()
    g = _gripper(object_mm=30.0, stiffness=5.0, start_counts=0, config=config)
    g.command(MAX_COUNT, now_s=0.0)
    _, widths, forces = _drive(g, seconds=3.0)
    assert forces[-1] == pytest.approx(config.force_limit_n, rel=1e-9)
    assert forces.max() <= config.force_limit_n * (1 + 1e-9)
    assert g.stalled and g.position_counts < MAX_COUNT
    assert np.all(widths[-1200:] == widths[-1])  # stalled, not creeping


def test_a_hard_object_stops_the_jaws_instead_of_being_crushed():
    # Once the pads bottom out the force rises with the object's own stiffness: a 40 mm object
    # under the largest force setting (235 N) stops the jaws a few millimetres in, far from count 255.
    config = dataclasses.replace(GripperConfig().bare_device(), force_limit_n=235.0)
    g = _gripper(object_mm=40.0, stiffness=5.0, start_counts=0, config=config)
    g.command(MAX_COUNT, now_s=0.0)
    _drive(g, seconds=2.0)
    assert g.stalled and g.force_n == pytest.approx(235.0, rel=1e-9)
    squeeze = 40.0 - g.width_mm
    assert squeeze == pytest.approx(6.0 + (235.0 - 5.0 * 6.0) / RIGID_STIFFNESS_N_PER_MM, rel=1e-6)
    assert g.position_counts < counts_of(40.0 - 10.0) < MAX_COUNT


@pytest.mark.parametrize("stiffness", [1.5, 5.0, 12.0])
def test_a_one_count_step_changes_the_force_by_stiffness_times_a_count(stiffness):
    # ΔF = k·0.33 mm while the pads give: the controller's one-count loosening, and its undoing.
    config = dataclasses.replace(GripperConfig().bare_device(), force_limit_n=235.0)
    start = int(math.ceil(counts_of(30.0 - 2.0)))  # 2 mm into a 30 mm object
    g = _gripper(object_mm=30.0, stiffness=stiffness, start_counts=start, config=config)
    before = g.force_n
    assert before == pytest.approx(stiffness * (30.0 - width_of(start)), rel=1e-9)
    g.command(start - 1, now_s=0.0)
    _drive(g, seconds=0.2)
    assert before - g.force_n == pytest.approx(stiffness * MM_PER_COUNT, rel=1e-9)
    g.command(start + 1, now_s=0.2)
    _drive(g, seconds=0.2, start_s=0.2)
    assert g.force_n - before == pytest.approx(stiffness * MM_PER_COUNT, rel=1e-9)


def test_the_pads_press_model_is_their_pillars_and_the_object_in_series():
    # The simulator's press table against its parts: at a load, the squeeze is both pads' depth
    # (from their pillars' springs over the surface gaps) plus load / the object's stiffness, and the
    # slope is the series stiffness of pads and object where every pillar touches.
    from fusion.sim.tactile import TactileSensorModel

    obj = select_objects("breadboard")[0]
    sensor = TactileSensorModel(obj, TactileConfig(), np.random.default_rng(3))
    press = sensor.press_model()
    for load in (2.0, 6.0, 12.0):
        depths = []
        for contact in sensor.contacts:
            grid = np.linspace(0.0, 10.0, 20001)
            depths.append(float(np.interp(load, contact.pad_force(grid, TactileConfig()), grid)))
        assert press.squeeze(load) == pytest.approx(sum(depths) + load / obj.stiffness, rel=1e-3)
        assert press.force(press.squeeze(load)) == pytest.approx(load, rel=1e-6)
    kz = TactileConfig().pillar_kz_n_per_mm
    series = 1.0 / (2.0 / (9 * kz) + 1.0 / obj.stiffness)
    assert press.stiffness(12.0) == pytest.approx(series, rel=0.02)


def test_commands_are_clamped_to_the_count_range():
    g = _gripper(object_mm=0.0, start_counts=10)
    g.command(400, now_s=0.0)
    assert g.command_counts == MAX_COUNT
    g.command(-7, now_s=0.0)
    assert g.command_counts == 0


def test_tactile_stream_frame_by_frame_equals_one_batch():
    """The closed loop pushes one frame at a time; the frames must be those of one batch call
    (chatter, residue, friction estimate, drift and repeats all carry their state)."""
    from fusion.sim.tactile import ContactRecord, TactileSensorModel

    obj = select_objects("spray1")[0]
    n = 240
    rng = np.random.default_rng(4)
    slipping = np.zeros(n, dtype=bool)
    slipping[60:120] = slipping[170:200] = True
    rec = ContactRecord(normal_n=np.linspace(6.0, 2.0, n), torque_nm=0.05 * rng.standard_normal(n),
                        load_n=rng.standard_normal((n, 2)), omega_rad_s=np.where(slipping, 3.0, 0.0),
                        slipping=slipping, capacity_ratio=np.linspace(0.2, 1.0, n))
    config = dataclasses.replace(TactileConfig(), repeat_prob=0.2)  # exercise repeats across chunk borders
    batch = TactileSensorModel(obj, config, np.random.default_rng(11)).frames(rec)
    stream = TactileSensorModel(obj, config, np.random.default_rng(11)).stream()
    rows = [stream.push(ContactRecord(**{f.name: getattr(rec, f.name)[k:k + 1] for f in dataclasses.fields(rec)}))
            for k in range(n)]
    np.testing.assert_allclose(np.concatenate(rows), batch, rtol=0, atol=1e-12)  # BLAS rounding only
    assert (np.diff(batch, axis=0) == 0).all(axis=1).any()  # some frames were repeated
