"""The fake robot's body on the floor: kinematic odometry from its legs.

The servo plant (hexbot.fakes.plant) knows where every joint is; this module says where that
puts the body. From the 18 physical joint angles, leg forward kinematics gives each foot in the
body frame. The feet on the ground hold still in the world, so the body moves by the rigid
transform that keeps them still:

    support  - over each interval between two samples, the feet on the ground are the three
               lowest (a tripod at least) and every other foot within `contact_tolerance` of the
               lowest, judged at the interval's midpoint (the mean of its two samples' heights).
               The tolerance is small (0.1 mm): a foot just touching down or just lifting off
               while the tripod carries the body would otherwise drag it back by its own motion;
    motion   - the planar rigid transform (dx, dy, dyaw) that best maps the support feet's new
               body-frame positions onto their old ones, by least squares (2-D Procrustes, closed
               form); a foot in the air moves nothing;
    height   - the body origin's height above the floor is the mean depth of the support feet;
    tilt     - roll and pitch level the plane through the support feet (for the record: the
               planar motion is fitted on the body-frame positions, as if the body were level).

Assumptions, plainly: the feet never slip, the floor is flat and level, and there are no dynamics
(no inertia, no tipping over the support polygon's edge, no compliance): the body is wherever
the legs kinematically put it. A gait whose support feet disagree (slip in a real robot) gets the
least-squares compromise of what they say.

World frame: the floor, x and y on it, z up; the body starts at the origin facing +x, its height
from its first sample. Times are whatever clock feeds `LegOdometry.update`; the servo emulator's
`--trajectory` uses its own clock, time.monotonic (CLOCK_MONOTONIC, shared by every process on
the machine, so a run can tell which part of the trajectory was its walk).
"""

from __future__ import annotations

import csv
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import astuple, dataclass, fields
from pathlib import Path

import numpy as np

from hexbot.hardware.joint_map import JointMap
from hexbot.errors import HexbotError
from hexbot.kinematics import body_fk
from hexbot.robot import Robot

SAMPLE_RATE = 100.0
"""Hz: how often the servo emulator samples its plant for the body's trajectory."""


@dataclass(frozen=True)
class FloorPose:
    """The body on the floor at time t: origin (m; x, y on the floor, z above it), roll, pitch, yaw
    (rad, z-y-x). The fake robot's odometry (BodyState) and the simulator's truth
    (hexbot.sim.world.BodyTruth) each add what they know besides."""

    t: float
    x: float
    y: float
    z: float
    roll: float
    pitch: float
    yaw: float


@dataclass(frozen=True)
class BodyState(FloorPose):
    """The fake robot's body on the floor, and which feet are on the ground."""

    support: str  # one character per leg in robot.legs order: 1 on the ground, 0 in the air


TRAJECTORY_FIELDS = tuple(f.name for f in fields(BodyState))


def support_feet(heights: np.ndarray, tolerance: float) -> np.ndarray:
    """Which feet bear the body (bool mask): the three lowest and any within `tolerance` m of the lowest."""
    order = np.argsort(heights, kind="stable")
    on_ground = heights <= heights[order[0]] + tolerance
    on_ground[order[:3]] = True
    return on_ground


def planar_motion(before: np.ndarray, after: np.ndarray) -> tuple[float, float, float]:
    """(dx, dy, dyaw): the body's planar move, in its old frame, that keeps the feet still.

    `before` and `after` are the same feet (n, 2 or 3; only x, y are used) in the body frame
    before and after; the move maps `after` onto `before` by least squares (Procrustes in 2-D:
    the rotation from the centred cross-covariance, the translation from the centroids). Plain
    floats: on six points numpy's per-call overhead would be most of the time, and this runs
    in the servo emulator's process, beside the thread that answers the bus.
    """
    b, a = before[:, :2].tolist(), after[:, :2].tolist()
    n = len(b)
    cbx, cby = sum(p[0] for p in b) / n, sum(p[1] for p in b) / n
    cax, cay = sum(p[0] for p in a) / n, sum(p[1] for p in a) / n
    cross = dot = 0.0
    for (bx, by), (ax, ay) in zip(b, a):
        bx, by, ax, ay = bx - cbx, by - cby, ax - cax, ay - cay
        cross += ax * by - ay * bx
        dot += ax * bx + ay * by
    yaw = math.atan2(cross, dot)
    c, s = math.cos(yaw), math.sin(yaw)
    return cbx - (c * cax - s * cay), cby - (s * cax + c * cay), yaw


def level_tilt(feet: np.ndarray) -> tuple[float, float]:
    """(roll, pitch) of a body whose feet (n >= 3, body frame) lie on a level floor.

    Fits the plane z = a x + b y + c through them (least squares, centred normal equations); the
    world's up seen from the body is then (-a, -b, 1), which z-y-x angles give as
    pitch = atan2(a, sqrt(1 + b^2)), roll = atan2(-b, 1). Feet in a line leave the tilt about
    that line unknown: reported as level.
    """
    points = feet.tolist()
    n = len(points)
    mx, my, mz = (sum(p[k] for p in points) / n for k in range(3))
    sxx = sxy = syy = sxz = syz = 0.0
    for x, y, z in points:
        x, y, z = x - mx, y - my, z - mz
        sxx, sxy, syy, sxz, syz = sxx + x * x, sxy + x * y, syy + y * y, sxz + x * z, syz + y * z
    det = sxx * syy - sxy * sxy
    if det <= 1e-9 * (sxx + syy) ** 2:
        return 0.0, 0.0
    a, b = (sxz * syy - syz * sxy) / det, (syz * sxx - sxz * sxy) / det
    return math.atan2(-b, 1.0), math.atan2(a, math.hypot(1.0, b))


