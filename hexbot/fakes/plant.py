"""The physical side of the fake robot: where each joint is, and how it moves.

The servo emulator speaks the wire protocol and keeps the control tables; a plant owns the
physics behind them. `KinematicPlant` moves every servo straight toward its goal at its moving
speed, with no inertia, load or gravity. The physics simulation (hexbot.sim.world.SimWorld)
implements the same `Plant`, without touching the emulator or the drivers; it is what the
torque limit, the compliance registers, the load and the voltage are for.

All angles are servo angles in radians from the servo's centre (tick 512), speeds in rad/s,
times in seconds of whatever clock the caller uses (the plant never reads a clock itself).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import NamedTuple, Protocol

from hexbot.drivers import ax12


class JointState(NamedTuple):
    """Where a servo is and how fast it turns (positive = increasing angle), what it carries and
    the supply it runs on."""

    position: float  # rad from the servo centre
    velocity: float  # rad/s
    load: float = 0.0  # output torque over stall torque, -1..1, positive = toward increasing angle
    voltage: float = 12.0  # V at the servo


@dataclass(frozen=True)
class Compliance:
    """An AX-12A's compliance registers (26-29) and punch (48), in their own units.

    Margins and slopes are in position ticks: no torque within the margin of the goal, then torque
    ramping up to full over the slope. Punch, in 1/1023 of max torque, is the least torque the
    motor gets outside the margin. CW is toward decreasing position, CCW toward increasing.
    Defaults are the factory values.
    """

    cw_margin: int = 1
    ccw_margin: int = 1
    cw_slope: int = 32
    ccw_slope: int = 32
    punch: int = 32


class Plant(Protocol):
    """What the servo emulator needs from the physical world."""

    def command(self, servo_id: int, goal: float, speed: float, torque_on: bool, now: float, *,
                torque_limit: float = 1.0, compliance: Compliance = Compliance()) -> None:
        """From `now` on, drive the servo toward `goal` (rad) at `speed` (rad/s, 0 = as fast as
        it can), or let it go limp if `torque_on` is false. `torque_limit` is the torque limit
        register as a fraction of max torque (0..1); a plant without forces may ignore it and
        `compliance`."""

    def state(self, servo_id: int, now: float) -> JointState:
        """The servo's position and velocity at time `now`."""

    def move_by_hand(self, servo_id: int, position: float, now: float) -> None:
        """A person turns the limp servo to `position` (rad); ValueError if it holds torque."""


@dataclass
class _Motion:
    """A servo's last command, and where it stood when the command came."""

    start: float  # position (rad) at `since`
    since: float  # time of the last command
    goal: float
    speed: float  # rad/s actually achieved, > 0
    torque_on: bool

    def at(self, now: float) -> JointState:
        if not self.torque_on:
            return JointState(self.start, 0.0)
        remaining = self.goal - self.start
        travelled = self.speed * max(0.0, now - self.since)
        if travelled >= abs(remaining):
            return JointState(self.goal, 0.0)
        direction = 1.0 if remaining > 0 else -1.0
        return JointState(self.start + direction * travelled, direction * self.speed)


class KinematicPlant:
    """Servos that move at constant speed straight to their goal and stay put without torque.

    Positions are computed from the time of the last command, so nothing runs between reads.
    Every servo starts at rest with torque off, at its centre unless `initial` gives its angle
    (e.g. a robot lying on the floor).
    """

    def __init__(self, servo_ids: Iterable[int], initial: Mapping[int, float] | None = None):
        initial = dict(initial or {})
        unknown = set(initial) - set(servo_ids)
        if unknown:
            raise ValueError(f"initial positions given for servos not in the plant: {sorted(unknown)}")
        self._motions = {
            servo_id: _Motion(initial.get(servo_id, 0.0), 0.0, initial.get(servo_id, 0.0), ax12.NO_LOAD_SPEED, False)
            for servo_id in servo_ids
        }

    def command(self, servo_id: int, goal: float, speed: float, torque_on: bool, now: float, *,
                torque_limit: float = 1.0, compliance: Compliance = Compliance()) -> None:
        """Start a new straight move from wherever the servo is at `now`; with no forces to limit,
        the torque limit and compliance change nothing."""
        if speed < 0:
            raise ValueError(f"speed must be >= 0 rad/s, got {speed}")
        here = self.state(servo_id, now).position
        self._motions[servo_id] = _Motion(here, now, goal, _achieved_speed(speed), torque_on)

    def state(self, servo_id: int, now: float) -> JointState:
        """Position and velocity of the servo at `now`."""
        return self._motions[servo_id].at(now)

    def move_by_hand(self, servo_id: int, position: float, now: float) -> None:
        """The limp servo now stands at `position`; its goal register is left as it was."""
        motion = self._motions[servo_id]
        if motion.torque_on:
            raise ValueError(f"servo {servo_id} holds its position with torque on; it cannot be moved by hand")
        self._motions[servo_id] = _Motion(position, now, motion.goal, motion.speed, False)


def _achieved_speed(speed: float) -> float:
    """An AX-12A cannot beat its no-load speed, and moving speed 0 means 'as fast as you can'."""
    return ax12.NO_LOAD_SPEED if speed == 0 else min(speed, ax12.NO_LOAD_SPEED)
