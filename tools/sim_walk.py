"""A gait walked in the physics simulation, driven directly (no emulators, no wire), as a run would.

The robot lies limp on the floor. As the runtime does (hexbot/runtime.py): read the pose, set
every servo's moving speed to the robot file's joint speed cap, enable torque holding the pose,
ramp (cosine, >= 1 s, 1 rad/s on the largest move) to the gait's first pose, walk the gait at
50 Hz through the same SafetyFilter, ramp to the rest pose, torque off. Goals are rounded to
whole ticks as on the wire.

Prints what the walk did (body truth over the gait phase): distance, mean velocity, heading
drift, whether it fell; the paper's stability indicators from the simulated IMU at 100 Hz; and
the physics' real-time factor (simulated seconds per wall second, actuator law included).

    python tools/sim_walk.py --gait ik --duration 10
    python tools/sim_walk.py --gait cpg --duration 10 --draw 3
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from hexbot.drivers import ax12
from hexbot.gaits import GAITS, make_gait
from hexbot.hardware.joint_map import JointMap
from hexbot.imu.sample import ImuSample
from hexbot.imu.stability import stability
from hexbot.kinematics import rest_pose
from hexbot.robot import load_robot
from hexbot.runtime import RuntimeConfig, ramp as runtime_ramp
from hexbot.safety import SafetyFilter
from hexbot.sim.world import SimParams, SimWorld

CONFIG = RuntimeConfig()  # the runtime's rate and start and stop ramps
RATE = CONFIG.rate
IMU_RATE = 100.0  # Hz, the IMU emulator's default stream
ROBOT_FILE = Path(__file__).resolve().parents[1] / "calibration" / "phantomx.toml"


class Driver:
    """Sends joint targets to the world as Ax12Joints would, and times the physics."""

    def __init__(self, world: SimWorld):
        self.world = world
        self.robot = world.robot
        self.map = JointMap.from_robot(self.robot)
        # set_speed_cap writes the cap in moving speed units: the servo sees it rounded.
        self.speed = ax12.speed_to_units(self.robot.max_joint_speed) * ax12.RAD_S_PER_SPEED_UNIT
        self.torque_on = False
        self.physics_wall = 0.0
        self.samples: list[ImuSample] = []
        self.truths = []
        self._next_imu = 0.0

    def pose(self) -> np.ndarray:
        servo = np.array([self.world.state(i, 0.0).position for i in self.robot.servo_ids])
        return self.map.to_joint(servo)

    def send(self, joints: np.ndarray) -> None:
        ticks = [ax12.angle_to_ticks(a) for a in self.map.to_servo(joints)]
        for servo_id, tick in zip(self.robot.servo_ids, ticks):
            self.world.command(servo_id, ax12.ticks_to_angle(tick), self.speed, self.torque_on, 0.0)

    def torque_off(self) -> None:
        self.torque_on = False
        for servo_id in self.robot.servo_ids:
            state = self.world.state(servo_id, 0.0)
            self.world.command(servo_id, state.position, self.speed, False, 0.0)

    def advance(self, t: float, record: bool) -> None:
        """Physics up to t, sampling the IMU and the truth at IMU_RATE on the way when recording."""
        while self._next_imu <= t + 1e-9:
            self._run_to(self._next_imu)
            if record:
                reading = self.world.reading(self.world.time)
                self.samples.append(ImuSample(time=self.world.time, quaternion=reading.orientation,
                                              free_acceleration=reading.free_acceleration))
                self.truths.append(self.world.truth())
            self._next_imu += 1.0 / IMU_RATE
        self._run_to(t)

    def _run_to(self, t: float) -> None:
        begin = time.perf_counter()
        self.world.step_to(t)
        self.physics_wall += time.perf_counter() - begin


def ramp(start: np.ndarray, end: np.ndarray):
    """The runtime's start and stop ramp (hexbot.runtime.ramp), tick by tick."""
    motion = runtime_ramp(start, end, CONFIG)
    k = 1
    while (target := motion(k / RATE)) is not None:
        yield target
        k += 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--gait", choices=GAITS, default="ik")
    parser.add_argument("--duration", type=float, default=10.0, help="s of gait (default 10)")
    parser.add_argument("--robot", default=str(ROBOT_FILE),
                        help="robot file with a [mass] section (default: calibration/phantomx.toml of this tree)")
    parser.add_argument("--draw", type=int, default=None, metavar="SEED",
                        help="simulate SimParams.draw(SEED) instead of the nominal robot")
    parser.add_argument("--seed", type=int, default=0, help="the IMU noise's seed")
    parser.add_argument("--friction", type=float, default=None, help="floor friction instead of the params'")
    parser.add_argument("--backlash-deg", type=float, default=None, help="servo backlash (deg) instead of the params'")
    args = parser.parse_args()

    robot = load_robot(args.robot)
    params = SimParams() if args.draw is None else SimParams.draw(args.draw, len(robot.joints))
    if args.friction is not None:
        params = replace(params, floor_friction=args.friction)
    if args.backlash_deg is not None:
        params = replace(params, backlash=math.radians(args.backlash_deg))
    gait = make_gait(args.gait, robot)
    world = SimWorld(robot, params, seed=args.seed)
    driver = Driver(world)
    safety = SafetyFilter.for_robot(robot, 1.0 / RATE)
    wall0 = time.perf_counter()

    # start: hold the present pose with torque on, ramp to the gait's first pose
    present = driver.pose()
    safety.reset(present)
    driver.torque_on = True
    driver.send(safety.last)
    t = 0.0
    first = gait.start(gait.default_command)
    for target in ramp(safety.last, first):
        driver.send(safety(target))
        t += 1.0 / RATE
        driver.advance(t, record=False)
    # gait
    t_walk = t
    begin = world.truth()
    ticks = round(args.duration * RATE)
    for k in range(ticks):
        driver.send(safety(gait.step(1.0 / RATE if k else 0.0, gait.default_command)))
        t += 1.0 / RATE
        driver.advance(t, record=True)
    end = world.truth()
    # stop: ramp to the rest pose, torque off, let it sink
    for target in ramp(safety.last, rest_pose(robot)):
        driver.send(safety(target))
        t += 1.0 / RATE
        driver.advance(t, record=False)
    sat = world.truth()
    driver.torque_off()
    driver.advance(t + 1.0, record=False)
    wall = time.perf_counter() - wall0

    walked = args.duration
    dx, dy = end.x - begin.x, end.y - begin.y
    distance = math.hypot(dx, dy)
    # Along the heading the robot started the walk with: forward progress, and sideways drift.
    forward = dx * math.cos(begin.yaw) + dy * math.sin(begin.yaw)
    sideways = -dx * math.sin(begin.yaw) + dy * math.cos(begin.yaw)
    drift = math.degrees(math.remainder(end.yaw - begin.yaw, math.tau))
    fell = any(truth.fallen for truth in driver.truths)
    indicators = stability(driver.samples)
    speed_figure = f"{gait.params.speed:.3f} m/s" if hasattr(gait, "params") else "n/a"
    print(f"gait {args.gait}, {walked:g} s at {RATE:g} Hz, params {'nominal' if args.draw is None else f'draw({args.draw})'}: "
          f"friction {params.floor_friction:.2f}, {params.supply_voltage:.1f} V, backlash {math.degrees(params.backlash):.2f} deg")
    print(f"  distance        {distance:.3f} m (forward {forward:.3f} m, sideways {sideways:+.3f} m)")
    print(f"  mean velocity   {distance / walked:.3f} m/s (forward {forward / walked:.3f} m/s; gait's nominal {speed_figure})")
    print(f"  heading drift   {drift:+.2f} deg")
    print(f"  fell            {'yes' if fell else 'no'}")
    print(f"  body height     {np.mean([tr.z for tr in driver.truths]):.3f} m walking, {sat.z:.3f} m at rest pose, "
          f"{world.truth().z:.3f} m after torque off")
    print(f"  IMU at {IMU_RATE:g} Hz  var acc_z {indicators.acc_z_var:.3f} m^2/s^4, var pitch {indicators.pitch_var:.3g} rad^2, "
          f"var roll {indicators.roll_var:.3g} rad^2")
    sim_time = world.time
    print(f"  real time       physics {sim_time / driver.physics_wall:.1f}x real time "
          f"({driver.physics_wall / (sim_time / 0.002) * 1e6:.0f} us a 2 ms step, actuator law included); "
          f"whole script {sim_time / wall:.1f}x")
    print(f"  start ramp {t_walk:.2f} s from lying; walk began at z {begin.z:.3f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
