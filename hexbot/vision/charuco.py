"""Calibrating camera intrinsics from a ChArUco board: find it in frames, keep the good views, solve.

Why ChArUco rather than a plain chessboard: every corner carries an id, so partial views of the
board (the corners of the image, where the distortion is) still count, and a board half out of
the frame is not thrown away.

The result is a CameraCalibration (hexbot.vision.intrinsics), which writes the ROS camera_info
file. The command `hexbot calibrate-camera` is in hexbot.cli.camera.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

from hexbot.errors import HexbotError
from hexbot.vision.intrinsics import CameraCalibration


class CalibrationFailed(HexbotError):
    """The frames given were not enough to calibrate the camera."""


BOARD_DICTIONARIES = {
    "4x4_50": cv2.aruco.DICT_4X4_50,
    "5x5_100": cv2.aruco.DICT_5X5_100,
    "6x6_250": cv2.aruco.DICT_6X6_250,
    "apriltag_36h11": cv2.aruco.DICT_APRILTAG_36h11,
}


@dataclass(frozen=True)
class CharucoBoardSpec:
    """A ChArUco board: `squares_x` x `squares_y` chessboard squares with ArUco markers in the white ones.

    Lengths in metres, as printed (measure the print: printers scale). The focal length does not
    depend on them, but the board poses and a later check of the scale do.
    """

    squares_x: int = 7
    squares_y: int = 5
    square_length: float = 0.04
    marker_length: float = 0.03
    dictionary: str = "5x5_100"

    def board(self) -> cv2.aruco.CharucoBoard:
        if self.dictionary not in BOARD_DICTIONARIES:
            raise HexbotError(f"unknown board dictionary {self.dictionary!r}; one of {', '.join(BOARD_DICTIONARIES)}")
        if not 0 < self.marker_length < self.square_length:
            raise HexbotError(f"marker length {self.marker_length} m must be positive and smaller than the "
                              f"square length {self.square_length} m")
        dictionary = cv2.aruco.getPredefinedDictionary(BOARD_DICTIONARIES[self.dictionary])
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_length, self.marker_length,
                                      dictionary)

    @property
    def corner_count(self) -> int:
        """Inner chessboard corners, the points calibration uses."""
        return (self.squares_x - 1) * (self.squares_y - 1)


@dataclass(frozen=True)
class BoardView:
    """The board corners found in one frame."""

    frame_index: int
    corners: np.ndarray  # N x 2 pixels
    ids: np.ndarray  # N corner ids


@dataclass(frozen=True)
class CalibrationResult:
    """A calibration and what it rests on."""

    calibration: CameraCalibration
    views_used: int
    frames_seen: int
    per_view_errors: list[float]  # RMS reprojection error of each view used, px

    def summary_line(self) -> str:
        c = self.calibration
        return (f"calibrated {c.width}x{c.height} from {self.views_used} views of {self.frames_seen} frames: "
                f"fx {c.fx:.1f} fy {c.fy:.1f} cx {c.cx:.1f} cy {c.cy:.1f} px, "
                f"reprojection error {c.reprojection_error:.3f} px RMS (worst view {max(self.per_view_errors):.3f})")


class BoardFinder:
    """Finds ChArUco corners in frames and keeps the views that are good enough to calibrate with."""

    def __init__(self, spec: CharucoBoardSpec, min_corners: int | None = None):
        self.spec = spec
        self.board = spec.board()
        params = cv2.aruco.CharucoParameters()
        # Corners are refined to sub-pixel by the ChArUco detector itself (on the chessboard
        # saddle points, which are more precise than the marker corners).
        self._detector = cv2.aruco.CharucoDetector(self.board, params)
        # Fewer than about half the corners gives views that pull the distortion estimate around.
        self.min_corners = min_corners if min_corners is not None else max(6, spec.corner_count // 2)
        self.views: list[BoardView] = []
        self.frames_seen = 0

    def add(self, image: np.ndarray, frame_index: int | None = None) -> BoardView | None:
        """Look for the board in one frame; keep and return the view if enough corners were found."""
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        index = self.frames_seen if frame_index is None else frame_index
        self.frames_seen += 1
        corners, ids, _, _ = self._detector.detectBoard(gray)
        if ids is None or len(ids) < self.min_corners:
            return None
        view = BoardView(index, corners.reshape(-1, 2), ids.ravel())
        self.views.append(view)
        return view


def calibrate(views: list[BoardView], spec: CharucoBoardSpec, image_size: tuple[int, int],
              frames_seen: int | None = None, camera_name: str = "camera") -> CalibrationResult:
    """Intrinsics and distortion (plumb_bob) from board views; CalibrationFailed when too few.

    `image_size` is (width, height). Views whose residual is far above the others' (a motion
    blurred frame, a mis-detected corner) are dropped and the calibration is solved again, once.
    """
    board = spec.board()
    if len(views) < 4:
        raise CalibrationFailed(f"the board was found in {len(views)} frame(s); at least 4 views are needed "
                                "(10-20 from different angles and distances give a good calibration)")
    result = _solve(views, board, image_size)
    errors = result[1]
    # A view more than 3x the median residual is almost always a bad detection, not information.
    keep = [v for v, e in zip(views, errors) if e <= 3 * float(np.median(errors)) + 1e-9]
    if 4 <= len(keep) < len(views):
        views = keep
        result = _solve(views, board, image_size)
    (rms, k, dist), errors = result
    calibration = CameraCalibration(image_size[0], image_size[1], k, dist.ravel()[:5], camera_name,
                                    reprojection_error=float(rms))
    return CalibrationResult(calibration, len(views), frames_seen if frames_seen is not None else len(views), errors)


def _solve(views: list[BoardView], board, image_size) -> tuple[tuple[float, np.ndarray, np.ndarray], list[float]]:
    object_points, image_points = [], []
    for v in views:
        obj, img = board.matchImagePoints(v.corners.reshape(-1, 1, 2).astype(np.float32), v.ids.reshape(-1, 1))
        object_points.append(obj.astype(np.float32))
        image_points.append(img.astype(np.float32))
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-9)
    try:
        rms, k, dist, rvecs, tvecs = cv2.calibrateCamera(object_points, image_points, image_size, None, None,
                                                         criteria=criteria)
    except cv2.error as e:
        raise CalibrationFailed(f"the calibration did not converge ({e.err}); take views from more angles") from None
    errors = []
    for obj, img, r, t in zip(object_points, image_points, rvecs, tvecs):
        projected, _ = cv2.projectPoints(obj, r, t, k, dist)
        errors.append(float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - img.reshape(-1, 2)) ** 2, axis=1)))))
    return (float(rms), k, dist), errors


def calibrate_from_frames(frames: Iterable, spec: CharucoBoardSpec, every: int = 1,
                          camera_name: str = "camera") -> CalibrationResult:
    """Calibrate from a stream of hexbot.vision.sources.Frame (or plain images), using every `every`-th.

    Consecutive video frames are nearly the same view; taking one in a few keeps the solve fast
    without losing information.
    """
    finder = BoardFinder(spec)
    size = None
    for i, frame in enumerate(frames):
        image = getattr(frame, "image", frame)
        size = (image.shape[1], image.shape[0])
        if i % every == 0:
            finder.add(image, i)
    if size is None:
        raise CalibrationFailed("the source gave no frames")
    return calibrate(finder.views, spec, size, finder.frames_seen, camera_name)


def calibrate_live(source, spec: CharucoBoardSpec, views: int = 25, camera_name: str = "camera",
                   report=None) -> CalibrationResult:
    """Collect `views` good views from a live camera, then calibrate; Ctrl-C calibrates with those so far.

    At most two views a second are kept, so the board gets moved between them: views of one
    pose add nothing. `report(count)` is called after each view kept.
    """
    finder = BoardFinder(spec)
    last_kept = -math.inf
    size = None
    try:
        for frame in source:
            size = (frame.image.shape[1], frame.image.shape[0])
            if frame.timestamp - last_kept < 0.5:
                continue
            if finder.add(frame.image, frame.index) is not None:
                last_kept = frame.timestamp
                if report is not None:
                    report(len(finder.views))
                if len(finder.views) >= views:
                    break
    except KeyboardInterrupt:
        pass
    if size is None:
        raise CalibrationFailed(f"{getattr(source, 'name', 'the camera')} gave no frames")
    return calibrate(finder.views, spec, size, finder.frames_seen, camera_name)
