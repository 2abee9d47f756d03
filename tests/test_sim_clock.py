"""The simulated robot's process plumbing, on a stand-in world: the stepped clock, the MTi sampled
on the world's time, the records, and the mounting between the emulators and the world.

The world here is kinematic (hexbot.fakes.plant) so these run without MuJoCo; tests/test_sim_backend.py
runs the real one."""

from __future__ import annotations

import socket
import types

import numpy as np
import pytest

from hexbot.assembly import StabilityOverWalk
from hexbot.drivers.dynamixel import Ax12Bus
from hexbot.drivers.xsens import XsensMTi
from hexbot.errors import HexbotError
from hexbot.fakes.imu_emulator import StandingBody
from hexbot.fakes.mounting import Mounting
from hexbot.fakes.plant import KinematicPlant
from hexbot.gaits import make_gait
from hexbot.hardware.ax12_joints import Ax12Joints
from hexbot.robot import load_robot
from hexbot.runtime import Runtime
from hexbot.sim.clock import SteppedClock
from hexbot.sim.recording import load_frames, read_contacts, read_truth_rows, walk_truth
from hexbot.sim.world import BodyTruth
from hexbot.sim.serve import Recorder, SimulatedRobot

DT = 0.002
PATIENT = 0.05  # s a read waits: the simulated robot serves its ports from threads of this process,
# which a loaded machine stalls beyond the 4 ms a servo takes (the world waits for the loop all the same)


class KinematicWorld:
    """The SimWorld interface over the kinematic plant: servos at constant speed, a body that walks
    along x at 0.1 m/s of world time."""

    def __init__(self, robot):
        self.steps = 0
        self.ids = robot.servo_ids
        self.plant = KinematicPlant(self.ids)
        self.body = StandingBody(seed=1)
        self.model = types.SimpleNamespace(opt=types.SimpleNamespace(timestep=DT))
        self.commands: list[tuple[float, int, float]] = []

    @property
    def time(self) -> float:
        return self.steps * DT

    def step_to(self, t: float) -> None:
        self.steps = max(self.steps, int(t / DT + 1e-6))

    def command(self, servo_id, goal, speed, torque_on, now, **registers):
        self.commands.append((self.time, servo_id, goal))
        self.plant.command(servo_id, goal, speed, torque_on, self.time)

    def command_servos(self, indices, registers):
        for i, (goal, speed, torque_on, *_) in zip(indices, registers):
            self.command(self.ids[i], goal, speed, bool(torque_on), self.time)

    def state(self, servo_id, now):
        return self.plant.state(servo_id, self.time)

    def servo_states(self):
        states = [self.plant.state(servo_id, self.time) for servo_id in self.ids]
        return tuple(np.array(column) for column in zip(*states))

    def move_by_hand(self, *args):
        raise ValueError("cannot be moved by hand in the simulator")

    def reading(self, t):
        return self.body.reading(self.time)

    def truth(self):
        return BodyTruth(self.time, 0.1 * self.time, 0.0, 0.1, 0.0, 0.0, 0.0, False)

    def feet_down(self):
        """A tripod changing feet every 0.5 s of world time."""
        first = int(self.time / 0.5 + 1e-9) % 2 == 0
        return np.array([first, not first] * 3)

    def qpos(self):
        return np.array([0.1 * self.time])


def stepped_run(tmp_path, duration=1.0, mounting=None, hardware=Ax12Joints):
    robot = load_robot()
    world = KinematicWorld(robot)
    ours, theirs = socket.socketpair()
    recorder = Recorder(tmp_path, tuple(leg.name for leg in robot.legs))
    simulated = SimulatedRobot(world, robot, mounting or Mounting.build(robot), clock_channel=theirs, recorder=recorder)
    phases = {}
    with simulated:
        clock = SteppedClock(ours)
        with Ax12Bus(simulated.devices[0], robot.baudrate, timeout=PATIENT, names=robot.servo_names) as bus, \
                XsensMTi(simulated.devices[1], 115_200, queue_size=None) as imu:
            imu.connect(rate_hz=100)
            stability = StabilityOverWalk(imu, device_time=clock.now)

            def on_phase(phase):
                phases[phase] = clock.now()
                stability(phase)

            report = Runtime(robot, make_gait("ik", robot), hardware(robot, bus), clock=clock,
                             on_phase=on_phase).run(duration, gait_name="ik")
            stability.finish()
            result = stability.result
        ours.close()
    return world, report, result, phases, clock


