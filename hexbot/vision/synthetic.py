"""A synthetic camera: renders an AprilTag on a moving robot, with the ground truth beside it.

What it renders: a grey floor seen by a pinhole camera (the intrinsics of a CameraCalibration,
lens distortion included), with the robot's back as a dark square plate carrying the tag on a
white border, at the tag's height above the floor; optionally static tags lying on the floor
(reference tags for the tracker's floor mode). Motion blur is the average of several renders
over the exposure time, defocus a Gaussian, sensor noise Gaussian in grey levels. It renders
ChArUco board views too, to test and benchmark the calibration.

It is part of the vision code, not of the fake robot: it renders through the same camera model
(hexbot.vision.intrinsics) and is a frame source like those of hexbot.vision.sources, and the
tests, tools/tracking.py and the fake run's video (hexbot.fakes.run_video) all use it.

Why it is built like this:

- Sub-pixel truth. Tracking accuracy is judged in tenths of a pixel, so each planar object is
  warped into a 4x supersampled patch around it and area-averaged down: edges get the partial
  coverage a real sensor gives, with OpenCV's pixel convention (pixel centres on integers) kept
  exactly through the supersampling.
- Blur the physical way. Averaging renders over the exposure spreads the tag as a moving
  robot does; the truth is the pose at mid-exposure, the time a camera's timestamp refers to.
- A pose source, not a fixed script. The renderer asks `pose_at(t)` of any `PoseSource`:
  a scripted `StraightLine` or `Waypoints`, or the fake robot's body odometry
  (hexbot.fakes.run_video renders a fake run from it).

Floor frame: x, y on the floor, z up, metres. A `BodyPose` (x, y, yaw) is the point of the floor
under the tag centre and the direction the robot faces; the tag is mounted flat with the top
edge of the printed marker towards the robot's front, so yaw is the direction of the tag's +y
axis (OpenCV's marker frame: x right, y up, z out of the marker).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from hexbot.vision.charuco import CharucoBoardSpec
from hexbot.vision.intrinsics import CameraCalibration
from hexbot.vision.sources import Frame

SUPERSAMPLE = 4  # sub-pixels per pixel side when warping planar objects
FLOOR_LEVEL, PLATE_LEVEL, PAPER_LEVEL, INK_LEVEL = 120.0, 55.0, 225.0, 30.0  # grey levels (0..255)


# ---------------------------------------------------------------------------------------------
# Where the robot is: pose sources


@dataclass(frozen=True)
class BodyPose:
    """The robot on the floor: the floor point under the tag centre (m) and its heading (rad).

    `height` is the tag's height above the floor (m) when the source knows it (a body that
    rises and sinks); None keeps TagOnRobot.height.
    """

    x: float
    y: float
    yaw: float
    height: float | None = None


class PoseSource(Protocol):
    """Anything that says where the robot is at a time (s): a script, or the fake robot's body."""

    def pose_at(self, t: float) -> BodyPose:
        ...


@dataclass(frozen=True)
class StraightLine:
    """Walk at `speed` (m/s) in direction `yaw` (rad), facing it, passing `start` at t = 0.

    With `start_time`, stand at `start` until then and walk from there. Without it the robot
    is walking already before t = 0, so the first frame's motion blur is that of walking too.
    """

    start: tuple[float, float] = (0.0, 0.0)
    yaw: float = 0.0
    speed: float = 0.15
    start_time: float | None = None

    def pose_at(self, t: float) -> BodyPose:
        travelled = self.speed * (t if self.start_time is None else max(0.0, t - self.start_time))
        return BodyPose(self.start[0] + travelled * math.cos(self.yaw),
                        self.start[1] + travelled * math.sin(self.yaw), self.yaw)


@dataclass(frozen=True)
class Waypoints:
    """Piecewise-linear motion through (t, x, y, yaw) waypoints, held at the ends.

    Use it for paths that leave the view and come back, or that turn.
    """

    points: Sequence[tuple[float, float, float, float]]

    def __post_init__(self):
        times = [p[0] for p in self.points]
        if len(times) < 2 or any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError("waypoints need at least two points with increasing times")

    def pose_at(self, t: float) -> BodyPose:
        p = np.asarray(self.points, dtype=np.float64)
        return BodyPose(*(float(np.interp(t, p[:, 0], p[:, k])) for k in (1, 2, 3)))


