"""Velocity from tracked positions: least-squares slopes of x(t), y(t) over a sliding window of capture times.

Differencing consecutive positions multiplies the position noise by ~40 at 30 Hz; a 0.5 s
window fit brings it down by ~sqrt(12 / n^3). The window never spans a gap in detection: across
a gap there is no velocity, only the gap, which the trial summary reports. Times are the
frames' capture times, so a late or dropped frame does not bend the slope.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VelocityWindow:
    """The least-squares window: `width` s centred on each frame (trailing, live), `min_span` of it
    covered by detections, at least `min_samples` of them, and no gap longer than `max_gap` s inside."""

    width: float = 0.5
    min_span: float = 0.6  # fraction of the width
    min_samples: int = 6
    max_gap: float = 0.1


def segments(t: np.ndarray, valid: np.ndarray, max_gap: float) -> list[np.ndarray]:
    """Indices of the valid samples, split wherever consecutive ones are more than `max_gap` s apart."""
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(t[idx]) > max_gap) + 1
    return np.split(idx, breaks)


def window_velocities(t: np.ndarray, x: np.ndarray, y: np.ndarray, valid: np.ndarray,
                      window: VelocityWindow = VelocityWindow(), centred: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """vx, vy (m/s) at every sample: the slope of a line fit over the window, NaN where none fits.

    Only samples of the same unbroken run of detections enter a window, so no velocity is
    made up across a gap; near a run's ends the window is cut short and, when it covers less
    than `min_span` of its width, the velocity is NaN rather than a guess from a few frames.
    """
    t, x, y = (np.asarray(a, dtype=np.float64) for a in (t, x, y))
    vx, vy = np.full(t.shape, np.nan), np.full(t.shape, np.nan)
    lo_off, hi_off = (-window.width / 2, window.width / 2) if centred else (-window.width, 0.0)
    for run in segments(t, np.asarray(valid, dtype=bool), window.max_gap):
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
