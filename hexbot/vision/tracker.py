"""The tracker: one AprilTag on the robot followed frame by frame, and a whole trial run through it.

The pipeline, one frame at a time (`TagTracker.process`), then once per trial (`track` does both):

1. Detection (hexbot.vision.detection): the tag and its refined corners, searched in a window
   around where the tag is predicted to be, in the full frame when it is not found there.
2. Where the tag is, in the floor frame (hexbot.vision.floor), once the floor is known:
   - floor mode (`tag_height` given): the tag-centre ray intersected with the plane at the
     tag's height;
   - PnP mode: the tag's position from its pose (hexbot.vision.pose), a frame whose two
     poses nothing settles between rejected as ambiguous.
   The floor is found from the first `floor_frames` frames of the tag (or of a reference tag
   lying on the floor); the frames seen before it was known are located then.
3. After the trial: velocities over windows of capture time (hexbot.vision.velocity), the rows,
   their gaps and the summary (hexbot.vision.trial). A gap is a stretch without the tag, or a
   jump of it faster than the robot can move (`VelocityWindow.max_speed`): no velocity spans
   either.

Frames: camera frame as OpenCV's (x right, y down, z forward); the floor frame is described in
hexbot.vision.floor.

The command `hexbot track` is in hexbot.cli.camera.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from hexbot.errors import HexbotError
from hexbot.vision.detection import NEXT_CORNER, Roi, TagDetection, TagDetector
from hexbot.vision.floor import FloorPlane, corners_on_plane, estimate_floor, tag_centre_ray
from hexbot.vision.intrinsics import CameraCalibration
from hexbot.vision.pose import AmbiguityPolicy, AmbiguityResolver, PoseCandidate, TagPose, pose_candidates
from hexbot.vision.sources import Frame, to_gray
from hexbot.vision.trial import TrackResult, build_rows, summarize
from hexbot.vision.velocity import VelocityWindow, window_velocities


# ---------------------------------------------------------------------------------------------
# Per-frame tracking


@dataclass(frozen=True)
class TrackerConfig:
    """What to track and how.

    `tag_height` (m above the floor) switches on floor mode. `floor_tag_id`/`floor_tag_size`
    name a reference tag lying on the floor to find the floor from, instead of the robot's tag.
    `floor_frames` is how many frames of the tag the floor is averaged over.
    """

    tag_id: int
    tag_size: float
    tag_height: float | None = None
    floor_tag_id: int | None = None
    floor_tag_size: float | None = None
    floor_frames: int = 30
    roi: bool = True
    roi_margin: float = 0.5  # tag sides added around the predicted tag (the robot moves ~0.1 of one a frame)
    roi_max_age: float = 0.25  # s since the last detection for a prediction to be trusted
    square_tolerance: float = 0.15  # floor mode: a tag whose sides on the plane are off by more is rejected
    ambiguity: AmbiguityPolicy = AmbiguityPolicy()

    def __post_init__(self):
        if not self.tag_size > 0:
            raise HexbotError(f"tag size {self.tag_size} m must be positive (the black square's side)")
        if self.tag_height is not None and self.tag_height < 0:
            raise HexbotError(f"tag height {self.tag_height} m must not be negative")
        if self.floor_tag_id is not None and not (self.floor_tag_size or 0) > 0:
            raise HexbotError("a floor reference tag needs its size (--floor-tag-size)")
        if self.floor_tag_id is not None and self.floor_tag_id == self.tag_id:
            raise HexbotError("the floor reference tag must be another tag than the robot's")

    @property
    def floor_mode(self) -> bool:
        return self.tag_height is not None


@dataclass
class Observation:
    """What became of one frame. x, y, yaw are NaN until the floor is known or when not detected.

    `status`: "ok", "not found", "ambiguous" (both poses fit and nothing settles which),
    "not square" (floor mode: corners that cannot be the tag, e.g. partly hidden or smeared).
    """

    t: float
    index: int
    status: str
    detection: TagDetection | None = None
    candidates: list[PoseCandidate] = field(default_factory=list)
    pose: TagPose | None = None
    x: float = math.nan
    y: float = math.nan
    yaw: float = math.nan
    searched_roi: bool = False
    fell_back: bool = False  # the window missed the tag and the full frame was searched

    @property
    def detected(self) -> bool:
        return self.status == "ok" and not math.isnan(self.x)


@dataclass
class SearchStats:
    """How the searches went: windows tried, windows that found the tag, full-frame searches."""

    roi_searches: int = 0
    roi_hits: int = 0
    full_frame_searches: int = 0


class TagTracker:
    """Follows one tag through frames; feed it frames in capture order with `process`."""

    def __init__(self, calibration: CameraCalibration, config: TrackerConfig, detector: TagDetector | None = None):
        self.calibration = calibration
        self.config = config
        self.detector = detector or TagDetector()
        self.resolver = AmbiguityResolver(config.ambiguity)
        self.floor: FloorPlane | None = None
        self.observations: list[Observation] = []
        self.search = SearchStats()
        self._floor_samples: list[tuple[list[PoseCandidate], TagDetection]] = []
        self._last_seen: list[tuple[float, TagDetection]] = []  # the last two detections, for the window

    # -- one frame ------------------------------------------------------------------------------

    def process(self, frame: Frame) -> Observation:
        """Detect, locate and record the tag in one frame."""
        gray = to_gray(frame.image)
        detections, searched_roi, fell_back = self._search(gray, frame.timestamp)
        mine = next((d for d in detections if d.tag_id == self.config.tag_id), None)
        self._collect_floor_reference(detections, frame.timestamp)
        obs = Observation(frame.timestamp, frame.index, "not found", mine,
                          searched_roi=searched_roi, fell_back=fell_back)
        if mine is not None:
            self._last_seen = (self._last_seen + [(frame.timestamp, mine)])[-2:]
            obs.status = "ok"
            # PnP is needed for every frame in PnP mode, and in floor mode only to find the floor.
            finding_floor = self.floor is None and self.config.floor_tag_id is None
            if finding_floor or not self.config.floor_mode:
                obs.candidates = pose_candidates(mine, self.config.tag_size, self.calibration)
            if finding_floor:
                self._floor_samples.append((obs.candidates, mine))
        self.observations.append(obs)
        if self.floor is None and len(self._floor_samples) >= self.config.floor_frames:
            self.set_floor(self._estimate_floor())
        elif self.floor is not None and mine is not None:
            self._locate(obs)
        return obs

    def _search(self, gray: np.ndarray, t: float) -> tuple[list[TagDetection], bool, bool]:
        # While a reference tag is still being averaged, the whole frame is searched for it.
        use_roi = self.config.roi and not self._needs_floor_tag()
        roi = self._predicted_roi(gray.shape, t) if use_roi else None
        if roi is not None:
            self.search.roi_searches += 1
            # Half the last size: the tag may come closer, but not halve in a frame's time.
            found = self.detector.detect(gray, roi, min_side=0.5 * self._last_seen[-1][1].side_px)
            if any(d.tag_id == self.config.tag_id for d in found):
                self.search.roi_hits += 1
                return found, True, False
        self.search.full_frame_searches += 1
        return self.detector.detect(gray), roi is not None, roi is not None

    def _needs_floor_tag(self) -> bool:
        return self.config.floor_tag_id is not None and self.floor is None

    def _predicted_roi(self, shape: tuple[int, ...], t: float) -> Roi | None:
        """A window around where the tag should be now, from its last two sightings."""
        if not self._last_seen or t - self._last_seen[-1][0] > self.config.roi_max_age:
            return None
        t_last, last = self._last_seen[-1]
        shift = np.zeros(2)
        if len(self._last_seen) == 2:
            t_prev, prev = self._last_seen[0]
            if t_last > t_prev:
                shift = (last.centre - prev.centre) / (t_last - t_prev) * (t - t_last)
        margin = self.config.roi_margin * last.side_px + 4.0
        roi = Roi.around(last.corners + shift, margin, shape[1], shape[0])
        return roi if roi.area > 0 else None

    def _collect_floor_reference(self, detections: list[TagDetection], t: float) -> None:
        cfg = self.config
        if cfg.floor_tag_id is None or self.floor is not None:
            return
        ref = next((d for d in detections if d.tag_id == cfg.floor_tag_id), None)
        if ref is not None:
            self._floor_samples.append((pose_candidates(ref, cfg.floor_tag_size, self.calibration), ref))

    # -- the floor --------------------------------------------------------------------------------

    def _estimate_floor(self) -> FloorPlane:
        cfg = self.config
        height = 0.0 if cfg.floor_tag_id is not None else (cfg.tag_height or 0.0)
        size = cfg.floor_tag_size if cfg.floor_tag_id is not None else cfg.tag_size
        sets = [c for c, _ in self._floor_samples]
        return estimate_floor(sets, [d for _, d in self._floor_samples], height, self.calibration, size)

    def set_floor(self, floor: FloorPlane) -> None:
        """Use this floor from now on, and locate every frame seen before it was known."""
        self.floor = floor
        for obs in self.observations:
            if obs.status == "ok" and math.isnan(obs.x):
                self._locate(obs)

    def finish(self) -> list[Observation]:
        """Settle the frames still waiting for the floor (a short trial) and return all observations.

        Raises HexbotError when the tag was not seen often enough to find the floor at all.
        """
        if self.floor is None:
            if len(self._floor_samples) < 3:
                what = (f"reference tag {self.config.floor_tag_id}" if self.config.floor_tag_id is not None
                        else f"tag {self.config.tag_id}")
                raise HexbotError(f"{what} was seen in {len(self._floor_samples)} frame(s); at least 3 are needed "
                                  "to find the floor (check --tag-id, the lighting and the focus)")
            self.set_floor(self._estimate_floor())
        return self.observations

    # -- where the tag is -------------------------------------------------------------------------

    def _locate(self, obs: Observation) -> None:
        if self.config.floor_mode:
            self._locate_on_plane(obs)
        else:
            self._locate_by_pnp(obs)

    def _locate_on_plane(self, obs: Observation) -> None:
        cfg, floor = self.config, self.floor
        corners = corners_on_plane(obs.detection, floor, cfg.tag_height, self.calibration)
        if corners is None or not _is_square(corners, cfg.tag_size, cfg.square_tolerance):
            obs.status = "not square"
            return
        centre = floor.intersect(tag_centre_ray(obs.detection, self.calibration), cfg.tag_height)
        x, y, _ = floor.to_floor(centre)
        front = (corners[0] + corners[1] - corners[2] - corners[3]) / 2
        obs.x, obs.y, obs.yaw = float(x), float(y), floor.direction_to_yaw(front)

    def _locate_by_pnp(self, obs: Observation) -> None:
        pose = self.resolver.resolve(obs.candidates, obs.t, self.floor.normal)
        if pose is None:
            obs.status = "ambiguous"
            return
        obs.pose = pose
        x, y, _ = self.floor.to_floor(pose.translation)
        obs.x, obs.y, obs.yaw = float(x), float(y), self.floor.direction_to_yaw(pose.rotation[:, 1])


def _is_square(corners: np.ndarray, size: float, tolerance: float) -> bool:
    sides = np.linalg.norm(corners - corners[NEXT_CORNER], axis=1)
    diagonals = np.linalg.norm(corners[:2] - corners[2:], axis=1)
    return bool(np.all(np.abs(sides / size - 1) <= tolerance) and
                np.all(np.abs(diagonals / (size * math.sqrt(2)) - 1) <= tolerance))


# ---------------------------------------------------------------------------------------------
# A whole trial


@dataclass(frozen=True)
class Progress:
    """What a live run reports once a second."""

    t: float
    frames: int
    detection_rate: float
    x: float
    y: float
    speed: float  # trailing window, NaN when there is none


def track(source: Iterable[Frame], calibration: CameraCalibration, config: TrackerConfig,
          window: VelocityWindow = VelocityWindow(), progress: Callable[[Progress], None] | None = None,
          progress_period: float = 1.0) -> TrackResult:
    """Track a tag through every frame of `source` and summarise the trial.

    With `progress`, it is called every `progress_period` s of capture time with the latest
    position and the speed over a trailing window (what a live run can know). Ctrl-C ends a
    live run early: the frames so far are still summarised.
    """
    tracker = TagTracker(calibration, config)
    checked_size = False
    next_report = None
    try:
        for frame in source:
            if not checked_size:
                height, width = frame.image.shape[:2]
                calibration.check_image_size(width, height, getattr(source, "name", "the source"))
                checked_size = True
            tracker.process(frame)
            if progress is not None:
                next_report = frame.timestamp if next_report is None else next_report
                if frame.timestamp >= next_report:
                    progress(_progress(tracker.observations, window))
                    next_report += progress_period
    except KeyboardInterrupt:
        if not getattr(source, "is_live", False):
            raise
    if not tracker.observations:
        raise HexbotError(f"{getattr(source, 'name', 'the source')} gave no frames")
    observations = tracker.finish()
    rows = build_rows(observations, window)
    stats = getattr(source, "stats", None)
    dropped = stats.dropped if stats is not None else 0
    summary = summarize(observations, rows, "floor" if config.floor_mode else "pnp", dropped, window)
    return TrackResult(rows, summary, observations, tracker.floor, tracker.search)


def _progress(observations: list[Observation], window: VelocityWindow) -> Progress:
    recent = [o for o in observations if o.t >= observations[-1].t - window.width]
    t = np.array([o.t for o in recent])
    valid = np.array([o.detected for o in recent], dtype=bool)
    speed = math.nan
    if valid.any():
        vx, vy = window_velocities(t, np.array([o.x for o in recent]), np.array([o.y for o in recent]), valid,
                                   window, centred=False)
        speed = float(np.hypot(vx[-1], vy[-1]))
    seen = [o for o in observations if o.detected]
    last = seen[-1] if seen else None
    return Progress(observations[-1].t, len(observations), len(seen) / len(observations),
                    last.x if last else math.nan, last.y if last else math.nan, speed)
