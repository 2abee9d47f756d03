"""`hexbot calibrate --check`: does the robot match its description? Reads only, writes nothing.

Per joint: its servo answers at its ID (and only one does), is an AX-12A, has the EEPROM settings
the runtime expects (hexbot.calibrate.eeprom), and stands within its joint limits. With
`reference=True` the robot stands in the reference pose, and every joint must read its reference
angle. Servos on the bus that the file does not know are listed too (a wrong ID).

What tells a swapped pair of servos (two servos each at the other's place): the EEPROM angle
limits travel with the servo, so after `servo setup` a servo at the wrong joint carries another
joint's limits; in the reference pose, a swapped servo reads what the other joint should read.
Two servos of joints with the same limits and horns that happen to read alike cannot be told
apart by reading; the hand motion of `hexbot calibrate --directions hand` catches those.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from hexbot.calibrate import eeprom
from hexbot.calibrate.reference import reference_angle
from hexbot.drivers import ax12
from hexbot.errors import ServoCorrupt, ServoTimeout
from hexbot.robot import Joint, Robot

POSE_TOLERANCE = math.radians(2.0)  # a joint this far from the reference pose (or its limits) is off


@dataclass
class Verdict:
    """One joint's check: `problems` is empty when it matches."""

    joint: Joint
    angle: float | None = None  # present joint angle (rad) through the file's calibration
    problems: list[str] = field(default_factory=list)
    servo_angle: float | None = None  # present servo angle (rad), for telling swaps
    limits: tuple[int, int] | None = None  # CW and CCW angle limits in its EEPROM, ticks

    @property
    def ok(self) -> bool:
        return not self.problems

    def row(self) -> str:
        where = "-" if self.angle is None else f"{math.degrees(self.angle) + 0.0:+7.1f} deg"
        verdict = "ok" if self.ok else "MISMATCH: " + "; ".join(self.problems)
        return f"{self.joint.name:<20} id {self.joint.servo_id:3d}  {where:>11}  {verdict}"


@dataclass
class CheckReport:
    verdicts: list[Verdict]
    strangers: list[str]  # servos on the bus the file does not list, as sentences

    @property
    def ok(self) -> bool:
        return all(v.ok for v in self.verdicts) and not self.strangers

    def lines(self) -> list[str]:
        bad = sum(not v.ok for v in self.verdicts)
        verdict = "robot matches the file" if self.ok else f"{bad} of {len(self.verdicts)} joints do not match"
        return [v.row() for v in self.verdicts] + self.strangers + [verdict]


def check_robot(bus, robot: Robot, reference: bool = False, scan: range | None = range(0, ax12.MAX_ID + 1)) -> CheckReport:
    """Compare the robot on `bus` with its description; `scan` (None: skip) finds strangers."""
    verdicts = [_check_joint(bus, robot, joint, reference) for joint in robot.joints]
    _tell_swapped_limits(robot, verdicts)
    if reference:
        _tell_swapped_pose(verdicts)
    strangers = []
    if scan is not None:
        for info in bus.scan(i for i in scan if i not in robot.servo_ids):
            strangers.append(f"servo {info.servo_id} (model {info.model}) answers but is not in {robot.source}: "
                             f"a wrong ID? give it its joint's with 'hexbot servo set-id --port {bus.port} "
                             f"{info.servo_id} NEW'")
    return CheckReport(verdicts, strangers)


def _check_joint(bus, robot: Robot, joint: Joint, reference: bool) -> Verdict:
    verdict = Verdict(joint)
    try:
        info = bus.ping(joint.servo_id)
    except ServoTimeout:
        verdict.problems.append("no servo answers to this ID")
        return verdict
    except ServoCorrupt:
        verdict.problems.append("garbled answers: more than one servo has this ID?")
        return verdict
    if info.model != ax12.MODEL_NUMBER:
        verdict.problems.append(f"model {info.model}, not an AX-12A ({ax12.MODEL_NUMBER})")
    want = {**eeprom.expected(joint), "baud_rate": eeprom.baud_register(robot.baudrate)}
    have = {register: bus.read_register(joint.servo_id, register) for register in want}
    for register, value in want.items():
        if register in ("cw_angle_limit", "ccw_angle_limit"):
            continue
        if have[register] != value:
            verdict.problems.append(f"{register.replace('_', ' ')} {have[register]}, want {value} "
                                    "('hexbot servo setup' writes it)")
    verdict.limits = limits = (have["cw_angle_limit"], have["ccw_angle_limit"])
    if limits != eeprom.angle_limits(joint):
        verdict.problems.append(f"angle limits {limits[0]}..{limits[1]}, want "
                                f"{'..'.join(map(str, eeprom.angle_limits(joint)))} ('hexbot servo setup' writes them)")
    verdict.servo_angle = ax12.ticks_to_angle(bus.read_register(joint.servo_id, "present_position"))
    verdict.angle = (verdict.servo_angle - joint.offset) * joint.direction
    if reference:
        want_angle = reference_angle(joint.segment)
        if abs(verdict.angle - want_angle) > POSE_TOLERANCE:
            verdict.problems.append(f"reads {math.degrees(verdict.angle):+.1f} deg in the reference pose, "
                                    f"want {math.degrees(want_angle):+.0f}")
    elif not joint.lower - POSE_TOLERANCE <= verdict.angle <= joint.upper + POSE_TOLERANCE:
        verdict.problems.append(f"stands at {math.degrees(verdict.angle):+.1f} deg, outside its limits "
                                f"[{math.degrees(joint.lower):g}, {math.degrees(joint.upper):g}]")
    return verdict


def _tell_swapped_limits(robot: Robot, verdicts: list[Verdict]) -> None:
    """A servo whose EEPROM limits are those of one other joint was set up there: name it. Of
    several joints with those limits, the one holding this joint's limits is its swap partner."""
    holding = {v.joint.name: v.limits for v in verdicts}
    for verdict in verdicts:
        if verdict.limits is None or verdict.limits == eeprom.angle_limits(verdict.joint):
            continue
        owners = [j for j in robot.joints if eeprom.angle_limits(j) == verdict.limits]
        if len(owners) > 1:
            owners = [j for j in owners if holding[j.name] == eeprom.angle_limits(verdict.joint)]
        if len(owners) == 1:
            other = owners[0]
            verdict.problems.append(f"its angle limits are {other.name}'s (servo {other.servo_id}): swapped with it?")


def _tell_swapped_pose(verdicts: list[Verdict]) -> None:
    """In the reference pose, two joints off by each reading what the other should: swapped."""
    off = [v for v in verdicts if v.servo_angle is not None and any("reference pose" in p for p in v.problems)]
    for a in off:
        for b in off:
            if a is not b and abs(_reference_servo_angle(b.joint) - a.servo_angle) <= POSE_TOLERANCE \
                    and abs(_reference_servo_angle(a.joint) - b.servo_angle) <= POSE_TOLERANCE:
                a.problems.append(f"it reads what {b.joint.name} (servo {b.joint.servo_id}) should: swapped with it?")


def _reference_servo_angle(joint: Joint) -> float:
    return joint.direction * reference_angle(joint.segment) + joint.offset
