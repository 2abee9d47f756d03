"""The joint map against expectations worked out by hand: for each of the 18 joints, the servo tick
a joint angle gives and the joint angle a tick gives, on the way to the wire and back.

Nothing here is computed by hexbot's mapping code. The ticks below were worked out on paper from
calibration/phantomx.toml (servo angle = direction * joint angle + offset) and the AX-12A's tick
law (ROBOTIS AX-12A e-manual, Goal Position: 0..1023 over 0..300 degrees, 512 at the centre,
1023 / 300 = 3.41 ticks a degree, ticks growing counterclockwise seen facing the horn). Tests that
compare two robots going through the same mapping code cannot see a direction negated in it;
these do, joint by joint.

The robot file's joints, by hand (direction, offset):

    leg            coxa (id)    femur (id)    tibia (id)
    front_left     +1, 0 (1)    +1, 0 (3)     +1, +90 deg (5)
    middle_left    +1, 0 (13)   +1, 0 (15)    +1, +90 deg (17)
    rear_left      +1, 0 (7)    +1, 0 (9)     +1, +90 deg (11)
    front_right    +1, 0 (2)    -1, 0 (4)     -1, -90 deg (6)
    middle_right   +1, 0 (14)   -1, 0 (16)    -1, -90 deg (18)
    rear_right     +1, 0 (8)    -1, 0 (10)    -1, -90 deg (12)

Every coxa has direction +1 on both sides: a positive coxa angle (the leg turned counterclockwise
seen from above) is a positive servo angle, ticks above 512. The right femurs and tibias are
mirrored servos: a positive joint angle there is ticks below their centre.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hexbot.drivers import ax12
from hexbot.drivers.dynamixel import Ax12Bus
from hexbot.fakes.plant import KinematicPlant
from hexbot.fakes.servos.server import ServoEmulator
from hexbot.hardware.ax12_joints import Ax12Joints
from hexbot.hardware.joint_map import JointMap
from hexbot.robot import load_robot

ROBOT = load_robot()
LEFT = ("front_left", "middle_left", "rear_left")
RIGHT = ("front_right", "middle_right", "rear_right")
SERVO_IDS = {  # by hand from the robot file's [joints.*] tables
    "front_left": (1, 3, 5), "middle_left": (13, 15, 17), "rear_left": (7, 9, 11),
    "front_right": (2, 4, 6), "middle_right": (14, 16, 18), "rear_right": (8, 10, 12),
}
TICK_DEG = 300 / 1023  # one tick, degrees (the e-manual's 0.29)
PATIENT = 0.05  # s: a bus timeout a loaded machine's emulator thread keeps


def by_leg(left: tuple, right: tuple) -> dict[str, object]:
    """A value per joint name: `left`'s (coxa, femur, tibia) on the left legs, `right`'s on the right."""
    values = {}
    for legs, triple in ((LEFT, left), (RIGHT, right)):
        for leg in legs:
            values.update({f"{leg}.{segment}": v for segment, v in zip(("coxa", "femur", "tibia"), triple)})
    return values


def pose(coxa_deg: float, femur_deg: float, tibia_deg: float) -> np.ndarray:
    """The same joint angles on every leg, in the robot's canonical order (rad)."""
    return np.radians(np.tile([coxa_deg, femur_deg, tibia_deg], len(ROBOT.legs)))


# Joint angles (deg) -> the goal tick of every servo, worked out by hand:
#   coxa +30:  servo +30 on every leg              -> 512 + 30 * 3.41  = 614.3 -> 614
#   femur +20: left servo +20, right servo -20     -> 580.2 -> 580,  443.8 -> 444
#   tibia -60: left servo -60 + 90 = +30           -> 614
#              right servo -(-60) - 90 = -30       -> 512 - 102.3 = 409.7 -> 410
#   coxa -30:  servo -30                           -> 410
#   femur -20: left servo -20, right servo +20     -> 444, 580
#   tibia -100: left servo -10, right servo +10    -> 477.9 -> 478, 546.1 -> 546
POSES = {
    "coxa +30, femur +20, tibia -60": (pose(30, 20, -60), by_leg((614, 580, 614), (614, 444, 410))),
    "coxa -30, femur -20, tibia -100": (pose(-30, -20, -100), by_leg((410, 444, 478), (410, 580, 546))),
}

# Present ticks -> joint angles (deg), worked out by hand; coxa 580, femur 444, tibia 614 everywhere:
#   580 = 512 + 68 ticks  = +19.9 deg of servo: coxa +19.9 on every leg
#   444 = 512 - 68 ticks  = -19.9 deg: left femur -19.9, right femur +19.9
#   614 = 512 + 102 ticks = +29.9 deg: left tibia 29.9 - 90 = -60.1, right tibia -(29.9 + 90) = -119.9
PRESENT_TICKS = by_leg((580, 444, 614), (580, 444, 614))
PRESENT_DEG = by_leg((19.9, -19.9, -60.1), (19.9, 19.9, -119.9))


