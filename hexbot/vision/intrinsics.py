"""Camera intrinsics: calibrate them from a ChArUco board, keep them in a file, undistort with them.

The file is the ROS camera_info YAML layout (what `camera_calibration` in ROS writes and
`camera_info_manager` reads), so one calibration serves hexbot and ROS tools alike:

    image_width: 1280
    image_height: 720
    camera_name: usb_cam
    camera_matrix: {rows: 3, cols: 3, data: [fx, 0, cx, 0, fy, cy, 0, 0, 1]}
    distortion_model: plumb_bob
    distortion_coefficients: {rows: 1, cols: 5, data: [k1, k2, p1, p2, k3]}
    rectification_matrix: {rows: 3, cols: 3, data: [identity]}
    projection_matrix: {rows: 3, cols: 4, data: [fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0]}

The reprojection error of the calibration is written as a comment, which ROS parsers skip.

Why ChArUco rather than a plain chessboard: every corner carries an id, so partial views of the
board (the corners of the image, where the distortion is) still count, and a board half out of
the frame is not thrown away.

The command `hexbot calibrate-camera` is in hexbot.camera_cli.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from hexbot.errors import HexbotError


class CalibrationFileError(HexbotError):
    """A camera calibration file is missing, unreadable or lacks a field."""


class CalibrationFailed(HexbotError):
    """The frames given were not enough to calibrate the camera."""


# ---------------------------------------------------------------------------------------------
# The calibration record


@dataclass(frozen=True, eq=False)  # eq on numpy arrays would raise, not compare
class CameraCalibration:
    """Pinhole intrinsics and lens distortion of one camera at one resolution.

    `camera_matrix` is K (3x3, pixels) with OpenCV's pixel convention: the centre of the top-left
    pixel is (0, 0). `dist_coeffs` are OpenCV's (k1, k2, p1, p2, k3[, ...]), "plumb_bob" in ROS
    terms. `reprojection_error` is the RMS residual in pixels of the calibration that produced
    it, None when unknown (a file written by another tool).
    """

    width: int
    height: int
    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray = field(default_factory=lambda: np.zeros(5))
    camera_name: str = "camera"
    distortion_model: str = "plumb_bob"
    reprojection_error: float | None = None

    def __post_init__(self):
        # Normalise the arrays once so every user can rely on shapes and dtype.
        object.__setattr__(self, "camera_matrix", np.asarray(self.camera_matrix, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "dist_coeffs", np.asarray(self.dist_coeffs, dtype=np.float64).ravel())

    @classmethod
    def ideal(cls, width: int, height: int, focal_px: float, camera_name: str = "ideal") -> CameraCalibration:
        """A distortion-free camera with square pixels and the principal point at the image centre."""
        k = np.array([[focal_px, 0.0, (width - 1) / 2], [0.0, focal_px, (height - 1) / 2], [0.0, 0.0, 1.0]])
        return cls(width, height, k, np.zeros(5), camera_name)

    @property
    def fx(self) -> float:
        return float(self.camera_matrix[0, 0])

    @property
    def fy(self) -> float:
        return float(self.camera_matrix[1, 1])

    @property
    def cx(self) -> float:
        return float(self.camera_matrix[0, 2])

    @property
    def cy(self) -> float:
        return float(self.camera_matrix[1, 2])

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist_coeffs != 0))

    def check_image_size(self, width: int, height: int, source: str = "the source") -> None:
        """Raise a one-line error when frames do not have the calibrated size.

        Intrinsics scale with the resolution: a calibration made at 1280x720 is wrong for 640x480
        frames, and using it silently would scale every distance the tracker reports.
        """
        if (width, height) != (self.width, self.height):
            raise HexbotError(f"{source} gives {width}x{height} frames but the camera was calibrated at "
                              f"{self.width}x{self.height}; calibrate at this resolution or set the camera to it")

    def to_yaml(self) -> str:
        """This calibration as ROS camera_info YAML text."""
        k = self.camera_matrix
        p = np.hstack([k, np.zeros((3, 1))])  # a monocular camera's P is [K | 0]
        lines = []
        if self.reprojection_error is not None:
            lines.append(f"# reprojection error: {self.reprojection_error:.4f} px RMS")
        lines += [
            f"image_width: {self.width}",
            f"image_height: {self.height}",
            f"camera_name: {self.camera_name}",
            _yaml_matrix("camera_matrix", k),
            f"distortion_model: {self.distortion_model}",
            _yaml_matrix("distortion_coefficients", self.dist_coeffs.reshape(1, -1)),
            _yaml_matrix("rectification_matrix", np.eye(3)),
            _yaml_matrix("projection_matrix", p),
        ]
        return "\n".join(lines) + "\n"

    def save(self, path: Path | str) -> None:
        """Write this calibration to `path` (ROS camera_info YAML)."""
        path = Path(path)
        try:
            path.write_text(self.to_yaml())
        except OSError as e:
            raise CalibrationFileError(f"cannot write the camera calibration {path}: {e.strerror}") from None


def _yaml_matrix(name: str, m: np.ndarray) -> str:
    # repr() of a float round-trips exactly, so a saved calibration loads back bit for bit.
    data = ", ".join(repr(float(v)) for v in m.ravel())
    return f"{name}:\n  rows: {m.shape[0]}\n  cols: {m.shape[1]}\n  data: [{data}]"


_ERROR_COMMENT = re.compile(r"^#\s*reprojection error:\s*([0-9.eE+-]+)", re.MULTILINE)


def load_calibration(path: Path | str) -> CameraCalibration:
    """Read a ROS camera_info YAML file; a one-line CalibrationFileError when it is missing or broken."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise CalibrationFileError(f"no camera calibration at {path}; "
                                   "make one with 'hexbot calibrate-camera'") from None
    except (OSError, UnicodeDecodeError) as e:
        reason = getattr(e, "strerror", None) or e
        raise CalibrationFileError(f"cannot read the camera calibration {path}: {reason}") from None
    import yaml  # light, and only needed here

    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise CalibrationFileError(f"{path} is not valid YAML{where}; expected a ROS camera_info file") from None
    if not isinstance(doc, dict):
        raise CalibrationFileError(f"{path} is not a ROS camera_info file (expected image_width, camera_matrix, ...)")
    try:
        calibration = _from_camera_info(doc)
    except (KeyError, TypeError, ValueError) as e:
        raise CalibrationFileError(f"{path}: {e}; expected a ROS camera_info file") from None
    found = _ERROR_COMMENT.search(text)
    if found:
        calibration = _replace_error(calibration, float(found.group(1)))
    return calibration


