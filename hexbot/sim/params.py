"""What a simulated run may vary: floor, supply, servo strength, backlash and where the robot starts.

`SimParams()` is the nominal robot; `SimParams.draw(seed)` a plausible other one, every figure
drawn uniformly within `DRAW_BOUNDS` (docs/simulation.md gives the reasons for each bound), so a
gait tuned in simulation can be tried on many robots that differ as real ones do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from hexbot.errors import HexbotError

N_JOINTS = 18
"""Joints of the hexapod; per-servo figures are drawn for this many unless told otherwise."""


@dataclass(frozen=True)
class Bounds:
    """A closed interval a drawn figure lies in."""

    low: float
    high: float

    def draw(self, rng: np.random.Generator, size: int | None = None):
        value = rng.uniform(self.low, self.high, size)
        return float(value) if size is None else tuple(float(v) for v in value)

    def __contains__(self, value: float) -> bool:
        return self.low <= value <= self.high


@dataclass(frozen=True)
class SimParams:
    """The figures of one simulated robot and its floor.

    floor_friction: sliding friction coefficient of the feet on the floor.
    supply_voltage: V at the servos; stall torque and no-load speed scale with it.
    stall_torque_scale, no_load_speed_scale: each servo's figure over the AX-12A's nominal, one
        number for all servos or one per joint in canonical order (units differ from unit to unit).
    backlash: total play of each servo's gear train, rad (0: none).
    start_x, start_y: m, where the body origin starts on the floor (ENU: x east, y north).
    start_yaw: rad from east, counter-clockwise, the heading the robot starts facing.
    """

    floor_friction: float = 0.9
    supply_voltage: float = 12.0
    stall_torque_scale: float | tuple[float, ...] = 1.0
    no_load_speed_scale: float | tuple[float, ...] = 1.0
    backlash: float = math.radians(0.5)
    start_x: float = 0.0
    start_y: float = 0.0
    start_yaw: float = 0.0

    @classmethod
    def draw(cls, seed: int, n_joints: int = N_JOINTS) -> SimParams:
        """A robot drawn uniformly within DRAW_BOUNDS; the same seed gives the same robot."""
        rng = np.random.default_rng(seed)
        b = DRAW_BOUNDS
        return cls(
            floor_friction=b["floor_friction"].draw(rng),
            supply_voltage=b["supply_voltage"].draw(rng),
            stall_torque_scale=b["stall_torque_scale"].draw(rng, n_joints),
            no_load_speed_scale=b["no_load_speed_scale"].draw(rng, n_joints),
            backlash=b["backlash"].draw(rng),
            start_x=b["start_x"].draw(rng),
            start_y=b["start_y"].draw(rng),
            start_yaw=b["start_yaw"].draw(rng),
        )

    @classmethod
    def for_seed(cls, seed: int, n_joints: int = N_JOINTS) -> SimParams:
        """The world of a run's --seed: 0 is the nominal robot, any other seed a draw."""
        return cls.draw(seed, n_joints) if seed else cls()

    def per_joint(self, name: str, n_joints: int) -> np.ndarray:
        """A per-servo figure (`stall_torque_scale` or `no_load_speed_scale`) as n_joints values."""
        value = getattr(self, name)
        values = np.full(n_joints, float(value)) if isinstance(value, (int, float)) else np.asarray(value, float)
        if values.shape != (n_joints,):
            raise HexbotError(f"sim params: {name} needs one number or {n_joints} (one per joint), "
                              f"got {len(values)}")
        return values

    def validate(self, n_joints: int) -> SimParams:
        """Self, if every figure is physical; a one-line HexbotError naming the first that is not."""
        for field in fields(self):
            if field.name in ("stall_torque_scale", "no_load_speed_scale"):
                values = self.per_joint(field.name, n_joints)
            else:
                values = np.array([getattr(self, field.name)], float)
            if not np.all(np.isfinite(values)):
                raise HexbotError(f"sim params: {field.name} must be finite, got {getattr(self, field.name)!r}")
            if field.name in _POSITIVE and not np.all(values > 0):
                raise HexbotError(f"sim params: {field.name} must be positive, got {getattr(self, field.name)!r}")
        if self.backlash < 0:
            raise HexbotError(f"sim params: backlash must be >= 0 rad, got {self.backlash!r}")
        return self


_POSITIVE = ("floor_friction", "supply_voltage", "stall_torque_scale", "no_load_speed_scale")

DRAW_BOUNDS: dict[str, Bounds] = {
    # Hard plastic or rubber-tipped feet on floors from lino to carpet.
    "floor_friction": Bounds(0.6, 1.2),
    # A 3S LiPo from nearly flat (3.7 V a cell) to full (4.2 V a cell).
    "supply_voltage": Bounds(11.1, 12.6),
    # Unit-to-unit spread and wear of the servos' motors and gears.
    "stall_torque_scale": Bounds(0.85, 1.05),
    "no_load_speed_scale": Bounds(0.9, 1.05),
    # Play of a new (0.2 deg) to a worn (1 deg) AX-12A gear train.
    "backlash": Bounds(math.radians(0.2), math.radians(1.0)),
    # Wherever the robot is put down in front of the camera, roughly facing along the track.
    "start_x": Bounds(-0.05, 0.05),
    "start_y": Bounds(-0.05, 0.05),
    "start_yaw": Bounds(math.radians(-10.0), math.radians(10.0)),
}
"""Where SimParams.draw draws each figure (uniformly); docs/simulation.md says why these."""
