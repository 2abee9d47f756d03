"""The fake robot's body odometry: the IK gait walks at its nominal speed, straight; standing is still."""

from __future__ import annotations

import math
import signal
import subprocess
import sys

import numpy as np
import pytest
from waiting import read_line, wait_until

from hexbot.fakes.body import (TRAJECTORY_FIELDS, LegOdometry, TrajectoryRecorder, level_tilt, planar_motion,
                               read_trajectory, support_feet)
from hexbot.gaits import play
from hexbot.gaits.ik import IkGait, IkParams
from hexbot.kinematics import body_ik, standing_feet
from hexbot.robot import load_robot

ROBOT = load_robot(None)


def walk(gait: IkGait, cycles: float, rate: float) -> LegOdometry:
    body = LegOdometry(ROBOT)
    ticks = int(round(cycles * gait.period * rate)) + 1
    for k, angles in enumerate(play(gait, gait.default_command, 1 / rate, ticks)):
        body.update(k / rate, angles)
    return body


@pytest.mark.parametrize("rate", [100.0, 137.0])  # on the gait's half-period grid, and off it
def test_ik_tripod_walks_forward_at_its_nominal_speed_and_straight(rate):
    gait = IkGait(ROBOT)
    cycles = 6
    s = walk(gait, cycles, rate).state
    speed = s.x / s.t
    assert speed == pytest.approx(gait.params.speed, rel=0.01)
    assert abs(s.y) < 1e-3 * s.x  # under 1 mm a metre sideways
    assert abs(s.yaw) < math.radians(0.1)
    assert s.z == pytest.approx(gait.params.stance_height, abs=1e-6)  # the body rides at the stance height
    assert abs(s.roll) < 1e-6 and abs(s.pitch) < 1e-6


def test_speed_follows_the_gait_parameters():
    params = IkParams(step_length=0.05, period=1.2)
    gait = IkGait(ROBOT, params)
    s = walk(gait, 4, 100.0).state
    assert s.x / s.t == pytest.approx(0.05 / 0.6, rel=0.01)


def test_a_tripod_carries_the_body_and_the_swinging_feet_do_not():
    gait = IkGait(ROBOT)
    body = LegOdometry(ROBOT)
    # Over the first quarter cycle the first tripod stands and the second swings.
    for k, angles in enumerate(play(gait, gait.default_command, 1 / 100, 24)):
        state = body.update(k / 100, angles)
    legs = [leg.name for leg in ROBOT.legs]
    on_ground = {name for name, flag in zip(legs, state.support) if flag == "1"}
    assert on_ground == {"front_left", "middle_right", "rear_left"}
    assert state.x == pytest.approx(gait.params.speed * 0.23, rel=0.02)


def test_a_standing_robot_does_not_move():
    pose = body_ik(ROBOT, standing_feet(ROBOT, 0.13, 0.09))
    body = LegOdometry(ROBOT)
    for k in range(200):
        state = body.update(k / 100, pose)
    assert (state.x, state.y, state.yaw) == (0.0, 0.0, 0.0)
    assert state.z == pytest.approx(0.09)
    assert state.support == "111111"


def test_a_body_lowering_on_its_feet_stays_in_place():
    body = LegOdometry(ROBOT)
    for k, height in enumerate(np.linspace(0.12, 0.05, 50)):
        state = body.update(k / 50, body_ik(ROBOT, standing_feet(ROBOT, 0.13, height)))
    assert math.hypot(state.x, state.y) < 1e-9 and abs(state.yaw) < 1e-9
    assert state.z == pytest.approx(0.05)


def test_planar_motion_recovers_a_rigid_move():
    rng = np.random.default_rng(3)
    before = rng.uniform(-0.2, 0.2, (4, 3))
    dx, dy, dyaw = 0.012, -0.004, math.radians(3)
    c, s = math.cos(dyaw), math.sin(dyaw)
    # The body moved by (dx, dy, dyaw): a foot fixed in the world is, in the new body frame, the inverse move.
    rel = before[:, :2] - (dx, dy)
    after = np.column_stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], before[:, 2]])
    assert planar_motion(before, after) == pytest.approx((dx, dy, dyaw), abs=1e-12)


