"""The grip monitor: held while the starting grip is unchanged and no slip shows, or in the starting
hold while the pads' torque stays in its still band; the band's fit; and, against the simulator's
truth, never a moving object held."""

from __future__ import annotations

import itertools

import numpy as np

from fusion.data.channels import N_CHANNELS, global_index
from fusion.data.sequences import TrialSequence
from fusion.data.trial import Protocol
from fusion.fused import FusionParams
from fusion.grip_monitor import STILL_LABEL_DEG, GripMonitor, held_frames, still_hold_torque_spread
from fusion.learned import load
from fusion.learned.checkpoint import default_model_path
from fusion.sim import select_objects, simulate_trial
from fusion.sim.protocols import TrialSpec
from fusion.studies.out_of_range import draw_objects


def test_grip_monitor_holds_while_the_starting_grip_does_and_no_slip_shows():
    mon = GripMonitor()
    assert [mon.update(gripper_cmd=100, normal_n=n) for n in (5.0, 4.9, 5.1)] == [False, True, True]  # force noise
    assert not mon.update(gripper_cmd=99, normal_n=5.0)  # opened
    assert [mon.update(gripper_cmd=255, normal_n=n) for n in (4.0, 5.0, 6.0)] == [False, True, True]  # loose, re-closed
    slipping = GripMonitor()
    frames = [(5.0, [0.0, 0.0]), (5.01, [0.0, 0.0]),  # held
              (4.99, [0.0, 0.7]), (4.99, [0.0, 0.7]), (5.02, [np.nan] * 2), (5.0, [0.0, 0.75]),  # incipient slip
              (5.01, [0.0, 0.75])]  # held again
    verdicts = [slipping.update(gripper_cmd=100, normal_n=n, friction=np.array(f)) for n, f in frames]
    assert verdicts == [False, True, False, False, False, False, True]  # a repeat or a dropped frame says nothing new


def _verdicts(monitor: GripMonitor, torques, commands=None) -> list[bool]:
    """Frames whose friction estimates change every frame (incipient slip throughout)."""
    commands = [100] * len(torques) if commands is None else commands
    return [monitor.update(gripper_cmd=c, normal_n=5.0 + 0.01 * k, friction=np.array([0.5 + 0.01 * k, 0.5]),
                           torque_nmm=q) for k, (c, q) in enumerate(zip(commands, torques))]


def test_a_steady_starting_hold_is_held_through_incipient_slip_until_its_torque_leaves_the_band():
    steady = [20.0, 21.0, 19.2, 20.9, 20.0]
    assert _verdicts(GripMonitor(), steady) == [False] * 5  # the friction verdict alone: slipping
    assert _verdicts(GripMonitor(1.0), steady) == [False, True, True, True, True]
    # the torque leaves the band (a slide starts): not held from then on, back in the band or not
    assert _verdicts(GripMonitor(1.0), [20.0, 20.5, 23.0, 20.0, 20.0]) == [False, True, False, False, False]
    # a torque not known ends the test too
    assert _verdicts(GripMonitor(1.0), [20.0, np.nan, 20.0]) == [False, False, False]
    # once the command has changed, the friction estimates decide alone, even back at the start
    assert _verdicts(GripMonitor(1.0), [20.0] * 4, commands=[100, 100, 99, 100]) == [False, True, False, False]


def _hold_trial(torques, alpha_deg, hold: int):
    """(commands, frames, labels) of a trial whose command changes after ``hold`` frames, with the
    pads' torque (sensor 0's gtZ; sensor 1's 0) and labels as given."""
    frames = np.zeros((len(torques), N_CHANNELS))
    frames[:, global_index(0, "gtZ")] = torques
    return np.r_[np.full(hold, 200.0), np.full(len(torques) - hold, 190.0)], frames, np.asarray(alpha_deg, dtype=float)


def test_the_still_band_is_the_largest_spread_of_the_holds_that_did_not_move():
    rng = np.random.default_rng(0)
    still_a = _hold_trial(30.0 + rng.normal(0.0, 0.3, 40), rng.normal(0.0, 0.2, 40), hold=30)
    still_b = _hold_trial(np.r_[10.0, 11.5, 9.0, np.full(37, 12.0)], np.zeros(40), hold=3)  # spread 1.5 in its hold
    moved = _hold_trial(np.linspace(30.0, 10.0, 40), np.linspace(0.0, 3.0 * STILL_LABEL_DEG, 40), hold=30)
    torque_a = still_a[1][:30, global_index(0, "gtZ")]
    assert still_hold_torque_spread([still_a, still_b, moved]) == max(np.abs(torque_a - torque_a[0]).max(), 1.5)
    assert still_hold_torque_spread([moved]) is None


def test_the_grip_monitor_never_holds_a_moving_object_in_simulated_pivots():
    """Against the simulator's truth, both protocols, objects light and heavy, and out-of-range ones
    that slip in their starting hold: every frame the monitor calls held, with the bundled model's
    still band or without it, is of an object turning slower than 1 °/s; and with the band the
    in-range objects' starting holds are held throughout, incipient slip or not."""
    band = FusionParams.from_checkpoint(load(default_model_path())[1]).ekf.still_torque_nmm
    assert band is not None
    slipping_in_hold = [o for o in draw_objects(n=100, seed=2) if o.name in ("oor2_0029", "oor2_0080")]
    objects = [*select_objects("shampoo,magnet,spray1,spray2"), *slipping_in_hold]
    specs = [TrialSpec(obj=o, protocol=p, approach_deg=a, perturb_deg=0.0, taped=False, seed=i, goal_deg=45.0)
             for i, (o, p, a) in enumerate(itertools.product(objects, (Protocol.ROTATE_TO_STOP, Protocol.ANGLE_GOAL),
                                                             (-30.0, 30.0)))]
    exempted, moved_in_hold = 0, 0
    for spec in specs:
        seq = TrialSequence.from_trial(simulate_trial(spec).trial, spec.obj.name)
        frames = seq.frames.astype(np.float64)
        unbanded, banded = held_frames(seq.gripper_cmd, frames), held_frames(seq.gripper_cmd, frames, band)
        for held in (unbanded, banded):
            assert np.all(np.abs(seq.omega_true_deg_s[held]) < 1.0), spec
        changed = np.flatnonzero(seq.gripper_cmd != seq.gripper_cmd[0])
        hold = slice(1, int(changed[0]) if len(changed) else seq.frames.shape[0])
        if spec.obj in slipping_in_hold:
            moved_in_hold += np.abs(seq.alpha_true_deg[hold]).max() > 1.0
        else:
            assert banded[hold].all(), spec
            exempted += not unbanded[hold].all()
    assert exempted > 0 and moved_in_hold > 0  # the band was needed, and was tested against slips
