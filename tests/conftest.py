"""Shared test helpers: ``make_trial`` builds a valid random Trial, ``assert_trials_equal`` compares two.

Import them in a test module with ``from conftest import make_trial``.

Session fixtures, built once and shared read-only (a test that writes a model copies it first):
``pill_earbud_data`` and ``cal_test_data``, small simulated data sets, and ``torque_free_model``,
the bundled model with the torque measurement taken out of its fusion (for the end-to-end tests
whose subject is not the torque: it makes the batch smoother several times faster).
"""

from __future__ import annotations

import copy
import dataclasses
import os

import numpy as np
import pytest

from fusion.data.channels import N_CHANNELS
from fusion.data.timing import DT_S
from fusion.data.trial import Protocol, Trial, TrialMeta

# Ray reads its token-auth mode once, when first imported, by whichever test that is: the local
# test clusters run without tokens (else ray.init writes ~/.ray/auth_token and clients need it).
os.environ.setdefault("RAY_AUTH_MODE", "disabled")

_TRIAL_FIELDS = {f.name for f in dataclasses.fields(Trial)}
_META_FIELDS = {f.name for f in dataclasses.fields(TrialMeta)}
_COUNTS_TO_MM = 0.33
_OPEN_WIDTH_MM = 85.0


def make_trial(n: int = 150, seed: int = 0, **overrides) -> Trial:
    """A valid simulated-looking trial of ``n`` samples with random finite data and every optional series.

    ``overrides`` replace Trial fields (``alpha_deg=...``, ``meta=...``, ``extra=...``) or, by name,
    TrialMeta fields (``object_name="pill"``, ``protocol=Protocol.ROTATE_TO_STOP``, ``goal_deg=None``).
    The same ``n`` and ``seed`` give the same trial; ``seed`` is also the trial's ``meta.seed``.
    """
    unknown = set(overrides) - _TRIAL_FIELDS - _META_FIELDS
    if unknown:
        raise TypeError(f"make_trial: unknown overrides {sorted(unknown)}; use Trial or TrialMeta field names")
    rng = np.random.default_rng(seed)
    alpha = np.cumsum(rng.uniform(0.0, 0.5, n))
    alpha_true = alpha + rng.normal(0.0, 0.1, n)
    gripper_cmd = rng.integers(0, 256, n).astype(np.float64)
    gripper_pos = np.clip(gripper_cmd + rng.integers(-3, 4, n), 0, 255).astype(np.float64)
    meta = TrialMeta(
        object_name="toothpaste",
        protocol=Protocol.ANGLE_GOAL,
        source="sim",
        goal_deg=30.0,
        approach_deg=-15.0,
        perturb_deg=0.0,
        phi0_deg=12.5,
        taped=False,
        seed=seed,
        object={"name": "toothpaste", "shape": "box", "length_mm": 190.0, "mass_g": 120.0, "deformable": False},
        config={"sensor": {"noise_n": 0.01}, "objects": ["toothpaste"]},
        events={"loosen_s": 0.5, "close_cmd_s": 1.2, "rest_s": 2.0},
    )
    meta = dataclasses.replace(meta, **{k: v for k, v in overrides.items() if k in _META_FIELDS})
    fields = dict(
        meta=meta,
        t_s=np.arange(n) * DT_S,
        tactile=rng.normal(0.0, 1.0, (n, N_CHANNELS)),
        alpha_deg=alpha,
        omega_deg_s=np.gradient(alpha, DT_S),
        gripper_pos=gripper_pos,
        gripper_cmd=gripper_cmd,
        width_mm=_OPEN_WIDTH_MM - _COUNTS_TO_MM * gripper_pos,
        alpha_cam_deg=alpha_true + rng.normal(0.0, 0.5, n),
        alpha_true_deg=alpha_true,
        omega_true_deg_s=np.gradient(alpha_true, DT_S),
    )
    fields.update({k: v for k, v in overrides.items() if k in _TRIAL_FIELDS})
    return Trial(**fields)


