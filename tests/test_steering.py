"""Steering through the runtime: the IK gait under command sources, on the in-process hardware.

What a user of a steered robot relies on: a command that jumps (full forward to full reverse)
never moves a joint faster than the speed cap, a source that goes silent leaves the robot
standing within the time the docs state, and the run's ticks carry the command they followed.
"""

import random

import numpy as np

from fake_hardware import FakeClock, FakeHardware
from fuzzing import random_line
from hexbot.command import STAND, Command
from hexbot.command.sources import Script, ScriptStep
from hexbot.command.stream import Lines, StreamSource
from hexbot.gaits.ik import IkGait
from hexbot.kinematics import rest_pose
from hexbot.robot import load_robot
from hexbot.runtime import Runtime, RuntimeConfig

ROBOT = load_robot()


def steered_run(gait, commands, duration, clock=None, on_tick=None):
    """A run of `gait` under `commands` on the in-process hardware and clock (which misses no
    deadline); the report, the hardware (its goals), and the gait phase's ticks that sent goals."""
    clock = clock or FakeClock()
    hardware = FakeHardware(ROBOT, clock, start=rest_pose(ROBOT))
    ticks = []

    def heard(record):
        ticks.append(record)
        if on_tick is not None:
            on_tick(record)

    runtime = Runtime(ROBOT, gait, hardware, RuntimeConfig(), clock=clock, rest_pose=rest_pose(ROBOT),
                      on_tick=heard, commands=commands)
    report = runtime.run(duration)
    return report, hardware, [t for t in ticks if t.phase == "gait" and t.command is not None]


def test_full_forward_to_full_reverse_never_outruns_the_speed_cap():
    gait = IkGait(ROBOT)
    full = gait.limits.max_speed
    report, hardware, ticks = steered_run(
        gait, Script((ScriptStep(Command(vx=full), 2.0), ScriptStep(Command(vx=-full), 2.0),
                      ScriptStep(Command(vx=full), 2.0))), 6.0)
    assert report.ended == "completed" and report.torque_off
    goals = hardware.goals()
    step = np.abs(np.diff(goals, axis=0)).max()
    assert step <= ROBOT.max_joint_speed / 50 + 1e-12
    # The gait itself kept under the cap: the safety filter had nothing to clamp.
    assert report.clamped_ticks == 0
    # Each tick carries the command it followed, in step with the script.
    assert ticks[10].drive == Command(vx=full) and ticks[150].drive == Command(vx=-full)


def test_a_silent_source_leaves_the_robot_standing_within_its_timeout_and_the_settle_time():
    gait = IkGait(ROBOT)
    clock = FakeClock()
    source = StreamSource(gait.limits, "a test channel", timeout=0.5, clock=clock.now)
    asked = []

    class Feeding:
        """The sender: one walking message as the walk begins (the runtime asks first for the pose
        to ramp to, then at every tick of the walk), then nothing."""

        def command(self, t):
            asked.append(t)
            if len(asked) == 2:
                source.handle(b'{"vx": 0.12, "wz": 0.2}')
            return source.command(t)

    standing_at = []

    def watch(record):
        if record.phase == "gait" and record.command is not None and gait.standing and not standing_at:
            standing_at.append(record.time)

    report, _, walk = steered_run(gait, Feeding(), 5.0, clock, watch)
    began = walk[0].time
    assert walk[1].drive == Command(vx=0.12, wz=0.2)  # it walked
    silent_from = next(t.time for t in walk if t.drive == STAND)
    assert silent_from - began <= 0.5 + 0.02 + 1e-9  # the timeout, to the tick
    assert standing_at and standing_at[0] - began <= 0.5 + gait.settle_time + 0.04
    assert report.ended == "completed" and report.torque_off


def test_a_fuzzed_stream_never_moves_a_goal_beyond_the_limits_nor_stops_the_loop():
    """Malformed, huge and out-of-range messages, mixed with good ones, several a tick, fed to the
    source a running IK walk follows: every goal stays within the joint limits and the speed cap,
    the gait never needs the safety filter, and the walk runs to its end."""
    gait = IkGait(ROBOT)
    limits = gait.limits
    clock = FakeClock()
    source = StreamSource(limits, "fuzz", timeout=0.5, clock=clock.now)
    rng = random.Random(15)
    lines = Lines()
    sent = []

    class Fuzzing:
        def command(self, t):
            for _ in range(rng.randrange(1, 6)):
                if rng.random() < 0.2:  # now and then a good message, so the robot walks and turns
                    line = (f'{{"vx": {rng.uniform(-1, 1) * limits.max_speed:.4f}, '
                            f'"wz": {rng.uniform(-0.5, 0.5) * limits.max_turn:.4f}}}').encode()
                else:
                    line = random_line(rng)
                sent.append(line)
                for piece in lines.feed(line + b"\n"):
                    source.handle(piece)
            return source.command(t)

    report, hardware, _ = steered_run(gait, Fuzzing(), 20.0, clock)
    print(f"loop fuzz: {len(sent)} messages tried, {source.accepted} accepted, {source.refused} refused")
    assert len(sent) > 2500 and source.accepted > 100 and source.refused > 1500
    assert report.ended == "completed" and report.ticks == 1000 and report.torque_off
    goals = hardware.goals()
    lower = np.array([j.lower for j in ROBOT.joints])
    upper = np.array([j.upper for j in ROBOT.joints])
    assert np.all(goals >= lower - 1e-12) and np.all(goals <= upper + 1e-12)
    assert np.abs(np.diff(goals, axis=0)).max() <= ROBOT.max_joint_speed / 50 + 1e-12
    assert report.clamped_ticks == 0