def test_support_is_the_three_lowest_and_any_as_low():
    assert support_feet(np.array([-0.1, -0.09, -0.1, -0.08, -0.1, -0.07]), 1e-4).tolist() == \
        [True, False, True, False, True, False]
    assert support_feet(np.array([-0.1, -0.1, -0.1, -0.1, -0.09, -0.1]), 1e-4).tolist() == \
        [True, True, True, True, False, True]
    assert support_feet(np.array([-0.1, -0.05, -0.06, -0.07, -0.04, -0.03]), 1e-4).sum() == 3


def test_tilt_of_feet_on_a_slope():
    # Feet on a plane rising 2 % towards +x in the body frame: the nose is pitched down by atan(0.02).
    feet = np.array([[0.1, 0.1, -0.1 + 0.002], [-0.1, 0.1, -0.1 - 0.002], [0.0, -0.1, -0.1]])
    roll, pitch = level_tilt(feet)
    assert pitch == pytest.approx(math.atan(0.02), rel=1e-6) and roll == pytest.approx(0.0, abs=1e-12)


def test_recorder_writes_a_row_per_sample_and_reads_back(tmp_path):
    gait = IkGait(ROBOT)
    gait.start(gait.default_command)
    clock = iter(np.arange(0, 100, 0.01))
    times = []

    def sample():
        t = next(clock)
        times.append(t)
        return t, gait.step(0.01 if len(times) > 1 else 0.0, gait.default_command)

    path = tmp_path / "trajectory.csv"
    with TrajectoryRecorder(sample, LegOdometry(ROBOT), path, rate=1000.0) as recorder:
        wait_until(lambda: recorder.samples >= 20, lambda: f"20 samples from the recorder (it took {recorder.samples})")
    trajectory = read_trajectory(path)
    assert path.read_text().splitlines()[0] == ",".join(TRAJECTORY_FIELDS)
    assert len(trajectory.t) == recorder.samples == len(times)
    assert trajectory.t.tolist() == times
    assert np.all(np.diff(trajectory.x) >= 0) and trajectory.x[-1] > 0
    x, _, z, _ = trajectory.at((times[3] + times[4]) / 2)
    assert x == pytest.approx((trajectory.x[3] + trajectory.x[4]) / 2) and z == pytest.approx(0.1)


def test_servo_emulator_records_a_still_robot_until_it_stops(tmp_path):
    path = tmp_path / "body.csv"
    process = subprocess.Popen([sys.executable, "-m", "hexbot", "emulate", "servos", "--trajectory", str(path)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert read_line(process.stdout, "the emulator's device path").startswith("/dev/")
        wait_until(lambda: path.exists() and len(path.read_text().splitlines()) >= 20,
                   f"20 lines in {path.name} (the emulator flushes its rows in batches)")
    finally:
        process.send_signal(signal.SIGTERM)
        try:
            _, stderr = process.communicate(timeout=10)
        finally:
            process.kill()  # ends it if SIGTERM did not within the deadline; nothing if it did
    assert process.returncode == 0, stderr
    trajectory = read_trajectory(path)
    assert len(trajectory.t) >= 10  # rows are buffered: at least those flushed before the stop
    # 100 Hz on the emulator's clock (time.monotonic), generous for a loaded machine.
    assert 0.005 < np.median(np.diff(trajectory.t)) < 0.05
    # Servos at their centres with torque off: femurs level, tibias straight down, nothing moves.
    assert np.all(trajectory.x == 0) and np.all(trajectory.yaw == 0)
    assert trajectory.z == pytest.approx(np.full(len(trajectory.z), ROBOT.geometry.tibia))


def test_trajectory_needs_every_servo_of_the_robot(tmp_path):
    result = subprocess.run([sys.executable, "-m", "hexbot", "emulate", "servos", "--ids", "1-6",
                             "--trajectory", str(tmp_path / "b.csv")], capture_output=True, text=True, timeout=30)
    assert result.returncode == 2 and "--trajectory need the servos of" in result.stderr