# ---------------------------------------------------------------------------------------------
# The camera's place and the scene


@dataclass(frozen=True)
class CameraMount:
    """Where the camera is in the floor frame and the point it looks at."""

    position: tuple[float, float, float] = (0.0, -0.89, 1.2)
    look_at: tuple[float, float, float] = (0.0, 0.0, 0.12)

    def rotation(self) -> np.ndarray:
        """R such that X_camera = R (X_floor - position); camera axes x right, y down, z forward."""
        z = np.subtract(self.look_at, self.position).astype(np.float64)
        z /= np.linalg.norm(z)
        x = np.cross(z, (0.0, 0.0, 1.0))
        if np.linalg.norm(x) < 1e-6:  # looking straight down: let the image's up be floor +y
            x = np.cross(z, (0.0, 1.0, 0.0))
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        return np.vstack([x, y, z])

    def floor_to_camera(self, points: np.ndarray) -> np.ndarray:
        """Floor-frame points (N x 3) in the camera frame."""
        return (np.asarray(points, dtype=np.float64) - np.asarray(self.position)) @ self.rotation().T


@dataclass(frozen=True)
class TagOnRobot:
    """The tag on the robot's back: its id, black-square side (m) and height above the floor (m)."""

    tag_id: int = 0
    size: float = 0.08
    height: float = 0.12
    plate_size: float = 0.18  # the robot's dark top plate around it


@dataclass(frozen=True)
class FloorTag:
    """A static tag lying on the floor, centred at (x, y), top edge towards `yaw`."""

    tag_id: int
    size: float
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0


@dataclass(frozen=True)
class Imaging:
    """How the frames are degraded: exposure (s, motion blur), defocus (px), noise (grey levels)."""

    exposure: float = 1 / 60
    blur_samples: int = 7  # renders averaged over the exposure
    defocus_sigma: float = 0.6  # Gaussian sigma, px
    noise_sigma: float = 2.0  # grey levels
    seed: int = 0


@dataclass(frozen=True)
class GroundTruth:
    """The truth for one frame: the pose at the frame's timestamp and where the tag really is."""

    t: float
    x: float
    y: float
    yaw: float
    visible: bool  # the whole tag is in front of the camera and inside the image
    corners: np.ndarray  # 4 x 2 px, OpenCV marker corner order (distorted, as in the image)
    centre_camera: np.ndarray  # tag centre in the camera frame, m


def tag_corners_local(size: float) -> np.ndarray:
    """The marker's corners in its own frame, in the order OpenCV's ArUco reports them.

    Top-left, top-right, bottom-right, bottom-left of the printed marker, with x right and y up.
    """
    h = size / 2
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def tag_pose_in_floor(pose: BodyPose, height: float) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) with X_floor = R X_tag + t for a flat tag at `height` facing `pose.yaw`."""
    c, s = math.cos(pose.yaw), math.sin(pose.yaw)
    # Columns: tag x (the robot's right), tag y (its front), tag z (up).
    r = np.array([[s, c, 0.0], [-c, s, 0.0], [0.0, 0.0, 1.0]])
    return r, np.array([pose.x, pose.y, height])


# ---------------------------------------------------------------------------------------------
# Planar objects and their rendering


@dataclass
class _Texture:
    """A planar picture: grey values and the metres per texture pixel, centred on its frame's origin."""

    values: np.ndarray  # float32 grey levels
    metres_per_px: float
    layers: np.ndarray = field(init=False)  # grey and coverage (255 = the object is there), 8-bit

    def __post_init__(self):
        # Warping 8-bit layers is ~4x faster than float ones; the rounding it costs (half a grey
        # level, 1/255 of a sub-pixel of coverage) is far below the noise and the corner accuracy.
        grey = np.clip(np.rint(self.values), 0, 255)
        self.layers = np.dstack([grey, np.full(grey.shape, 255)]).astype(np.uint8)

    def plane_from_texture(self) -> np.ndarray:
        """Texture pixel (u, v) -> plane point (X, Y) in its own frame (x right, y up), homogeneous."""
        m, (h, w) = self.metres_per_px, self.values.shape
        return np.array([[m, 0.0, -m * (w - 1) / 2], [0.0, -m, m * (h - 1) / 2], [0.0, 0.0, 1.0]])

    def outline(self) -> np.ndarray:
        """The four corners of the texture in its plane, metres (4 x 3)."""
        h, w = self.values.shape
        hx, hy = w * self.metres_per_px / 2, h * self.metres_per_px / 2
        return np.array([[-hx, hy, 0.0], [hx, hy, 0.0], [hx, -hy, 0.0], [-hx, -hy, 0.0]])


