"""The runtime's logic with an injected clock and an in-process bus: timing, phases, safety, faults.

The real driver and emulator are exercised end to end in test_cli.py; here the bus is a recorder
so each rule (no drift, safe start, safe stop, fault bounds) can be checked exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from hexbot.calibration import Calibration
from hexbot.errors import BusError, HexbotError, ServoTimeout
from hexbot.robot import load_robot
from hexbot.runtime import RateLoop, Runtime, RuntimeConfig

ROBOT = load_robot()
CAL = Calibration.from_robot(ROBOT)


class FakeClock:
    """Time advances only when the loop sleeps or when a bus operation costs time."""

    def __init__(self, wake_latency: float = 0.0):
        self.t = 100.0
        self.wake_latency = wake_latency

    def now(self) -> float:
        return self.t

    def sleep_until(self, deadline: float) -> None:
        self.t = max(self.t, deadline) + self.wake_latency

    def spend(self, seconds: float) -> None:
        self.t += seconds


@dataclass
class Fb:
    position: float
    errors: tuple = ()
    temperature: float = 35.0
    voltage: float = 12.0


class RecordingBus:
    """Servos that reach their goal at once; records every call in order."""

    def __init__(self, clock: FakeClock, start: np.ndarray | None = None, cost: float = 0.001):
        self.clock = clock
        self.cost = cost
        servo = CAL.to_servo(start if start is not None else np.zeros(18))
        self.position = dict(zip(ROBOT.servo_ids, servo))
        self.torque = dict.fromkeys(ROBOT.servo_ids, 0)
        self.calls: list[tuple] = []
        self.silent_after: dict[int, float] = {}
        self.alarm: dict[int, tuple] = {}
        self.fail_writes_after: float | None = None

    def write_goals(self, ids, angles):
        if self.fail_writes_after is not None and self.clock.now() > self.fail_writes_after:
            raise BusError("the serial port went away")
        self.clock.spend(self.cost)
        self.calls.append(("goals", tuple(angles)))
        self.position.update(zip(ids, angles))

    def read_feedback(self, servo_id, retries=None):
        self.calls.append(("read", servo_id))
        if servo_id in self.silent_after and self.clock.now() >= self.silent_after[servo_id]:
            raise ServoTimeout(servo_id, f"servo {servo_id} did not answer")
        return Fb(self.position[servo_id], self.alarm.get(servo_id, ()))

    def set_torque(self, ids, enabled):
        self.calls.append(("torque", enabled))
        for i in ids:
            self.torque[i] = int(enabled)

    def write_register(self, servo_id, name, value):
        self.calls.append(("write", servo_id, name))

    def read_register(self, servo_id, name):
        assert name == "torque_enable"
        if servo_id in self.silent_after and self.clock.now() >= self.silent_after[servo_id]:
            raise ServoTimeout(servo_id, "silent")
        return self.torque[servo_id]

    def disable_torque_all(self):
        self.calls.append(("torque_all_off",))
        self.torque = dict.fromkeys(self.torque, 0)

    def goals(self) -> np.ndarray:
        """Joint angles of every goal written, one row a tick."""
        return np.array([CAL.to_joint(np.array(c[1])) for c in self.calls if c[0] == "goals"])


class SwayGait:
    """A small sinusoid around a standing pose: inside every limit, never too fast."""

    joint_names = ROBOT.joint_names
    period = 1.0

    def __init__(self):
        self.stand = np.clip(np.tile([0.0, 0.3, -1.6], 6), CAL.lower, CAL.upper)

    def angles(self, t: float) -> np.ndarray:
        return self.stand + 0.1 * math.sin(2 * math.pi * t / self.period)


REST = np.tile([0.0, 0.6, -2.2], 6)


def make(clock=None, start=None, config=RuntimeConfig(), gait=None):
    clock = clock or FakeClock()
    bus = RecordingBus(clock, start)
    runtime = Runtime(ROBOT, gait or SwayGait(), bus, config, clock=clock, rest_pose=REST)
    return runtime, bus, clock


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
    runtime, bus, _ = make(start=lying)
    report = runtime.run(duration=1.0)
    kinds = [c[0] for c in bus.calls]
    first_torque, first_goal = kinds.index("torque"), kinds.index("goals")
    assert set(c[1] for c in bus.calls[:first_torque] if c[0] == "read") == set(ROBOT.servo_ids)
    # Before torque comes on, every goal is the present pose: a servo turned by hand while limp
    # must not jump back to a stale goal.
    assert first_goal == first_torque - 1
    goals = bus.goals()
    np.testing.assert_allclose(goals[0], lying, atol=1e-9)
    # The first ramp goal is within one speed-capped step of where the robot lay, not a jump.
    assert np.max(np.abs(goals[1] - lying)) <= ROBOT.max_joint_speed / 50 + 1e-9
    assert report.start_ticks >= 50  # at least 1 s at 50 Hz
    np.testing.assert_allclose(goals[report.start_ticks], SwayGait().angles(0.0), atol=1e-9)


def test_run_walks_for_the_duration_then_sits_and_disables_torque():
    runtime, bus, _ = make()
    report = runtime.run(duration=2.0)
    assert report.ended == "completed" and not report.failed
    assert report.ticks == 100
    assert report.missed_deadlines == 0
    np.testing.assert_allclose(bus.goals()[-1], REST, atol=1e-9)
    kinds = [c[0] for c in bus.calls]
    assert kinds.index("torque_all_off") > len(kinds) - 1 - kinds[::-1].index("goals")
    assert all(v == 0 for v in bus.torque.values())
    assert report.torque_off and report.torque_unconfirmed == []
    assert (report.max_temperature_c, report.min_voltage_v) == (35.0, 12.0)


def test_stop_request_ends_the_gait_and_still_sits_down():
    runtime, bus, clock = make()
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
    np.testing.assert_allclose(bus.goals()[-1], REST, atol=1e-9)
    assert report.torque_off


def test_every_goal_respects_limits_and_speed_cap():
    class WildGait(SwayGait):
        def angles(self, t):
            return np.full(18, 5.0 * (-1) ** int(t * 10))  # far outside limits, flipping

    runtime, bus, _ = make(gait=WildGait())
    report = runtime.run(duration=1.0)
    goals = bus.goals()
    assert np.all(goals >= CAL.lower - 1e-12) and np.all(goals <= CAL.upper + 1e-12)
    step = np.max(np.abs(np.diff(goals, axis=0)))
    assert step <= ROBOT.max_joint_speed / 50 + 1e-9
    assert report.clamped_ticks > 0


def test_missing_servo_refuses_to_start_without_enabling_torque():
    runtime, bus, clock = make()
    bus.silent_after[7] = 0.0
    with pytest.raises(HexbotError, match=r"servo 7 \(rear_left.coxa\) did not answer"):
        runtime.run(duration=1.0)
    assert not any(c[0] in ("torque", "goals") for c in bus.calls)


# --- faults --------------------------------------------------------------------------------


def test_silent_servo_mid_run_keeps_rate_and_stops_after_the_bound():
    runtime, bus, clock = make()
    bus.silent_after[9] = clock.now() + 3.0  # during the gait phase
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
    np.testing.assert_allclose(bus.goals()[-1], REST, atol=1e-9)
    assert report.torque_unconfirmed == [9]  # torque off was broadcast; 9 cannot confirm it


def test_torque_off_is_asked_again_of_a_servo_whose_answer_was_lost():
    runtime, bus, clock = make()
    lost = {7: 2}  # the first two read-backs of servo 7 go unanswered, then it answers again
    read_register = bus.read_register

    def flaky(servo_id, name):
        if lost.get(servo_id):
            lost[servo_id] -= 1
            raise ServoTimeout(servo_id, "no answer")
        return read_register(servo_id, name)

    bus.read_register = flaky
    report = runtime.run(duration=1.0)
    assert report.torque_off and report.torque_unconfirmed == []
    # One broadcast a round, three rounds: the third read-back of servo 7 confirmed it.
    assert [c for c in bus.calls if c == ("torque_all_off",)] == [("torque_all_off",)] * 3


def test_a_servo_that_fails_as_torque_comes_on_ends_the_run_with_a_whole_report():
    runtime, bus, clock = make()

    def refuse(servo_id, name, value):
        raise ServoTimeout(servo_id, f"servo {servo_id} did not answer")

    bus.write_register = refuse  # the moving speed written before torque on
    report = runtime.run(duration=1.0)
    assert report.ended == "error: servo 1 did not answer" and report.failed and report.ticks == 0
    assert report.tick_jitter_ms == report.bus_cycle_ms == {"p50": 0.0, "p99": 0.0, "max": 0.0}
    assert report.torque_off and ("torque", True) not in bus.calls


def test_persistent_alarm_stops_the_run_with_its_name():
    runtime, bus, clock = make()
    bus.alarm[4] = ("overheating",)
    report = runtime.run(duration=60.0)
    assert report.ended.startswith("fault: servo 4 (front_right.femur) reporting overheating for more than 0.5 s")
    assert any(f.kind == "overheating" and f.servo == 4 for f in report.faults)


def test_a_fault_while_sitting_down_is_reported_but_does_not_cut_the_stop_short():
    walked = make()[0].run(duration=2.0)  # the same run without a fault: when its stop ramp begins
    runtime, bus, clock = make()
    bus.silent_after[9] = clock.now() + (walked.start_ticks + walked.ticks) / 50 + 0.3
    report = runtime.run(duration=2.0)
    assert report.ended == "completed" and not report.failed
    assert [f.kind for f in report.faults if f.servo == 9] == ["silent"]
    assert report.stop_ticks >= 50  # the whole stop ramp, silent servo or not
    np.testing.assert_allclose(bus.goals()[-1], REST, atol=1e-9)


def test_bus_failure_mid_run_ends_with_error_and_torque_off_attempt():
    runtime, bus, clock = make()
    bus.fail_writes_after = clock.now() + 2.0
    report = runtime.run(duration=60.0)
    assert report.ended.startswith("error: the serial port went away")
    assert report.failed
    assert ("torque_all_off",) in bus.calls


def test_stop_requested_before_start_never_enables_torque():
    runtime, bus, _ = make()
    runtime.request_stop("interrupted (Ctrl-C)")
    report = runtime.run(duration=5.0)
    assert report.ended == "interrupted (Ctrl-C)"
    assert not any(c[0] in ("torque", "goals") for c in bus.calls)


def test_an_abort_mid_walk_still_disables_torque():
    # A second Ctrl-C raises KeyboardInterrupt wherever the loop is; torque goes off regardless.
    class AbortingGait(SwayGait):
        def angles(self, t):
            if t > 0.5:
                raise KeyboardInterrupt
            return super().angles(t)

    runtime, bus, _ = make(gait=AbortingGait())
    with pytest.raises(KeyboardInterrupt):
        runtime.run(duration=60.0)
    assert ("torque_all_off",) in bus.calls
    assert all(v == 0 for v in bus.torque.values())


def test_phase_listener_hears_the_walk_begin_and_the_stop():
    heard = []
    clock = FakeClock()
    bus = RecordingBus(clock)
    runtime = Runtime(ROBOT, SwayGait(), bus, clock=clock, rest_pose=REST,
                      on_phase=lambda name: heard.append((name, len(bus.goals()))))
    report = runtime.run(duration=1.0)
    held = 1  # the goal write that holds the present pose before torque comes on
    assert heard == [("gait", held + report.start_ticks), ("stop", held + report.start_ticks + report.ticks)]


def test_tick_observer_hears_every_wake_up_and_what_each_tick_sent_and_read():
    records = []
    clock = FakeClock(wake_latency=0.0002)
    bus = RecordingBus(clock)
    runtime = Runtime(ROBOT, SwayGait(), bus, clock=clock, rest_pose=REST, on_tick=records.append)
    report = runtime.run(duration=1.0)
    ticked = [r for r in records if r.command is not None]
    for phase, count in (("start", report.start_ticks), ("gait", report.ticks), ("stop", report.stop_ticks)):
        assert sum(r.phase == phase for r in ticked) == count
    assert len(records) == len(ticked) + 3  # each phase ends on a wake-up that sends nothing
    np.testing.assert_allclose(np.array([r.command for r in ticked]), bus.goals()[1:])  # [0]: the hold before torque
    assert [r.jitter for r in records] == pytest.approx([0.0002] * len(records))
    assert sum(r.missed for r in records) == report.missed_deadlines
    reads = [read.servo_id for r in ticked for read in r.reads]
    assert reads == [c[1] for c in bus.calls if c[0] == "read"][18:]  # after the 18 reads of the start pose
    assert all(read.feedback is not None and read.failure is None for r in ticked for read in r.reads)
