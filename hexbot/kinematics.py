"""Forward and inverse kinematics of the 3-DOF legs, in the body frame.

Conventions are those of the robot description (calibration/phantomx.toml): body frame x forward,
y left, z up; every coxa axis is vertical and sits at its mount (x, y) in the body's z = 0 plane.

    coxa  - yaw about the mount's z axis, 0 along the mount's yaw;
    femur - pitch, 0 horizontal, positive lifts the knee;
    tibia - angle relative to the femur, 0 in line, negative folds the foot down.

So a leg lives in the vertical plane through its coxa axis at heading yaw + coxa. In that plane,
with r the horizontal distance of the foot from the coxa axis and z its height:

    r = coxa + femur * cos(femur_angle) + tibia * cos(femur_angle + tibia_angle)
    z =        femur * sin(femur_angle) + tibia * sin(femur_angle + tibia_angle)

The inverse picks the knee-up solution (tibia angle <= 0: femur up, tibia down), the PhantomX
posture. It runs at 50 Hz on a small computer, so the per-leg solver is plain `math` on floats;
numpy is only used at the edges, for the arrays callers pass around.
"""

from __future__ import annotations

import math

import numpy as np

from hexbot.errors import UnreachableError
from hexbot.robot import Geometry, Leg, Robot

_TOLERANCE = 1e-9
"""Metres of slack on the reach limits, so a pose that leg_fk produced at full stretch or full fold
still solves after rounding."""


def leg_fk(geometry: Geometry, leg: Leg, angles) -> np.ndarray:
    """Foot position (3,) in the body frame for joint angles (coxa, femur, tibia) in radians."""
    coxa, femur, tibia = (float(a) for a in angles)
    heading = leg.yaw + coxa
    r = geometry.coxa + geometry.femur * math.cos(femur) + geometry.tibia * math.cos(femur + tibia)
    z = geometry.femur * math.sin(femur) + geometry.tibia * math.sin(femur + tibia)
    return np.array([leg.x + r * math.cos(heading), leg.y + r * math.sin(heading), z])


def leg_ik(geometry: Geometry, leg: Leg, foot) -> np.ndarray:
    """Joint angles (3,) (coxa, femur, tibia), radians, that put the foot at a body-frame point.

    Returns the knee-up solution. Raises UnreachableError, naming the leg, the target and the
    reason, when the target is too far from or too close to the femur axis, or lies at or behind
    the coxa axis (reaching it would need the leg to flip over).
    """
    x, y, z = (float(v) for v in foot)
    return np.array(_solve(geometry, leg, x, y, z))


def leg_ik_many(geometry: Geometry, leg: Leg, feet) -> np.ndarray:
    """Joint angles (n, 3) for many body-frame foot targets (n, 3) at once, NaN rows where a target
    is out of reach (the same rules and knee-up solution as leg_ik, in numpy): for checking a
    whole range of motion at construction, not for the 50 Hz path."""
    feet = np.asarray(feet, dtype=np.float64).reshape(-1, 3)
    dx, dy, z = feet[:, 0] - leg.x, feet[:, 1] - leg.y, feet[:, 2]
    ahead = dx * math.cos(leg.yaw) + dy * math.sin(leg.yaw)
    coxa = np.remainder(np.arctan2(dy, dx) - leg.yaw + math.pi, math.tau) - math.pi
    u = np.hypot(dx, dy) - geometry.coxa
    d = np.hypot(u, z)
    femur_len, tibia_len = geometry.femur, geometry.tibia
    reachable = (ahead > 0.0) & (d <= femur_len + tibia_len + _TOLERANCE) & (d >= abs(femur_len - tibia_len) - _TOLERANCE)
    cos_tibia = (d * d - femur_len * femur_len - tibia_len * tibia_len) / (2.0 * femur_len * tibia_len)
    tibia = -np.arccos(np.clip(cos_tibia, -1.0, 1.0))
    femur = np.arctan2(z, u) - np.arctan2(tibia_len * np.sin(tibia), femur_len + tibia_len * np.cos(tibia))
    femur = np.remainder(femur + math.pi, math.tau) - math.pi
    angles = np.stack([coxa, femur, tibia], axis=1)
    angles[~reachable] = np.nan
    return angles