def tag_texture(tag_id: int, size: float, surround: float, surround_level: float, px_per_cell: int = 24) -> _Texture:
    """An AprilTag 36h11 marker (generated by cv2.aruco) on a one-cell white border, on a square of `surround` m."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    cells = dictionary.markerSize + 2  # data bits plus the black border
    marker = cv2.aruco.generateImageMarker(dictionary, tag_id, cells * px_per_cell, borderBits=1)
    metres_per_px = size / (cells * px_per_cell)
    paper = np.where(marker > 127, PAPER_LEVEL, INK_LEVEL).astype(np.float32)
    paper = np.pad(paper, px_per_cell, constant_values=PAPER_LEVEL)  # the white border AprilTags need
    pad = max(0, int(round((surround / metres_per_px - paper.shape[0]) / 2)))
    return _Texture(np.pad(paper, pad, constant_values=surround_level), metres_per_px)


def board_texture(spec: CharucoBoardSpec, px_per_square: int = 60) -> _Texture:
    """A ChArUco board as printed, with one square of white paper around it."""
    board = spec.board()
    size = (spec.squares_x * px_per_square, spec.squares_y * px_per_square)
    image = board.generateImage(size, marginSize=0, borderBits=1)
    values = np.where(image > 127, PAPER_LEVEL, INK_LEVEL).astype(np.float32)
    values = np.pad(values, px_per_square, constant_values=PAPER_LEVEL)
    return _Texture(values, spec.square_length / px_per_square)


@dataclass(frozen=True)
class _Placement:
    """A texture's plane in the camera frame: X_camera = R X_plane + t."""

    texture: _Texture
    rotation: np.ndarray
    translation: np.ndarray


def _ideal_projection(k: np.ndarray, points_camera: np.ndarray) -> np.ndarray:
    return (points_camera @ k.T)[:, :2] / points_camera[:, 2:3]


def _render_patch(image: np.ndarray, placements: list[_Placement], k: np.ndarray, margin: int) -> None:
    """Composite the placements (one exposure's worth: their average) onto `image`, in place.

    Every placement is warped into one supersampled patch around all of them, so the average
    over the exposure is the average of coverages, as on a sensor.
    """
    boxes = []
    for p in placements:
        corners = p.texture.outline() @ p.rotation.T + p.translation
        if np.any(corners[:, 2] <= 0.01):
            return  # behind the camera (or touching it): not seen
        boxes.append(_ideal_projection(k, corners))
    pts = np.vstack(boxes)
    height, width = image.shape
    x0, y0 = (max(0, int(math.floor(v)) - margin) for v in pts.min(axis=0))
    x1, y1 = (min(lim, int(math.ceil(v)) + margin + 1) for v, lim in zip(pts.max(axis=0), (width, height)))
    if x1 <= x0 or y1 <= y0:
        return
    s = SUPERSAMPLE
    # Low-res pixel (x, y) -> its sub-pixel grid: x' = s (x - x0 + 0.5) - 0.5 keeps pixel centres on integers.
    to_hi = np.array([[s, 0.0, s * (0.5 - x0) - 0.5], [0.0, s, s * (0.5 - y0) - 0.5], [0.0, 0.0, 1.0]])
    patch = image[y0:y1, x0:x1]
    accumulated = np.zeros_like(patch)
    for p in placements:
        plane_to_image = k @ np.column_stack([p.rotation[:, 0], p.rotation[:, 1], p.translation])
        h = to_hi @ plane_to_image @ p.texture.plane_from_texture()
        hi = cv2.warpPerspective(p.texture.layers, h, ((x1 - x0) * s, (y1 - y0) * s), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        lo = cv2.resize(hi, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA).astype(np.float32)
        alpha = lo[..., 1] / 255.0
        # Bilinear warping of grey and coverage alike keeps grey x coverage: the grey is premultiplied.
        accumulated += lo[..., 0] + (1.0 - alpha) * patch
    patch[:] = accumulated / len(placements)


def _floor_background(width: int, height: int) -> np.ndarray:
    # A gentle gradient, as uneven lighting gives: a flat field would flatter the thresholding.
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    return (FLOOR_LEVEL + 15.0 * (xx / width - 0.5) - 10.0 * (yy / height - 0.5)).astype(np.float32)


class _Lens:
    """Applies the calibration's lens distortion to an ideal (pinhole) image, with tables built once."""

    def __init__(self, calibration: CameraCalibration):
        self.calibration = calibration
        self._maps = None
        if calibration.has_distortion:
            # For each pixel of the distorted image, where its ray lands in the ideal image.
            w, h = calibration.width, calibration.height
            grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), axis=-1)
            ideal = cv2.undistortPoints(grid.reshape(-1, 1, 2), calibration.camera_matrix, calibration.dist_coeffs,
                                        P=calibration.camera_matrix).reshape(h, w, 2).astype(np.float32)
            self._maps = (ideal[..., 0], ideal[..., 1])

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if self._maps is None:
            return image
        return cv2.remap(image, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def project(self, points_camera: np.ndarray) -> np.ndarray:
        """Camera-frame points -> pixels in the (distorted) image."""
        c = self.calibration
        pixels, _ = cv2.projectPoints(points_camera.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), c.camera_matrix,
                                      c.dist_coeffs)
        return pixels.reshape(-1, 2)


