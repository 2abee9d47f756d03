"""A filmed walk: the video a run made of itself, and what `hexbot track` needs to measure it.

The fake robot films its walk with the synthetic camera (hexbot.fakes.run_video), the simulated
robot with MuJoCo's renderer (hexbot.sim.render); either hands back a `Film`, so the run's
report, `hexbot experiment` and the user's shell see one record whoever drew the frames.
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass
from pathlib import Path

from hexbot.errors import HexbotError

CODECS = {".mp4": "mp4v", ".avi": "FFV1", ".mkv": "FFV1"}  # FFV1: lossless; mp4v: what most players read


def check_video_option(path: Path | None, camera: Path | None) -> Path:
    """`hexbot run --video PATH [--camera FILE]` checked before anything moves: the path to write."""
    if path is None:
        raise HexbotError("--camera applies to --video only")
    if path.suffix.lower() not in CODECS:
        raise HexbotError(f"--video {path}: use a .mp4, .avi or .mkv file")
    if not path.parent.is_dir():
        raise HexbotError(f"--video {path}: no such directory {path.parent}")
    return path


@dataclass(frozen=True)
class Film:
    """A video of a walk, its camera intrinsics, its per-frame truth and the tag it shows."""

    video: Path
    camera_file: Path  # ROS camera_info YAML of the camera that filmed it
    truth_file: Path  # per-frame truth CSV (t, x, y, yaw, visible), hexbot.vision.synthetic's layout
    tag_id: int
    tag_size: float  # m, the black square's side
    tag_height: float  # m above the floor (median over the walk), for the tracker's floor mode
    frames: int
    frames_in_view: int  # frames with the whole tag in the image
    fps: float
    width: int
    height: int
    rendered_by: str  # e.g. "MuJoCo offscreen (EGL)", or "synthetic camera: <why>" where it stood in
    caveat: str | None = None  # what the frames do not show, for the user (e.g. a stand-in renderer)

    def track_command(self) -> str:
        """The `hexbot track` command that measures this video."""
        q = lambda p: shlex.quote(str(p))  # noqa: E731
        return (f"hexbot track --source {q(self.video)} --camera {q(self.camera_file)} --tag-id {self.tag_id} "
                f"--tag-size {self.tag_size:g} --tag-height {self.tag_height:.4f}")

    def lines(self) -> list[str]:
        """What to tell the user once the film is written: what it is, any caveat, how to track it."""
        renderer = self.rendered_by.partition(": ")[0]
        return [f"video {self.video}: {self.frames} frames, {self.width}x{self.height} at {self.fps:g} fps, "
                f"tag in view in {self.frames_in_view}, rendered by {renderer}; truth {self.truth_file}, "
                f"camera {self.camera_file}", *([self.caveat] if self.caveat else []),
                f"track it: {self.track_command()}"]
