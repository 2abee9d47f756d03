"""The CPG's training target: the joint signals of the IK tripod gait, recorded and preprocessed
the way the paper prepared its robot recordings.

Recording: 4.7 s of the gait (5 cycles at the default 0.94 s period) sampled at 2350 points,
taken after the runtime's safety filter, i.e. exactly the joint angles the servos would be sent.
Preprocessing: each joint normalized to [0, 1] over the recording, smoothed with a Gaussian,
downsampled by 3. The per-joint ranges are kept so a CPG's [0, 1] outputs can be turned back
into radians.

The recording is periodic (a whole number of cycles), so the smoothing wraps around the ends
instead of padding them: the first and last samples are smoothed like any other.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from hexbot.errors import HexbotError
from hexbot.gaits import play
from hexbot.gaits.ik import IkGait, IkParams
from hexbot.robot import Robot
from hexbot.safety import SafetyFilter


@dataclass(frozen=True)
class Recording:
    """How the gait is sampled and preprocessed."""

    cycles: int = 5  # whole gait cycles recorded (4.7 s at the default period)
    points: int = 2350  # samples over the recording, before downsampling
    sigma: float = 6.0  # Gaussian smoothing width, in samples before downsampling (12 ms)
    downsample: int = 3


@dataclass(frozen=True)
class IkDataset:
    """Normalized joint signals of the IK gait and what is needed to undo the normalization.

    `signals` is (samples, 18) in [0, 1], canonical joint order; angle = lower + signal * (upper
    - lower). `sample_dt` is the wall-clock time between samples (s) and `period` the gait's.
    """

    signals: np.ndarray
    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    sample_dt: float
    period: float
    gait: IkParams
    recording: Recording

    @property
    def samples_per_period(self) -> float:
        return self.period / self.sample_dt

    def to_angles(self, signals: np.ndarray) -> np.ndarray:
        """[0, 1] signals (..., 18) -> joint angles in radians."""
        return self.lower + signals * (self.upper - self.lower)

    def save(self, path: str | Path) -> None:
        np.savez(
            path,
            signals=self.signals,
            joint_names=np.array(self.joint_names),
            lower=self.lower,
            upper=self.upper,
            sample_dt=self.sample_dt,
            period=self.period,
            meta=json.dumps({"gait": asdict(self.gait), "recording": asdict(self.recording)}),
        )

    @classmethod
    def load(cls, path: str | Path) -> "IkDataset":
        """Read a file written by save(); HexbotError if it is missing or not such a file."""
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                return cls(
                    signals=data["signals"],
                    joint_names=tuple(str(n) for n in data["joint_names"]),
                    lower=data["lower"],
                    upper=data["upper"],
                    sample_dt=float(data["sample_dt"]),
                    period=float(data["period"]),
                    gait=IkParams(**meta["gait"]),
                    recording=Recording(**meta["recording"]),
                )
        except FileNotFoundError:
            raise HexbotError(f"{path}: no such dataset file; make one with 'hexbot record-ik'") from None
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise HexbotError(f"{path}: not a hexbot IK dataset ({e})") from None


def record_ik(robot: Robot, gait: IkParams = IkParams(), recording: Recording = Recording()) -> IkDataset:
    """Record the IK tripod gait's joint signals and preprocess them (see the module doc)."""
    duration = recording.cycles * gait.period
    dt = duration / recording.points
    angles = _commanded_angles(robot, IkGait(robot, gait), dt, recording.points)
    lower, upper = angles.min(axis=0), angles.max(axis=0)
    span = np.where(upper > lower, upper - lower, 1.0)  # a joint that never moves stays at 0
    normalized = (angles - lower) / span
    smoothed = _gaussian_smooth_periodic(normalized, recording.sigma)
    return IkDataset(
        signals=smoothed[:: recording.downsample],
        joint_names=robot.joint_names,
        lower=lower,
        upper=lower + span,
        sample_dt=dt * recording.downsample,
        period=gait.period,
        gait=gait,
        recording=recording,
    )


def _commanded_angles(robot: Robot, gait: IkGait, dt: float, points: int) -> np.ndarray:
    """The joint angles the runtime would send at each sample, safety filter included."""
    angles = play(gait, gait.default_command, dt, points)
    safety = SafetyFilter.for_robot(robot, dt)
    safety.reset(angles[0])
    return np.array([safety(a) for a in angles])


def _gaussian_smooth_periodic(signals: np.ndarray, sigma: float) -> np.ndarray:
    """Smooth each column with a Gaussian of `sigma` samples, treating the rows as one period."""
    if sigma <= 0:
        return signals.copy()
    radius = int(math.ceil(4 * sigma))
    offsets = np.arange(-radius, radius + 1)
    kernel = np.exp(-0.5 * (offsets / sigma) ** 2)
    kernel /= kernel.sum()
    padded = np.concatenate([signals[-radius:], signals, signals[:radius]])
    return np.stack([np.convolve(padded[:, j], kernel, mode="valid") for j in range(signals.shape[1])], axis=1)
