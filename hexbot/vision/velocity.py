"""Velocity from tracked positions: least-squares slopes of x(t), y(t) over a sliding window of capture times.

Differencing consecutive positions multiplies the position noise by ~40 at 30 Hz; a 0.5 s
window fit brings it down by ~sqrt(12 / n^3). Times are the frames' capture times, so a late or
dropped frame does not bend the slope.

A window never spans a break in the track, of which there are two kinds, both reported by the
trial summary as gaps:

- a gap in detection: consecutive detections more than `max_gap` s apart;
- a jump: consecutive detections farther apart than the robot could have moved in the time
  between them (`max_speed`, plus `position_noise` for two detections of a still tag). A
  misdetection, or the full-frame search finding the tag where the robot was put by hand,
  is not a walk; a line fitted across it would be a speed made up out of the jump.

docs/tracking.md derives the default `max_speed` from the robot file.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hexbot.errors import HexbotError

DEFAULT_MAX_SPEED = 2.2
"""m/s: faster than the shipped robot can walk with its joints at their speed cap (derived in docs/tracking.md)."""


@dataclass(frozen=True)
class VelocityWindow:
    """The least-squares window and what it may span.

    `width` s centred on each frame (trailing, live), `min_span` of it covered by detections, at
    least `min_samples` of them; no gap longer than `max_gap` s inside, and no jump: a step
    between two consecutive detections longer than `max_speed` (m/s) times the time between them
    plus `position_noise` (m).
    """

    width: float = 0.5
    min_span: float = 0.6  # fraction of the width
    min_samples: int = 6
    max_gap: float = 0.1
    max_speed: float = DEFAULT_MAX_SPEED
    # Two detections of a still tag differ by their position errors: under 1 mm on the synthetic
    # frames of tools/tracking.py, more on a real camera (not measured yet; 20 mm leaves room).
    # Capture times jitter, so two frames may be stamped closer than the frame interval, and the
    # speed term alone would take that noise for a jump.
    position_noise: float = 0.02

    def __post_init__(self):
        if not self.max_speed > 0:
            raise HexbotError(f"top speed {self.max_speed} m/s must be positive")
        if not self.position_noise >= 0:
            raise HexbotError(f"position noise {self.position_noise} m must not be negative")

    def is_jump(self, dt, distance):
        """Whether the tag moving `distance` m in `dt` s is more than the robot can (arrays too)."""
        return distance > self.max_speed * np.maximum(dt, 0.0) + self.position_noise


def track_breaks(t: np.ndarray, x: np.ndarray, y: np.ndarray,
                 window: VelocityWindow = VelocityWindow()) -> tuple[np.ndarray, np.ndarray]:
    """Between each sample and the next (all of them detections): (too long a gap, a jump), as two bool arrays."""
    dt = np.diff(np.asarray(t, dtype=np.float64))
    step = np.hypot(np.diff(np.asarray(x, dtype=np.float64)), np.diff(np.asarray(y, dtype=np.float64)))
    return dt > window.max_gap, window.is_jump(dt, step)


def segments(t: np.ndarray, x: np.ndarray, y: np.ndarray, valid: np.ndarray,
             window: VelocityWindow = VelocityWindow()) -> list[np.ndarray]:
    """Indices of the valid samples, split wherever the track breaks (a gap or a jump, see track_breaks)."""
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return []
    too_long, jumped = track_breaks(t[idx], x[idx], y[idx], window)
    # A break between samples k and k + 1 starts a new run at k + 1.
    return np.split(idx, np.flatnonzero(too_long | jumped) + 1)


def window_velocities(t: np.ndarray, x: np.ndarray, y: np.ndarray, valid: np.ndarray,
                      window: VelocityWindow = VelocityWindow(), centred: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """vx, vy (m/s) at every sample: the slope of a line fit over the window, NaN where none fits.

    Only samples of the same unbroken run of detections enter a window, so no velocity is
    made up across a gap or a jump; near a run's ends the window is cut short and, when it
    covers less than `min_span` of its width, the velocity is NaN rather than a guess from a
    few frames.
    """
    t, x, y = (np.asarray(a, dtype=np.float64) for a in (t, x, y))
    vx, vy = np.full(t.shape, np.nan), np.full(t.shape, np.nan)
    lo_off, hi_off = (-window.width / 2, window.width / 2) if centred else (-window.width, 0.0)
    for run in segments(t, x, y, np.asarray(valid, dtype=bool), window):
        tr, xr, yr = t[run], x[run], y[run]
        lo = np.searchsorted(tr, tr + lo_off - 1e-9, side="left")
        hi = np.searchsorted(tr, tr + hi_off + 1e-9, side="right")
        for k, (a, b) in enumerate(zip(lo, hi)):
            if b - a < window.min_samples or tr[b - 1] - tr[a] < window.min_span * window.width:
                continue
            vx[run[k]], vy[run[k]] = _slope(tr[a:b], xr[a:b]), _slope(tr[a:b], yr[a:b])
    return vx, vy


def _slope(t: np.ndarray, v: np.ndarray) -> float:
    tc = t - t.mean()
    return float(np.dot(tc, v - v.mean()) / np.dot(tc, tc))
