"""Servo calibration end to end: the real driver on the servo emulator, whose servos are mounted
off the robot file by known amounts (horn offsets, mirrored servos).

The test's `Hands` is the person at the robot: it poses the emulated robot, turns limp joints by
hand and watches the physical joint angles, so the session has to find what the test knows.
"""

from __future__ import annotations

import difflib
import math
import os
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest
from process_helpers import after_robot_line

from hexbot import cli
from hexbot.calibrate import eeprom
from hexbot.calibrate.answers import ScriptedOperator, load_answers
from hexbot.calibrate.check import check_robot
from hexbot.calibrate.reference import reference_angle
from hexbot.calibrate.robot_file import changes, write_calibration
from hexbot.calibrate.session import CalibrationAborted, CalibrationSession, Place, Plan, Recheck, calibrate
from hexbot.calibrate.slips import find_slips, mirror_twins
from hexbot.config import config_path, load_config
from hexbot.drivers import ax12, dynamixel
from hexbot.drivers.dynamixel import Ax12Bus
from hexbot.errors import HexbotError, RobotFileError, ServoTimeout
from hexbot.fakes.mounting import Mounting, parse_mounting
from hexbot.fakes.plant import KinematicPlant
from hexbot.fakes.servos.server import ServoEmulator
from hexbot.robot import default_robot_path, load_robot

ROBOT = load_robot()
NAMES = ROBOT.servo_names
REFERENCE = {j.name: reference_angle(j.segment) for j in ROBOT.joints}
PATIENT = 0.05  # s: a loaded machine can stall the emulator's thread for milliseconds
TICK = ax12.RAD_PER_TICK
FAST = Plan(directions="motion", nudge_speed=math.radians(300))  # nudges a test can wait for


class Rig:
    """An emulated robot with a mounting, a bus on it, and the test's hands."""

    def __init__(self, mounting: Mounting, clock=None, posed: bool = True, bus: bool = True):
        self.mounting = mounting
        options = {"clock": clock} if clock else {}
        self.emulator = ServoEmulator(ROBOT.servo_ids, KinematicPlant(ROBOT.servo_ids), mounting=mounting, **options)
        self.emulator.start()
        self.bus = Ax12Bus(self.emulator.device, timeout=PATIENT, names=NAMES, echo=False)
        if bus:  # not for the CLI tests: the command opens the port itself, exclusively
            self.bus.open()
        self.hands = Hands(self.emulator)
        if posed:
            self.hands.pose_reference()

    def close(self) -> None:
        self.bus.close()
        self.emulator.stop()

    def physical(self) -> dict[str, float]:
        return dict(zip(ROBOT.joint_names, self.emulator.physical_joint_angles()))

    def total(self, counter) -> int:
        return sum(counter.values())


class Hands:
    """The person at the robot, as an Operator of the session: says yes, poses, turns, watches."""

    def __init__(self, emulator: ServoEmulator, consent: bool = True):
        self.emulator = emulator
        self.agree = consent
        self.asked: list[str] = []
        self.posed: dict[str, float] = {}
        self.sweeps: list[float] = []
        self.rechecked: list[str] = []

    def consent(self, step: str, question: str) -> bool:
        self.asked.append(step)
        return self.agree

    def pose_reference(self) -> None:
        self.emulator.move_by_hand(REFERENCE)
        self.posed = dict(zip(ROBOT.joint_names, self.emulator.physical_joint_angles()))

    def pose_joint(self, place) -> None:
        self.emulator.move_by_hand({place.joint.name: REFERENCE[place.joint.name]})

    def move_by_hand(self, place) -> None:
        name = place.joint.name
        now = dict(zip(ROBOT.joint_names, self.emulator.physical_joint_angles()))
        self.emulator.move_by_hand({name: now[name] + math.radians(15)})

    def saw_positive(self, place) -> bool:
        now = dict(zip(ROBOT.joint_names, self.emulator.physical_joint_angles()))
        return now[place.joint.name] > self.posed[place.joint.name]

    def sweep_by_hand(self, place) -> None:
        joint = place.joint
        self.sweeps = [joint.lower - math.radians(5), joint.upper + math.radians(5), REFERENCE[joint.name]]

    def sweep_done(self, place) -> bool:
        if not self.sweeps:
            return True
        self.emulator.move_by_hand({place.joint.name: self.sweeps.pop(0)})
        return False

    def recheck(self, place, slips) -> Recheck:
        # The hands built the robot: a servo mounted mirrored is flagged, and it is as found.
        self.rechecked.append(place.joint.name)
        return Recheck.CONFIRM

    def note(self, message: str) -> None:
        self.asked.append(message)


class PatientBus(Ax12Bus):
    """The bus a command run in this process opens on a rig: as patient as the rig's own. The
    emulator's thread is this process's, and a loaded machine stalls it beyond the 4 ms a servo
    takes to answer; what a test checks of a command does not hang on how busy the machine is.

    Patient with the ids a rig's servo answers to (`answering`, which rig_of sets), that is: an id
    that none answers to gets no reply however long it is waited for, and a scan asks those with
    the driver's own timeout, as the command does on the robot. Every one of the 254 ids asked
    at 50 ms made a command's scan of the bus (a check's, for strangers) 12 s of waiting."""

    answering: Callable[[], set[int]] = staticmethod(set)

    def __init__(self, *args, timeout: float = PATIENT, **options):
        super().__init__(*args, timeout=timeout, **options)

    def scan(self, ids=range(0, ax12.MAX_ID + 1), expected=()) -> list:
        answering, patient, expected = self.answering(), self.timeout, set(expected)
        found = []
        try:
            for servo_id in ids:
                self.timeout = patient if servo_id in answering else dynamixel.REPLY_TIMEOUT
                found += super().scan([servo_id], expected)
        finally:
            self.timeout = patient
        return found


