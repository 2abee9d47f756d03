"""The floor: its plane in the camera frame, found from a flat tag, and the floor frame that positions are given in.

Floor mode (the tracker's `tag_height` given): the robot walks on a floor and its tag stays at a
known height, so the tag-centre ray is intersected with the plane at that height. A ray's
direction is known to a fraction of a pixel, while PnP depth rests on the tag's apparent size
(~57 px on the benchmark) and is several times noisier; the plane is estimated once, from the
first frames, so its error is a fixed scale, not noise. PnP mode expresses the tag's PnP
position in the same floor frame.

The plane's normal is the tag normal most frames agree on (`consensus_normal`): a flat tag keeps
the floor's normal wherever it goes, its mirror IPPE pose does not.

Floor frame: origin on the floor under the tag (or the reference tag) when the floor was found,
x the direction the tag's top edge faced then (the robot's front, if the tag is mounted that
way), y to its left, z up.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from hexbot.vision.detection import TagDetection, diagonal_intersection
from hexbot.vision.intrinsics import CameraCalibration, undistort_points
from hexbot.vision.pose import PoseCandidate, angle_between


@dataclass(frozen=True)
class FloorPlane:
    """The floor in the camera frame, and the floor frame drawn on it.

    Points X on the floor satisfy normal . X + distance = 0; `normal` points up (towards the
    camera side), so the height of any point above the floor is normal . X + distance.
    """

    normal: np.ndarray
    distance: float  # camera centre's height above the floor, m
    origin: np.ndarray  # a floor point, camera frame
    x_axis: np.ndarray  # unit, in the plane
    y_axis: np.ndarray = field(init=False)  # normal x x_axis: to the left of x, seen from above

    def __post_init__(self):
        object.__setattr__(self, "y_axis", np.cross(self.normal, self.x_axis))

    def height_of(self, point: np.ndarray) -> float:
        return float(np.dot(self.normal, point) + self.distance)

    def intersect(self, ray: np.ndarray, height: float = 0.0) -> np.ndarray | None:
        """Where a ray from the camera centre meets the plane `height` above the floor; None if it does not."""
        along = float(np.dot(self.normal, ray))
        if abs(along) < 1e-9:
            return None
        s = (height - self.distance) / along
        return s * ray if s > 0 else None

    def to_floor(self, point: np.ndarray) -> np.ndarray:
        """A camera-frame point -> (x, y, z) in the floor frame."""
        d = np.asarray(point) - self.origin
        return np.array([np.dot(d, self.x_axis), np.dot(d, self.y_axis), np.dot(d, self.normal)])

    def direction_to_yaw(self, direction: np.ndarray) -> float:
        """The floor-frame angle of a camera-frame direction (its part in the plane)."""
        return math.atan2(float(np.dot(direction, self.y_axis)), float(np.dot(direction, self.x_axis)))


def consensus_normal(candidate_sets: Sequence[Sequence[PoseCandidate]], tolerance: float = math.radians(4.0)
                     ) -> tuple[np.ndarray, list[PoseCandidate]]:
    """The tag normal most frames agree on, and each agreeing frame's candidate nearest to it.

    A flat tag keeps the floor's normal wherever it goes; its mirror IPPE solution does not
    agree from frame to frame (it depends on where the tag is in the image and on the noise).
    So among all candidates of all frames, the normal with the most frames within `tolerance`
    is the floor's, whichever solution each frame ranked first.
    """
    all_normals = [(c.normal, c) for cs in candidate_sets for c in cs]
    if not all_normals:
        raise ValueError("no tag poses to find the floor from")

    def members(normal: np.ndarray) -> list[PoseCandidate]:
        chosen = []
        for cs in candidate_sets:
            near = [c for c in cs if angle_between(c.normal, normal) <= tolerance]
            if near:
                chosen.append(min(near, key=lambda c: angle_between(c.normal, normal)))
        return chosen

    best = max((n for n, _ in all_normals), key=lambda n: len(members(n)))
    agreeing = members(best)
    mean = np.mean([c.normal for c in agreeing], axis=0)
    mean /= np.linalg.norm(mean)
    return mean, members(mean)


def estimate_floor(candidate_sets: Sequence[Sequence[PoseCandidate]], detections: Sequence[TagDetection],
                   tag_height: float, calibration: CameraCalibration, tag_size: float) -> FloorPlane:
    """The floor from observations of one flat tag `tag_height` above it (0 for a tag lying on the floor).

    Its normal is the consensus of the tag normals; its distance the mean over the frames of the
    tag's PnP depth along that normal. The floor frame's origin is under the tag's first
    observation and its x axis the tag's mean facing direction, both from corner rays
    intersected with the plane, which are far steadier than PnP.
    """
    normal, agreeing = consensus_normal(candidate_sets)
    if normal[2] > 0:  # n must point towards the camera: a tag seen face-on has its z axis towards it
        normal = -normal
    heights = [tag_height - float(np.dot(normal, c.translation)) for c in agreeing]
    plane = FloorPlane(normal, float(np.mean(heights)), np.zeros(3), _any_perpendicular(normal))
    fronts = []
    first_centre = None
    for det in detections:
        on_plane = corners_on_plane(det, plane, tag_height, calibration)
        if on_plane is None:
            continue
        if first_centre is None:
            first_centre = _diagonal_intersection_3d(on_plane)
        fronts.append((on_plane[0] + on_plane[1] - on_plane[2] - on_plane[3]) / 2)
    if first_centre is None:
        raise ValueError("no tag corner ray meets the floor")
    front = np.mean(fronts, axis=0)
    front -= np.dot(front, normal) * normal
    origin = first_centre - (plane.height_of(first_centre)) * normal
    return FloorPlane(normal, plane.distance, origin, front / np.linalg.norm(front))


def _any_perpendicular(n: np.ndarray) -> np.ndarray:
    v = np.cross(n, (1.0, 0.0, 0.0))
    if np.linalg.norm(v) < 1e-6:
        v = np.cross(n, (0.0, 1.0, 0.0))
    return v / np.linalg.norm(v)


def corners_on_plane(detection: TagDetection, plane: FloorPlane, height: float,
                     calibration: CameraCalibration) -> np.ndarray | None:
    """The tag's four corners as points of the plane `height` above the floor (4 x 3, camera frame)."""
    rays = np.hstack([undistort_points(detection.corners, calibration), np.ones((4, 1))])
    points = [plane.intersect(r, height) for r in rays]
    if any(p is None for p in points):
        return None
    return np.array(points)


def _diagonal_intersection_3d(c: np.ndarray) -> np.ndarray:
    # Coplanar square corners: the diagonals of the square meet at its centre (its mean).
    return c.mean(axis=0)


def tag_centre_ray(detection: TagDetection, calibration: CameraCalibration) -> np.ndarray:
    """The ray (camera frame, z = 1) through the tag's centre, lens distortion removed first."""
    normalised = undistort_points(detection.corners, calibration)
    centre = diagonal_intersection(normalised)  # the perspective centre, in ideal coordinates
    return np.array([centre[0], centre[1], 1.0])
