"""Joint angles <-> servo angles, from the per-joint calibration in the robot description.

servo angle (rad from the servo's centre) = direction * joint angle + offset, joint by joint in
canonical order. The driver turns servo angles into ticks; gaits and the runtime see neither.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hexbot.robot import Robot


@dataclass(frozen=True)
class JointMap:
    """The robot file's directions and offsets as arrays in canonical joint order."""

    servo_ids: tuple[int, ...]
    direction: np.ndarray
    offset: np.ndarray

    @classmethod
    def from_robot(cls, robot: Robot) -> JointMap:
        return cls(
            servo_ids=robot.servo_ids,
            direction=np.array([j.direction for j in robot.joints], dtype=float),
            offset=np.array([j.offset for j in robot.joints]),
        )

    def to_servo(self, joint_angles: np.ndarray) -> np.ndarray:
        """Joint angles (rad) -> servo angles (rad from each servo's centre)."""
        return self.direction * joint_angles + self.offset

    def to_joint(self, servo_angles: np.ndarray) -> np.ndarray:
        """Servo angles (rad from centre) -> joint angles (rad)."""
        return (servo_angles - self.offset) * self.direction