@pytest.fixture
def rig_of(monkeypatch):
    monkeypatch.setattr(dynamixel, "Ax12Bus", PatientBus)  # where hexbot.cli.options opens the bus from
    rigs = []

    def answering() -> set[int]:  # the ids the rigs' servos answer to now (a test may readdress one)
        return {rig.emulator.read_register(i, "id") for rig in rigs for i in rig.emulator.ids}

    monkeypatch.setattr(PatientBus, "answering", staticmethod(answering))

    def make(mounting=None, **options) -> Rig:
        rig = Rig(mounting or Mounting.build(ROBOT), **options)
        rigs.append(rig)
        return rig

    yield make
    for rig in rigs:
        rig.close()


def assert_recovered(joints, mounting: Mounting) -> list[float]:
    """Every direction exact, every offset within a tick of the truth; the errors in ticks."""
    errors = []
    for joint in joints:
        truth = mounting.servos[joint.servo_id]
        assert joint.direction == truth.direction, joint.name
        errors.append(abs(joint.offset - truth.offset) / TICK)
        assert errors[-1] <= 1.0, (joint.name, errors[-1])
    return errors


# --- the mounting of the fake robot ---------------------------------------------------------


def test_a_mounting_maps_servo_and_physical_joint_angles_both_ways():
    mounting = Mounting.build(ROBOT, {5: 12}, mirrored={5})
    tibia = mounting.servos[5]
    assert (tibia.direction, tibia.offset) == (-1, pytest.approx(-math.pi / 2 + 12 * TICK))
    assert mounting.joint_angle(5, mounting.servo_angle(5, -1.0)) == pytest.approx(-1.0)
    # Mirrored, the joint's whole range still lies inside the servo's travel.
    joint = ROBOT.joints[ROBOT.joint_names.index("front_left.tibia")]
    assert all(abs(mounting.servo_angle(5, a)) < math.radians(150) for a in (joint.lower, joint.upper))
    perfect = Mounting.build(ROBOT)
    assert all(perfect.servos[j.servo_id].offset == j.offset for j in ROBOT.joints)


def test_random_mountings_stay_within_40_ticks_and_mirror_3_servos():
    for seed in range(20):
        servos = Mounting.random(ROBOT, seed).servos.values()
        assert max(abs(s.horn_ticks) for s in servos) <= 40
        assert sum(s.mirrored for s in servos) == 3


@pytest.mark.parametrize("spec, ticks, mirrored", [
    ("3:+25,5:mirrored,9:-12:mirrored", {3: 25, 9: -12}, {5, 9}),
    ("7:4", {7: 4}, set()),
])
def test_parse_mounting(spec, ticks, mirrored):
    mounting = parse_mounting(spec, ROBOT)
    assert {i: s.horn_ticks for i, s in mounting.servos.items() if s.horn_ticks} == ticks
    assert {i for i, s in mounting.servos.items() if s.mirrored} == mirrored


@pytest.mark.parametrize("spec", ["3", "3:x", "99:4", "random:x", "3:4:5:mirrored"])
def test_a_bad_mounting_spec_names_the_valid_forms(spec):
    with pytest.raises(HexbotError, match="valid forms|not in"):
        parse_mounting(spec, ROBOT)


def test_a_joint_holding_torque_cannot_be_moved_by_hand(rig_of):
    rig = rig_of()
    rig.bus.write_register(1, "torque_enable", 1)
    with pytest.raises(ValueError, match="torque on"):
        rig.emulator.move_by_hand({"front_left.coxa": 0.3})


# --- the session recovers the mounting ---------------------------------------------------------


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_scripted_calibration_by_hand_recovers_every_offset_and_direction(rig_of, tmp_path, seed):
    mounting = Mounting.random(ROBOT, seed)
    rig = rig_of(mounting)
    joints = calibrate(rig.bus, ROBOT, Plan(directions="hand", hand_timeout=5), rig.hands).joints
    errors = assert_recovered(joints, mounting)
    assert max(errors) <= 0.5  # the reference pose is read to the tick
    # Written and read back (offsets rounded to 0.01 deg), still within a tick.
    out = tmp_path / "robot.toml"
    assert_recovered(write_calibration(default_robot_path(), joints, out).joints, mounting)
    assert rig.total(rig.emulator.counts.eeprom_writes) == 0
    assert rig.total(rig.emulator.counts.driven) == 0  # by hand: the motors never pushed


def test_scripted_calibration_by_motion_recovers_every_direction_and_restores_the_servos(rig_of):
    mounting = Mounting.random(ROBOT, 4)
    rig = rig_of(mounting)
    before = {j.servo_id: (rig.bus.read_register(j.servo_id, "torque_limit"),
                           rig.bus.read_register(j.servo_id, "moving_speed")) for j in ROBOT.joints}
    joints = calibrate(rig.bus, ROBOT, FAST, rig.hands).joints
    assert_recovered(joints, mounting)
    # The three servos mounted mirrored turn the same way as their twins: flagged, confirmed.
    assert rig.hands.asked[0] == "move" and rig.hands.asked[1].startswith("3 results look like slips")
    assert rig.hands.rechecked == ["rear_left.femur", "front_right.femur", "front_right.tibia"]
    counts = rig.emulator.counts
    assert set(counts.driven) == set(ROBOT.servo_ids) and rig.total(counts.eeprom_writes) == 0
    for joint in ROBOT.joints:
        assert rig.bus.read_register(joint.servo_id, "torque_enable") == 0
        assert (rig.bus.read_register(joint.servo_id, "torque_limit"),
                rig.bus.read_register(joint.servo_id, "moving_speed")) == before[joint.servo_id]
    # Back where it was posed, to the tick.
    np.testing.assert_allclose(list(rig.physical().values()), list(REFERENCE.values()), atol=2.5 * TICK)


def test_ranges_recorded_by_hand_become_the_joint_limits_inside_a_margin(rig_of):
    mounting = Mounting.random(ROBOT, 5)
    rig = rig_of(mounting)
    joints = calibrate(rig.bus, ROBOT, Plan(directions="hand", ranges="hand", hand_timeout=5), rig.hands).joints
    for new, old in zip(joints, ROBOT.joints):
        assert new.lower == pytest.approx(old.lower - math.radians(5) + math.radians(2), abs=1.5 * TICK)
        assert new.upper == pytest.approx(old.upper + math.radians(5) - math.radians(2), abs=1.5 * TICK)