def servo_id(joint: str) -> int:
    leg, segment = joint.split(".")
    return SERVO_IDS[leg][("coxa", "femur", "tibia").index(segment)]


def off_by_hand(got: dict[str, float], expected: dict[str, float], tolerance: float = 0.0) -> list[str]:
    """The joints whose figure is not the one worked out by hand, each with both figures."""
    return [f"{joint}: {got[joint]} instead of {value}" for joint, value in expected.items()
            if not abs(got[joint] - value) <= tolerance]


def test_the_hand_copied_servo_ids_are_the_robot_files():
    assert {servo_id(joint): joint for joint in PRESENT_TICKS} == ROBOT.servo_names


@pytest.mark.parametrize("name", POSES)
def test_each_joint_angle_gives_the_servo_tick_worked_out_by_hand(name):
    angles, expected = POSES[name]
    ticks = [ax12.angle_to_ticks(a) for a in JointMap.from_robot(ROBOT).to_servo(angles)]
    got = dict(zip(ROBOT.joint_names, ticks))
    assert off_by_hand(got, expected) == []


def test_each_servo_tick_gives_the_joint_angle_worked_out_by_hand():
    ticks = np.array([PRESENT_TICKS[joint] for joint in ROBOT.joint_names])
    angles = JointMap.from_robot(ROBOT).to_joint(np.array([ax12.ticks_to_angle(t) for t in ticks]))
    got = dict(zip(ROBOT.joint_names, np.degrees(angles).round(2)))
    assert off_by_hand(got, PRESENT_DEG, tolerance=TICK_DEG / 2) == []


def test_a_positive_step_of_each_joint_turns_its_servo_the_way_the_robot_file_says():
    # Coxae: counterclockwise seen from above, servo ticks up on both sides. Femurs and tibias:
    # ticks up on the left, down on the mirrored right servos.
    expected = by_leg(("up", "up", "up"), ("up", "down", "down"))
    joint_map = JointMap.from_robot(ROBOT)
    start = pose(0, 0, -90)
    got = {}
    for i, joint in enumerate(ROBOT.joint_names):
        stepped = start.copy()
        stepped[i] += math.radians(10)
        before, after = (ax12.angle_to_ticks(joint_map.to_servo(p)[i]) for p in (start, stepped))
        got[joint] = "up" if after > before else "down"
    assert {j: g for j, g in got.items() if g != expected[j]} == {}


@pytest.fixture
def servos_at_hand_ticks():
    """The 18 servos standing, limp, at PRESENT_TICKS; yields (emulator, bus)."""
    at = {servo_id(joint): math.radians((tick - 512) * TICK_DEG) for joint, tick in PRESENT_TICKS.items()}
    with ServoEmulator(ROBOT.servo_ids, plant=KinematicPlant(ROBOT.servo_ids, at)) as emulator:
        with Ax12Bus(emulator.device, timeout=PATIENT, names=ROBOT.servo_names, echo=False) as bus:
            yield emulator, bus


@pytest.mark.parametrize("name", POSES)
def test_the_goal_on_the_wire_is_the_tick_worked_out_by_hand_for_each_servo_id(servos_at_hand_ticks, name):
    emulator, bus = servos_at_hand_ticks
    angles, expected = POSES[name]
    Ax12Joints(ROBOT, bus).cycle(angles)
    got = {joint: emulator.read_register(servo_id(joint), "goal_position") for joint in expected}
    assert off_by_hand(got, expected) == []


def test_the_pose_read_from_the_servos_is_the_joint_angles_worked_out_by_hand(servos_at_hand_ticks):
    emulator, bus = servos_at_hand_ticks
    assert {j: emulator.read_register(servo_id(j), "present_position") for j in PRESENT_TICKS} == PRESENT_TICKS
    pose_read = dict(zip(ROBOT.joint_names, np.degrees(Ax12Joints(ROBOT, bus).read_pose()).round(2)))
    assert off_by_hand(pose_read, PRESENT_DEG, tolerance=TICK_DEG / 2) == []


def test_the_feedback_of_a_tick_is_the_joint_angles_worked_out_by_hand(servos_at_hand_ticks):
    # A tick's reads go their own way through the calibration, apart from read_pose's.
    _, bus = servos_at_hand_ticks
    reads = Ax12Joints(ROBOT, bus, fixed_reads=18).cycle(pose(20, 0, -90))  # limp: the servos stay put
    fed_back = {ROBOT.servo_names[r.servo_id]: round(math.degrees(r.feedback.position), 2) for r in reads}
    assert off_by_hand(fed_back, PRESENT_DEG, tolerance=TICK_DEG / 2) == []
