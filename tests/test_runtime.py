"""The runtime's logic with an injected clock and in-process hardware: timing, phases, safety, faults.

The real hardware boundary, driver and emulator are exercised in test_hardware.py and end to end
in test_cli.py; here the hardware is a recorder so each rule (no drift, safe start, safe stop,
fault bounds) can be checked exactly.
"""

from __future__ import annotations

import math
import os
import signal

import numpy as np
import pytest

from fake_hardware import FakeClock, FakeHardware
from hexbot.command import Command, CommandLimits, EndOfCommands
from hexbot.errors import STOP_SIGNALS, HexbotError, ServoTimeout, StopSignal
from hexbot.gaits import TimedGait
from hexbot.robot import load_robot
from hexbot.hardware import JointFeedback, JointRead
from hexbot.runtime import RateLoop, RunReport, Runtime, RuntimeConfig, ServoHealth, stop_on_signals
from hexbot.safety import SafetyFilter

ROBOT = load_robot()
LIMITS = SafetyFilter.for_robot(ROBOT, 0.02)


class SwayGait(TimedGait):
    """A small sinusoid around a standing pose: inside every limit, never too fast."""

    joint_names = ROBOT.joint_names
    period = 1.0

    def __init__(self):
        self.stand = np.clip(np.tile([0.0, 0.3, -1.6], 6), LIMITS.lower, LIMITS.upper)

    def angles(self, t: float) -> np.ndarray:
        return self.stand + 0.1 * math.sin(2 * math.pi * t / self.period)


REST = np.tile([0.0, 0.6, -2.2], 6)


def make(clock=None, start=None, config=RuntimeConfig(), gait=None):
    clock = clock or FakeClock()
    hardware = FakeHardware(ROBOT, clock, start)
    runtime = Runtime(ROBOT, gait or SwayGait(), hardware, config, clock=clock, rest_pose=REST)
    return runtime, hardware, clock


# --- the rate loop ---------------------------------------------------------------------------


def test_rate_loop_keeps_its_grid_without_drift():
    clock = FakeClock(wake_latency=0.0002)
    loop = RateLoop(0.02, clock)
    for _ in range(5000):
        loop.wait()
        clock.spend(0.013)  # work that fits in the period
    assert loop.missed == 0
    # The 5000th deadline is exactly 5000 periods after the start: latencies never accumulate.
    assert clock.now() == pytest.approx(loop.t0 + 5000 * 0.02 + 0.0002 + 0.013)
    assert max(loop.jitter) == pytest.approx(0.0002)


def test_rate_loop_counts_missed_deadlines_and_skips_them():
    clock = FakeClock()
    loop = RateLoop(0.02, clock)
    loop.wait()
    clock.spend(0.065)  # overruns the next three deadlines (0.04, 0.06 and 0.08 pass by 0.085)
    t = loop.wait()
    assert loop.missed == 3
    assert t == pytest.approx(0.1)  # back on the grid, not 0.02 late forever
    assert clock.now() == pytest.approx(loop.t0 + 0.1)


# --- phases --------------------------------------------------------------------------------


def test_safe_start_reads_pose_holds_it_enables_torque_then_ramps_from_there():
    lying = np.tile([0.0, 1.0, -2.4], 6)
    runtime, hardware, _ = make(start=lying)
    report = runtime.run(duration=1.0)
    kinds = [c[0] for c in hardware.calls]
    assert kinds[:3] == ["pose", "speed_cap", "torque_on"]
    assert hardware.calls[1][1] == ROBOT.max_joint_speed  # the servos' own cap backs up the software's
    # Torque comes on holding the present pose: a servo turned by hand while limp must not jump
    # back to a stale goal.
    np.testing.assert_allclose(hardware.calls[2][1], lying, atol=1e-9)
    goals = hardware.goals()
    # The first ramp goal is within one speed-capped step of where the robot lay, not a jump.
    assert np.max(np.abs(goals[0] - lying)) <= ROBOT.max_joint_speed / 50 + 1e-9
    assert report.start_ticks >= 50  # at least 1 s at 50 Hz
    np.testing.assert_allclose(goals[report.start_ticks], SwayGait().angles(0.0), atol=1e-9)


