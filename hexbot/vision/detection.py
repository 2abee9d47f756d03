"""Finding AprilTag 36h11 markers in a grey frame and refining their corners to a few hundredths of a pixel.

cv2.aruco finds the tags, with cornerSubPix over a window relative to the tag's size (OpenCV's
default parameters refine no corner and leave ~0.8 px corner errors on synthetic 1280x720 frames
of the benchmark's walk). Straight lines fitted to the four outer edges (`refine_corners`) then
bring the corners to ~0.03 px on the benchmark frames, where cornerSubPix alone leaves ~0.25 px
and a bias that shrinks the tag: every distance the tracker reports scales with the tag's size
in the image. The tracker searches a window (`Roi`) around where it predicts the tag, and the
full frame when the tag is not found there; `TagDetector` does both.

Pixels are OpenCV's: pixel centres on integers; corners go clockwise from the top-left of the
printed marker.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

TAG_FAMILY = cv2.aruco.DICT_APRILTAG_36h11
NEXT_CORNER = [1, 2, 3, 0]  # corners[NEXT_CORNER][i] ends the side from corner i (np.roll costs ~10 us)


@dataclass(frozen=True)
class TagDetection:
    """One tag found in a frame: its id and four corners in pixels (OpenCV's order and convention).

    Corners go clockwise from the top-left of the printed marker; pixel centres are on integers.
    """

    tag_id: int
    corners: np.ndarray  # 4 x 2

    @property
    def centre(self) -> np.ndarray:
        """Intersection of the diagonals: the image of the tag's centre under any perspective."""
        return diagonal_intersection(self.corners)

    @property
    def side_px(self) -> float:
        """Mean side length in pixels."""
        return float(np.mean(np.linalg.norm(self.corners - self.corners[NEXT_CORNER], axis=1)))


def diagonal_intersection(c: np.ndarray) -> np.ndarray:
    """Where the diagonals of a quad (4 x 2, corners in order) cross: a square's centre under any perspective."""
    # TL + s (BR - TL) = TR + u (BL - TR), solved for s (Cramer's rule; np.cross costs more here).
    d1, d2, r = c[2] - c[0], c[3] - c[1], c[1] - c[0]
    det = d2[0] * d1[1] - d1[0] * d2[1]
    if abs(det) < 1e-12:
        return c.mean(axis=0)
    return c[0] + (d2[0] * r[1] - r[0] * d2[1]) / det * d1


@dataclass(frozen=True)
class Roi:
    """A search window in pixels: columns x0..x1-1, rows y0..y1-1."""

    x0: int
    y0: int
    x1: int
    y1: int

    @classmethod
    def around(cls, points: np.ndarray, margin: float, width: int, height: int) -> Roi:
        lo = np.floor(points.min(axis=0) - margin).astype(int)
        hi = np.ceil(points.max(axis=0) + margin).astype(int) + 1
        return cls(max(0, lo[0]), max(0, lo[1]), min(width, hi[0]), min(height, hi[1]))

    @property
    def area(self) -> int:
        return max(0, self.x1 - self.x0) * max(0, self.y1 - self.y0)


def detector_parameters() -> cv2.aruco.DetectorParameters:
    """ArUco detector parameters for AprilTag 36h11: reliable in small windows, sub-pixel corners.

    CORNER_REFINE_SUBPIX with a window of half a tag cell (relative, so it scales with the tag)
    rather than the default fixed 5 px. Measured on synthetic 1280x720 frames of an 80 mm tag
    at 1.4 m (the benchmark's walk), RMS corner error: 0.76 px with OpenCV's default parameters,
    which refine no corner and leave it where the thresholded contour put it; 0.33 px with
    CORNER_REFINE_SUBPIX in its default 5 px window; 0.26 px in half a cell. CORNER_REFINE_APRILTAG
    is no more accurate here and about 100x slower. The edge fit of `refine_corners` then
    removes the bias cornerSubPix has on blurred L-shaped corners.
    """
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    p.relativeCornerRefinmentWinSize = 0.5
    p.cornerRefinementWinSize = 20  # px, an upper bound for the relative window on big tags
    p.cornerRefinementMaxIterations = 100
    p.cornerRefinementMinAccuracy = 0.001
    return p


TAG_CELLS = 8  # 36h11: 6 x 6 data cells inside a one-cell black border


MAX_CORNER_MOVE = 0.7  # tag cells: how far the edge fit may move a corner from cv2.aruco's
SETTLED_MOVE = 0.1  # tag cells: a pass that moves no corner further than this is the last


def refine_corners(gray: np.ndarray, corners: np.ndarray, max_passes: int = 2) -> np.ndarray | None:
    """Corners moved to the intersections of straight lines fitted to the tag's four outer edges.

    cornerSubPix looks for a point where the gradients around it are orthogonal to the lines
    to it, which for an L-shaped corner (dark square on white paper) is pulled inside the square
    once blur rounds it: on the benchmark frames the tag came out ~0.8 % small, and PnP depth
    and the floor's scale with it. An edge has no such bias: along each side, the edge's offset
    is found from the area under its normalised intensity profile (exact for any symmetric blur,
    and averaging the noise instead of picking a threshold crossing), a line is fitted through
    those offsets, and adjacent lines are intersected. None when the edges are too faint, the
    tag too small (cells under 3 px) or the result moves a corner implausibly far (more than
    MAX_CORNER_MOVE cells).

    A corner may move up to 0.7 cell, and a pass that moved one by more than 0.1 cell is
    followed by another, fitted from the corners it found. On a tag seen at a grazing angle near
    the image's edge (fake-run videos, camera 1.3 m up and 1.2 m aside, tag ~1.9 m away)
    cornerSubPix left corners up to ~1.8 px (0.4 cell) off; a 0.35-cell limit refused the fit
    and kept them, and the floor found from those frames tilted by 1.5 deg (distances 2 % long).
    Measured there, the worst corner error fell from 1.8 to 0.34 px, the floor's tilt to
    0.07 deg and the speed error from 1.8 % to 0.16 %. On the benchmark frames the first pass
    moves corners by ~0.05 cell and is the only one.
    """
    side = float(np.mean(np.linalg.norm(corners - corners[NEXT_CORNER], axis=1)))
    cell = side / TAG_CELLS
    if cell < 3.0:
        return None
    reach = 0.45 * cell  # stays on the black border inside and the white border outside
    current = corners.astype(np.float64)
    for _ in range(max_passes):
        lines = _fit_edges(gray, current, reach)
        if lines is None:
            return None
        points, directions = lines
        refined = np.array([_intersect(points[i - 1], directions[i - 1], points[i], directions[i]) for i in range(4)])
        if not np.all(np.isfinite(refined)) or np.max(np.linalg.norm(refined - corners, axis=1)) > MAX_CORNER_MOVE * cell:
            return None
        moved = float(np.max(np.linalg.norm(refined - current, axis=1)))
        current = refined
        if moved <= SETTLED_MOVE * cell:
            break
    return current


def _fit_edges(gray: np.ndarray, corners: np.ndarray, reach: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Lines (a point and a unit direction each, 4 x 2) of the dark-to-bright edges of the quad's sides."""
    a, b = corners, corners[NEXT_CORNER]  # side i runs from corner i to corner i + 1
    lengths = np.linalg.norm(b - a, axis=1)
    d = (b - a) / lengths[:, None]
    n = np.column_stack([-d[:, 1], d[:, 0]])
    outwards = np.sum(n * ((a + b) / 2 - corners.mean(axis=0)), axis=1) > 0
    n[~outwards] *= -1  # from the black border to the white paper
    along = np.linspace(0.12, 0.88, int(min(max(lengths.min() / 2, 6), 40)))  # off the rounded corners
    offsets = np.linspace(-reach, reach, 2 * int(math.ceil(reach * 4)) + 1)
    points = (a[:, None, None, :] + (along[None, :, None, None] * lengths[:, None, None, None]) * d[:, None, None, :]
              + offsets[None, None, :, None] * n[:, None, None, :])  # side x sample x offset x 2
    profiles = _sample(gray, points)
    if profiles is None:
        return None
    k = max(1, len(offsets) // 5)
    ends = np.concatenate([profiles[:, :, :k].reshape(4, -1), profiles[:, :, -k:].reshape(4, -1)])
    dark, bright = np.median(ends, axis=1).reshape(2, 4, 1, 1)  # each side's black border, its white paper
    if np.any(bright - dark < 15.0):
        return None
    normalised = (profiles - dark) / (bright - dark)
    step = offsets[1] - offsets[0]
    # For a step at s0: the integral over [-r, r] of the normalised profile is r - s0.
    s0 = reach - (normalised[..., 1:] + normalised[..., :-1]).sum(axis=2) * step / 2  # side x sample
    median = np.median(s0, axis=1, keepdims=True)
    spread = np.maximum(0.5, 3 * 1.4826 * np.median(np.abs(s0 - median), axis=1, keepdims=True))
    keep = np.abs(s0 - median) <= spread  # a data bit or a speck of dirt does not bend the line
    if np.any(keep.sum(axis=1) < 4):
        return None
    distance_along = (along[None, :] * lengths[:, None])[..., None]
    edge = a[:, None, :] + distance_along * d[:, None, :] + s0[..., None] * n[:, None, :]
    w = keep[..., None].astype(np.float64)
    centre = (edge * w).sum(axis=1) / w.sum(axis=1)
    centred = (edge - centre[:, None, :]) * w
    x, y = centred[..., 0], centred[..., 1]
    # The direction of largest spread: the scatter matrix's main eigenvector, in closed form for 2 x 2.
    angle = 0.5 * np.arctan2(2 * (x * y).sum(axis=1), (x * x).sum(axis=1) - (y * y).sum(axis=1))
    return centre, np.column_stack([np.cos(angle), np.sin(angle)])


def _sample(gray: np.ndarray, points: np.ndarray) -> np.ndarray | None:
    """Bilinear samples of the image at sub-pixel points, from a float copy of just the patch they cover.

    `points` (side x sample x offset x 2) is an affine grid on each side, so the patch is the
    bounding box of the grids' corners (a min over all the points costs ~90 us: a tenth of the fit).
    """
    flat = points.reshape(-1, 2)
    corners = points[:, [0, -1]][:, :, [0, -1]].reshape(-1, 2)
    lo = np.floor(corners.min(axis=0)).astype(int) - 1
    hi = np.ceil(corners.max(axis=0)).astype(int) + 2
    if np.any(lo < 0) or hi[0] > gray.shape[1] or hi[1] > gray.shape[0]:
        return None
    patch = gray[lo[1]:hi[1], lo[0]:hi[0]].astype(np.float32)
    local = (flat - lo).astype(np.float32).reshape(-1, 1, 2)
    values = cv2.remap(patch, local[..., 0], local[..., 1], cv2.INTER_LINEAR)
    return values.reshape(points.shape[:-1]).astype(np.float64)


def _intersect(p1: np.ndarray, d1: np.ndarray, p2: np.ndarray, d2: np.ndarray) -> np.ndarray:
    # p1 + s d1 = p2 + u d2, solved for s by Cramer's rule (cheaper than np.linalg for 2 x 2).
    det = d2[0] * d1[1] - d1[0] * d2[1]
    if abs(det) < 1e-9:
        return np.array([np.nan, np.nan])
    r = p2 - p1
    s = (d2[0] * r[1] - r[0] * d2[1]) / det
    return p1 + s * d1


# Flat grey put around a window before detection, px. Measured on the benchmark frames: with
# no border or an 8 px one the detector lost the tag in 40-80 % of the windows whenever the
# window's edge ran close along the robot's dark outline; from 16 px on, in none. 16 px is
# more than half the largest adaptive-threshold window (23 px): a threshold window reaching
# past the crop sees the flat border, not an edge made by the crop.
ROI_BORDER = 16


class TagDetector:
    """Finds AprilTag 36h11 markers in an 8-bit grey image, in the whole of it or in a window.

    With `edge_refinement` (the default) corners are refined by `refine_corners`; a tag whose
    edges cannot be fitted keeps the corners cv2.aruco gave.
    """

    def __init__(self, parameters: cv2.aruco.DetectorParameters | None = None, edge_refinement: bool = True):
        dictionary = cv2.aruco.getPredefinedDictionary(TAG_FAMILY)
        self._parameters = parameters or detector_parameters()
        self._full = cv2.aruco.ArucoDetector(dictionary, self._parameters)
        # A second detector for windows, whose size limits are set for each window.
        self._window_parameters = _copy_parameters(self._parameters)
        self._window = cv2.aruco.ArucoDetector(dictionary, self._window_parameters)
        self.edge_refinement = edge_refinement

    def detect(self, gray: np.ndarray, roi: Roi | None = None, min_side: float | None = None) -> list[TagDetection]:
        """All markers found, with corners in full-image pixels.

        In a window, `min_side` (px) sets the smallest tag looked for. The detector's size
        limits are relative to the image, so in a small window its default minimum falls to a
        few pixels and every speck of noise becomes a candidate to decode: measured on the
        benchmark frames, that made a window search cost 1-4 ms instead of ~0.5 ms.
        """
        if roi is None:
            return self._refined(gray, self._full.detectMarkers(gray), np.zeros(2))
        crop = gray[roi.y0:roi.y1, roi.x0:roi.x1]
        image = cv2.copyMakeBorder(crop, ROI_BORDER, ROI_BORDER, ROI_BORDER, ROI_BORDER, cv2.BORDER_CONSTANT,
                                   value=int(cv2.mean(crop)[0]))
        largest = max(image.shape)
        rate = self._parameters.minMarkerPerimeterRate
        if min_side is not None:
            rate = max(rate, min(4 * min_side / largest, 0.9 * self._parameters.maxMarkerPerimeterRate))
        self._window_parameters.minMarkerPerimeterRate = rate
        self._window.setDetectorParameters(self._window_parameters)
        offset = np.array([roi.x0 - ROI_BORDER, roi.y0 - ROI_BORDER], dtype=np.float64)
        return self._refined(gray, self._window.detectMarkers(image), offset)

    def _refined(self, gray: np.ndarray, found, offset: np.ndarray) -> list[TagDetection]:
        corners, ids, _ = found
        if ids is None:
            return []
        detections = []
        for c, i in zip(corners, ids.ravel()):
            c = c.reshape(4, 2).astype(np.float64) + offset
            if self.edge_refinement:
                refined = refine_corners(gray, c)
                c = refined if refined is not None else c
            detections.append(TagDetection(int(i), c))
        return detections


def _copy_parameters(p: cv2.aruco.DetectorParameters) -> cv2.aruco.DetectorParameters:
    copy = cv2.aruco.DetectorParameters()
    for name in dir(p):
        if not name.startswith("_") and not callable(getattr(p, name)):
            setattr(copy, name, getattr(p, name))
    return copy
