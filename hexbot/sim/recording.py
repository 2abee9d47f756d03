"""What the simulator writes down about a run, and the truth of its walk read back from it.

The simulator process records, on the run's clock (time.monotonic in real time, the simulated
time with --fast), the trunk's pose (hexbot.sim.world.BodyTruth) at `TRUTH_RATE` Hz into a CSV that grows while it runs, and
the whole state (MuJoCo's qpos) at the video's frame rate, saved when it stops, for rendering
the walk afterwards. The run knows when its walk began and ended on the same clock, so
`walk_truth` gives the simulator's ground truth over exactly the walk phase: what the camera and
the IMU are measured against.

No MuJoCo here (hexbot.sim.world imports it only to build a world): the run's side reads these
files without loading the simulator.
"""

from __future__ import annotations

import csv
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from hexbot.sim.world import BodyTruth

TRUTH_RATE = 100.0  # Hz of the trunk's truth
FRAME_RATE = 25.0  # Hz of the states recorded to render: the paper's camera rate


TRUTH_FIELDS = tuple(f.name for f in fields(BodyTruth))


class TruthWriter:
    """The truth CSV, written a row at a time as the world reaches it."""

    def __init__(self, path: Path | str):
        self.path = Path(path)
        self._file = self.path.open("w", newline="")
        self._writer = csv.writer(self._file)
        self._writer.writerow(TRUTH_FIELDS)

    def write(self, row: BodyTruth) -> None:
        # Written at 100 Hz while a --fast run waits for the world: fields read directly, not by
        # dataclasses.astuple (a deep copy, half the time of a row).
        *numbers, fallen = (getattr(row, name) for name in TRUTH_FIELDS)
        self._writer.writerow([*map(repr, map(float, numbers)), int(fallen)])

    def close(self) -> None:
        self._file.close()


def read_truth_rows(path: Path | str) -> list[BodyTruth]:
    """The truth CSV read back, a BodyTruth a row (t on the run's clock)."""
    with Path(path).open(newline="") as f:
        return [BodyTruth(*(float(r[k]) for k in TRUTH_FIELDS[:-1]), bool(int(r["fallen"]))) for r in csv.DictReader(f)]


def save_frames(path: Path | str, times: list[float], qpos: list[np.ndarray]) -> None:
    """The states to render, at the video's rate: t (run clock, s) and MuJoCo qpos rows."""
    np.savez(path, t=np.asarray(times, dtype=float), qpos=np.asarray(qpos, dtype=float))


def load_frames(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    with np.load(path) as data:
        return data["t"], data["qpos"]


@dataclass(frozen=True)
class WalkTruth:
    """The simulator's ground truth over a walk: where the trunk went and whether it fell."""

    walk_s: float  # duration of the walk phase
    distance_m: float  # straight-line distance from where the walk began to where it ended
    velocity_mps: float  # distance_m / walk_s
    heading_deg: float  # direction of travel, from the robot's heading at the walk's start (0 = straight ahead)
    yaw_drift_deg: float  # change of the robot's heading over the walk
    falls: int  # times the trunk went down during the walk (touched the floor or tilted > 45 deg)
    pitch_var: float  # rad^2, the trunk's true pitch over the walk, beside the IMU's (which adds its own error)
    roll_var: float  # rad^2

    def to_dict(self) -> dict:
        return {k: float(f"{v:.6g}") if isinstance(v, float) else v for k, v in asdict(self).items()}

    def line(self) -> str:
        fell = f", fell {self.falls} time{'s' if self.falls != 1 else ''}" if self.falls else ", no fall"
        return (f"simulator truth: walked {self.distance_m:.3f} m in {self.walk_s:.2f} s ({self.velocity_mps:.3f} m/s), "
                f"heading {self.heading_deg:+.1f} deg, yaw drift {self.yaw_drift_deg:+.1f} deg{fell}")


def walk_truth(rows: list[BodyTruth], start: float, end: float) -> WalkTruth:
    """The truth between the run-clock times `start` and `end` (the walk phase)."""
    t = np.array([r.t for r in rows])
    yaw = np.unwrap([r.yaw for r in rows])
    at = lambda values, when: float(np.interp(when, t, values))  # noqa: E731
    x0, y0, x1, y1 = (at([getattr(r, k) for r in rows], w) for w, k in ((start, "x"), (start, "y"), (end, "x"), (end, "y")))
    yaw0, yaw1 = at(yaw, start), at(yaw, end)
    dx, dy = x1 - x0, y1 - y0
    distance = math.hypot(dx, dy)
    travel = math.atan2(dy, dx) if distance > 1e-6 else yaw0
    # The robot lies on its belly before the start ramp lifts it and after the stop ramp sets it
    # down: only the walk counts, each time the trunk goes down, and a walk that began down.
    down = [r.fallen for r in rows if start <= r.t <= end]
    falls = int(bool(down) and down[0]) + sum(1 for before, after in zip(down, down[1:]) if after and not before)
    walk_s = end - start
    walking = [r for r in rows if start < r.t <= end]
    pitch_var, roll_var = (float(np.var([getattr(r, k) for r in walking])) if walking else 0.0 for k in ("pitch", "roll"))
    return WalkTruth(walk_s, distance, distance / walk_s if walk_s > 0 else 0.0,
                     math.degrees(math.remainder(travel - yaw0, math.tau)), math.degrees(yaw1 - yaw0), falls,
                     pitch_var, roll_var)