def test_run_walks_for_the_duration_then_sits_and_disables_torque():
    runtime, hardware, _ = make()
    report = runtime.run(duration=2.0)
    assert report.ended == "completed" and not report.failed
    assert report.ticks == 100
    assert report.missed_deadlines == 0
    np.testing.assert_allclose(hardware.goals()[-1], REST, atol=1e-9)
    assert hardware.calls[-1] == ("torque_off",)  # after the last goal, and once
    assert [c[0] for c in hardware.calls].count("torque_off") == 1
    assert not any(hardware.torque.values())
    assert report.torque_off and report.torque_unconfirmed == []
    assert (report.max_temperature_c, report.min_voltage_v) == (35.0, 12.0)


def test_the_loop_runs_with_what_the_process_holds_out_of_the_collectors_reach():
    # A full collection of torch's or MuJoCo's objects takes a tick or more: not while the loop runs.
    import gc

    frozen = []

    class WatchedGait(SwayGait):
        def angles(self, t):
            frozen.append(gc.get_freeze_count())
            return super().angles(t)

    runtime, _, _ = make(gait=WatchedGait())
    gc.unfreeze()  # the harness's own freeze (tests/conftest.py): nothing is frozen but what the run freezes
    assert gc.get_freeze_count() == 0
    runtime.run(duration=0.2)
    assert frozen and min(frozen) > 0
    assert gc.get_freeze_count() == 0  # handed back once the run is over


def test_stop_request_ends_the_gait_and_still_sits_down():
    runtime, hardware, clock = make()
    gait = runtime.gait
    original = gait.angles

    def angles(t):
        if t > 0.5:
            runtime.request_stop("interrupted (Ctrl-C)")
        return original(t)

    gait.angles = angles
    report = runtime.run(duration=60.0)
    assert report.ended == "interrupted (Ctrl-C)" and not report.failed
    assert report.ticks < 30
    assert report.stop_ticks >= 50
    np.testing.assert_allclose(hardware.goals()[-1], REST, atol=1e-9)
    assert report.torque_off


def test_every_goal_respects_limits_and_speed_cap():
    class WildGait(SwayGait):
        def angles(self, t):
            return np.full(18, 5.0 * (-1) ** int(t * 10))  # far outside limits, flipping

    runtime, hardware, _ = make(gait=WildGait())
    report = runtime.run(duration=1.0)
    goals = hardware.goals()
    assert np.all(goals >= LIMITS.lower - 1e-12) and np.all(goals <= LIMITS.upper + 1e-12)
    step = np.max(np.abs(np.diff(goals, axis=0)))
    assert step <= ROBOT.max_joint_speed / 50 + 1e-9
    assert report.clamped_ticks > 0


# The speed cap, worked out by hand from the robot file: max_joint_speed_dps = 300 at 50 Hz is
# 6 degrees a tick, whatever a target asks for.
CAP_STEP_DEG = 6.0


@pytest.mark.parametrize("end", ["upper", "lower"])
def test_a_far_target_is_approached_at_the_cap_every_tick_then_held(end):
    # From the middle of each joint's range to the end of it: coxa 75 deg, femur 95, tibia 80 (the
    # robot file's limits), covered in whole 6-degree steps and one last part-step.
    safety = SafetyFilter.for_robot(ROBOT, 0.02)
    start = (LIMITS.lower + LIMITS.upper) / 2
    target = getattr(LIMITS, end)
    safety.reset(start)
    poses = [start] + [safety(target) for _ in range(20)]
    moves = np.degrees(np.abs(np.diff(poses, axis=0)))  # one row a tick, a column a joint
    by_hand = {"coxa": [6.0] * 12 + [3.0], "femur": [6.0] * 15 + [5.0], "tibia": [6.0] * 13 + [2.0]}
    for i, joint in enumerate(ROBOT.joints):
        expected = by_hand[joint.segment] + [0.0] * (20 - len(by_hand[joint.segment]))
        np.testing.assert_allclose(moves[:, i], expected, atol=1e-9, err_msg=joint.name)
    np.testing.assert_allclose(poses[-1], target, atol=1e-12)  # there, and held


