"""A fake run filmed: the synthetic camera's video of the walk, from the body's odometry.

`hexbot run --backend fake --video FILE` asks the servo emulator to record the body's trajectory
(hexbot.fakes.body: kinematic odometry of the legs, sampled in the emulator's process) and
notes when the walk began and ended. After the run, never during it, `RunVideo.render` films
that walk with hexbot.vision.synthetic: an 80 mm AprilTag 36h11 (id 0) on the robot's top
plate, `TAG_ABOVE_BODY` above the body origin, so its height follows the body's; a fixed camera
to the right of the start looking along the walk, the synthetic camera's blur and noise. Beside
the video it writes the truth of every frame (FILE.truth.csv, SyntheticCamera's layout), the
whole run's trajectory (FILE.trajectory.csv) and, without --camera, the intrinsics it used
(FILE.camera.yaml), so `hexbot track` can measure the walk and be checked against the truth.

The video covers the walk phase only: the start and stop ramps raise and lower the body, and
the tracker's floor mode wants the tag at one known height while it finds the floor.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from hexbot.errors import HexbotError
from hexbot.vision.film import CODECS, Film, check_video_option

if TYPE_CHECKING:
    from hexbot.vision.intrinsics import CameraCalibration

TAG_ID, TAG_SIZE = 0, 0.08  # the tag's id and black-square side, m
TAG_ABOVE_BODY = 0.03  # m from the body origin (the coxa axes' plane) up to the tag on the top plate
FPS = 30.0
DEFAULT_CAMERA = (1280, 720, 1000.0)  # width, height, focal length in px (about 65 deg across)


def camera_mount():
    """The default camera: 0.9 m to the right of the walk and 1.6 m up, looking down (~60 deg) at a point
    0.85 m ahead of the start: a walk along +x is in view from 0.2 m behind the start to 1.9 m ahead
    (~11 s of the IK gait), the tag 1.7-1.9 m away, ~40 px wide at 1280x720.

    Steep on purpose: the tracker finds the floor from the tag's pose, which is the surer the less
    the tag is foreshortened (on a 4 s fake walk, 0.02 % speed error from here, 0.16 % from 1.3 m
    up and 1.2 m aside).
    """
    from hexbot.vision.synthetic import CameraMount

    return CameraMount(position=(0.85, -0.9, 1.6), look_at=(0.85, 0.0, 0.1))


class WalkPoses:
    """A PoseSource for the synthetic camera: the recorded body, video time 0 at the walk's start."""

    def __init__(self, trajectory, start: float, tag_above_body: float = TAG_ABOVE_BODY):
        self.trajectory, self.start, self.tag_above_body = trajectory, start, tag_above_body

    def pose_at(self, t: float):
        from hexbot.vision.synthetic import BodyPose

        x, y, z, yaw = self.trajectory.at(self.start + t)
        return BodyPose(x, y, yaw, z + self.tag_above_body)


@dataclass
class RunVideo:
    """What --video asked for (checked before the run), the walk's times, and the rendering after it.

    Pass it as the runtime's on_phase listener (it notes the walk's start and end on
    time.monotonic, the emulator's clock) and give the emulator `--trajectory trajectory_path`.
    """

    path: Path
    calibration: CameraCalibration
    camera_file: Path
    write_camera: bool  # the default intrinsics: written beside the video for `hexbot track`
    walk_start: float | None = None
    walk_end: float | None = None

    @classmethod
    def prepare(cls, path: Path | None, camera: Path | None) -> RunVideo:
        """Check the options before anything moves; one-line HexbotErrors for what a user can fix."""
        path = check_video_option(path, camera)
        from hexbot.vision.intrinsics import CameraCalibration, load_calibration  # OpenCV: before the run

        if camera is not None:
            return cls(path, load_calibration(camera), camera, False)
        width, height, focal = DEFAULT_CAMERA
        return cls(path, CameraCalibration.ideal(width, height, focal, "fake_run"), _beside(path, "camera.yaml"), True)

    @property
    def trajectory_path(self) -> Path:
        return _beside(self.path, "trajectory.csv")

    def __call__(self, phase: str) -> None:
        if phase == "gait":
            self.walk_start = time.monotonic()
        elif phase == "stop" and self.walk_start is not None:
            self.walk_end = time.monotonic()

    def render(self) -> tuple[Film | None, list[str]]:
        """Film the walk: the Film (None when the run never walked) and lines for the user."""
        if self.walk_start is None or self.walk_end is None or self.walk_end - self.walk_start < 1 / FPS:
            return None, [f"no video: the run stopped before it walked (body trajectory in {self.trajectory_path})"]
        import numpy as np

        from hexbot.fakes.body import read_trajectory
        from hexbot.vision.synthetic import Imaging, SyntheticCamera, TagOnRobot

        poses = WalkPoses(read_trajectory(self.trajectory_path), self.walk_start)
        duration = self.walk_end - self.walk_start
        camera = SyntheticCamera(self.calibration, poses, fps=FPS, duration=duration, mount=camera_mount(),
                                 tag=TagOnRobot(TAG_ID, TAG_SIZE), imaging=Imaging())
        try:
            truth_path = camera.write_video(self.path, CODECS[self.path.suffix.lower()])
        except OSError as e:
            raise HexbotError(f"--video {self.path}: {e}") from None
        if self.write_camera:
            self.calibration.save(self.camera_file)
        truth = camera.truth
        height = float(np.median([poses.pose_at(g.t).height for g in truth]))
        walked = math.hypot(truth[-1].x - truth[0].x, truth[-1].y - truth[0].y)
        span = truth[-1].t - truth[0].t
        c = self.calibration
        film = Film(self.path, self.camera_file, truth_path, TAG_ID, TAG_SIZE, height, len(truth),
                    sum(g.visible for g in truth), FPS, c.width, c.height,
                    "the synthetic camera, from the legs' odometry")
        summary, track = film.lines()
        return film, [
            f"{summary}; body trajectory {self.trajectory_path}",
            f"truth: the body walked {walked:.4f} m in {span:.2f} s ({walked / span if span > 0 else 0.0:.4f} m/s)",
            track,
        ]


def _beside(path: Path, suffix: str) -> Path:
    return path.with_name(f"{path.name}.{suffix}")
