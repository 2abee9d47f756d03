"""The hardware boundary: what the runtime drives, in joint terms and SI units.

The runtime never sees a servo register, a tick or a serial port. It talks to a `Hardware`: the
robot's 18 joints in the canonical order of the robot description, angles in radians, speeds in
rad/s. Once a run, it reads the present pose, caps the joints' speed and switches torque on;
then one `cycle()` a tick sends every goal and returns the feedback read this tick; at the end it
switches torque off and is told which joints could not confirm it (moteus's "build the commands,
then one cycle() a tick does all the I/O" is the model).

Implementations:
- `hexbot.hardware.ax12_joints.Ax12Joints`: AX-12A servos on a serial bus (a USB adapter, or a
  pseudo-terminal served by one of hexbot's emulators: the fakes stay at the wire);
- tests use an in-process fake of this protocol (tests/fake_hardware.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np

ALARMS = frozenset({"input_voltage", "overheating", "overload"})
"""Named states of a servo in trouble: a reply that flags one of them is not a clean reply."""


@dataclass(frozen=True)
class JointFeedback:
    """One joint's state as its servo reported it, in joint terms (calibration applied)."""

    position: float  # rad, joint angle
    speed: float  # rad/s, positive toward increasing joint angle
    load: float  # signed fraction of the servo's max torque, positive toward increasing joint angle
    voltage: float  # V, the servo's supply
    temperature: float  # degrees C
    flags: tuple[str, ...] = ()  # named states the servo flagged, e.g. ("overload",); see ALARMS


@dataclass(frozen=True)
class JointRead:
    """One feedback read of a tick: the joint's feedback, or how the read failed."""

    servo_id: int
    feedback: JointFeedback | None
    failure: str | None = None  # "silent" (no reply) or "corrupt" (broken replies) when feedback is None

    @property
    def alarms(self) -> tuple[str, ...]:
        """The ALARMS the servo flagged in this read (none when it did not answer)."""
        return tuple(f for f in self.feedback.flags if f in ALARMS) if self.feedback else ()


class Hardware(Protocol):
    """The robot's joints as the runtime drives them. Arrays are (18,), canonical joint order."""

    def read_pose(self) -> np.ndarray:
        """Every joint's present angle (rad). Raises HexbotError naming the joints that did not answer."""
        ...

    def set_speed_cap(self, speed: float) -> None:
        """Limit every joint to `speed` rad/s in the servos themselves, behind the runtime's own cap."""
        ...

    def enable_torque(self, hold: np.ndarray) -> None:
        """Make every joint hold `hold` (rad), then switch its torque on, each one confirmed.

        Holding first matters: a servo keeps its last goal while limp, and one turned by hand
        since would jump back to it as torque comes on.
        """
        ...

    def cycle(self, goals: np.ndarray) -> Sequence[JointRead]:
        """Send every joint its goal (rad) and return the feedback read this tick (some joints, or all)."""
        ...

    def disable_torque(self) -> list[int]:
        """Switch every joint's torque off, on every exit path; returns the servo ids that did not
        confirm it (empty when all did). Never raises for a lost bus: it reports all unconfirmed."""
        ...