def test_a_jump_of_the_gait_mid_walk_reaches_the_servos_at_the_cap_both_ways():
    # A glitch upstream (a gait, a model) asks every joint to jump 27 degrees and, half a second
    # later, back: the goals follow at 6 degrees a tick, four whole steps and a half, each way.
    jump = math.radians(27.0)

    class JumpingGait(SwayGait):
        def angles(self, t):
            return self.stand + (jump if 0.5 <= t < 1.0 else 0.0)

    runtime, hardware, _ = make(gait=JumpingGait())
    report = runtime.run(duration=1.5)
    walk = hardware.goals()[report.start_ticks:report.start_ticks + report.ticks]
    moves = np.degrees(np.diff(walk, axis=0))
    moving = [row for row in moves if np.any(np.abs(row) > 1e-9)]
    expected = [CAP_STEP_DEG] * 4 + [3.0] + [-CAP_STEP_DEG] * 4 + [-3.0]
    assert len(moving) == len(expected), np.round(moving, 3)
    for row, step in zip(moving, expected):
        np.testing.assert_allclose(row, np.full(18, step), atol=1e-9)  # every joint, the same capped step


def test_missing_servo_refuses_to_start_without_enabling_torque():
    runtime, hardware, clock = make()
    hardware.fail(7, "silent")
    with pytest.raises(HexbotError, match=r"servo 7 \(rear_left.coxa\) did not answer"):
        runtime.run(duration=1.0)
    assert [c[0] for c in hardware.calls] == ["pose"]


# --- faults --------------------------------------------------------------------------------


def test_silent_servo_mid_run_keeps_rate_and_stops_after_the_bound():
    runtime, hardware, clock = make()
    hardware.fail(9, "silent", at=clock.now() + 3.0)  # during the gait phase
    report = runtime.run(duration=60.0)
    assert report.ended.startswith("fault: servo 9 (rear_left.femur) silent for more than 0.5 s")
    assert report.failed
    assert report.missed_deadlines == 0
    silent = [f for f in report.faults if f.servo == 9 and f.kind == "silent"]
    assert silent and silent[0].joint == "rear_left.femur"
    # Stopped within the bound plus one round-robin visit (18 servos / 6 reads = 3 ticks).
    assert silent[0].first_s <= 3.0 + 3 / 50 + 1e-9
    # The bound runs from the last clean reply, at most one visit (3 ticks) before the silence.
    stopped_at = (report.start_ticks + report.ticks) / 50
    assert 3.5 - 3 / 50 <= stopped_at <= 3.5 + 2 / 50
    np.testing.assert_allclose(hardware.goals()[-1], REST, atol=1e-9)
    assert report.torque_unconfirmed == [9]  # torque off was broadcast; 9 cannot confirm it


def test_a_servo_that_fails_as_torque_comes_on_ends_the_run_with_a_whole_report():
    runtime, hardware, clock = make()
    hardware.refuse = ServoTimeout(1, "servo 1 did not answer")  # as the speed cap is written, before torque on
    report = runtime.run(duration=1.0)
    assert report.ended == "error: servo 1 did not answer" and report.failed and report.ticks == 0
    assert report.tick_jitter_ms == report.bus_cycle_ms == {"p50": 0.0, "p99": 0.0, "max": 0.0}
    assert report.torque_off and [c[0] for c in hardware.calls] == ["pose", "torque_off"]


def test_persistent_alarm_stops_the_run_with_its_name():
    runtime, hardware, clock = make()
    hardware.fail(4, "overheating")
    report = runtime.run(duration=60.0)
    assert report.ended.startswith("fault: servo 4 (front_right.femur) reporting overheating for more than 0.5 s")
    assert any(f.kind == "overheating" and f.servo == 4 for f in report.faults)