def test_hand_motion_of_the_wrong_joint_is_told_not_waited_for(rig_of):
    rig = rig_of()
    session = CalibrationSession(rig.bus, ROBOT)
    probe = session.hand_probe("front_left.coxa")
    rig.emulator.move_by_hand({"front_left.femur": math.radians(20)})
    with pytest.raises(HexbotError, match="front_left.femur moved, not front_left.coxa"):
        probe.poll()


class FakeClock:
    """Shared by the runtime and the emulator: time jumps to each deadline, so a run is quick."""

    def __init__(self):
        self.t = 1000.0

    def now(self) -> float:
        return self.t

    def __call__(self) -> float:
        return self.t

    def sleep_until(self, deadline: float) -> None:
        self.t = max(self.t, deadline)


class GoalRecorder:
    """The bus, passing everything through and keeping every goal written, in servo angles."""

    def __init__(self, bus: Ax12Bus):
        self.bus = bus
        self.goals: list[dict[int, float]] = []

    def write_goals(self, ids, angles):
        self.goals.append({i: ax12.ticks_to_angle(ax12.angle_to_ticks(a)) for i, a in zip(ids, angles)})
        self.bus.write_goals(ids, angles)

    def __getattr__(self, name):
        return getattr(self.bus, name)


def walk(rig: Rig, robot, clock: FakeClock) -> tuple[np.ndarray, np.ndarray]:
    """Run the IK gait for 1 s from the reference pose: (physical goals a tick, final physical pose)."""
    from hexbot.gaits import make_gait
    from hexbot.hardware.ax12_joints import Ax12Joints
    from hexbot.runtime import Runtime

    recorder = GoalRecorder(rig.bus)
    report = Runtime(robot, make_gait("ik", robot), Ax12Joints(robot, recorder), clock=clock).run(1.0, gait_name="ik")
    assert report.ended == "completed" and report.torque_off
    goals = np.array([rig.mounting.joint_angles(g) for g in recorder.goals])
    return goals, np.array(rig.emulator.physical_joint_angles())


def test_after_calibration_the_ik_gait_commands_the_joint_angles_of_a_perfect_robot(rig_of, tmp_path):
    mounting = Mounting.random(ROBOT, 6)
    clock = FakeClock()
    crooked = rig_of(mounting, clock=clock)
    calibrated = write_calibration(default_robot_path(),
                                   calibrate(crooked.bus, ROBOT, Plan("hand", hand_timeout=5), crooked.hands).joints,
                                   tmp_path / "robot.toml")
    crooked.hands.pose_reference()
    goals, pose = walk(crooked, calibrated, clock)

    perfect = rig_of(Mounting.build(ROBOT), clock=clock)
    want_goals, want_pose = walk(perfect, ROBOT, clock)
    assert goals.shape == want_goals.shape and len(goals) >= 150  # start ramp, 50 ticks of gait, stop ramp
    error = np.abs(goals - want_goals).max() / TICK
    assert error <= 1.5, error  # the goal's tick rounding on either robot, and the file's 0.01 deg
    assert np.abs(pose - want_pose).max() <= 1.5 * TICK

    # The same walk with the file as shipped misses by up to the horn offsets, backwards on mirrored servos.
    uncalibrated = rig_of(mounting, clock=clock)
    wrong, _ = walk(uncalibrated, ROBOT, clock)
    assert np.abs(wrong - want_goals).max() > math.radians(20)


# --- --check ----------------------------------------------------------------------------------


@pytest.fixture
def set_up(rig_of, tmp_path):
    """A calibrated robot in the reference pose whose EEPROM `servo setup` wrote: --check passes.
    The servos of each pair swapped below have horns far enough apart for the pose to tell."""
    ticks = {j.servo_id: 0 for j in ROBOT.joints} | {1: 30, 2: -25, 3: 20, 5: -15, 11: 7, 16: -33}
    mounting = Mounting.build(ROBOT, ticks, mirrored={2, 9, 16})
    rig = rig_of(mounting)
    robot = write_calibration(default_robot_path(), calibrate(rig.bus, ROBOT, Plan("hand", hand_timeout=5), rig.hands).joints,
                              tmp_path / "robot.toml")
    eeprom.apply_setup(rig.bus, eeprom.plan_setup(rig.bus, robot))
    rig.hands.pose_reference()
    return rig, robot


def check(rig, robot, reference=True):
    return check_robot(rig.bus, robot, reference=reference, scan=range(0, 24))


def problems(report) -> dict[str, str]:
    return {v.joint.name: "; ".join(v.problems) for v in report.verdicts if v.problems}


def readdress(bus: Ax12Bus, old: int, new: int) -> None:
    try:
        bus.write_register(old, "id", new)
    except ServoTimeout:
        pass  # answered under the new ID


def test_check_passes_a_calibrated_robot_and_writes_nothing(set_up):
    rig, robot = set_up
    writes = rig.total(rig.emulator.counts.ram_writes), rig.total(rig.emulator.counts.eeprom_writes)
    report = check(rig, robot)
    assert report.ok, report.lines()
    assert report.lines()[-1] == "robot matches the file"
    assert (rig.total(rig.emulator.counts.ram_writes), rig.total(rig.emulator.counts.eeprom_writes)) == writes


def test_check_flags_a_wrong_id(set_up):
    rig, robot = set_up
    readdress(rig.bus, 5, 20)
    report = check(rig, robot)
    assert problems(report) == {"front_left.tibia": "no servo answers to this ID"}
    assert len(report.strangers) == 1 and report.strangers[0].startswith("servo 20 (model 12) answers but is not in")
    assert not report.ok


def test_check_flags_a_return_delay_of_250(set_up):
    rig, robot = set_up
    rig.bus.write_register(9, "return_delay_time", 250)
    assert problems(check(rig, robot)) == {
        "rear_left.femur": "return delay time 250, want 0 ('hexbot servo setup' writes it)"}


