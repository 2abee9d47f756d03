"""Where a track's velocities start and stop: its runs, split at gaps in detection and at jumps no robot makes.

Plain arrays, no camera: each motion changes speed or direction across the break, so a window
that reached across it, or a run that started a sample early, would give a visibly wrong velocity.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hexbot.errors import HexbotError
from hexbot.vision.trial import find_gaps, summarize, build_rows
from hexbot.vision.tracker import Observation
from hexbot.vision.velocity import VelocityWindow, segments, track_breaks, window_velocities

# Frames 1/8 s apart (exact in binary), a 1 s window needing 0.65 s of detections: a run's first
# centred velocity is at its third sample (0.75 s of the window covered; the second has 0.625 s).
DT = 0.125
WINDOW = VelocityWindow(width=1.0, min_span=0.65, min_samples=3, max_gap=0.2)


def two_runs(v1, v2, gap_frames=2, n1=12, n2=12):
    """Detections moving at v1 (m/s, 2-vector), `gap_frames` frames unseen, then at v2 from elsewhere."""
    t = np.arange(n1 + gap_frames + n2) * DT
    valid = np.ones(t.size, bool)
    valid[n1:n1 + gap_frames] = False
    p = np.zeros((t.size, 2))
    p[:n1] = np.outer(t[:n1], v1)
    after = t[n1 + gap_frames:] - t[n1 + gap_frames]
    p[n1 + gap_frames:] = p[n1 - 1] + (0.01, 0.0) + np.outer(after, v2)  # 1 cm off the line at the gap
    p[~valid] = np.nan
    return t, p, valid


def velocities(t, p, valid, window=WINDOW, centred=True):
    vx, vy = window_velocities(t, p[:, 0], p[:, 1], valid, window, centred=centred)
    return np.column_stack([vx, vy])


# ---------------------------------------------------------------------------------------------
# Runs


def test_runs_split_after_the_last_detection_before_each_gap():
    t = np.arange(20) * 0.0625
    t[15:] += 0.2  # the camera stalled: no frame lost, but 0.26 s between frames 14 and 15
    valid = np.ones(20, bool)
    valid[[0, 5, 10, 11, 19]] = False  # frame 5 alone leaves exactly max_gap: no break
    runs = segments(t, np.zeros(20), np.zeros(20), valid, VelocityWindow(max_gap=0.125))
    assert [r.tolist() for r in runs] == [[1, 2, 3, 4, 6, 7, 8, 9], [12, 13, 14], [15, 16, 17, 18]]


def test_runs_split_at_a_jump_and_not_at_a_walk_that_was_late_or_noisy():
    window = VelocityWindow(max_gap=1.0, max_speed=1.0, position_noise=0.02)
    # The limit: 1 m/s times the time between two detections, plus 2 cm. Two frames stamped alike
    # 11 mm apart are noise; 0.30 m in 0.3 s (late frames) is a walk; 0.13 m in 0.1 s is a jump.
    t = np.array([0.0, 0.1, 0.2, 0.2, 0.5, 0.6, 0.7])
    x = np.array([0.0, 0.119, 0.119, 0.130, 0.43, 0.56, 0.56])
    _, jumped = track_breaks(t, x, np.zeros(7), window)
    assert jumped.tolist() == [False, False, False, False, True, False]
    assert [r.tolist() for r in segments(t, x, np.zeros(7), np.ones(7, bool), window)] == [[0, 1, 2, 3, 4], [5, 6]]
    with pytest.raises(HexbotError, match="top speed"):
        VelocityWindow(max_speed=0.0)


# ---------------------------------------------------------------------------------------------
# Where velocities start and stop


def test_centred_velocities_start_and_stop_where_a_run_covers_the_window_and_never_reach_across_a_gap():
    # Along x at 0.2 m/s, then back and to the left: a window reaching across would average the two.
    t, p, valid = two_runs((0.2, 0.0), (-0.1, 0.05))
    v = velocities(t, p, valid)
    has = np.flatnonzero(~np.isnan(v[:, 0]))
    assert has.tolist() == [*range(2, 10), *range(16, 24)]  # runs 0-11 and 14-25, two samples in at each end
    assert np.allclose(v[2:10], (0.2, 0.0), atol=1e-9)
    assert np.allclose(v[16:24], (-0.1, 0.05), atol=1e-9)


def test_the_live_window_speaks_once_it_covers_its_span_of_the_past_and_starts_again_after_a_gap():
    # Trailing window: sample k sees k - 8 .. k; it needs 0.65 s of them, so from each run's 7th sample.
    t, p, valid = two_runs((0.0, 0.15), (0.3, 0.0), gap_frames=3)
    v = velocities(t, p, valid, centred=False)
    has = np.flatnonzero(~np.isnan(v[:, 0]))
    assert has.tolist() == [*range(6, 12), *range(21, 27)]  # runs 0-11 and 15-26
    assert np.allclose(v[6:12], (0.0, 0.15), atol=1e-9)
    assert np.allclose(v[21:27], (0.3, 0.0), atol=1e-9)


def test_a_robot_speeding_up_is_measured_at_its_frame_by_the_centred_window_and_half_a_window_late_live():
    # Steady acceleration, 0.2 m/s^2 from rest for 3 s: a line fit over a window gives the speed at
    # the mean of the window's times, so only a window of exactly the right frames gets these.
    t = np.arange(24) * DT
    p = np.column_stack([0.1 * t ** 2, np.zeros(24)])
    valid = np.ones(24, bool)
    centred, live = velocities(t, p, valid), velocities(t, p, valid, centred=False)
    assert np.flatnonzero(~np.isnan(centred[:, 0])).tolist() == list(range(2, 22))
    assert np.flatnonzero(~np.isnan(live[:, 0])).tolist() == list(range(6, 24))
    whole = slice(4, 20)  # windows not cut short by the run's ends
    assert np.allclose(centred[whole, 0], 0.2 * t[whole], atol=1e-9)
    assert np.allclose(live[8:, 0], 0.2 * (t[8:] - WINDOW.width / 2), atol=1e-9)


def test_a_standing_tag_detected_once_far_off_gets_no_speed_from_it():
    # A misdetection 25 cm off in one frame of a still tag (0.5 mm noise), at 30 fps.
    rng = np.random.default_rng(3)
    t = np.arange(90) / 30.0
    x, y = rng.normal(0, 0.0005, 90), rng.normal(0, 0.0005, 90)
    x[45] += 0.25
    vx, vy = window_velocities(t, x, y, np.ones(90, bool))
    speed = np.hypot(vx, vy)
    assert np.nanmax(speed) < 0.01  # 0.19 m/s when the windows took the misdetection in
    assert math.isnan(speed[45])  # alone in its run: no velocity at all
    # The summary says where: two jumps, out and back, no frame lost; the tag went nowhere.
    observations = []
    for i in range(90):
        o = Observation(t[i], i, "ok")
        o.x, o.y, o.yaw = x[i], y[i], 0.0
        observations.append(o)
    summary = summarize(observations, build_rows(observations), "floor")
    assert [(g.frames, round(g.start * 30), round(g.end * 30)) for g in summary.gaps] == [(0, 44, 45), (0, 45, 46)]
    assert [g.jump for g in summary.gaps] == pytest.approx([0.25, 0.25], abs=0.005)
    assert summary.distance < 0.005
    assert sum("jumped" in line for line in summary.lines()) == 2


def test_a_robot_walking_with_noisy_detections_and_late_frames_is_never_split():
    # 0.2 m/s with the trunk's sway (1 cm at 1.4 Hz), 3 mm detection noise, capture times jittered by
    # 2 ms, and every 20th frame dropped; at 30 and at 120 frames a second.
    rng = np.random.default_rng(7)
    for fps in (30.0, 120.0):
        k = np.arange(int(10 * fps))
        t = np.sort(k[k % 20 != 0] / fps + rng.normal(0, 0.002, np.count_nonzero(k % 20)))
        x = 0.2 * t + rng.normal(0, 0.003, t.size)
        y = 0.01 * np.sin(2 * math.pi * 1.4 * t) + rng.normal(0, 0.003, t.size)
        too_long, jumped = track_breaks(t, x, y)
        assert not too_long.any() and not jumped.any(), fps
        vx, _ = window_velocities(t, x, y, np.ones(t.size, bool))
        assert np.nanmean(vx) == pytest.approx(0.2, abs=0.005)


def test_gaps_in_detection_and_jumps_are_both_gaps_of_the_summary():
    def obs(i, x):
        o = Observation(i / 30.0, i, "not found" if x is None else "ok")
        if x is not None:
            o.x, o.y, o.yaw = x, 0.0, 0.0
        return o

    # Walking 5 mm a frame; unseen for 10 frames (walked on meanwhile); then found 0.4 m further on.
    xs = [0.005 * i for i in range(20)] + [None] * 10 + [0.005 * i for i in range(30, 50)] + \
         [0.4 + 0.005 * i for i in range(50, 60)]
    gaps = find_gaps([obs(i, x) for i, x in enumerate(xs)], VelocityWindow(max_gap=0.1))
    assert [(g.frames, round(g.start * 30), round(g.end * 30), g.jump) for g in gaps] == \
        [(10, 19, 30, None), (0, 49, 50, pytest.approx(0.405))]
