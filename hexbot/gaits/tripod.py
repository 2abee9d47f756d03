"""The inverse-kinematics tripod gait: the reference gait the CPG learns from.

Two tripods of three legs alternate with duty factor 0.5: while one supports the body, the other
swings forward, so three feet are always on the ground. Each foot follows the same closed path
around its neutral point (`foot_reach` out from its coxa mount, `stance_height` below the body):

    stance (first half of its cycle): straight backward along -x on the ground, constant speed;
    swing (second half): straight forward along +x at constant speed, lifted on a triangle that
                         peaks at `step_height` at mid-swing.

The path is a target in the body frame; joint angles come from body_ik.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, fields

import numpy as np

from hexbot.errors import HexbotError
from hexbot.kinematics import body_ik, standing_feet
from hexbot.robot import Robot

TRIPODS = (
    ("front_left", "middle_right", "rear_left"),
    ("front_right", "middle_left", "rear_right"),
)
"""The two tripods; the first starts its stance at t = 0, the second half a period later."""


@dataclass(frozen=True)
class TripodParams:
    """Shape and timing of the tripod gait; lengths in metres, period in seconds."""

    step_length: float = 0.08  # distance a foot travels along x in one stance (and one swing)
    step_height: float = 0.03  # peak lift of a swinging foot above the ground
    period: float = 0.94  # one full cycle of a leg; the paper's 5 cycles in 4.7 s
    stance_height: float = 0.10  # height of the body origin above the feet
    foot_reach: float = 0.13  # horizontal distance of a neutral foot from its coxa mount

    def __post_init__(self):
        for field in fields(self):
            value = getattr(self, field.name)
            # bool is a numbers.Real too, but step_length=True is a typo, not a length.
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) or value <= 0:
                raise HexbotError(f"tripod gait: {field.name} must be a positive number, got {value!r}")
        if self.step_height >= self.stance_height:
            raise HexbotError(f"tripod gait: step_height ({self.step_height:g} m) must be below stance_height "
                              f"({self.stance_height:g} m), or the swinging feet would rise to the body")

    @property
    def speed(self) -> float:
        """Forward speed of the body, m/s: a stance lasts half a period and moves one step length."""
        return self.step_length / (self.period / 2)


class TripodGait:
    """The tripod gait of a hexapod as body-frame foot targets and joint angles over time."""

    def __init__(self, robot: Robot, params: TripodParams = TripodParams()):
        self.robot = robot
        self.params = params
        self.period = params.period
        self.joint_names = robot.joint_names
        # The middle of every step, (6, 3) in the body frame.
        self.neutral = standing_feet(robot, params.foot_reach, params.stance_height)
        self._phase_offsets = _phase_offsets(robot)
        self._check_one_cycle()

    def feet(self, t: float) -> np.ndarray:
        """Body-frame foot targets (6, 3) at time t (s), rows in robot.legs order."""
        feet = self.neutral.copy()
        for i, offset in enumerate(self._phase_offsets):
            forward, lift = self._step(_phase(t / self.period - offset))
            feet[i, 0] += forward
            feet[i, 2] += lift
        return feet

    @property
    def limits(self):
        from hexbot.command import CommandLimits, neutral_xy
        return CommandLimits(self.params.speed, neutral_xy(self.neutral), (-0.02, 0.02), 0.14)

    @property
    def default_command(self):
        from hexbot.command import Command
        return Command(vx=self.params.speed)

    def start(self, command) -> np.ndarray:
        self._t = 0.0
        return self.angles(0.0)

    def step(self, dt: float, command) -> np.ndarray:
        self._t += dt
        return self.angles(self._t)

    def angles(self, t: float) -> np.ndarray:
        """Joint angles (18,), radians, canonical order (self.joint_names), at time t (s)."""
        return body_ik(self.robot, self.feet(t))

    def _check_one_cycle(self, samples: int = 200) -> None:
        """Fail at construction, not mid-step on the robot, if some pose is out of reach or limits."""
        for k in range(samples):
            angles = self.angles(k * self.period / samples)  # raises UnreachableError
            for joint, angle in zip(self.robot.joints, angles):
                if not joint.lower - 1e-9 <= angle <= joint.upper + 1e-9:
                    raise HexbotError(
                        f"tripod gait: {joint.name} would reach {math.degrees(angle):.1f} deg, outside "
                        f"its limits [{math.degrees(joint.lower):.0f}, {math.degrees(joint.upper):.0f}] "
                        f"in {self.robot.source}; use a shorter step or another stance")

    def _step(self, phase: float) -> tuple[float, float]:
        """Forward offset from the neutral point and lift above the ground at a leg phase in [0, 1)."""
        half = self.params.step_length / 2
        if phase < 0.5:
            return half - self.params.step_length * (phase / 0.5), 0.0
        swing = (phase - 0.5) / 0.5  # 0 at lift-off, 1 at touch-down
        return -half + self.params.step_length * swing, self.params.step_height * (1.0 - abs(2.0 * swing - 1.0))


def _phase(cycles: float) -> float:
    """The fractional part of a cycle count, in [0, 1)."""
    phase = cycles % 1.0
    # A tiny negative count rounds up to exactly 1.0, which is the same instant as 0.0.
    return 0.0 if phase >= 1.0 else phase


def _phase_offsets(robot: Robot) -> tuple[float, ...]:
    """The phase delay (0 or 0.5 cycle) of every leg in robot.legs order; checks the legs first."""
    offsets = {name: 0.5 * k for k, tripod in enumerate(TRIPODS) for name in tripod}
    names = [leg.name for leg in robot.legs]
    missing = [name for name in offsets if name not in names]
    extra = [name for name in names if name not in offsets]
    if missing or extra:
        problem = f"lacks {', '.join(missing)}" if missing else f"has legs it cannot move: {', '.join(extra)}"
        raise HexbotError(f"the tripod gait needs exactly the legs {', '.join(offsets)}; "
                          f"robot {robot.name!r} ({robot.source}) {problem}")
    return tuple(offsets[name] for name in names)