@pytest.mark.parametrize("a, b", [(3, 5), (1, 2)])  # femur and tibia of a leg; the two front coxas
def test_check_flags_a_swapped_pair_by_angle_limits_and_by_the_reference_pose(set_up, a, b):
    rig, robot = set_up
    readdress(rig.bus, a, 99)
    readdress(rig.bus, b, a)
    readdress(rig.bus, 99, b)
    name_a, name_b = NAMES[a], NAMES[b]
    found = problems(check(rig, robot))
    assert set(found) == {name_a, name_b}
    assert f"its angle limits are {name_b}'s (servo {b}): swapped with it?" in found[name_a]
    assert f"its angle limits are {name_a}'s (servo {a}): swapped with it?" in found[name_b]
    assert f"it reads what {name_b} (servo {b}) should: swapped with it?" in found[name_a]
    # Without the reference pose, the limits still tell.
    assert set(problems(check(rig, robot, reference=False))) == {name_a, name_b}


def test_a_swap_of_servos_with_matching_horns_is_told_by_the_limits_alone(set_up):
    # middle_left femur and tibia both have true horns: in the reference pose each reads its servo
    # centre, as the other should, so only the EEPROM limits written at setup tell them apart.
    rig, robot = set_up
    readdress(rig.bus, 15, 99)
    readdress(rig.bus, 17, 15)
    readdress(rig.bus, 99, 17)
    found = problems(check(rig, robot))
    assert set(found) == {"middle_left.femur", "middle_left.tibia"}
    assert "its angle limits are middle_left.tibia's (servo 17): swapped with it?" in found["middle_left.femur"]
    # Every femur has these limits; the partner is the one holding the tibia's.
    assert "its angle limits are middle_left.femur's (servo 15): swapped with it?" in found["middle_left.tibia"]
    assert not any("reference pose" in text for text in found.values())


def test_check_flags_a_joint_outside_its_limits(set_up):
    rig, robot = set_up
    rig.emulator.move_by_hand({"rear_right.coxa": math.radians(85)})
    found = problems(check(rig, robot, reference=False))
    assert list(found) == ["rear_right.coxa"] and "outside its limits [-75, 75]" in found["rear_right.coxa"]


# --- the robot file ------------------------------------------------------------------------------


TEXT = default_robot_path().read_text()


@pytest.mark.parametrize("old, new, says", [
    ("offset_deg = 0.0", 'offset_deg = "zero"', "joints.front_left.coxa.offset_deg: must be a number, got 'zero'"),
    ("[joints.front_left.tibia]\nid = 5\ndirection = 1\noffset_deg = 90.0\nmin_deg = -140\nmax_deg = 20\n", "",
     "joints.front_left.tibia: missing table"),
    ("min_deg = -95\nmax_deg = 95", "min_deg = -95\nmax_deg = 170",
     "joints.front_left.femur.max_deg: puts the servo outside its 0..300 deg travel"),
    ("min_deg = -75\nmax_deg = 75", "min_deg = -75\nmax_deg = 200",
     "joints.front_left.coxa.max_deg: must be within [-180, 180], got 200"),
])
def test_a_broken_file_is_refused_in_one_line_with_file_key_and_reason(tmp_path, capsys, old, new, says):
    assert old in TEXT
    path = tmp_path / "robot.toml"
    path.write_text(TEXT.replace(old, new, 1))
    for command in (["calibrate", "--check"], ["calibrate", "--yes"], ["servo", "setup"]):
        assert cli.main([*command, "--port", "/dev/hexbot-none", "--robot", str(path)]) == 2
        assert capsys.readouterr().err == f"hexbot: robot file {path} (--robot)\nhexbot: {path}: {says}\n"


