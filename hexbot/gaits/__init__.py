"""Gaits: what turns time into joint angles. This is the one place gaits are named.

A gait is anything with `joint_names`, `period` and `angles(t)`; the runtime steps it at a fixed rate and
never needs to know which gait it runs. Gaits with heavy dependencies (the TorchScript CPG) are
imported inside make_gait, so running the IK gait never imports torch.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Protocol, runtime_checkable

import numpy as np

from hexbot.errors import HexbotError
from hexbot.robot import Robot

GAITS = ("ik", "cpg")
"""Gait names make_gait accepts: "ik" is the inverse-kinematics tripod gait, "cpg" a learned CPG
(a TorchScript file; setting `model`, default the model shipped with hexbot)."""


@runtime_checkable
class Gait(Protocol):
    """Joint angles as a function of time, in the robot's canonical joint order."""

    joint_names: tuple[str, ...]
    period: float  # s, one gait cycle; what moves with the gait (the fake IMU's sway) takes it from here

    def angles(self, t: float) -> np.ndarray:
        """Joint angles (18,), radians, in the order of joint_names, at time t (s)."""
        ...


def make_gait(name: str, robot: Robot, **params) -> Gait:
    """Build the gait called `name` (one of GAITS) for robot; params are that gait's settings."""
    if name == "ik":
        from hexbot.gaits.tripod import TripodGait, TripodParams

        _check_params(name, TripodParams, params)
        return TripodGait(robot, TripodParams(**params))
    if name == "cpg":
        from hexbot.gaits.cpg_model import make_cpg_gait

        unknown = [key for key in params if key != "model"]
        if unknown:
            raise HexbotError(f"gait 'cpg' has no setting {unknown[0]!r}; its settings are: model")
        return make_cpg_gait(robot, **params)
    raise HexbotError(f"unknown gait {name!r}; choose one of: {', '.join(GAITS)}")


def _check_params(gait: str, params_class: type, params: dict) -> None:
    """Reject a misspelt setting with the list of real ones, rather than a TypeError traceback."""
    known = [field.name for field in fields(params_class)]
    unknown = [key for key in params if key not in known]
    if unknown:
        raise HexbotError(f"gait {gait!r} has no setting {unknown[0]!r}; its settings are: {', '.join(known)}")