def test_a_fault_while_sitting_down_is_reported_but_does_not_cut_the_stop_short():
    walked = make()[0].run(duration=2.0)  # the same run without a fault: when its stop ramp begins
    runtime, hardware, clock = make()
    hardware.fail(9, "silent", at=clock.now() + (walked.start_ticks + walked.ticks) / 50 + 0.3)
    report = runtime.run(duration=2.0)
    assert report.ended == "completed" and not report.failed
    assert [f.kind for f in report.faults if f.servo == 9] == ["silent"]
    assert report.stop_ticks >= 50  # the whole stop ramp, silent servo or not
    np.testing.assert_allclose(hardware.goals()[-1], REST, atol=1e-9)


def test_bus_failure_mid_run_ends_with_error_and_torque_off_attempt():
    runtime, hardware, clock = make()
    hardware.lose_bus_after = clock.now() + 2.0
    report = runtime.run(duration=60.0)
    assert report.ended.startswith("error: the serial port went away")
    assert report.failed and not report.sat_down  # only a bus that no longer answers leaves it standing
    assert hardware.calls[-1] == ("torque_off",)


class FailingGait(SwayGait):
    """Fails `after` s into the walk with `error`."""

    def __init__(self, error: Exception, after: float = 0.5):
        super().__init__()
        self.error, self.after = error, after

    def angles(self, t):
        if t > self.after:
            raise self.error
        return super().angles(t)


@pytest.mark.parametrize("error", [ZeroDivisionError("a bug"), HexbotError("foot 3 cannot reach that")],
                         ids=["a bug", "a HexbotError"])
def test_an_exception_in_the_gait_sits_the_robot_down_before_it_is_told(error):
    runtime, hardware, _ = make(gait=FailingGait(error))
    report = runtime.run(duration=60.0)
    assert report.failed and report.sat_down and report.torque_off
    assert report.stop_ticks >= 50
    np.testing.assert_allclose(hardware.goals()[-1], REST, atol=1e-9)  # the whole stop ramp, then torque off
    assert hardware.calls[-1] == ("torque_off",)
    if isinstance(error, HexbotError):
        assert report.ended == "error: foot 3 cannot reach that" and report.traceback is None
    else:
        assert report.ended == "error: ZeroDivisionError: a bug (a bug in hexbot; its traceback is in the report)"
        assert "ZeroDivisionError: a bug" in report.traceback and "in angles" in report.traceback


def test_a_listener_that_fails_while_sitting_down_is_dropped_not_the_robot():
    heard = []

    def listen(record):
        heard.append(record.phase)
        if record.phase == "stop":
            raise RuntimeError("a broken log")

    clock = FakeClock()
    hardware = FakeHardware(ROBOT, clock)
    runtime = Runtime(ROBOT, SwayGait(), hardware, clock=clock, rest_pose=REST, on_tick=listen)
    report = runtime.run(duration=0.5)
    assert heard.count("stop") == 1  # told once, then dropped
    assert report.sat_down and report.stop_ticks >= 50 and report.failed
    assert "RuntimeError: a broken log" in report.traceback
    np.testing.assert_allclose(hardware.goals()[-1], REST, atol=1e-9)


def test_a_source_that_ends_the_walk_ends_it_as_it_says():
    class Quits:
        def command(self, t):
            if t >= 0.5:
                raise EndOfCommands("quit (the x key)")
            return Command()

    clock = FakeClock()
    hardware = FakeHardware(ROBOT, clock)
    runtime = Runtime(ROBOT, SteeredSway(), hardware, clock=clock, rest_pose=REST, commands=Quits())
    report = runtime.run(duration=60.0)
    assert report.ended == "quit (the x key)" and not report.failed
    assert report.ticks == 25 and report.sat_down
    np.testing.assert_allclose(hardware.goals()[-1], REST, atol=1e-9)


class SteeredSway(SwayGait):
    """The sway, taking a command (which it ignores)."""

    limits = CommandLimits.uniform(0.1, [(0.2, 0.0)], height=(-0.01, 0.01), tilt=0.1)


