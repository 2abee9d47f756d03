"""Camera intrinsics: the pinhole model and lens distortion of one camera, its file, and undistortion.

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

Everything that uses the camera model reads it from here: the tracker (undistort_points gives
its rays), the synthetic camera (it renders through the same distortion) and the ChArUco
calibration in hexbot.vision.charuco, which produces it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from hexbot.errors import HexbotError


class CalibrationFileError(HexbotError):
    """A camera calibration file is missing, unreadable or lacks a field."""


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
