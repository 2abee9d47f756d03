"""The reference pose of a calibration, and which way each joint turns positive.

Light on purpose (no numpy, no driver): the servo emulator imports it to start a fake robot in
this pose. docs/calibration.md draws the pose.

The reference pose, joint angles in the conventions of the robot description:

    coxa   0 deg   the leg points straight out along its mount direction;
    femur  0 deg   the femur is horizontal;
    tibia -90 deg  the tibia hangs straight down, at a right angle to the femur.

With the body on a stand, every leg free, a set square against femur and tibia is all it takes.
"""

from __future__ import annotations

import math

REFERENCE_DEG = {"coxa": 0.0, "femur": 0.0, "tibia": -90.0}
"""Joint angle of each segment in the reference pose, degrees."""

POSITIVE_WAY = {
    "coxa": "counter-clockwise seen from above (a left leg swings back, a right leg forward)",
    "femur": "up (the knee rises)",
    "tibia": "outward (the foot swings away from the body, unfolding the leg)",
}
"""Which way a joint moves when its angle grows, in words a person at the robot can follow."""


def reference_angle(segment: str) -> float:
    """The segment's joint angle in the reference pose, radians."""
    return math.radians(REFERENCE_DEG[segment])
