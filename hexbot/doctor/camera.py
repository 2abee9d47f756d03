"""Checks of the camera that films the robot: it opens and gives frames, its calibration file is
for the resolution it gives, and an AprilTag 36h11 (the robot's) is in view.

OpenCV comes in with hexbot.vision, imported when the checks run.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from hexbot.doctor.verdict import Verdict, fail, ok, warn
from hexbot.errors import HexbotError

TAG_FRAMES = 30  # frames searched for a tag: a second of a 30 fps camera


@dataclass(frozen=True)
class FirstFrames:
    """What the source gave: the size of its frames, its nominal rate, and a few grey frames."""

    width: int
    height: int
    fps: float | None
    frames: list  # 8-bit grey images (numpy arrays)


def check_opens(source_spec: str) -> tuple[Verdict, FirstFrames | None]:
    """Open the source (a camera index, a video or a folder of images) and read TAG_FRAMES frames."""
    from hexbot.vision.sources import open_source, to_gray

    check = "camera"
    try:
        with open_source(source_spec) as source:
            frames = []
            for frame in source:
                frames.append(to_gray(frame.image))
                if len(frames) >= TAG_FRAMES:
                    break
            fps = source.fps
    except HexbotError as e:
        return fail(check, str(e), "check --camera-source: a camera index (ls /dev/video*), a video or a folder"), None
    if not frames:
        return fail(check, f"{source_spec} opened but gave no frame", "check the camera's cable and that no other "
                    "program uses it"), None
    height, width = frames[0].shape[:2]
    rate = f" at {fps:g} fps" if fps else ""
    return ok(check, f"{source_spec} gives {width}x{height} frames{rate}"), FirstFrames(width, height, fps, frames)


def check_calibration(calibration_path: Path, source_spec: str, first: FirstFrames) -> Verdict:
    """The calibration file loads and is for the resolution the camera gives: intrinsics scale
    with the resolution, and a file for another one would scale every distance tracked."""
    from hexbot.vision.intrinsics import load_calibration

    check = "camera calibration"
    recalibrate = f"hexbot calibrate-camera --source {source_spec} --out {calibration_path}"
    try:
        calibration = load_calibration(calibration_path)
    except HexbotError as e:
        return fail(check, str(e), recalibrate)
    size = f"{calibration.width}x{calibration.height}"
    if (calibration.width, calibration.height) != (first.width, first.height):
        return fail(check, f"{calibration_path} is for {size} frames, the camera gives {first.width}x{first.height}",
                    f"set the camera to {size}, or calibrate it at {first.width}x{first.height}: {recalibrate}")
    error = f", reprojection error {calibration.reprojection_error:.2f} px" if calibration.reprojection_error else ""
    return ok(check, f"{calibration_path} is for {size}, as the camera gives{error}")


def check_tag(first: FirstFrames) -> Verdict:
    """An AprilTag 36h11 in view in any of the first frames: without one, `hexbot track` has
    nothing to follow."""
    from hexbot.vision.detection import TagDetector

    check = "tag seen"
    detector = TagDetector(edge_refinement=False)  # finding it is enough here
    seen: dict[int, int] = {}
    for gray in first.frames:
        for detection in detector.detect(gray):
            seen[detection.tag_id] = seen.get(detection.tag_id, 0) + 1
    if not seen:
        return warn(check, f"no AprilTag 36h11 in {len(first.frames)} frames",
                    "put the robot, its tag up and flat, in the camera's view, lit evenly")
    frames = len(first.frames)
    return ok(check, ", ".join(f"tag {tag} in {count} of {frames} frames" for tag, count in sorted(seen.items())))