def assert_trials_equal(a: Trial, b: Trial) -> None:
    """Equal metadata and bit-equal arrays (None where either lacks a series)."""
    assert a.meta == b.meta
    for field in dataclasses.fields(Trial):
        if field.name in ("meta", "extra"):
            continue
        x, y = getattr(a, field.name), getattr(b, field.name)
        assert (x is None) == (y is None), f"{field.name}: {x is None=} {y is None=}"
        if x is not None:
            np.testing.assert_array_equal(x, y, err_msg=field.name)
    assert a.extra.keys() == b.extra.keys()
    for name in a.extra:
        np.testing.assert_array_equal(a.extra[name], b.extra[name], err_msg=f"extra {name}")


# The driver's wait for one Modbus answer in the HIL tests (s, wall time; the rig's is 0.1 s): the
# machine's load is not their subject, and on a loaded one a slow answer must not read as a link fault.
HIL_LINK_TIMEOUT_S = 0.5


class ManualClock:
    """A clock that moves only when slept on: real-time loops run at machine-independent speed."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


@pytest.fixture(scope="session")
def pill_earbud_data(tmp_path_factory):
    """A small simulated data set (pill and earbud, 10 trials, seed 3), shared read-only by the CLI tests."""
    from fusion.cli.main import main

    d = tmp_path_factory.mktemp("pill-earbud") / "data"
    assert main(["simulate", "--objects", "pill,earbud", "--trials", "10", "--seed", "3", "--out", str(d),
                 "--no-progress"]) == 0
    return d


@pytest.fixture(scope="session")
def pill_earbud_seqs(pill_earbud_data):
    """``pill_earbud_data`` loaded (read-only)."""
    from fusion.data.sequences import load_sequences

    return load_sequences(pill_earbud_data)


@pytest.fixture(scope="session")
def cal_test_data(tmp_path_factory):
    """Two small simulated data sets of toothpaste and pill, neither the bundled model's training
    data: ``cal`` (8 trials, seed 1), which the maps are fitted on, and ``test`` (4 trials, seed 2:
    each object in each protocol once, the test split's rows are compared, not fitted); shared
    read-only by the calibration and notebook tests. Returns their parent folder."""
    from fusion.cli.main import main

    root = tmp_path_factory.mktemp("cal-test")
    for name, seed, trials in (("cal", 1, 8), ("test", 2, 4)):
        assert main(["simulate", "--objects", "toothpaste,pill", "--trials", str(trials), "--seed", str(seed),
                     "--out", str(root / name), "--no-progress"]) == 0
    return root


@pytest.fixture(scope="session")
def torque_free_model(tmp_path_factory):
    """The bundled model (its network, training record and fusion as fitted) with the fusion's torque
    measurement removed (``ekf.torque`` null): the EKF and the smoother as fitted, less the torque
    ratio's factors, which make the smoother several times slower (a second or more a trial instead
    of about half a second on these short trials). For tests whose subject is not the torque.
    Read-only: copy it into tmp_path before writing to it."""
    from fusion.learned import default_model_path, load, save

    model, info = load(default_model_path())
    assert info.fusion["ekf"]["torque"] is not None  # else this fixture no longer removes anything
    fusion = copy.deepcopy(info.fusion)
    fusion["ekf"]["torque"] = None
    path = tmp_path_factory.mktemp("torque-free") / "model.safetensors"
    return save(model, path, training=info.training, fusion=fusion, recalibration=info.recalibration)


@pytest.fixture
def one_thread():
    """This test's process on one thread, as every worker is, so results can be compared bit for bit."""
    from fusion.learned import threads

    with threads.one_thread():
        yield


def pytest_collection_modifyitems(config, items):
    """Files with slow tests first (keeping each file's order): ``make test`` hands files to its
    workers in this order, and the longest started first finish soonest together."""
    slow = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow)