def body_fk(robot: Robot, angles) -> np.ndarray:
    """Feet (n_legs, 3) in the body frame for joint angles (3 * n_legs,) in canonical order."""
    angles = np.asarray(angles, dtype=np.float64)
    _check_shape("angles", angles, (3 * len(robot.legs),))
    return np.array([leg_fk(robot.geometry, leg, angles[3 * i:3 * i + 3]) for i, leg in enumerate(robot.legs)])


def body_ik(robot: Robot, feet) -> np.ndarray:
    """Joint angles (3 * n_legs,) in canonical order (robot.joints) for feet (n_legs, 3).

    Row i of feet is the target of robot.legs[i]; raises UnreachableError for the first leg
    that cannot reach its target.
    """
    feet = np.asarray(feet, dtype=np.float64)
    _check_shape("feet", feet, (len(robot.legs), 3))
    angles: list[float] = []
    # tolist() hands the solver Python floats, several times faster than indexing numpy scalars.
    for leg, (x, y, z) in zip(robot.legs, feet.tolist()):
        angles.extend(_solve(robot.geometry, leg, x, y, z))
    return np.array(angles)


def standing_feet(robot: Robot, reach: float, height: float) -> np.ndarray:
    """Feet (n_legs, 3): each `reach` m out from its coxa mount along the mount yaw, at z = -height."""
    return np.array([
        [leg.x + reach * math.cos(leg.yaw), leg.y + reach * math.sin(leg.yaw), -height]
        for leg in robot.legs
    ])


def rest_pose(robot: Robot) -> np.ndarray:
    """Joint angles (3 * n_legs,) of the rest pose of the robot description (sitting, feet down)."""
    return body_ik(robot, standing_feet(robot, robot.rest.foot_reach, robot.rest.body_height))


def _solve(geometry: Geometry, leg: Leg, x: float, y: float, z: float) -> tuple[float, float, float]:
    """The knee-up (coxa, femur, tibia) for a body-frame foot target; the hot path of body_ik."""
    dx, dy = x - leg.x, y - leg.y
    # Distance of the target in front of the coxa axis, along the mount direction: the coxa can
    # only turn the leg within +-90 deg of it without folding the leg back under itself.
    ahead = dx * math.cos(leg.yaw) + dy * math.sin(leg.yaw)
    if ahead <= 0.0:
        raise _unreachable(leg, x, y, z, f"it lies at or behind the coxa axis ({abs(ahead) * 1e3:.1f} mm back "
                                         "along the mount direction); the leg would have to flip")
    coxa = math.remainder(math.atan2(dy, dx) - leg.yaw, math.tau)

    # Work in the leg plane, from the femur axis: u outward, z up.
    u = math.hypot(dx, dy) - geometry.coxa
    d = math.hypot(u, z)
    femur_len, tibia_len = geometry.femur, geometry.tibia
    longest, shortest = femur_len + tibia_len, abs(femur_len - tibia_len)
    if d > longest + _TOLERANCE:
        raise _unreachable(leg, x, y, z, f"it needs {d * 1e3:.1f} mm from the femur axis, "
                                         f"the leg reaches {longest * 1e3:.1f} mm")
    if d < shortest - _TOLERANCE:
        raise _unreachable(leg, x, y, z, f"it needs {d * 1e3:.1f} mm from the femur axis, "
                                         f"the leg folds no closer than {shortest * 1e3:.1f} mm")

    # Law of cosines for the knee; the clamp absorbs rounding within the tolerance above.
    cos_tibia = (d * d - femur_len * femur_len - tibia_len * tibia_len) / (2.0 * femur_len * tibia_len)
    tibia = -math.acos(max(-1.0, min(1.0, cos_tibia)))  # negative: knee up, foot folded down
    # The femur points at the target, raised by the angle the folded tibia opens at the femur axis.
    femur = math.atan2(z, u) - math.atan2(tibia_len * math.sin(tibia), femur_len + tibia_len * math.cos(tibia))
    return coxa, math.remainder(femur, math.tau), tibia


def _unreachable(leg: Leg, x: float, y: float, z: float, why: str) -> UnreachableError:
    return UnreachableError(f"{leg.name} cannot reach foot target "
                            f"({x * 1e3:.1f}, {y * 1e3:.1f}, {z * 1e3:.1f}) mm: {why}")


def _check_shape(name: str, array: np.ndarray, shape: tuple[int, ...]) -> None:
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