def test_the_world_moves_only_while_the_loop_sleeps_and_every_command_lands_on_a_tick(tmp_path):
    world, report, _, phases, clock = stepped_run(tmp_path)
    assert report.ticks == 50 and report.missed_deadlines == 0
    assert world.time == pytest.approx(clock.now())
    # Goals land at the instant their tick was due: whole 20 ms ticks of world time.
    torque_on_times = {round(t / 0.02, 6) for t, _, _ in world.commands if t > 0}
    assert torque_on_times and all(k == int(k) for k in torque_on_times)
    # The walk phase: its 50 ticks, and the stop phase told at the wake-up after the last of them.
    assert phases["stop"] - phases["gait"] == pytest.approx(1.02, abs=1e-9)
    assert clock.real_time_factor() > 0


def test_the_mti_samples_on_the_world_clock_at_its_rate_exactly_over_the_walk(tmp_path):
    _, _, stability, phases, _ = stepped_run(tmp_path)
    # Chosen by device time, (gait, stop]: the same 102 samples however late the pty delivered them.
    assert stability.samples == 102
    assert stability.duration_s == pytest.approx(1.01, abs=1e-9)
    assert stability.sample_rate_hz == pytest.approx(100.0, rel=1e-6)
    assert stability.dropped_samples == 0


class BusLostMidWalk(Ax12Joints):
    """The servo bus gone after 80 cycles (30 of them walking): the stop phase fails at its first tick."""

    cycles = 0

    def cycle(self, goals, budget=None, first=()):
        self.cycles += 1
        if self.cycles > 80:
            raise HexbotError("the servo bus is gone")
        return super().cycle(goals, budget, first)


def test_a_walk_ended_by_a_bus_failure_keeps_its_imu_figures_up_to_the_failure(tmp_path):
    _, report, stability, phases, clock = stepped_run(tmp_path, hardware=BusLostMidWalk)
    # The stop phase begins (the robot would sit down if the bus answered) and fails at its first tick.
    assert report.failed and not report.sat_down and report.stop_ticks == 0
    assert 0 <= clock.now() - phases["stop"] <= 0.041  # the failed ramp's one wait, no more
    assert stability.duration_s == pytest.approx(phases["stop"] - phases["gait"], abs=0.011)
    assert 0 < stability.samples < 102


def test_the_records_are_on_the_runs_clock(tmp_path):
    world, _, _, phases, _ = stepped_run(tmp_path)
    rows = read_truth_rows(tmp_path / "truth.csv")
    assert rows[0].t == 0.0 and rows[-1].t == pytest.approx(world.time, abs=0.011)
    assert np.diff([r.t for r in rows]) == pytest.approx(0.01, abs=1e-9)
    truth = walk_truth(rows, phases["gait"], phases["stop"])
    assert truth.velocity_mps == pytest.approx(0.1, rel=1e-6) and truth.falls == 0
    # The feet's contacts at the truth's instants, a column a leg in the robot file's order.
    t, down, legs = read_contacts(tmp_path / "contacts.csv")
    assert legs == tuple(leg.name for leg in load_robot().legs)
    assert t.tolist() == [r.t for r in rows]
    assert down.tolist() == [[k, not k] * 3 for k in (np.floor(t / 0.5 + 1e-9) % 2 == 0)]
    times, states = load_frames(tmp_path / "frames.npz")
    assert np.diff(times) == pytest.approx(0.04, abs=1e-9) and states.shape == (len(times), 1)