def test_a_hang_up_goes_to_the_source_that_owns_the_terminal_and_never_stops_at_once():
    class OwnsTheTerminal:
        hung_up = 0

        def command(self, t):
            return Command()

        def hang_up(self):
            self.hung_up += 1

    runtime, _, _ = make()
    with stop_on_signals(runtime):
        os.kill(os.getpid(), signal.SIGHUP)
        assert runtime.stop_reason == STOP_SIGNALS[signal.SIGHUP]
        os.kill(os.getpid(), signal.SIGHUP)  # the shell passing the same hang-up on: not a second stop
        with pytest.raises(StopSignal):
            os.kill(os.getpid(), signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGTERM)
    source = OwnsTheTerminal()
    runtime, _, _ = make()
    runtime.commands = source
    with stop_on_signals(runtime):
        os.kill(os.getpid(), signal.SIGHUP)
    assert source.hung_up == 1 and runtime.stop_reason is None  # the keyboard stands the robot first


def test_stop_requested_before_start_never_enables_torque():
    runtime, hardware, _ = make()
    runtime.request_stop("interrupted (Ctrl-C)")
    report = runtime.run(duration=5.0)
    assert report.ended == "interrupted (Ctrl-C)"
    assert not any(c[0] in ("speed_cap", "torque_on", "cycle") for c in hardware.calls)


def test_an_abort_mid_walk_still_disables_torque():
    # A second Ctrl-C raises KeyboardInterrupt wherever the loop is; torque goes off regardless.
    class AbortingGait(SwayGait):
        def angles(self, t):
            if t > 0.5:
                raise KeyboardInterrupt
            return super().angles(t)

    runtime, hardware, _ = make(gait=AbortingGait())
    with pytest.raises(KeyboardInterrupt):
        runtime.run(duration=60.0)
    assert hardware.calls[-1] == ("torque_off",)
    assert not any(hardware.torque.values())


def test_phase_listener_hears_the_walk_begin_and_the_stop():
    heard = []
    clock = FakeClock()
    hardware = FakeHardware(ROBOT, clock)
    runtime = Runtime(ROBOT, SwayGait(), hardware, clock=clock, rest_pose=REST,
                      on_phase=lambda name: heard.append((name, len(hardware.goals()))))
    report = runtime.run(duration=1.0)
    assert heard == [("gait", report.start_ticks), ("stop", report.start_ticks + report.ticks)]


def test_tick_observer_hears_every_wake_up_and_what_each_tick_sent_and_read():
    records = []
    clock = FakeClock(wake_latency=0.0002)
    hardware = FakeHardware(ROBOT, clock)
    runtime = Runtime(ROBOT, SwayGait(), hardware, clock=clock, rest_pose=REST, on_tick=records.append)
    report = runtime.run(duration=1.0)
    ticked = [r for r in records if r.command is not None]
    for phase, count in (("start", report.start_ticks), ("gait", report.ticks), ("stop", report.stop_ticks)):
        assert sum(r.phase == phase for r in ticked) == count
    assert len(records) == len(ticked) + 3  # each phase ends on a wake-up that sends nothing
    np.testing.assert_allclose(np.array([r.command for r in ticked]), hardware.goals())
    assert [r.jitter for r in records] == pytest.approx([0.0002] * len(records))
    assert sum(r.missed for r in records) == report.missed_deadlines
    reads = [read.servo_id for r in ticked for read in r.reads]
    assert reads == [c[1] for c in hardware.calls if c[0] == "read"]
    assert all(read.feedback is not None and read.failure is None for r in ticked for read in r.reads)


# --- feedback reads: budget, age, the silence bound ----------------------------------------


def test_the_report_gives_each_servos_feedback_age_and_the_reads_per_second():
    runtime, hardware, _ = make()  # 6 of 18 servos read a tick: each one every 3 ticks
    report = runtime.run(duration=1.0)
    assert report.reads_per_s == pytest.approx(300.0)
    assert [age.servo for age in report.feedback_age] == list(ROBOT.servo_ids)
    # Read every third tick: 0, 20 or 40 ms old at a tick's end (older only before a first read).
    assert {age.p50_s for age in report.feedback_age} == {0.02}
    assert all(0.04 <= age.p99_s < 0.06 for age in report.feedback_age)
    oldest = max(age.p99_s for age in report.feedback_age)
    assert f"300 reads/s, feedback age p99 {oldest:.3f} s" in report.summary_line()
    rebuilt = RunReport(**report.to_dict())  # as `hexbot report` rebuilds it from the log
    assert rebuilt.summary_line() == report.summary_line()


