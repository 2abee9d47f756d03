"""A detected tag's pose, and settling the two-fold ambiguity of a small square's pose.

solvePnP with SOLVEPNP_IPPE_SQUARE returns the two poses a small square cannot tell apart (the
tag tilted one way or the mirror way). A frame is kept only when the ambiguity is settled: one
pose fits clearly better, or only one agrees with the previous pose (or with the floor's
normal); otherwise it is rejected as ambiguous, not guessed (`AmbiguityResolver`). The
tracker's PnP mode needs the pose of every frame; floor mode only those it finds the floor from.

Camera frame as OpenCV's (x right, y down, z forward); the tag's frame is OpenCV's marker frame
(x right, y up, z out of the printed face).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from hexbot.vision.detection import TagDetection
from hexbot.vision.intrinsics import CameraCalibration


@dataclass(frozen=True)
class PoseCandidate:
    """One of the IPPE solutions: X_camera = rotation X_tag + translation (m), and its fit (px RMS)."""

    rotation: np.ndarray
    translation: np.ndarray
    reprojection_error: float

    @property
    def normal(self) -> np.ndarray:
        """The tag's z axis (out of the printed face) in the camera frame."""
        return self.rotation[:, 2]


@dataclass(frozen=True)
class TagPose:
    """The pose kept for a frame, and how its ambiguity was settled."""

    rotation: np.ndarray
    translation: np.ndarray
    reprojection_error: float
    ambiguity: float  # best / other reprojection error: near 1 = the two poses fit alike
    resolved_by: str  # "fit", "previous pose", "floor normal" or "agree" (the two poses nearly coincide)


def tag_object_points(size: float) -> np.ndarray:
    """The corners of a tag of side `size` in its own frame, in ArUco's order (what IPPE_SQUARE expects)."""
    h = size / 2
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def pose_candidates(detection: TagDetection, tag_size: float, calibration: CameraCalibration) -> list[PoseCandidate]:
    """Both IPPE_SQUARE poses of a detected tag, best fit first."""
    count, rvecs, tvecs, errors = cv2.solvePnPGeneric(
        tag_object_points(tag_size), detection.corners.reshape(4, 1, 2), calibration.camera_matrix,
        calibration.dist_coeffs, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    candidates = []
    for k in range(count):
        r, _ = cv2.Rodrigues(rvecs[k])
        candidates.append(PoseCandidate(r, tvecs[k].ravel().astype(np.float64), float(np.ravel(errors)[k])))
    return sorted(candidates, key=lambda c: c.reprojection_error)


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """The angle (rad) between two unit vectors."""
    return math.acos(max(-1.0, min(1.0, float(np.dot(a, b)))))


@dataclass(frozen=True)
class AmbiguityPolicy:
    """When a frame's pose counts as settled.

    `clear_ratio`: the best pose is taken on its own when the other fits this much worse.
    `max_deviation`: a pose chosen by consistency must be this close (rad) to the reference
    normal. `same_angle`: two solutions this close (rad) are the same pose for our purpose.
    `max_age`: the previous pose is a reference for this long (s).
    """

    clear_ratio: float = 0.3
    max_deviation: float = math.radians(12.0)
    same_angle: float = math.radians(2.0)
    max_age: float = 0.5


class AmbiguityResolver:
    """Chooses between the two IPPE poses frame after frame, or rejects the frame."""

    def __init__(self, policy: AmbiguityPolicy = AmbiguityPolicy()):
        self.policy = policy
        self._previous: tuple[float, np.ndarray] | None = None  # (time, normal)

    def resolve(self, candidates: Sequence[PoseCandidate], t: float,
                reference_normal: np.ndarray | None = None) -> TagPose | None:
        """The settled pose, or None when the frame is ambiguous."""
        if not candidates:
            return None
        best = candidates[0]
        if len(candidates) == 1:
            return self._keep(best, 0.0, "fit", t)
        other = candidates[1]
        ratio = best.reprojection_error / max(other.reprojection_error, 1e-12)
        if angle_between(best.normal, other.normal) < self.policy.same_angle:
            return self._keep(best, ratio, "agree", t)
        if ratio < self.policy.clear_ratio:
            return self._keep(best, ratio, "fit", t)
        reference, how = self._reference(t, reference_normal)
        if reference is None:
            return None
        chosen = min(candidates[:2], key=lambda c: angle_between(c.normal, reference))
        if angle_between(chosen.normal, reference) > self.policy.max_deviation:
            return None
        return self._keep(chosen, ratio, how, t)

    def _reference(self, t: float, floor_normal: np.ndarray | None) -> tuple[np.ndarray | None, str]:
        if self._previous is not None and t - self._previous[0] <= self.policy.max_age:
            return self._previous[1], "previous pose"
        if floor_normal is not None:
            return floor_normal, "floor normal"
        return None, ""

    def _keep(self, c: PoseCandidate, ratio: float, how: str, t: float) -> TagPose:
        self._previous = (t, c.normal)
        return TagPose(c.rotation, c.translation, c.reprojection_error, ratio, how)