def test_the_world_is_told_the_joint_angles_a_servo_mounted_off_the_description_gives():
    from hexbot.drivers.ax12 import RAD_PER_TICK
    from hexbot.sim.shared import MountedPlant

    robot = load_robot()
    world = KinematicWorld(robot)
    served = MountedPlant(world, robot, Mounting.build(robot, {3: 25}, mirrored=[5]))
    served.command(3, 0.3, 1.0, True, 0.0)
    served.command(5, 0.3, 1.0, True, 0.0)
    goals = {servo_id: goal for _, servo_id, goal in world.commands}
    # Horn 25 ticks on: the same servo angle turns the joint 25 ticks less than the description says.
    assert goals[3] == pytest.approx(0.3 - 25 * RAD_PER_TICK)
    # Mirrored (direction and offset flipped): servo angle 0.3 puts the joint at -(0.3 + offset), which a
    # servo mounted as described reaches at -0.3.
    assert goals[5] == pytest.approx(-0.3)
    world.steps = 10_000  # long enough for both to get there
    assert served.state(3, 0.0).position == pytest.approx(0.3)
    assert served.state(5, 0.0).position == pytest.approx(0.3)


def test_the_servos_commands_and_states_cross_the_shared_memory_whole_and_once():
    from hexbot.fakes.plant import Compliance, JointState
    from hexbot.sim.shared import SharedServos

    ids = (1, 3, 5)
    physics = SharedServos.create(ids)
    emulator = SharedServos(ids, physics.path)  # the other process's map of the same file
    physics.unlink()
    told = []
    world = types.SimpleNamespace(time=0.26, command_servos=lambda indices, rows: told.append((indices, rows.copy())),
                                  servo_states=lambda: (np.array([0.1, 0.2, 0.3]), np.zeros(3), np.full(3, -0.5), 11.1))

    emulator.command(3, 0.5, 1.2, True, 0.0, torque_limit=0.8, compliance=Compliance(2, 3, 16, 64, 50))
    physics.take_commands(world)
    physics.take_commands(world)  # nothing new: nothing told twice
    assert len(told) == 1 and told[0][0].tolist() == [1]
    assert told[0][1].tolist() == [[0.5, 1.2, 1.0, 0.8, 2, 3, 16, 64, 50]]
    emulator.command(1, -0.1, 0.0, False, 0.0)
    emulator.command(5, 0.2, 0.0, True, 0.0)
    physics.take_commands(world)
    assert told[1][0].tolist() == [0, 2]

    physics.publish(world)
    assert emulator.state(3, 0.0) == JointState(0.2, 0.0, -0.5, 11.1)
    assert emulator.now() == 0.26
    with pytest.raises(ValueError, match="by hand"):
        emulator.move_by_hand(3, 0.0, 0.0)
    emulator.close()
    physics.close()


def test_walk_truth_counts_falls_during_the_walk_not_lying_before_or_after_it():
    def rows(down):
        return [BodyTruth(t, 0.1 * t, 0.0, 0.1, 0.0, 0.0, 0.0, fallen) for t, fallen in enumerate(down)]

    # Lying (and flickering on the floor) before the walk, a fall in it, sitting down after it.
    truth = walk_truth(rows([True, False, True, False, False, True, False, False, True]), 3.0, 7.0)
    assert truth.falls == 1 and truth.distance_m == pytest.approx(0.4) and truth.velocity_mps == pytest.approx(0.1)
    assert truth.heading_deg == pytest.approx(0.0) and truth.yaw_drift_deg == 0.0
    assert walk_truth(rows([True, True, False, True]), 1.0, 3.0).falls == 2  # began down, then went down again
    assert walk_truth(rows([True, False, False, True]), 1.0, 2.0).falls == 0


def test_walk_truth_gives_the_trunks_true_tilt_variances_over_the_walk():
    rows = [BodyTruth(t, 0.0, 0.0, 0.1, 0.02 * (-1) ** t, 0.01 * (-1) ** t if t < 4 else 0.5, 0.0, False)
            for t in range(6)]
    truth = walk_truth(rows, 0.0, 3.0)  # (0, 3]: rows 1, 2, 3; row 4's pitch of 0.5 is after the walk
    assert truth.roll_var == pytest.approx(0.02 ** 2 * 8 / 9)  # -0.02, 0.02, -0.02 about their mean
    assert truth.pitch_var == pytest.approx(0.01 ** 2 * 8 / 9)