def test_the_bus_gets_the_share_of_the_period_that_the_ticks_own_work_leaves():
    clock = FakeClock()
    runtime, hardware, _ = make(clock=clock)
    runtime.on_tick = lambda record: clock.spend(0.003)  # an observer that takes 3 ms of every tick
    runtime.run(duration=0.5)
    share = RuntimeConfig().bus_share * 0.02
    seconds = [budget.seconds for budget in hardware.budgets]
    assert seconds[0] == pytest.approx(share)  # the work is not known before the first tick
    assert all(budget <= share for budget in seconds)
    assert seconds[-1] == pytest.approx(share - 0.003, abs=2e-4)


@pytest.mark.parametrize("fits, rate, least", [
    (18, 50.0, 6),  # 18 servos x 8 reads in 0.5 s at 50 Hz: 5.76 reads a tick, so 6
    (18, 100.0, 3),  # twice the ticks in the same bound: half the reads each
    (2, 50.0, 2),  # a slow bus: what fits, and the start says what that leaves of the bound
])
def test_every_tick_makes_the_reads_the_silence_bound_was_planned_on_whatever_they_cost(fits, rate, least):
    runtime, hardware, _ = make(config=RuntimeConfig(rate=rate))
    hardware.reads_per_tick = fits
    report = runtime.run(duration=0.3)
    assert {budget.least for budget in hardware.budgets} == {least} and report.least_reads == least


def test_a_servo_that_cannot_be_read_within_the_silence_bound_is_refused_before_torque():
    runtime, hardware, _ = make(config=RuntimeConfig(rate=20.0))
    hardware.reads_per_tick = 1  # 18 ticks of 50 ms between two reads of a servo: 0.9 s
    hardware.advice = "set the adapter's latency timer to 1 ms"
    with pytest.raises(HexbotError, match=r"cannot start: 1 of 18 servos are read a tick at 20 Hz, so each is "
                                          r"read every 0.90 s, longer than the 0.5 s .*latency timer to 1 ms"):
        runtime.run(duration=1.0)
    assert [c[0] for c in hardware.calls] == ["pose"]  # never enabled torque


def test_a_bound_that_one_lost_reply_would_break_is_said_before_torque_comes_on():
    heard = []
    runtime, hardware, _ = make()
    hardware.reads_per_tick = 1  # each servo every 0.36 s: twice that is past the 0.5 s bound
    hardware.advice = "set the adapter's latency timer to 1 ms"
    runtime.warn = lambda message: heard.append((message, [c[0] for c in hardware.calls]))
    report = runtime.run(duration=1.0)
    (message, calls_then), = heard
    assert "one lost reply leaves a servo unheard for 0.72 s" in message and "latency timer to 1 ms" in message
    assert calls_then == ["pose"]  # said before torque came on
    assert report.warnings == [message] and report.ended == "completed"


def test_slow_reads_are_told_with_their_fix_even_when_the_bound_holds():
    heard = []
    runtime, hardware, _ = make()
    hardware.advice = "set the adapter's latency timer to 1 ms"
    runtime.warn = heard.append
    runtime.run(duration=0.2)
    assert heard == ["set the adapter's latency timer to 1 ms"]


def test_a_reading_asked_a_tick_before_it_was_taken_counts_as_old_as_its_asking():
    # A split read (asked at the end of one tick, taken at the start of the next) is not fresh.
    servo = ROBOT.servo_ids[0]
    health = ServoHealth(ROBOT, 0.5, 0.0)
    health.observe(JointRead(servo, JointFeedback(0.0, 0.0, 0.0, 12.0, 35.0), asked_at=0.98), t=1.0, now=1.0)
    health.tick_done(1.0)
    assert health.ages[-1][0] == pytest.approx(0.02)
    assert health.last_clean[servo] == 0.98  # the silence bound counts from then too