def _finish(ideal: np.ndarray, lens: _Lens, imaging: Imaging, rng: np.random.Generator) -> np.ndarray:
    image = lens(ideal)
    if imaging.defocus_sigma > 0:
        image = cv2.GaussianBlur(image, (0, 0), imaging.defocus_sigma)
    if imaging.noise_sigma > 0:
        image = image + imaging.noise_sigma * rng.standard_normal(image.shape, dtype=np.float32)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------------
# The camera


class SyntheticCamera:
    """Renders what a fixed camera sees of a robot carrying an AprilTag, frame by frame.

    It is a frame source like those of hexbot.vision.sources (iterate it for `Frame`s, `stats`,
    `is_live` False), so the tracker takes it directly; `truth` holds the ground truth of every
    frame it gave. `write_video` and `write_images` record it with the truth in a CSV beside.
    """

    is_live = False

    def __init__(self, calibration: CameraCalibration, pose_source: PoseSource, *, fps: float = 30.0,
                 duration: float = 5.0, mount: CameraMount = CameraMount(), tag: TagOnRobot = TagOnRobot(),
                 imaging: Imaging = Imaging(), floor_tags: Sequence[FloorTag] = (),
                 hidden: Sequence[tuple[float, float]] = ()):
        if calibration.width <= 0 or fps <= 0 or duration <= 0:
            raise ValueError("the synthetic camera needs a positive image size, frame rate and duration")
        self.calibration, self.pose_source, self.fps, self.duration = calibration, pose_source, fps, duration
        self.mount, self.tag, self.imaging = mount, tag, imaging
        self.floor_tags = list(floor_tags)
        self.hidden = list(hidden)  # (from, to) times when something stands between camera and robot
        self.name = "synthetic camera"
        self.truth: list[GroundTruth] = []
        from hexbot.vision.sources import SourceStats

        self.stats = SourceStats()
        self._robot_texture = tag_texture(tag.tag_id, tag.size, tag.plate_size, PLATE_LEVEL)
        self._floor_textures = [tag_texture(f.tag_id, f.size, f.size * 1.25, PAPER_LEVEL) for f in self.floor_tags]
        self._background = _floor_background(calibration.width, calibration.height)
        self._lens = _Lens(calibration)
        self._rng = np.random.default_rng(imaging.seed)
        self._r_cam = mount.rotation()

    @property
    def frame_count(self) -> int:
        return int(math.floor(self.duration * self.fps + 1e-9))

    def times(self) -> np.ndarray:
        """The capture times of the frames (s): frame i at i / fps."""
        return np.arange(self.frame_count) / self.fps

    def __iter__(self) -> Iterator[Frame]:
        self.truth = []
        for i, t in enumerate(self.times()):
            image, truth = self.render(float(t))
            self.truth.append(truth)
            self.stats.frames += 1
            yield Frame(image, float(t), i)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass

    def close(self) -> None:
        pass

    def render(self, t: float) -> tuple[np.ndarray, GroundTruth]:
        """The 8-bit grey frame captured at `t` (mid-exposure) and its ground truth."""
        ideal = self._background.copy()
        margin = 3 + int(math.ceil(3 * self.imaging.defocus_sigma))
        for f, texture in zip(self.floor_tags, self._floor_textures):
            placement = self._placement(texture, BodyPose(f.x, f.y, f.yaw), 0.0)
            _render_patch(ideal, [placement], self.calibration.camera_matrix, margin)
        if not self._is_hidden(t):
            poses = [self.pose_source.pose_at(s) for s in self._exposure_times(t)]
            _render_patch(ideal, [self._placement(self._robot_texture, p, self._tag_height(p)) for p in poses],
                          self.calibration.camera_matrix, margin)
        return _finish(ideal, self._lens, self.imaging, self._rng), self.ground_truth(t)

    def ground_truth(self, t: float) -> GroundTruth:
        """Where the robot and its tag are at `t`, and whether the whole tag can be seen."""
        pose = self.pose_source.pose_at(t)
        r, p = tag_pose_in_floor(pose, self._tag_height(pose))
        corners_cam = self.mount.floor_to_camera(tag_corners_local(self.tag.size) @ r.T + p)
        centre_cam = self.mount.floor_to_camera(p[None, :])[0]
        corners_px = self._lens.project(corners_cam)
        w, h = self.calibration.width, self.calibration.height
        inside = bool(np.all(corners_cam[:, 2] > 0) and np.all(corners_px >= 2) and
                      np.all(corners_px[:, 0] <= w - 3) and np.all(corners_px[:, 1] <= h - 3))
        return GroundTruth(t, pose.x, pose.y, pose.yaw, inside and not self._is_hidden(t), corners_px, centre_cam)

    def _tag_height(self, pose: BodyPose) -> float:
        return self.tag.height if pose.height is None else pose.height

    def _exposure_times(self, t: float) -> np.ndarray:
        n = max(1, self.imaging.blur_samples) if self.imaging.exposure > 0 else 1
        if n == 1:
            return np.array([t])
        # Mid-points of n equal slices of the exposure, centred on t.
        return t + self.imaging.exposure * ((np.arange(n) + 0.5) / n - 0.5)

    def _is_hidden(self, t: float) -> bool:
        return any(a <= t < b for a, b in self.hidden)

    def _placement(self, texture: _Texture, pose: BodyPose, height: float) -> _Placement:
        r_floor, p_floor = tag_pose_in_floor(pose, height)
        r = self._r_cam @ r_floor
        t = self._r_cam @ (p_floor - np.asarray(self.mount.position))
        return _Placement(texture, r, t)

    # -- recording ------------------------------------------------------------------------------

    def write_video(self, path: Path | str, fourcc: str = "FFV1") -> Path:
        """Record all frames to a video file and the truth to `<path>.truth.csv`; returns the CSV's path.

        FFV1 is lossless (no compression artefacts in a benchmark); MJPG or mp4v give files
        closer to what a webcam records. The camera is monochrome and so is its video (FFV1:
        one 8-bit plane, half the time to write of three colour channels and an alpha).
        """
        path = Path(path)
        size = (self.calibration.width, self.calibration.height)
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), self.fps, size, False)
        if not writer.isOpened():
            raise OSError(f"OpenCV cannot write {path} with codec {fourcc}")
        try:
            for frame in self:
                writer.write(frame.image)
        finally:
            writer.release()
        return self.write_truth(path.with_name(path.name + ".truth.csv"))

    def write_images(self, folder: Path | str) -> Path:
        """Record all frames as PNGs with a timestamps.csv into `folder`, the truth into truth.csv."""
        from hexbot.vision.sources import write_timestamps

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        names = []
        for frame in self:
            names.append(f"frame_{frame.index:05d}.png")
            cv2.imwrite(str(folder / names[-1]), frame.image)
        write_timestamps(folder, names, [g.t for g in self.truth])
        return self.write_truth(folder / "truth.csv")

    def write_truth(self, path: Path | str) -> Path:
        """The ground truth of the frames rendered so far as CSV: t, x, y, yaw, visible."""
        path = Path(path)
        with path.open("w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["t", "x", "y", "yaw", "visible"])
            writer.writerows([repr(g.t), repr(g.x), repr(g.y), repr(g.yaw), int(g.visible)] for g in self.truth)
        return path


def read_truth(path: Path | str) -> list[dict[str, float]]:
    """Read back a truth CSV written by SyntheticCamera."""
    with Path(path).open(newline="") as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


# ---------------------------------------------------------------------------------------------
# ChArUco board views, to test and benchmark camera calibration


@dataclass(frozen=True)
class BoardPose:
    """A board in front of the camera: rotation vector and translation (board frame -> camera frame)."""

    rvec: tuple[float, float, float]
    tvec: tuple[float, float, float]


def render_board(calibration: CameraCalibration, spec: CharucoBoardSpec, pose: BoardPose,
                 imaging: Imaging = Imaging(exposure=0.0, defocus_sigma=0.5, noise_sigma=1.5),
                 rng: np.random.Generator | None = None, texture: _Texture | None = None) -> np.ndarray:
    """One grey frame of a ChArUco board held at `pose` (board centre at tvec) before a plain wall."""
    texture = texture or board_texture(spec)
    ideal = np.full((calibration.height, calibration.width), FLOOR_LEVEL, np.float32)
    r, _ = cv2.Rodrigues(np.asarray(pose.rvec, dtype=np.float64))
    margin = 3 + int(math.ceil(3 * imaging.defocus_sigma))
    placement = _Placement(texture, r, np.asarray(pose.tvec, dtype=np.float64))
    _render_patch(ideal, [placement], calibration.camera_matrix, margin)
    return _finish(ideal, _Lens(calibration), imaging, rng or np.random.default_rng(0))


def board_poses(calibration: CameraCalibration, spec: CharucoBoardSpec, count: int, seed: int = 0,
                distance: tuple[float, float] = (0.35, 0.7), max_tilt: float = 0.6) -> list[BoardPose]:
    """`count` varied board poses (tilted up to `max_tilt` rad, spread over the image) that keep the board in view."""
    rng = np.random.default_rng(seed)
    lens = _Lens(calibration)
    half = np.array([spec.squares_x * spec.square_length / 2, spec.squares_y * spec.square_length / 2])
    outline = np.array([[-half[0], half[1], 0], [half[0], half[1], 0], [half[0], -half[1], 0], [-half[0], -half[1], 0]])
    poses: list[BoardPose] = []
    while len(poses) < count:
        z = rng.uniform(*distance)
        # Aim anywhere in the central 70% of the image, so the corners and the distortion are covered.
        u, v = rng.uniform(0.15, 0.85) * calibration.width, rng.uniform(0.15, 0.85) * calibration.height
        ray = np.array([(u - calibration.cx) / calibration.fx, (v - calibration.cy) / calibration.fy, 1.0])
        tilt = rng.uniform(-max_tilt, max_tilt, 2)
        # Board facing the camera (its z axis towards it: rotate pi about x), then tilted.
        rvec = _compose(np.array([tilt[0], tilt[1], rng.uniform(-0.3, 0.3)]), np.array([math.pi, 0.0, 0.0]))
        r, _ = cv2.Rodrigues(rvec)
        tvec = ray * z
        corners = outline @ r.T + tvec
        px = lens.project(corners)
        if np.all(corners[:, 2] > 0.05) and np.all(px >= 5) and np.all(px[:, 0] < calibration.width - 5) \
                and np.all(px[:, 1] < calibration.height - 5):
            poses.append(BoardPose(tuple(rvec), tuple(tvec)))
    return poses


def _compose(outer: np.ndarray, inner: np.ndarray) -> np.ndarray:
    r1, _ = cv2.Rodrigues(outer)
    r2, _ = cv2.Rodrigues(inner)
    rvec, _ = cv2.Rodrigues(r1 @ r2)
    return rvec.ravel()