class LegOdometry:
    """Integrates the body's pose from joint angles sampled over time (see the module doc).

    (Not the IMU emulator's BodyPlant protocol: that one answers IMU readings; this one knows
    poses only, with no dynamics to give accelerations from.)
    """

    def __init__(self, robot: Robot, contact_tolerance: float = 0.1e-3):
        self.robot = robot
        self.contact_tolerance = contact_tolerance
        self.state: BodyState | None = None
        self._feet: np.ndarray | None = None  # body frame, at the last sample

    def update(self, t: float, joint_angles: np.ndarray) -> BodyState:
        """Take the joint angles (rad, canonical order) at time t (s); return the body's state then."""
        feet = body_fk(self.robot, joint_angles)
        if self._feet is None:
            x = y = yaw = 0.0
        else:
            # The feet that carried the body over the interval: the lowest around its middle.
            carried = support_feet((self._feet[:, 2] + feet[:, 2]) / 2, self.contact_tolerance)
            dx, dy, dyaw = planar_motion(self._feet[carried], feet[carried])
            s = self.state
            c, n = math.cos(s.yaw), math.sin(s.yaw)
            x, y, yaw = s.x + c * dx - n * dy, s.y + n * dx + c * dy, math.remainder(s.yaw + dyaw, math.tau)
        on_ground = support_feet(feet[:, 2], self.contact_tolerance)
        roll, pitch = level_tilt(feet[on_ground])
        z = -float(np.mean(feet[on_ground, 2]))
        self._feet = feet
        self.state = BodyState(t, x, y, z, roll, pitch, yaw, "".join("1" if g else "0" for g in on_ground))
        return self.state


def calibrated_joint_angles(robot: Robot) -> Callable[[Mapping[int, float]], np.ndarray]:
    """Servo angles by servo id (rad from centre) -> physical joint angles (rad, canonical order).

    The fake robot is built exactly as its description says, so its physical joints are the
    calibration's joint angles; a fake robot mounted otherwise needs another mapping here.
    """
    joint_map = JointMap.from_robot(robot)
    ids = robot.servo_ids
    return lambda servo_angles: joint_map.to_joint(np.array([servo_angles[i] for i in ids]))


class TrajectoryRecorder:
    """Samples joint angles at a fixed rate in a thread, feeds a LegOdometry, writes the trajectory CSV.

    `sample()` returns (t, joint angles) at its clock's now; the thread wakes every 1/rate s of
    `clock`, and each row of the CSV (TRAJECTORY_FIELDS) is one sample's BodyState. Use as a
    context manager: the file is complete when the block exits.
    """

    def __init__(self, sample: Callable[[], tuple[float, np.ndarray]], body: LegOdometry, path: Path | str,
                 rate: float = SAMPLE_RATE, clock: Callable[[], float] = time.monotonic):
        if not rate > 0:
            raise ValueError(f"sample rate must be positive, got {rate}")
        self.sample, self.body, self.path, self.period, self.clock = sample, body, Path(path), 1.0 / rate, clock
        self.samples = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="body trajectory", daemon=True)
        self._file = None

    def __enter__(self) -> TrajectoryRecorder:
        try:
            self._file = self.path.open("w", newline="")
        except OSError as e:
            raise HexbotError(f"cannot write the body trajectory {self.path}: {e.strerror}") from None
        self._writer = csv.writer(self._file)
        self._writer.writerow(TRAJECTORY_FIELDS)
        self._record()  # the starting pose, before anything moves
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self._record()  # where it ended
        self._file.close()

    def _run(self) -> None:
        next_at = self.clock() + self.period
        while not self._stop.wait(max(0.0, next_at - self.clock())):
            self._record()
            # On the grid, skipping what a stalled thread missed rather than bunching samples up.
            next_at += self.period * max(1, math.ceil((self.clock() - next_at) / self.period))

    def _record(self) -> None:
        t, angles = self.sample()
        s = self.body.update(t, angles)
        self._writer.writerow([repr(float(v)) if isinstance(v, float) else v for v in astuple(s)])
        self.samples += 1


@dataclass(frozen=True)
class Trajectory:
    """A recorded body trajectory: one array per TRAJECTORY_FIELDS column (support as strings), yaw unwrapped."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    yaw: np.ndarray
    support: tuple[str, ...]

    def at(self, t: float) -> tuple[float, float, float, float]:
        """(x, y, z, yaw) at time t, linearly interpolated (yaw unwrapped), held beyond the ends."""
        return (float(np.interp(t, self.t, self.x)), float(np.interp(t, self.t, self.y)),
                float(np.interp(t, self.t, self.z)), float(np.interp(t, self.t, self.yaw)))


def read_trajectory(path: Path | str) -> Trajectory:
    """Read back a trajectory CSV written by TrajectoryRecorder."""
    with Path(path).open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path}: no samples")
    columns = {name: np.array([float(r[name]) for r in rows]) for name in TRAJECTORY_FIELDS if name != "support"}
    columns["yaw"] = np.unwrap(columns["yaw"])  # continuous, so interpolation never swings the long way round
    return Trajectory(**columns, support=tuple(r["support"] for r in rows))
