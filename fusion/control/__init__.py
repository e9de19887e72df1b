"""Grip-controller policies: what the gripper should do given an estimate of (α, ω)."""

from fusion.control.paper_policy import GripAction, PaperController, PaperControllerParams

__all__ = ["GripAction", "PaperController", "PaperControllerParams"]
