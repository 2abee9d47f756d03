"""A trial's result: the per-frame rows and their CSV, the gaps in detection, and the summary of the walk.

Once the trial is over, every frame gets a row, with a velocity from a window centred on it
(`build_rows`), and the trial its summary (`summarize`): mean speed and its standard deviation,
heading, distance, lateral drift, detection rate and every gap: in detection, or a jump of the
tag faster than the robot can move (hexbot.vision.velocity), across which nothing is measured.

No OpenCV here (the tracker's types are imported for annotations only): `hexbot report` rebuilds
a track log's summary from TrialSummary and Gap.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hexbot.vision.velocity import VelocityWindow, track_breaks, window_velocities

if TYPE_CHECKING:
    from hexbot.vision.floor import FloorPlane
    from hexbot.vision.tracker import Observation, SearchStats


@dataclass(frozen=True)
class TrackRow:
    """One line of the per-frame CSV. Floor frame, m, rad, m/s; NaN where unknown."""

    t: float
    x: float
    y: float
    yaw: float
    vx: float
    vy: float
    speed: float
    detected: bool


CSV_FIELDS = ("t", "x", "y", "yaw", "vx", "vy", "speed", "detected")


@dataclass(frozen=True)
class Gap:
    """A break in the track: from the last frame the tag was seen to the next (s), frames lost.

    `jump` (m) is how far the tag moved across it when that was faster than the robot can move
    (a misdetection, or the robot put down elsewhere), None when the break is only in time.
    A jump between two consecutive frames is a gap with no frame lost.
    """

    start: float
    end: float
    frames: int
    jump: float | None = None

    @property
    def duration(self) -> float:
        return self.end - self.start


@dataclass(frozen=True)
class TrialSummary:
    """How the robot walked in one trial, and how well it was seen.

    Speeds are over the frames with a windowed velocity (`velocity_coverage` of them); distance
    and heading from the first to the last position seen, less every jump (the gaps with a
    `jump`: the robot did not walk those); `lateral_drift` is the end's offset to the left (+)
    of the line the robot faced at the start; `yaw_change` its turn (rad).
    Any of the walking figures is None when the tag was not seen enough to give it, and the
    heading also when the distance is within the detections' noise (`position_noise`).
    """

    mode: str  # "floor" or "pnp"
    frames: int
    detected: int
    detection_rate: float
    dropped_frames: int
    duration: float
    mean_speed: float | None
    speed_std: float | None
    velocity_coverage: float
    heading: float | None
    distance: float | None
    lateral_drift: float | None
    yaw_change: float | None
    gaps: list[Gap]
    rejected: dict[str, int]  # frames with the tag found but not used, by reason
    # distance over the time from the first to the last position seen: how fast the robot got on.
    # The mean speed is larger by the sway of a walking trunk (the speed of a swaying tag).
    velocity: float | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["gaps"] = [dict(start=g.start, end=g.end, duration=g.duration, frames=g.frames, jump=g.jump)
                     for g in self.gaps]
        return d

    def lines(self) -> list[str]:
        """The summary as a few lines for a person."""
        out = [f"{self.detected}/{self.frames} frames with the tag ({100 * self.detection_rate:.1f} %), "
               f"{self.dropped_frames} dropped by the source, over {self.duration:.2f} s ({self.mode} mode)"]
        if self.mean_speed is not None:
            out.append(f"speed {self.mean_speed:.4f} m/s, std {self.speed_std:.4f} m/s "
                       f"(over {100 * self.velocity_coverage:.0f} % of the frames)")
        else:
            out.append("speed: not measured (no stretch of the track long enough for the velocity window)")
        if self.distance is not None:
            if self.velocity is not None:
                out.append(f"velocity {self.velocity:.4f} m/s (distance over the time from the first to the last "
                           "position seen)")
            heading = (f"heading {math.degrees(self.heading):.1f} deg" if self.heading is not None
                       else "no heading (it moved less than the detections' noise)")
            out.append(f"distance {self.distance:.4f} m, {heading}, "
                       f"lateral drift {self.lateral_drift * 1000:+.1f} mm, "
                       f"turned {math.degrees(self.yaw_change):+.1f} deg")
        if self.rejected:
            out.append("rejected: " + ", ".join(f"{n} {why}" for why, n in sorted(self.rejected.items())))
        out.extend(_gap_line(g) for g in self.gaps)
        return out


def _gap_line(g: Gap) -> str:
    if g.jump is None:
        return f"gap: no tag from {g.start:.3f} s to {g.end:.3f} s ({g.duration:.3f} s, {g.frames} frames)"
    rate = f"{g.jump / g.duration:.2f} m/s" if g.duration > 0 else "at once"
    lost = f", {g.frames} frames without the tag" if g.frames else ""
    return (f"gap: the tag jumped {g.jump:.3f} m from {g.start:.3f} s to {g.end:.3f} s ({rate}{lost}), "
            "faster than the robot's top speed: a misdetection or the robot carried, no velocity across it")


@dataclass
class TrackResult:
    """A whole trial: every frame's row, the summary, and the raw observations behind them."""

    rows: list[TrackRow]
    summary: TrialSummary
    observations: list[Observation]
    floor: FloorPlane
    search: SearchStats

    def write_csv(self, path: Path | str) -> None:
        """The per-frame CSV: t, x, y, yaw, vx, vy, speed, detected (empty where unknown)."""
        with Path(path).open("w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(CSV_FIELDS)
            for r in self.rows:
                values = (r.t, r.x, r.y, r.yaw, r.vx, r.vy, r.speed)
                writer.writerow([_fmt(v) for v in values] + [int(r.detected)])


def _fmt(v: float) -> str:
    return "" if math.isnan(v) else f"{v:.6f}"


def build_rows(observations: Sequence[Observation], window: VelocityWindow = VelocityWindow()) -> list[TrackRow]:
    """Per-frame rows with windowed velocities (centred windows: the trial is complete)."""
    t = np.array([o.t for o in observations])
    x = np.array([o.x for o in observations])
    y = np.array([o.y for o in observations])
    valid = np.array([o.detected for o in observations], dtype=bool)
    vx, vy = window_velocities(t, x, y, valid, window)
    speed = np.hypot(vx, vy)
    return [TrackRow(float(t[i]), float(x[i]), float(y[i]), observations[i].yaw if valid[i] else math.nan,
                     float(vx[i]), float(vy[i]), float(speed[i]), bool(valid[i])) for i in range(len(observations))]


def find_gaps(observations: Sequence[Observation], window: VelocityWindow = VelocityWindow()) -> list[Gap]:
    """The breaks in the track: stretches longer than `window.max_gap` s without a usable tag, at the
    trial's start and end included, and jumps of the tag faster than `window.max_speed`.

    Lost frames are counted from the frame indices, so frames the source dropped count too.
    """
    if not observations:
        return []
    first, final = observations[0], observations[-1]
    seen = [o for o in observations if o.detected]
    if not seen:
        return [Gap(first.t, final.t, final.index - first.index + 1)]
    gaps = []
    for before, after in [(None, seen[0]), *zip(seen, seen[1:]), (seen[-1], None)]:
        start = before.t if before else first.t
        end = after.t if after else final.t
        lost = (after.index if after else final.index + 1) - (before.index + 1 if before else first.index)
        step = math.hypot(after.x - before.x, after.y - before.y) if before and after else 0.0
        jump = step if before and after and window.is_jump(end - start, step) else None
        if (lost > 0 and end - start > window.max_gap) or jump is not None:
            gaps.append(Gap(start, end, lost, jump))
    return gaps


def summarize(observations: Sequence[Observation], rows: Sequence[TrackRow], mode: str, dropped_frames: int = 0,
              window: VelocityWindow = VelocityWindow()) -> TrialSummary:
    """The trial's figures from its rows; see TrialSummary for what each one means."""
    seen = [r for r in rows if r.detected]
    speeds = np.array([r.speed for r in rows if not math.isnan(r.speed)])
    frames = len(observations) + dropped_frames
    rejected: dict[str, int] = {}
    for o in observations:
        if o.status not in ("ok", "not found"):
            rejected[o.status] = rejected.get(o.status, 0) + 1
    heading = distance = drift = yaw_change = velocity = None
    if len(seen) >= 2:
        first, last = seen[0], seen[-1]
        dx, dy = _walked(seen, window)
        distance = math.hypot(dx, dy)
        # Within the detection noise the direction of the displacement is the noise's: none.
        heading = math.atan2(dy, dx) if distance > window.position_noise else None
        velocity = distance / (last.t - first.t) if last.t > first.t else None
        facing = _initial_yaw(seen, window.width)
        drift = -dx * math.sin(facing) + dy * math.cos(facing)
        yaw_change = _wrap(_circular_mean([r.yaw for r in seen[-5:]]) - facing)
    duration = rows[-1].t - rows[0].t if rows else 0.0
    return TrialSummary(
        mode=mode, frames=frames, detected=len(seen), detection_rate=len(seen) / frames if frames else 0.0,
        dropped_frames=dropped_frames, duration=duration,
        mean_speed=float(speeds.mean()) if speeds.size else None,
        speed_std=float(speeds.std(ddof=1)) if speeds.size > 1 else (0.0 if speeds.size else None),
        velocity_coverage=speeds.size / frames if frames else 0.0,
        heading=heading, distance=distance, lateral_drift=drift, yaw_change=yaw_change,
        gaps=find_gaps(observations, window), rejected=rejected, velocity=velocity)


def _walked(seen: Sequence[TrackRow], window: VelocityWindow) -> tuple[float, float]:
    # From the first to the last position seen, less every jump: where the tag jumped to, the
    # robot did not walk (and a misdetection jumps out and back, which cancels anyway).
    t, x, y = (np.array([getattr(r, k) for r in seen]) for k in ("t", "x", "y"))
    _, jumped = track_breaks(t, x, y, window)
    return float(np.diff(x)[~jumped].sum()), float(np.diff(y)[~jumped].sum())


def _initial_yaw(seen: Sequence[TrackRow], span: float) -> float:
    # The facing at the start, averaged over the first window: one frame's yaw is noisy.
    t0 = seen[0].t
    return _circular_mean([r.yaw for r in seen if r.t - t0 <= span])


def _circular_mean(angles: Sequence[float]) -> float:
    return math.atan2(float(np.mean(np.sin(angles))), float(np.mean(np.cos(angles))))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