def test_writing_keeps_comments_and_unrelated_keys_and_changes_only_calibration_values(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text(TEXT + "\n[notes]\nbuilt = 2024  # a key hexbot does not know\n")
    joints = list(ROBOT.joints)
    joints[0] = replace(joints[0], offset=math.radians(3.52), direction=-1)
    write_calibration(path, tuple(joints))
    new = path.read_text()
    diff = [line for line in difflib.ndiff(TEXT.splitlines(), new.splitlines()) if line[:1] in "+-"]
    assert diff == ["- direction = 1", "+ direction = -1", "- offset_deg = 0.0", "+ offset_deg = 3.52",
                    "+ ", "+ [notes]", "+ built = 2024  # a key hexbot does not know"]
    assert new.count("\n# ") == TEXT.count("\n# ")  # every comment line kept
    row = changes(ROBOT, tuple(joints))[0].row()
    assert row == "front_left.coxa      id   1  direction +1 -> -1  offset +0.00 -> +3.52 deg (+12 ticks)"


def test_a_calibration_that_would_not_load_is_refused_and_nothing_written(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text(TEXT)
    joints = list(ROBOT.joints)
    i = ROBOT.joint_names.index("front_left.tibia")
    joints[i] = replace(joints[i], offset=math.radians(140))  # its range would pass the servo's end
    with pytest.raises(RobotFileError, match=r"robot.toml: joints.front_left.tibia.max_deg: puts the servo outside"):
        write_calibration(path, tuple(joints))
    assert path.read_text() == TEXT and os.listdir(tmp_path) == ["robot.toml"]


@pytest.mark.parametrize("where", ["fsync", "replace"])
def test_an_interrupted_write_leaves_the_old_file_intact(tmp_path, monkeypatch, where):
    path = tmp_path / "robot.toml"
    path.write_text(TEXT)
    joints = tuple(replace(j, offset=j.offset + 5 * TICK) for j in ROBOT.joints)

    def interrupt(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, where, interrupt)
    with pytest.raises(KeyboardInterrupt):
        write_calibration(path, joints)
    monkeypatch.undo()
    assert path.read_text() == TEXT and os.listdir(tmp_path) == ["robot.toml"]


def test_a_calibration_interrupted_mid_session_writes_nothing_and_leaves_torque_off(rig_of, tmp_path, monkeypatch):
    rig = rig_of(Mounting.random(ROBOT, 9), bus=False)
    path = tmp_path / "robot.toml"
    path.write_text(TEXT)
    replies = iter(["motion", "keep", "", "y"])  # directions, ranges, posed, consent to move
    asked = []

    def person(prompt=""):
        asked.append(prompt)
        answer = next(replies, None)
        if answer is None:
            raise KeyboardInterrupt  # Ctrl-C at the first nudge's question, the joint held off its pose
        return answer

    monkeypatch.setattr("builtins.input", person)
    assert cli.main(["calibrate", "--port", rig.emulator.device, "--robot", str(path)]) == 130
    assert asked[-1].startswith("directions by motion, joint 1 of 18: left front coxa (front_left.coxa, servo 1): "
                                "it just moved and holds")
    assert path.read_text() == TEXT
    assert rig.emulator.counts.driven[ROBOT.servo_ids[0]] > 0  # it did move, with consent
    assert all(rig.emulator.read_register(i, "torque_enable") == 0 for i in ROBOT.servo_ids)
    assert rig.total(rig.emulator.counts.eeprom_writes) == 0


# --- results that look like slips ------------------------------------------------------------


def seen_by_motion(rig: Rig) -> dict[str, bool]:
    """What a person watching each nudge would answer: the nudge turns the servo toward its centre,
    so the joint moves positive when that turn and the joint's true direction agree."""
    seen = {}
    for joint in ROBOT.joints:
        toward_centre = 1 if rig.emulator.read_register(joint.servo_id, "present_position") <= ax12.TICK_CENTER else -1
        seen[joint.name] = toward_centre == rig.mounting.servos[joint.servo_id].direction
    return seen


def answers_file(tmp_path, seen: dict[str, object], recheck: dict[str, str] | None = None):
    """An answers file for a session by motion on a posed robot, with these answers."""
    def value(v):
        return f"[{', '.join(map(value, v))}]" if isinstance(v, list) else "true" if v is True else \
            "false" if v is False else f'"{v}"'

    lines = ["in_reference_pose = true", 'directions = "motion"', "move = true", "write = true", "[moved_positive]"]
    lines += [f'"{name}" = {value(v)}' for name, v in seen.items()]
    lines += ["[recheck]"] + [f'"{name}" = {value(v)}' for name, v in (recheck or {}).items()]
    path = tmp_path / "answers.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def scripted(path):
    said: list[str] = []
    return ScriptedOperator(load_answers(path, ROBOT), said.append), said


MIRROR_SLIP = ("FLAGGED: direction +1 against +1 of its mirror twin front_left.femur: on a mirror-built robot the "
               "two have opposite directions")


def test_a_place_names_the_step_and_the_joint_as_a_person_would():
    joint = ROBOT.joints[ROBOT.joint_names.index("middle_left.femur")]
    assert str(Place("directions by hand", joint, 5, 18)) == \
        "directions by hand, joint 5 of 18: left middle femur (middle_left.femur, servo 15)"


def test_one_wrong_direction_answer_is_flagged_before_the_file_is_written(rig_of, tmp_path, capsys):
    rig = rig_of(bus=False)  # mounted as the file says: only the wrong answer can make a slip
    seen = seen_by_motion(rig)
    path = tmp_path / "robot.toml"
    path.write_text(TEXT)
    answers = answers_file(tmp_path, seen | {"front_right.femur": not seen["front_right.femur"]})
    assert cli.main(["calibrate", "--port", rig.emulator.device, "--robot", str(path), "--answers", str(answers)]) == 2
    out, err = capsys.readouterr()
    assert "directions by motion, joint 11 of 18: right front femur (front_right.femur, servo 4): moved up" in out
    table = out[out.index("1 result looks like a slip; each is asked again before anything is written:"):]
    flagged = [row for row in table.splitlines()[1:19] if "FLAGGED" in row]
    assert flagged == ["front_right.femur    id   4  direction -1 -> +1  offset +0.00 deg  " + MIRROR_SLIP]
    assert after_robot_line(err)[0].startswith(
        "hexbot: recheck, joint 11 of 18: right front femur (front_right.femur, servo 4): looks like a slip "
        "(direction +1 against +1 of its mirror twin front_left.femur")
    assert 'recheck."front_right.femur" = "again" or "confirm"' in err and err.rstrip().endswith("nothing written")
    assert path.read_text() == TEXT
    assert all(rig.emulator.read_register(i, "torque_enable") == 0 for i in ROBOT.servo_ids)


@pytest.mark.parametrize("wrong", ["front_right.femur", "middle_left.tibia"])
def test_a_flagged_direction_asked_again_and_answered_right_writes_the_true_calibration(rig_of, tmp_path, wrong):
    rig = rig_of(Mounting.build(ROBOT, {4: 9, 17: -14}))
    seen = seen_by_motion(rig)
    answers = answers_file(tmp_path, seen | {wrong: [not seen[wrong], seen[wrong]]}, recheck={wrong: "again"})
    operator, said = scripted(answers)
    calibration = calibrate(rig.bus, ROBOT, FAST, operator)
    assert calibration.confirmed == ()
    # A tibia's wrong direction moves its offset by a half turn too: the joint is posed and read again.
    posed_again = [line for line in said if "in the reference pose (answers)" in line]
    assert len(posed_again) == (1 if wrong.endswith("tibia") else 0)
    written = write_calibration(default_robot_path(), calibration.joints, tmp_path / "robot.toml")
    assert_recovered(written.joints, rig.mounting)
    assert rig.total(rig.emulator.counts.eeprom_writes) == 0


class ClumsyHands(Hands):
    """Turns `joint` the wrong way the first time, and asks for it again when it is flagged."""

    def __init__(self, emulator, joint: str):
        super().__init__(emulator)
        self.joint = joint
        self.turns = 0

    def move_by_hand(self, place) -> None:
        if place.joint.name != self.joint or self.turns:
            return super().move_by_hand(place)
        self.turns += 1
        now = dict(zip(ROBOT.joint_names, self.emulator.physical_joint_angles()))
        self.emulator.move_by_hand({self.joint: now[self.joint] - math.radians(15)})

    def recheck(self, place, slips) -> Recheck:
        self.rechecked.append(place.joint.name)
        return Recheck.AGAIN


def test_a_joint_turned_the_wrong_way_by_hand_is_flagged_asked_again_and_keeps_its_recorded_range(rig_of):
    rig = rig_of()
    hands = ClumsyHands(rig.emulator, "rear_right.tibia")
    hands.pose_reference()
    calibration = calibrate(rig.bus, ROBOT, Plan(directions="hand", ranges="hand", hand_timeout=5), hands)
    assert hands.rechecked == ["rear_right.tibia"]  # flagged twice over (mirror, half-turn offset), asked once
    assert any(line.startswith("1 result looks like a slip") for line in hands.asked)
    assert_recovered(calibration.joints, rig.mounting)
    tibia = calibration.joints[ROBOT.joint_names.index("rear_right.tibia")]
    assert (tibia.lower, tibia.upper) == (pytest.approx(math.radians(-140 - 5 + 2), abs=1.5 * TICK),
                                          pytest.approx(math.radians(20 + 5 - 2), abs=1.5 * TICK))


def test_a_flagged_direction_confirmed_as_found_is_written_as_confirmed(rig_of, tmp_path):
    rig = rig_of()
    seen = seen_by_motion(rig)
    answers = answers_file(tmp_path, seen | {"front_right.femur": not seen["front_right.femur"]},
                           recheck={"front_right.femur": "confirm"})
    operator, said = scripted(answers)
    calibration = calibrate(rig.bus, ROBOT, FAST, operator)
    assert [s.joint for s in calibration.confirmed] == ["front_right.femur"]
    rows = [c.row() for c in changes(ROBOT, calibration.joints, calibration.confirmed, confirmed=True)]
    assert rows[10] == ("front_right.femur    id   4  direction -1 -> +1  offset +0.00 deg  "
                       + MIRROR_SLIP.replace("FLAGGED", "confirmed as found"))
    written = write_calibration(default_robot_path(), calibration.joints, tmp_path / "robot.toml")
    femur = ROBOT.joint_names.index("front_right.femur")
    assert written.joints[femur].direction == +1  # as confirmed, though the servo turns the other way
    others = [j.direction for j in written.joints[:femur] + written.joints[femur + 1:]]
    assert others == [j.direction for j in ROBOT.joints[:femur] + ROBOT.joints[femur + 1:]]


def test_a_horn_half_a_turn_off_is_flagged_and_not_written(rig_of, tmp_path, capsys):
    # Servo 5 (a tibia, centred in the reference pose by the file) reads 470 ticks (138 deg) off:
    # as near its end of travel as a half-turn horn from a centred one can read.
    rig = rig_of(Mounting.build(ROBOT, {5: 470}), bus=False)
    path = tmp_path / "robot.toml"
    path.write_text(TEXT)
    answers = tmp_path / "answers.toml"
    answers.write_text("in_reference_pose = true\nwrite = true\n")
    assert cli.main(["calibrate", "--port", rig.emulator.device, "--robot", str(path), "--answers", str(answers)]) == 2
    out, err = capsys.readouterr()
    assert ("front_left.tibia     id   5  direction +1  offset +90.00 -> +227.83 deg (+470 ticks)  FLAGGED: offset "
            "moved +137.8 deg (+470 ticks) from the file's, near a half turn: a horn seated or read half a turn off?") in out
    assert "recheck, joint 3 of 18: left front tibia (front_left.tibia, servo 5): looks like a slip" in err
    assert path.read_text() == TEXT


def test_a_person_asked_again_is_told_the_place_poses_the_joint_and_may_quit(rig_of, tmp_path, monkeypatch,
                                                                             capsys):
    rig = rig_of(Mounting.build(ROBOT, {5: 470}), bus=False)  # the half-turn horn above, with a person
    path = tmp_path / "robot.toml"
    path.write_text(TEXT)
    asked = []
    replies = iter(["keep", "keep", "", "again", "", "quit"])  # steps, posed, again, posed again, quit
    monkeypatch.setattr("builtins.input", lambda prompt="": asked.append(prompt) or next(replies))
    assert cli.main(["calibrate", "--port", rig.emulator.device, "--robot", str(path)]) == 2
    place = "recheck, joint 3 of 18: left front tibia (front_left.tibia, servo 5)"
    assert asked[3:] == ["measure it again, confirm it as found, or quit without writing? [again/confirm/quit] ",
                         f"{place}: put it back in the reference pose (-90 deg), then press Enter ",
                         "measure it again, confirm it as found, or quit without writing? [again/confirm/quit] "]
    out, err = capsys.readouterr()
    assert out.count(f"{place}: looks like a slip: offset moved +137.8 deg (+470 ticks)") == 2  # read again, as far
    assert err == f"hexbot: robot file {path} (--robot)\nhexbot: quit at a flagged result; nothing written\n"
    assert path.read_text() == TEXT


@pytest.mark.parametrize("ticks, flagged", [(460, False), (461, True), (-461, True)])
def test_an_offset_is_flagged_from_135_deg_a_half_turn_less_45(ticks, flagged):
    joints = list(ROBOT.joints)
    joints[0] = replace(joints[0], offset=joints[0].offset + ticks * TICK)
    slips = find_slips(ROBOT, tuple(joints), set())
    assert [(s.joint, s.rule) for s in slips] == ([("front_left.coxa", "offset")] if flagged else [])


def test_mirror_twins_agree_as_the_shipped_file_and_only_found_directions_are_judged():
    twins = mirror_twins(ROBOT)
    assert len(twins) == 18
    assert {(t.joint, t.twin, t.product) for t in twins.values() if t.joint.startswith("rear_left")} == {
        ("rear_left.coxa", "rear_right.coxa", 1), ("rear_left.femur", "rear_right.femur", -1),
        ("rear_left.tibia", "rear_right.tibia", -1)}
    assert find_slips(ROBOT, ROBOT.joints, set(ROBOT.joint_names)) == []
    joints = list(ROBOT.joints)
    i = ROBOT.joint_names.index("rear_right.coxa")
    joints[i] = replace(joints[i], direction=-1)
    assert find_slips(ROBOT, tuple(joints), set()) == []  # kept from the file: nobody answered
    # Both found, one changed from the file: that one is the likely slip.
    slips = find_slips(ROBOT, tuple(joints), {"rear_left.coxa", "rear_right.coxa"})
    assert [(s.joint, s.rule) for s in slips] == [("rear_right.coxa", "mirror")]
    assert "equal directions" in slips[0].why


# --- consent -------------------------------------------------------------------------------------


def test_no_motion_and_no_write_without_consent(rig_of):
    rig = rig_of(Mounting.random(ROBOT, 10))
    hands = Hands(rig.emulator, consent=False)
    hands.pose_reference()
    with pytest.raises(CalibrationAborted, match="no consent to move"):
        calibrate(rig.bus, ROBOT, FAST, hands)
    counts = rig.emulator.counts
    assert (rig.total(counts.eeprom_writes), rig.total(counts.ram_writes), rig.total(counts.driven)) == (0, 0, 0)


def test_torque_is_released_only_with_consent(rig_of):
    rig = rig_of()
    rig.bus.set_torque([7], True)
    hands = Hands(rig.emulator, consent=False)
    with pytest.raises(CalibrationAborted, match="torque left on"):
        calibrate(rig.bus, ROBOT, Plan(), hands)
    assert rig.emulator.read_register(7, "torque_enable") == 1
    hands.agree = True
    calibrate(rig.bus, ROBOT, Plan(), hands)
    assert hands.asked == ["release_torque", "release_torque"]
    assert rig.emulator.read_register(7, "torque_enable") == 0


def test_a_nudge_switches_torque_off_and_restores_the_servo_when_the_answer_fails(rig_of):
    rig = rig_of()
    session = CalibrationSession(rig.bus, ROBOT)

    def ctrl_c():
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        session.nudge("rear_left.coxa", ctrl_c, speed=math.radians(300))
    assert rig.emulator.read_register(7, "torque_enable") == 0
    assert rig.emulator.read_register(7, "torque_limit") == 1023
    assert rig.total(rig.emulator.counts.eeprom_writes) == 0


def test_a_nudge_the_servo_refuses_still_ends_with_torque_off(rig_of):
    rig = rig_of()
    here = rig.bus.read_register(7, "present_position")
    rig.bus.write_register(7, "ccw_angle_limit", here + 5)  # the nudge's goal lies beyond it
    rig.bus.write_register(7, "cw_angle_limit", here - 5)
    with pytest.raises(HexbotError, match="rejected writing .* to goal_position: angle_limit error"):
        CalibrationSession(rig.bus, ROBOT).nudge("rear_left.coxa", lambda: True)
    assert rig.emulator.read_register(7, "torque_enable") == 0
    assert rig.emulator.read_register(7, "torque_limit") == 1023


def test_interactive_motion_declined_moves_nothing(rig_of, tmp_path, monkeypatch):
    rig = rig_of(bus=False)
    path = tmp_path / "robot.toml"
    path.write_text(TEXT)
    replies = iter(["motion", "keep", "", "n"])
    monkeypatch.setattr("builtins.input", lambda prompt="": next(replies))
    assert cli.main(["calibrate", "--port", rig.emulator.device, "--robot", str(path)]) == 2
    assert rig.total(rig.emulator.counts.driven) == 0 and rig.total(rig.emulator.counts.eeprom_writes) == 0
    assert path.read_text() == TEXT


def test_servo_setup_writes_eeprom_only_after_yes(rig_of, monkeypatch, capsys):
    rig = rig_of(bus=False)
    port = rig.emulator.device
    monkeypatch.setattr("builtins.input", lambda prompt="": "n")
    assert cli.main(["servo", "setup", "--port", port]) == 2
    assert rig.total(rig.emulator.counts.eeprom_writes) == 0
    assert "hexbot: nothing written" in capsys.readouterr().err
    assert cli.main(["servo", "setup", "--port", port, "--yes"]) == 0
    # Return delay, both angle limits (the factory 0..1023 fits no joint), status return level is right already.
    assert "wrote 54 EEPROM registers" in capsys.readouterr().out
    written = rig.total(rig.emulator.counts.eeprom_writes)
    # Each write at least once; a reply late on a loaded machine makes the driver send it again
    # (at most its two retries), which rewrites the same value.
    assert 3 * 18 <= written <= 3 * 3 * 18
    assert all(rig.emulator.read_register(i, "return_delay_time") == 0 for i in ROBOT.servo_ids)
    assert cli.main(["servo", "setup", "--port", port]) == 0  # nothing left to write: not even asked
    assert "already have the EEPROM settings" in capsys.readouterr().out
    assert rig.total(rig.emulator.counts.eeprom_writes) == written


# --- set-id -------------------------------------------------------------------------------------


@pytest.fixture
def replacement():
    """A new servo alone on the bus (factory ID 1), and a robot servo with ID 5."""
    with ServoEmulator((1, 5)) as emulator:
        yield emulator


def test_set_id_gives_a_replacement_servo_its_id(capsys):
    with ServoEmulator((1,)) as emulator:
        assert cli.main(["servo", "set-id", "--port", emulator.device, "1", "11"]) == 0
        assert emulator.read_register(1, "id") == 11
        assert emulator.counts.eeprom_writes[1] == 1
        with Ax12Bus(emulator.device, timeout=PATIENT, echo=False) as bus:
            assert [s.servo_id for s in bus.scan(range(0, 20))] == [11]
    assert "servo 1 now answers to ID 11" in capsys.readouterr().out


@pytest.mark.parametrize("old, new, says", [
    (1, 5, "a servo already answers to ID 5"),
    (9, 11, "no servo answers to ID 9"),
    (1, 1, "the servo already has ID 1"),
    (1, 254, "servo ids go 0..253"),
])
def test_set_id_refuses_a_duplicate_or_a_missing_servo_and_writes_nothing(replacement, capsys, old, new, says):
    assert cli.main(["servo", "set-id", "--port", replacement.device, str(old), str(new)]) == 2
    [err] = after_robot_line(capsys.readouterr().err)
    assert says in err
    assert sum(replacement.counts.eeprom_writes.values()) == 0


# --- the command line ----------------------------------------------------------------------------


def test_unattended_calibrate_from_answers_then_check(rig_of, tmp_path, capsys):
    mounting = Mounting.build(ROBOT, {1: 12, 5: -7, 16: 30})  # horns off; directions as the file says
    rig = rig_of(mounting, bus=False)
    answers = tmp_path / "answers.toml"
    answers.write_text("in_reference_pose = true\nwrite = true\n")
    out = tmp_path / "mine.toml"
    assert cli.main(["calibrate", "--port", rig.emulator.device, "--answers", str(answers), "--out", str(out)]) == 0
    shown = capsys.readouterr().out
    assert "front_left.coxa      id   1  direction +1  offset +0.00 -> +3.52 deg (+12 ticks)" in shown
    assert "middle_right.femur   id  16  direction -1  offset +0.00 -> +8.80 deg (+30 ticks)" in shown
    assert shown.count("unchanged") == 15
    assert f"load {out} in every hexbot command from now on (robot = it, in {config_path()})? no (answers)" in shown
    assert not config_path().exists()  # configure = true would have written it
    assert_recovered(load_robot(out).joints, mounting)
    assert rig.total(rig.emulator.counts.eeprom_writes) == 0
    assert cli.main(["calibrate", "--check", "--reference", "--port", rig.emulator.device, "--robot", str(out)]) == 1
    assert "return delay time 250, want 0" in capsys.readouterr().out  # servo setup is still to run


def test_an_answers_file_names_the_written_file_in_the_configuration_only_when_it_says_so(tmp_path):
    robot = load_robot()
    said = []
    for text, agreed in (("write = true\n", False), ("write = true\nconfigure = true\n", True)):
        answers = tmp_path / "answers.toml"
        answers.write_text(text)
        operator = ScriptedOperator(load_answers(answers, robot), say=said.append)
        assert operator.consent("configure", "load it?") is agreed
    assert said == ["load it? no (answers)", "load it? yes (answers)"]


def test_unattended_calibrate_needs_to_be_told_the_robot_is_posed(rig_of, tmp_path, capsys):
    rig = rig_of(bus=False)
    answers = tmp_path / "answers.toml"
    answers.write_text("write = true\n")
    out = tmp_path / "mine.toml"
    assert cli.main(["calibrate", "--port", rig.emulator.device, "--answers", str(answers), "--out", str(out)]) == 2
    assert "in_reference_pose = true" in capsys.readouterr().err and not out.exists()


@pytest.mark.parametrize("text, says", [
    ("directions = 'sideways'\n", "directions must be keep, hand or motion"),
    ("wirte = true\n", "wirte: unknown answer"),
    ("write = 'yes'\n", "write: must be a bool"),
    ("[moved_positive]\n'front_left.knee' = true\n", "moved_positive.front_left.knee: no such joint"),
    ("[moved_positive]\n'front_left.coxa' = [true, 'no']\n",
     "moved_positive.front_left.coxa: must be true or false, or a list of them, got [True, 'no']"),
    ("[recheck]\n'front_left.coxa' = 'maybe'\n",
     "recheck.front_left.coxa: must be \"again\" or \"confirm\", or a list of them, got 'maybe'"),
    ("recheck = 'again'\n", "recheck: must be a table of answers by joint"),
])
def test_a_bad_answers_file_is_refused_in_one_line(tmp_path, capsys, text, says):
    answers = tmp_path / "answers.toml"
    answers.write_text(text)
    assert cli.main(["calibrate", "--port", "/dev/hexbot-none", "--answers", str(answers),
                     "--out", str(tmp_path / "o.toml")]) == 2
    [err] = after_robot_line(capsys.readouterr().err)
    assert says in err and str(answers) in err


def test_the_shipped_description_is_never_rewritten(capsys):
    assert cli.main(["calibrate", "--port", "/dev/hexbot-none", "--yes"]) == 2
    assert "--out FILE is needed" in capsys.readouterr().err


def test_interactive_calibrate_asks_before_writing(rig_of, tmp_path, monkeypatch, capsys):
    rig = rig_of(Mounting.build(ROBOT, {7: -9}), bus=False)
    path = tmp_path / "robot.toml"
    path.write_text(TEXT)
    asked = []
    replies = iter(["keep", "keep", "", "n"])
    monkeypatch.setattr("builtins.input", lambda prompt="": asked.append(prompt) or next(replies))
    assert cli.main(["calibrate", "--port", rig.emulator.device, "--robot", str(path)]) == 2
    assert path.read_text() == TEXT and "reference pose" in asked[2] and "write 1 changed joints" in asked[3]
    replies = iter(["keep", "keep", "", "y", "y"])  # ... write, and load it from now on
    capsys.readouterr()
    assert cli.main(["calibrate", "--port", rig.emulator.device, "--robot", str(path)]) == 0
    assert load_robot(path).joints[ROBOT.joint_names.index("rear_left.coxa")].offset == pytest.approx(-9 * TICK,
                                                                                                         abs=0.01)
    config = config_path()
    assert asked[-1] == f"load {path} in every hexbot command from now on (robot = it, in {config})? [y/N] "
    assert load_config().robot == path
    out = capsys.readouterr().out
    assert f"wrote {config}: robot = {path}" in out
    assert f"now run 'hexbot servo setup --port {rig.emulator.device}' so" in out  # no --robot needed any more
