"""Results of a calibration that look like a slip of the hand, flagged before anything is written.

A calibration result is flagged (a `Slip`) by two rules; docs/calibration.md states them for
users, with the reasoning below.

**An offset that moved near a half turn.** The offset is compared with the one in the robot file
the session started from (the previous calibration). An AX-12A reads 0..1023 ticks over 300 deg
(0.293 deg a tick, ROBOTIS AX-12A e-manual), centre 512: it reads at most 150 deg (512 ticks)
either side of its centre, and a half turn, 180 deg, is 614 ticks, more than it can read on either
side. A change of the offset that large therefore comes from one of:

- a direction flipped on a joint whose reference angle is not 0: offset = servo angle - direction
  * reference angle, so flipping the direction of a tibia (-90 deg in the reference pose) moves its
  offset by exactly 180 deg with the same reading;
- a horn seated (or a servo read) half a turn from where the previous calibration had it: from a
  centred previous reading it reads at an end of the travel, 150 deg away at most; from an
  off-centre one it can read the whole 180 deg away.

So the rule is |offset change| >= 135 deg (461 ticks and more): within 45 deg of a half turn, wide
enough to take a half-turn horn that stops at the servo's end of travel, while a horn re-seated a
tooth or two off moves the offset by tens of ticks.

**A direction that disagrees with the leg's mirror twin.** Two legs are mirror twins when their
mounts are mirror images in the body's x-z plane: (x, y, yaw) and (x, -y, -yaw). Mirroring a pose
of one leg gives a pose of its twin, and the kinematics (hexbot.kinematics.leg_fk) say which joint
angles that negates: a coxa's (positive is counter-clockwise from above on both sides, and a mirror
turns counter-clockwise into clockwise), not a femur's or a tibia's (up is up on both sides).
On a mirror-built robot each right servo sits where the mirror image of its left twin would, its
horn facing the mirrored way; but it is a real servo, not a mirror image, so its ticks grow
counter-clockwise seen on its horn where the mirror image of the left servo's would grow clockwise:
the same tick increase turns the two joints mirror-opposite ways. The direction is the servo
angle's change over the joint angle's, so twins agree when

    direction(left) * direction(right) = -(sign the mirror gives the joint angle)

that is equal directions for the coxas, opposite ones for the femurs and the tibias (the shipped
description, calibration/phantomx.toml, is so). Only directions found in the session are judged;
of a pair that disagrees, the joint whose direction changed from the file's is flagged (both, when
neither or both changed). A robot built with a servo mounted otherwise than the mirror image of
its twin gets this flag at every calibration: confirm it.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

from hexbot.calibrate.reference import reference_angle
from hexbot.drivers import ax12
from hexbot.kinematics import leg_fk
from hexbot.robot import SEGMENTS, Joint, Leg, Robot

HALF_TURN_SLACK = math.radians(45.0)
SUSPECT_OFFSET_CHANGE = math.pi - HALF_TURN_SLACK
"""135 deg (460.35 ticks: 461 ticks and more): an offset moved this far from the file's is flagged."""

MOUNT_TOLERANCE = (0.001, math.radians(1.0))  # m, rad: how closely twin mounts must mirror each other
_PROBE_POSES = ((0.3, 0.4, -1.1), (-0.5, -0.2, -0.4))  # generic poses, rad: no joint at 0 or +-90 deg


@dataclass(frozen=True)
class Slip:
    """One reason to think a joint's result is a slip; `why` is the sentence the table shows."""

    joint: str  # "<leg>.<segment>"
    rule: str  # "offset" (moved near a half turn) or "mirror" (direction against its mirror twin)
    why: str


@dataclass(frozen=True)
class MirrorTwin:
    """A joint's twin on the mirror leg, and the product of their directions on a mirror build."""

    joint: str
    twin: str
    product: int  # +1: equal directions, -1: opposite


