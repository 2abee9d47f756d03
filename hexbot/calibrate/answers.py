"""The unattended form of `hexbot calibrate`: every answer of the session from a file or flags.

An answers file (TOML), all keys optional:

    in_reference_pose = true    # the robot stands in the reference pose now (e.g. held by a jig)
    release_torque = false      # may torque be switched off if a servo holds it (the legs go limp)
    directions = "keep"         # keep (the file's) | hand (a person or jig turns each joint) | motion
    move = false                # consent to the small low-torque motions of directions = "motion"
    ranges = "keep"             # keep | hand (each joint is swept by hand for range_seconds)
    hand_timeout_s = 30.0       # how long to wait for each hand motion
    range_seconds = 5.0
    write = false               # write the file without asking

    [moved_positive]            # directions = "motion": what the person watching saw, by joint
    "front_left.coxa" = true

A question the answers do not cover is answered no, so an unattended run never moves, releases
or writes anything it was not told to.
"""

from __future__ import annotations

import time
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Callable

from hexbot.calibrate.reference import POSITIVE_WAY
from hexbot.calibrate.session import CalibrationAborted, Plan
from hexbot.errors import HexbotError
from hexbot.robot import Joint, Robot


@dataclass(frozen=True)
class Answers:
    in_reference_pose: bool = False
    release_torque: bool = False
    directions: str = "keep"
    move: bool = False
    ranges: str = "keep"
    hand_timeout_s: float = 30.0
    range_seconds: float = 5.0
    write: bool = False
    moved_positive: dict[str, bool] = field(default_factory=dict)

    def plan(self) -> Plan:
        return Plan(self.directions, self.ranges, self.hand_timeout_s)


def load_answers(path: Path, robot: Robot) -> Answers:
    """Read and check an answers file; HexbotError naming the file and key on a bad one."""
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise HexbotError(f"{path}: no such answers file") from None
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise HexbotError(f"{path}: cannot read the answers: {e}") from None
    kinds = {f.name: f.type for f in fields(Answers)}
    values = {}
    for key, value in data.items():
        if key not in kinds:
            raise HexbotError(f"{path}: {key}: unknown answer; known: {', '.join(kinds)}")
        expected = {"bool": bool, "str": str, "float": (int, float)}.get(kinds[key], dict)
        if not isinstance(value, expected) or (expected != bool and isinstance(value, bool)):
            raise HexbotError(f"{path}: {key}: must be a {kinds[key]}, got {value!r}")
        values[key] = value
    for joint, seen in values.get("moved_positive", {}).items():
        if joint not in robot.joint_names:
            raise HexbotError(f"{path}: moved_positive.{joint}: no such joint in {robot.source}")
        if not isinstance(seen, bool):
            raise HexbotError(f"{path}: moved_positive.{joint}: must be true or false, got {seen!r}")
    answers = Answers(**values)
    try:
        answers.plan()
    except HexbotError as e:
        raise HexbotError(f"{path}: {e}") from None
    return answers


class ScriptedOperator:
    """Answers the session's questions from `answers`; tells what it waits for through `say`."""

    def __init__(self, answers: Answers, say: Callable[[str], None] = print):
        self.answers = answers
        self.say = say
        self._sweep_end = 0.0

    def consent(self, step: str, question: str) -> bool:
        agreed = {"move": self.answers.move, "release_torque": self.answers.release_torque,
                  "write": self.answers.write}[step]
        self.say(f"{question} {'yes' if agreed else 'no'} (answers)")
        return agreed

    def pose_reference(self) -> None:
        if not self.answers.in_reference_pose:
            raise CalibrationAborted("the answers do not say the robot stands in the reference pose "
                                     "(in_reference_pose = true)")

    def move_by_hand(self, joint: Joint) -> None:
        self.say(f"waiting up to {self.answers.hand_timeout_s:g} s for {joint.name} to be turned "
                 f"{POSITIVE_WAY[joint.segment]}")

    def saw_positive(self, joint: Joint) -> bool:
        try:
            return self.answers.moved_positive[joint.name]
        except KeyError:
            raise CalibrationAborted(f"the answers do not say which way {joint.name} moved "
                                     f"(moved_positive.\"{joint.name}\")") from None

    def sweep_by_hand(self, joint: Joint) -> None:
        self.say(f"recording {joint.name} for {self.answers.range_seconds:g} s: sweep it through its range")
        self._sweep_end = time.monotonic() + self.answers.range_seconds

    def sweep_done(self, joint: Joint) -> bool:
        return time.monotonic() >= self._sweep_end

    def note(self, message: str) -> None:
        self.say(message)
