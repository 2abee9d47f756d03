"""How well and how fast `hexbot track` measures a walking robot, against pupil-apriltags.

The scene: synthetic 1280x720 videos at 30 fps of an 80 mm AprilTag 36h11 on a robot walking at
0.15 m/s about 1.4 m from the camera (camera 1.2 m up, looking down at ~50 deg), with motion
blur (1/60 s exposure), defocus (0.6 px) and sensor noise (2 grey levels): a tag small enough
for the robot's back, at about the IK gait's speed, filmed from the edge of the floor it walks
on; the renderer knows the true pose of every frame, the yardstick of the figures. Each
video is written to disk losslessly (FFV1) and read back through VideoFileSource, so the
timestamps are the stream's. Every video is then tracked in floor mode (tag 0.12 m above the
floor, floor found from the first 30 frames) by:

- hexbot: cv2.aruco + edge refinement, full frame on every frame, then with the region of
  interest;
- pupil-apriltags (the AprilTag library; benchmark only): its corners converted to OpenCV's
  order and pixel convention and fed to the same floor-mode pipeline, full frame and in the
  same windows.

Figures: mean speed error against the true 0.15 m/s, position error (distance between the
tracked and the true tag centre, camera frame, so the floor estimate's errors are included),
corner error, detection rate, and the time per frame of detection + pose, single-threaded
(cv2.setNumThreads(1), nthreads=1), median and 95th percentile. This machine's speed drifts
by tens of percent within minutes (other virtual machines on the host), so every detector runs
over every video `--repeats` times, in rounds (each round runs them all once), and each frame's
time is its best over the rounds: a slow spell then costs all detectors alike.

    python tools/tracking.py [--videos 3] [--duration 8] [--repeats 3] [--keep DIR]

Run by hand; not a test.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import shutil
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from hexbot.vision.intrinsics import CameraCalibration
from hexbot.vision.sources import VideoFileSource
from hexbot.vision.synthetic import Imaging, StraightLine, SyntheticCamera, TagOnRobot
from hexbot.vision.detection import Roi, TagDetection, TagDetector
from hexbot.vision.tracker import TagTracker, TrackerConfig
from hexbot.vision.trial import build_rows, summarize

SPEED, TAG_ID, TAG_SIZE, TAG_HEIGHT = 0.15, 7, 0.08, 0.12


@dataclass
class Run:
    """One detector on one video."""

    speed_error: float  # relative
    position_errors: list[float]  # m, detected frames
    corner_errors: list[float]  # px, detected frames
    detection_rate: float
    frame_ms: list[float]  # CPU time of the tracking thread
    wall_ms: list[float]


class PupilDetector:
    """pupil-apriltags behind the TagDetector interface, corners converted to OpenCV's convention.

    Measured on these frames: its corners are in the order (TR, TL, BL, BR) of OpenCV's
    (TL, TR, BR, BL) and half a pixel off (its pixel centres are at +0.5).
    """

    def __init__(self, decimate: float):
        from pupil_apriltags import Detector

        # decimate 1 finds quads at full resolution (slow); 2 halves it for the quad search
        # and, with refine_edges, still fits the edges at full resolution.
        self._detector = Detector(families="tag36h11", nthreads=1, quad_decimate=decimate, refine_edges=1)

    def detect(self, gray: np.ndarray, roi: Roi | None = None, min_side: float | None = None) -> list[TagDetection]:
        offset = np.zeros(2)  # min_side is for cv2.aruco's relative size limits; the AprilTag library has none
        if roi is not None:
            gray = np.ascontiguousarray(gray[roi.y0:roi.y1, roi.x0:roi.x1])
            offset = np.array([roi.x0, roi.y0], dtype=np.float64)
        return [TagDetection(int(d.tag_id), d.corners[[1, 0, 3, 2]].astype(np.float64) - 0.5 + offset)
                for d in self._detector.detect(gray)]


def make_videos(folder: Path, count: int, duration: float) -> list[tuple[Path, SyntheticCamera]]:
    """Benchmark videos: the robot crosses the view at 0.15 m/s, each on its own line, heading and noise."""
    calibration = CameraCalibration.ideal(1280, 720, 1000.0, "benchmark")
    videos = []
    for k in range(count):
        heading = math.radians((-8, 5, 12, -3, 0)[k % 5])
        lateral = (0.0, 0.05, -0.05, 0.1, -0.1)[k % 5]
        start = (-0.5 * SPEED * duration * math.cos(heading), lateral - 0.5 * SPEED * duration * math.sin(heading))
        camera = SyntheticCamera(calibration, StraightLine(start, heading, SPEED), fps=30.0, duration=duration,
                                 tag=TagOnRobot(TAG_ID, TAG_SIZE, TAG_HEIGHT),
                                 imaging=Imaging(exposure=1 / 60, defocus_sigma=0.6, noise_sigma=2.0, seed=k))
        path = folder / f"walk_{k}.avi"
        camera.write_video(path)
        videos.append((path, camera))
    return videos


def run(video: Path, camera: SyntheticCamera, detector, use_roi: bool) -> Run:
    calibration = camera.calibration
    config = TrackerConfig(TAG_ID, TAG_SIZE, TAG_HEIGHT, roi=use_roi)
    tracker = TagTracker(calibration, config, detector)
    frame_ms, wall_ms = [], []
    with VideoFileSource(video) as source:
        frames = list(source)  # decode first: decoding is not what is being timed
    for frame in frames:
        gray = cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY)
        plain = type(frame)(gray, frame.timestamp, frame.index)
        # CPU time of this thread: the figure a loaded machine (other jobs on its two cores)
        # does not inflate, and the one that says whether a core keeps up with the camera.
        start, wall = time.thread_time(), time.perf_counter()
        tracker.process(plain)
        frame_ms.append((time.thread_time() - start) * 1e3)
        wall_ms.append((time.perf_counter() - wall) * 1e3)
    observations = tracker.finish()
    rows = build_rows(observations)
    summary = summarize(observations, rows, "floor")
    floor = tracker.floor
    positions, corners = [], []
    for obs in observations:
        if not obs.detected:
            continue
        estimated = floor.origin + obs.x * floor.x_axis + obs.y * floor.y_axis + TAG_HEIGHT * floor.normal
        g = camera.ground_truth(obs.t)
        positions.append(float(np.linalg.norm(estimated - g.centre_camera)))
        corners.append(float(np.sqrt(np.mean(np.sum((obs.detection.corners - g.corners) ** 2, axis=1)))))
    speed_error = (summary.mean_speed - SPEED) / SPEED if summary.mean_speed is not None else math.nan
    return Run(speed_error, positions, corners, summary.detection_rate, frame_ms, wall_ms)


def best_times(runs: list[Run]) -> Run:
    """The first of the same detector's runs over one video, with each frame's best time of them all.

    The tracking is deterministic, so only the times differ between rounds (checked here)."""
    first = runs[0]
    assert all(r.position_errors == first.position_errors for r in runs), "rounds tracked differently"
    return dataclasses.replace(first, frame_ms=list(np.min([r.frame_ms for r in runs], axis=0)),
                               wall_ms=list(np.min([r.wall_ms for r in runs], axis=0)))


def table(results: dict[str, list[Run]]) -> str:
    head = (f"{'detector':<40} {'speed err %':>12} {'pos err mm':>17} {'corner px':>10} {'detected':>9} "
            f"{'CPU ms/frame p50':>17} {'p95':>6} {'wall p50':>9}")
    lines = [head, "-" * len(head)]
    for name, runs in results.items():
        speed = max(abs(r.speed_error) for r in runs) * 100
        pos = [p for r in runs for p in r.position_errors]
        corner = [c for r in runs for c in r.corner_errors]
        ms = [m for r in runs for m in r.frame_ms]
        wall = [m for r in runs for m in r.wall_ms]
        detected = min(r.detection_rate for r in runs) * 100
        lines.append(f"{name:<40} {speed:>12.3f} {np.mean(pos) * 1e3:>8.2f} max {np.max(pos) * 1e3:>4.2f} "
                     f"{np.sqrt(np.mean(np.square(corner))):>10.3f} {detected:>8.1f}% "
                     f"{statistics.median(ms):>17.2f} {np.percentile(ms, 95):>6.2f} {statistics.median(wall):>9.2f}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--videos", type=int, default=3)
    parser.add_argument("--duration", type=float, default=8.0, help="seconds per video (default 8: 1.2 m of walk)")
    parser.add_argument("--repeats", type=int, default=3, help="rounds over every detector and video (default 3)")
    parser.add_argument("--keep", type=Path, help="write the videos here and keep them (~95 MB each)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    folder = args.keep or Path(tempfile.mkdtemp(prefix="hexbot-track-bench-"))
    folder.mkdir(parents=True, exist_ok=True)
    print(f"rendering {args.videos} videos of {args.duration:g} s into {folder} ...", flush=True)
    videos = make_videos(folder, args.videos, args.duration)

    detectors = {"hexbot (cv2.aruco)": TagDetector()}
    try:
        detectors["pupil-apriltags"] = PupilDetector(decimate=1.0)
        detectors["pupil-apriltags, decimate 2"] = PupilDetector(decimate=2.0)
    except ImportError:
        print("pupil-apriltags is not installed: pip install -e \".[bench]\" (benchmark only)", file=sys.stderr)
    rounds: list[dict[str, list[Run]]] = []
    for k in range(args.repeats):
        rounds.append({})
        for name, detector in detectors.items():
            for use_roi in (False, True):
                label = f"{name}, {'ROI' if use_roi else 'full frame'}"
                rounds[-1][label] = [run(v, c, detector, use_roi) for v, c in videos]
        print(f"  round {k + 1}/{args.repeats}: done", flush=True)
    results = {label: [best_times([r[label][v] for r in rounds]) for v in range(len(videos))] for label in rounds[0]}
    print()
    print(f"{args.videos} videos x {args.duration:g} s, 1280x720 at 30 fps, tag {TAG_SIZE * 1000:g} mm at ~1.4 m, "
          f"{SPEED} m/s; speed error = worst video, detected = worst video; times: each frame's best of "
          f"{args.repeats} rounds")
    print(table(results))
    sys.stdout.flush()
    if args.keep is None:
        shutil.rmtree(folder)  # ~95 MB a video: lossless noise does not compress
    # pupil-apriltags' detector crashes in its destructor at interpreter exit (seen here,
    # pupil-apriltags 1.0.4): leave without running destructors, the figures are out.
    os._exit(0)


if __name__ == "__main__":
    main()