def mirror_twins(robot: Robot) -> dict[str, MirrorTwin]:
    """Every joint of a leg that has a mirror twin, by name; see the module doc for the rule."""
    twins = {}
    for a, b in itertools.permutations(robot.legs, 2):
        if not _mirrored(a, b):
            continue
        signs = _mirror_signs(robot, a, b)
        if signs is None:
            continue  # mounts mirror each other but the kinematics do not: no rule to judge by
        for segment, sign in zip(SEGMENTS, signs):
            name = f"{a.name}.{segment}"
            twins[name] = MirrorTwin(name, f"{b.name}.{segment}", -sign)
    return twins


def find_slips(robot: Robot, joints: tuple[Joint, ...], found_directions: set[str]) -> list[Slip]:
    """The slips of a result `joints` against the file's `robot`, in canonical joint order.

    `found_directions` names the joints whose direction the session found (not kept from the file).
    """
    old = {j.name: j for j in robot.joints}
    new = {j.name: j for j in joints}
    slips = [_offset_slip(old[name], new[name]) for name in robot.joint_names]
    slips += _mirror_slips(robot, old, new, found_directions)
    order = {name: i for i, name in enumerate(robot.joint_names)}
    return sorted((s for s in slips if s is not None), key=lambda s: (order[s.joint], s.rule != "offset"))


def _offset_slip(old: Joint, new: Joint) -> Slip | None:
    change = new.offset - old.offset
    if abs(change) < SUSPECT_OFFSET_CHANGE:
        return None
    why = (f"offset moved {math.degrees(change):+.1f} deg ({round(change / ax12.RAD_PER_TICK):+d} ticks) from the "
           "file's, near a half turn")
    reference = reference_angle(new.segment)
    if new.direction != old.direction and reference != 0:
        why += (f": its direction changed, which alone moves the offset of a joint at {math.degrees(reference):+.0f} "
                f"deg in the reference pose by {math.degrees(2 * abs(reference)):.0f} deg")
    else:
        why += ": a horn seated or read half a turn off?"
    return Slip(new.name, "offset", why)


def _mirror_slips(robot: Robot, old: dict[str, Joint], new: dict[str, Joint], found: set[str]) -> list[Slip]:
    slips = []
    for name, twin in mirror_twins(robot).items():
        me, other = new[name], new[twin.twin]
        if me.direction * other.direction == twin.product or name not in found:
            continue
        changed = [n for n in (name, twin.twin) if n in found and new[n].direction != old[n].direction]
        if changed and name not in changed:
            continue  # its twin changed from the file's: that one is the likely slip
        relation = "equal" if twin.product > 0 else "opposite"
        slips.append(Slip(name, "mirror", f"direction {me.direction:+d} against {other.direction:+d} of its mirror "
                                          f"twin {twin.twin}: on a mirror-built robot the two have {relation} "
                                          "directions"))
    return slips


def _mirrored(a: Leg, b: Leg) -> bool:
    metres, radians = MOUNT_TOLERANCE
    return (a.y != 0 and abs(a.x - b.x) <= metres and abs(a.y + b.y) <= metres
            and abs(math.remainder(a.yaw + b.yaw, math.tau)) <= radians)


def _mirror_signs(robot: Robot, a: Leg, b: Leg) -> tuple[int, int, int] | None:
    """The sign each joint angle takes when a pose of leg `a` is mirrored (y -> -y) onto leg `b`:
    the (s_coxa, s_femur, s_tibia) for which b at s * angles puts its foot at a's foot mirrored."""
    for signs in itertools.product((1, -1), repeat=3):
        if all(_feet_mirror(robot, a, b, pose, signs) for pose in _PROBE_POSES):
            return signs
    return None


def _feet_mirror(robot: Robot, a: Leg, b: Leg, pose, signs) -> bool:
    foot_a = leg_fk(robot.geometry, a, pose)
    foot_b = leg_fk(robot.geometry, b, [s * angle for s, angle in zip(signs, pose)])
    return math.dist((foot_a[0], -foot_a[1], foot_a[2]), foot_b) <= 1e-6
