"""How each servo really sits on the fake robot: the one mapping between a servo's angle and the
physical angle of the joint it turns.

The robot description says servo angle = direction * joint angle + offset for every joint, but a
real robot differs: a horn seated a few teeth off shifts the offset, and a servo mounted the other
way round (mirrored) turns the joint backwards. A `Mounting` is the truth the emulator moves by,
so a test can build a robot whose file is wrong by known amounts and check that calibration finds
them, and anything that needs where the joints physically are (body odometry, a test comparing
two robots) asks the same object.

    servo angle = direction * physical joint angle + offset      (per servo, radians)

A mirrored servo negates both the nominal direction and offset: flipped over, the servo's centre
still meets the joint where the nominal mount puts it, and the joint's range stays inside the
servo's travel. A horn offset then adds whole ticks (a horn is off by teeth; the tick is the
servo's own resolution, 0.29 deg).

Light on purpose (no numpy): `hexbot emulate servos` imports it when the CLI builds its parser.
"""

from __future__ import annotations

import random
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from hexbot.drivers import ax12
from hexbot.errors import HexbotError
from hexbot.robot import Robot

MOUNTING_FORMS = "ID:TICKS, ID:mirrored, ID:TICKS:mirrored (comma-separated), or random:SEED"
RANDOM_HORN_TICKS = 40  # random:SEED draws horn offsets in -40..40 ticks (+-11.7 deg) ...
RANDOM_MIRRORED = 3  # ... and mirrors this many servos


@dataclass(frozen=True)
class MountedServo:
    """One servo as built: the joint it turns, and servo angle = direction * joint angle + offset."""

    joint: str  # "<leg>.<segment>"
    direction: int
    offset: float  # rad
    horn_ticks: int = 0  # how far this differs from the nominal mount, for messages
    mirrored: bool = False


@dataclass(frozen=True)
class Mounting:
    """Every servo of the fake robot, by the id it was built with; see the module doc."""

    servos: Mapping[int, MountedServo]
    joint_names: tuple[str, ...]  # canonical order of the robot description

    @classmethod
    def build(cls, robot: Robot, horn_ticks: Mapping[int, int] | None = None,
              mirrored: Iterable[int] = ()) -> Mounting:
        """The robot as its file describes it, then with these horn offsets and mirrored servos."""
        horn_ticks, mirrored = dict(horn_ticks or {}), set(mirrored)
        unknown = sorted((set(horn_ticks) | mirrored) - set(robot.servo_ids))
        if unknown:
            raise HexbotError(f"mounting: servo {unknown[0]} is not in {robot.source}")
        servos = {}
        for joint in robot.joints:
            flip = -1 if joint.servo_id in mirrored else 1
            ticks = horn_ticks.get(joint.servo_id, 0)
            servos[joint.servo_id] = MountedServo(
                joint.name, flip * joint.direction, flip * joint.offset + ticks * ax12.RAD_PER_TICK,
                ticks, joint.servo_id in mirrored)
        return cls(servos, robot.joint_names)

    @classmethod
    def random(cls, robot: Robot, seed: int, max_ticks: int = RANDOM_HORN_TICKS,
               mirrored: int = RANDOM_MIRRORED) -> Mounting:
        """Horn offsets drawn in -max_ticks..max_ticks for every servo, `mirrored` servos flipped."""
        rng = random.Random(seed)
        ticks = {servo_id: rng.randint(-max_ticks, max_ticks) for servo_id in robot.servo_ids}
        return cls.build(robot, ticks, rng.sample(sorted(robot.servo_ids), mirrored))

    def servo_angle(self, servo_id: int, joint_angle: float) -> float:
        """Physical joint angle (rad) -> the angle of the servo that turns it (rad from centre)."""
        servo = self.servos[servo_id]
        return servo.direction * joint_angle + servo.offset

    def joint_angle(self, servo_id: int, servo_angle: float) -> float:
        """A servo's angle (rad from centre) -> the physical angle of its joint (rad)."""
        servo = self.servos[servo_id]
        return (servo_angle - servo.offset) * servo.direction

    def servo_for(self, joint: str) -> int:
        """The id (as built) of the servo that turns this joint."""
        for servo_id, servo in self.servos.items():
            if servo.joint == joint:
                return servo_id
        raise KeyError(joint)

    def joint_angles(self, servo_angles: Mapping[int, float]) -> tuple[float, ...]:
        """Servo angles by id -> physical joint angles in canonical joint order."""
        by_joint = {s.joint: self.joint_angle(i, servo_angles[i]) for i, s in self.servos.items()}
        return tuple(by_joint[name] for name in self.joint_names)

    def describe(self) -> str:
        """'horn offsets 1:+12 3:-7 ..., mirrored 5,9' for a log line."""
        offsets = " ".join(f"{i}:{s.horn_ticks:+d}" for i, s in sorted(self.servos.items()) if s.horn_ticks)
        mirrored = ",".join(str(i) for i, s in sorted(self.servos.items()) if s.mirrored)
        return f"horn offsets {offsets or 'none'}, mirrored {mirrored or 'none'}"


def parse_mounting(spec: str, robot: Robot) -> Mounting:
    """A --mounting spec -> the Mounting, e.g. '3:+25,5:mirrored,9:-12:mirrored' or 'random:7'.

    Raises HexbotError naming the valid forms when the spec is not one of them.
    """
    def fail(why: str) -> HexbotError:
        return HexbotError(f"bad mounting {spec!r}: {why}; valid forms: {MOUNTING_FORMS}")

    if spec.startswith("random:"):
        seed = spec.removeprefix("random:")
        if not seed.lstrip("-").isdigit():
            raise fail(f"seed {seed!r} is not an integer")
        return Mounting.random(robot, int(seed))
    ticks: dict[int, int] = {}
    mirrored: set[int] = set()
    for item in filter(None, (part.strip() for part in spec.split(","))):
        id_text, *rest = item.split(":")
        if not id_text.isdigit() or not rest or len(rest) > 2:
            raise fail(f"item {item!r}")
        servo_id = int(id_text)
        if rest[-1] == "mirrored":
            mirrored.add(servo_id)
            rest = rest[:-1]
        if rest:
            try:
                ticks[servo_id] = int(rest[0])
            except ValueError:
                raise fail(f"horn offset {rest[0]!r} is not a whole number of ticks") from None
    return Mounting.build(robot, ticks, mirrored)
