"""The simulator's configuration: one frozen tree, stored in every trial file it writes."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from typing import Any

from fusion.sim.camera import CameraConfig
from fusion.sim.gripper import GripperConfig
from fusion.sim.physics import FrictionConfig
from fusion.sim.tactile import TactileConfig


@dataclasses.dataclass(frozen=True)
class ProtocolConfig:
    """How the simulated experimenter runs a trial.

    The paper gives approach and perturbation as yaw angles without saying how they tilt the object
    about the pivot axis; we take the wrist tilt ψ = ``tilt_per_perturb``·perturbation and the grasp
    angle β = ``tilt_per_approach``·approach, so φ0 = ψ + β spans −45°…+37.5° over the paper's grid.
    Forces are fractions of F_h, the per-jaw force that just holds the object horizontal.
    """

    hold_s: float = 0.5
    settle_s: float = 1.0
    tilt_per_perturb: float = 0.5
    tilt_per_approach: float = 0.5
    grasp_jitter_deg: float = 2.0
    grip_point_jitter_mm: float = 3.0
    friction_jitter: float = 0.05
    hold_margin: float = 1.3  # the hold width grips with this multiple of F_h
    # The experimenter raises the gripper's force setting (rFR) for an object the configured limit cannot
    # hold, to what the hold needs (at most the 2F-85's 235 N), as they set the widths per object. Off by
    # default: the paper's objects and the training ranges need at most the 20 N setting (but 1.5 %).
    force_per_object: bool = False
    rts_open_range: tuple[float, float] = (0.1, 0.5)  # Rotate-To-Stop opens to this share of F_h
    weight_margin: float = 1.15  # Rotate-To-Stop keeps this multiple of the force that carries the weight
    ag_loosen_margin: float = 1.0  # Angle-Goal loosens to this multiple of the force that holds the listed object at φ0
    rest_frames: int = 15  # consecutive still frames that count as "at rest"
    rest_omega_deg_s: float = 2.0  # "still": slower than this
    start_timeout_s: float = 2.0  # Rotate-To-Stop: no rotation by then → invalid trial
    control_timeout_s: float = 8.0  # Angle-Goal: close anyway after this long


@dataclasses.dataclass(frozen=True)
class SimConfig:
    physics_hz: float = 1200.0
    friction: FrictionConfig = FrictionConfig()
    gripper: GripperConfig = GripperConfig()
    tactile: TactileConfig = TactileConfig()
    camera: CameraConfig = CameraConfig()
    protocol: ProtocolConfig = ProtocolConfig()

    def to_json_dict(self) -> dict[str, Any]:
        """Plain JSON types (tuples become lists), so a trial's metadata survives its file unchanged."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def with_settings(self, assignments: Sequence[str]) -> SimConfig:
        """This configuration with ``SECTION.FIELD=VALUE`` assignments applied (``--set`` on the
        command line), e.g. ``gripper.close_path_s=0.3`` or ``physics_hz=2400``; values are JSON."""
        config = self
        for text in assignments:
            key, sep, raw = text.partition("=")
            path = key.strip().split(".")
            if not sep or len(path) > 2:
                raise ValueError(f"--set {text!r}: write SECTION.FIELD=VALUE, e.g. gripper.close_path_s=0.3")
            try:
                value = json.loads(raw)
            except json.JSONDecodeError:
                raise ValueError(f"--set {text!r}: {raw!r} is not a JSON value (a number, true/false or a list)") from None
            config = _replace_path(config, path, value, text)
        return config


def _replace_path(node: Any, path: list[str], value: Any, text: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(node)}
    if path[0] not in fields:
        raise ValueError(f"--set {text!r}: no setting {path[0]!r} in {type(node).__name__}; known: {', '.join(fields)}")
    current = getattr(node, path[0])
    if len(path) == 1:
        if dataclasses.is_dataclass(current):
            raise ValueError(f"--set {text!r}: {path[0]!r} is a section; name one of its fields")
        if isinstance(current, tuple):
            value = tuple(value)
        elif isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if type(value) is not type(current):
            raise ValueError(f"--set {text!r}: {path[0]!r} takes a {type(current).__name__}, got {value!r}")
        return dataclasses.replace(node, **{path[0]: value})
    if not dataclasses.is_dataclass(current):
        raise ValueError(f"--set {text!r}: {path[0]!r} is not a section")
    return dataclasses.replace(node, **{path[0]: _replace_path(current, path[1:], value, text)})