def _from_camera_info(doc: dict) -> CameraCalibration:
    for key in ("image_width", "image_height", "camera_matrix"):
        if key not in doc:
            raise KeyError(f"missing field {key}")
    width, height = int(doc["image_width"]), int(doc["image_height"])
    if width <= 0 or height <= 0:
        raise ValueError(f"image size {width}x{height} is not positive")
    k = _matrix(doc, "camera_matrix", (3, 3))
    if not (k[0, 0] > 0 and k[1, 1] > 0 and k[2, 2] == 1):
        raise ValueError("camera_matrix is not a camera matrix (fx, fy > 0 and a last row 0 0 1 expected)")
    model = str(doc.get("distortion_model", "plumb_bob"))
    if model not in ("plumb_bob", "rational_polynomial"):
        raise ValueError(f"distortion_model {model} is not supported (plumb_bob or rational_polynomial)")
    dist = _matrix(doc, "distortion_coefficients", None) if "distortion_coefficients" in doc else np.zeros(5)
    return CameraCalibration(width, height, k, dist.ravel(), str(doc.get("camera_name", "camera")), model)


def _matrix(doc: dict, key: str, shape: tuple[int, int] | None) -> np.ndarray:
    entry = doc[key]
    if not isinstance(entry, dict) or "data" not in entry:
        raise ValueError(f"{key} has no data list")
    data = np.asarray([float(v) for v in entry["data"]], dtype=np.float64)
    rows, cols = int(entry.get("rows", 1)), int(entry.get("cols", data.size))
    if rows * cols != data.size or (shape is not None and (rows, cols) != shape):
        expected = f", {shape[0]}x{shape[1]} expected" if shape else ""
        raise ValueError(f"{key} has {data.size} values for {rows}x{cols}{expected}")
    if not np.all(np.isfinite(data)):
        raise ValueError(f"{key} holds a value that is not a finite number")
    return data.reshape(rows, cols)


def _replace_error(c: CameraCalibration, error: float) -> CameraCalibration:
    return CameraCalibration(c.width, c.height, c.camera_matrix, c.dist_coeffs, c.camera_name, c.distortion_model,
                             error)


# ---------------------------------------------------------------------------------------------
# Undistortion


class Undistorter:
    """Removes lens distortion from whole images, with the remap tables computed once.

    The output keeps the camera matrix K (not a new optimal one), so pixel coordinates in an
    undistorted image mean the same as undistort_points(..., pixels=True) gives.
    """

    def __init__(self, calibration: CameraCalibration):
        self.calibration = calibration
        size = (calibration.width, calibration.height)
        self._maps = cv2.initUndistortRectifyMap(calibration.camera_matrix, calibration.dist_coeffs, None,
                                                 calibration.camera_matrix, size, cv2.CV_16SC2)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        return cv2.remap(image, self._maps[0], self._maps[1], cv2.INTER_LINEAR)


def undistort_image(image: np.ndarray, calibration: CameraCalibration) -> np.ndarray:
    """One image without lens distortion (use Undistorter for a stream: it keeps the tables)."""
    return Undistorter(calibration)(image)


def undistort_points(points: np.ndarray, calibration: CameraCalibration, pixels: bool = False) -> np.ndarray:
    """Distorted pixel coordinates (N x 2) -> ideal ones.

    Normalised image coordinates (x/z, y/z) by default, which are the ray directions the
    tracker intersects with the floor; ideal pixel coordinates of the same camera with
    `pixels=True`.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 1, 2)
    p = calibration.camera_matrix if pixels else None
    return cv2.undistortPoints(pts, calibration.camera_matrix, calibration.dist_coeffs, P=p).reshape(-1, 2)


# ---------------------------------------------------------------------------------------------
# The ChArUco board and the calibration itself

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
