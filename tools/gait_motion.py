"""How hard a gait drives the robot, from its commanded joint angles alone: joint accelerations,
the feet's vertical acceleration and their speed at touchdown (body frame, kinematics only).

These explain why two gaits that walk equally fast shake the trunk differently: a foot that lands
faster, or joints pushed harder, hit the body harder. Prints figures; asserts nothing.

    python tools/gait_motion.py              # the IK gait and the shipped CPG
    python tools/gait_motion.py --gaits ik --seconds 20
"""

from __future__ import annotations

import argparse

import numpy as np

from hexbot.gaits import make_gait, play
from hexbot.kinematics import body_fk
from hexbot.robot import load_robot

RATE = 50.0  # Hz: the runtime's ticks, where a gait's angles are sampled
LANDING_LEVELS = (5e-3, 1e-3)  # m above a foot's lowest point where a landing foot's speed is taken


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--gaits", default="ik,cpg")
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args()
    robot = load_robot()
    dt = 1.0 / RATE
    t = np.arange(0.0, args.seconds, dt)
    for name in args.gaits.split(","):
        gait = make_gait(name, robot)
        angles = play(gait, gait.default_command, dt, len(t))
        joint_acc = np.diff(angles, 2, axis=0) / dt ** 2
        z = np.array([body_fk(robot, a) for a in angles])[:, :, 2]  # feet heights, (ticks, legs)
        vz = np.gradient(z, dt, axis=0)
        foot_acc = np.gradient(vz, dt, axis=0)
        landings = []
        for level in LANDING_LEVELS:
            floor = z.min(axis=0) + level
            speeds = [-vz[k - 1, leg] for leg in range(z.shape[1]) for k in range(1, len(t))
                      if z[k, leg] <= floor[leg] < z[k - 1, leg]]
            landings.append(f"{np.mean(speeds):.3f} m/s at {1000 * level:g} mm ({len(speeds)} crossings)")
        print(f"{name:4s} joint acceleration RMS {np.sqrt(np.mean(joint_acc ** 2)):5.1f} rad/s^2, "
              f"peak {np.abs(joint_acc).max():5.1f}; foot vertical acceleration RMS "
              f"{np.sqrt(np.mean(foot_acc ** 2)):.2f} m/s^2; foot lift {1000 * np.ptp(z, axis=0).mean():.1f} mm; "
              f"landing foot's speed {', '.join(landings)}")


if __name__ == "__main__":
    main()
