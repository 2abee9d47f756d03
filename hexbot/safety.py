"""The last word before the motors: every joint target is clamped to its limits and its speed capped.

Gaits may ask for anything; this filter guarantees that what reaches the servos lies inside the
robot description's joint limits and never moves a joint faster than the configured cap, whatever
the gait, the ramp or a glitch upstream asks for.
"""

from __future__ import annotations

import numpy as np

from hexbot.robot import Robot


class SafetyFilter:
    """Clamp joint targets to [lower, upper] and limit each joint to max_speed (rad/s)."""

    def __init__(self, lower: np.ndarray, upper: np.ndarray, max_speed: float, period: float):
        self.lower = lower
        self.upper = upper
        self.max_step = max_speed * period
        self.last: np.ndarray | None = None
        self.clamped_ticks = 0  # ticks on which a limit or the speed cap changed the target

    @classmethod
    def for_robot(cls, robot: Robot, period: float) -> SafetyFilter:
        """The robot file's joint limits and speed cap, for a loop ticking every `period` seconds."""
        return cls(np.array([j.lower for j in robot.joints]), np.array([j.upper for j in robot.joints]),
                   robot.max_joint_speed, period)

    def reset(self, pose: np.ndarray) -> None:
        """Start from the pose the joints are in (clamped to the limits)."""
        self.last = np.clip(pose, self.lower, self.upper)

    def __call__(self, target: np.ndarray) -> np.ndarray:
        safe = np.clip(target, self.lower, self.upper)
        if self.last is not None:
            safe = np.clip(safe, self.last - self.max_step, self.last + self.max_step)
        if not np.array_equal(safe, target):
            self.clamped_ticks += 1
        self.last = safe
        return safe
