"""The AprilTag tracker on synthetic frames: accuracy, ambiguity, windows, velocity, honest gaps, the command."""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np
import pytest

from hexbot.vision.intrinsics import CameraCalibration
from hexbot.errors import HexbotError
from hexbot.vision.sources import ImageFolderSource, open_source
from hexbot.vision.synthetic import (CameraMount, FloorTag, Imaging, StraightLine, SyntheticCamera, TagOnRobot,
                                     Waypoints, read_truth)
from hexbot.cli.camera import add_track_arguments
from hexbot.vision.detection import TagDetector, refine_corners
from hexbot.vision.pose import AmbiguityResolver, PoseCandidate, pose_candidates
from hexbot.vision.tracker import Observation, TrackerConfig, track
from hexbot.vision.trial import CSV_FIELDS, find_gaps
from hexbot.vision.velocity import DEFAULT_MAX_SPEED, VelocityWindow, window_velocities

# 640x480 keeps the tests fast; with f = 1000 px the 80 mm tag at ~1.4 m spans ~57 px, as on the
# benchmark's 1280x720 camera. The view is ~0.9 m wide where the robot walks.
CALIBRATION = CameraCalibration.ideal(640, 480, 1000.0, "test")
TAG = TagOnRobot(tag_id=5, size=0.08, height=0.12)
SPEED = 0.15
# Blur and noise as in the benchmark; 4 renders over the exposure instead of 7 (faster to render,
# and a 1.7 px smear is smooth with 4).
IMAGING = Imaging(exposure=1 / 60, blur_samples=4, defocus_sigma=0.6, noise_sigma=2.0)


def walking_camera(duration=3.0, pose_source=None, imaging=IMAGING, **kw) -> SyntheticCamera:
    source = pose_source or StraightLine(start=(-0.5 * SPEED * duration, 0.02), yaw=math.radians(4), speed=SPEED)
    return SyntheticCamera(CALIBRATION, source, duration=duration, tag=TAG, imaging=imaging, **kw)


def tracked_centre(result, obs, height):
    f = result.floor
    return f.origin + obs.x * f.x_axis + obs.y * f.y_axis + height * f.normal


@pytest.fixture(scope="module")
def walk():
    camera = walking_camera()
    result = track(camera, CALIBRATION, TrackerConfig(TAG.tag_id, TAG.size, TAG.height))
    return camera, result


# ---------------------------------------------------------------------------------------------
# Detection and pose


def test_corners_are_found_to_a_tenth_of_a_pixel():
    camera = walking_camera()
    detector, errors = TagDetector(), []
    for t in (0.0, 1.0, 2.0):
        image, truth = camera.render(t)
        (found,) = [d for d in detector.detect(image) if d.tag_id == TAG.tag_id]
        errors.append(found.corners - truth.corners)
    rms = float(np.sqrt(np.mean(np.sum(np.square(errors), axis=-1))))
    assert rms < 0.1  # measured 0.03-0.05 px; cornerSubPix alone gives ~0.25 px


def test_corners_of_a_tag_seen_at_a_grazing_angle_near_the_edge():
    # Camera 1.3 m up and 1.2 m aside, the tag ~1.9 m away at the image's left edge: cornerSubPix
    # leaves corners up to ~2 px off there, which the edge fit must be allowed to correct.
    calibration = CameraCalibration.ideal(1280, 720, 1000.0)
    mount = CameraMount(position=(0.85, -1.2, 1.3), look_at=(0.85, 0.0, 0.1))
    detector, errors = TagDetector(), []
    for x, yaw_deg in ((0.0, 1.4), (0.1, 5.0), (0.2, -8.0)):
        pose = StraightLine(start=(x, 0.0), yaw=math.radians(yaw_deg), speed=0.0)
        camera = SyntheticCamera(calibration, pose, tag=TagOnRobot(0, 0.08, 0.13), mount=mount, imaging=IMAGING)
        image, truth = camera.render(0.0)
        (found,) = [d for d in detector.detect(image) if d.tag_id == 0]
        errors.append(float(np.sqrt(np.mean(np.sum((found.corners - truth.corners) ** 2, axis=1)))))
    assert max(errors) < 0.4, errors  # measured 0.02-0.07 px; 1.2 and 1.8 px when the fit could move them 0.35 cell


def test_edge_refinement_gives_up_on_a_tag_too_small_to_fit():
    corners = np.array([[10.0, 10.0], [20.0, 10.0], [20.0, 20.0], [10.0, 20.0]])  # 10 px: cells of 1.25 px
    assert refine_corners(np.zeros((40, 40), np.uint8), corners) is None


def test_pnp_pose_matches_the_truth():
    camera = walking_camera()
    image, truth = camera.render(1.0)
    (found,) = TagDetector().detect(image)
    candidates = pose_candidates(found, TAG.size, CALIBRATION)
    assert len(candidates) == 2 and candidates[0].reprojection_error <= candidates[1].reprojection_error
    best = min(candidates, key=lambda c: np.linalg.norm(c.translation - truth.centre_camera))
    assert np.linalg.norm(best.translation - truth.centre_camera) < 0.01 * np.linalg.norm(truth.centre_camera)


def _candidate(normal, error):
    n = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
    x = np.cross((0.0, 1.0, 0.0), n)
    x /= np.linalg.norm(x)
    return PoseCandidate(np.column_stack([x, np.cross(n, x), n]), np.array([0, 0, 1.0]), error)


def test_ambiguity_is_settled_by_fit_by_the_previous_pose_or_not_at_all():
    true, mirror = (0.0, -0.3, -1.0), (0.0, 0.3, -1.0)
    resolver = AmbiguityResolver()
    # Nothing to go by and both fit alike: rejected, not guessed.
    assert resolver.resolve([_candidate(mirror, 0.20), _candidate(true, 0.21)], t=0.0) is None
    # One fits far better: taken.
    clear = resolver.resolve([_candidate(true, 0.05), _candidate(mirror, 0.9)], t=0.1)
    assert clear.resolved_by == "fit"
    # Ambiguous again, but now the previous pose says which: the mirror ranked first is refused.
    kept = resolver.resolve([_candidate(mirror, 0.20), _candidate(true, 0.21)], t=0.2)
    assert kept.resolved_by == "previous pose"
    assert np.allclose(kept.rotation[:, 2], _candidate(true, 0).normal)
    # Long after, with the floor's normal as the reference instead.
    late = resolver.resolve([_candidate(mirror, 0.20), _candidate(true, 0.21)], t=5.0,
                            reference_normal=_candidate(true, 0).normal)
    assert late.resolved_by == "floor normal"


def test_pnp_mode_never_flips_on_a_camera_looking_straight_down():
    # Seen face-on, a small tag's two IPPE poses fit alike in most frames: the classic flip.
    mount = CameraMount(position=(0.0, 0.0, 1.52), look_at=(0.0, 0.0, 0.0))
    camera = walking_camera(duration=2.0, pose_source=StraightLine((-0.15, 0.0), 0.0, SPEED), mount=mount)
    result = track(camera, CALIBRATION, TrackerConfig(TAG.tag_id, TAG.size))
    assert result.summary.mode == "pnp"
    true_normal = mount.floor_to_camera(np.array([[0, 0, 1.0]]))[0] - mount.floor_to_camera(np.zeros((1, 3)))[0]
    kept = [o for o in result.observations if o.detected]
    assert len(kept) >= 0.9 * len(result.observations)
    worst = max(math.degrees(math.acos(np.clip(np.dot(o.pose.rotation[:, 2], true_normal), -1, 1))) for o in kept)
    assert worst < 6.0  # a flip would be ~2x the tilt of the mirror pose, tens of degrees
    assert result.summary.mean_speed == pytest.approx(SPEED, rel=0.03)


# ---------------------------------------------------------------------------------------------
# Floor mode


def test_floor_mode_measures_speed_within_1_percent_and_position_within_2_mm(walk):
    camera, result = walk
    s = result.summary
    assert s.mode == "floor" and s.detection_rate == 1.0 and s.gaps == []
    assert s.mean_speed == pytest.approx(SPEED, rel=0.01)
    errors = [np.linalg.norm(tracked_centre(result, o, TAG.height) - g.centre_camera)
              for o, g in zip(result.observations, camera.truth)]
    assert max(errors) < 0.002
    assert s.distance == pytest.approx(SPEED * (camera.times()[-1]), rel=0.01)
    # The floor frame's x is where the robot faced at the start: it walked straight along it.
    assert abs(s.lateral_drift) < 0.003 and abs(s.yaw_change) < math.radians(1)


def test_floor_found_from_a_reference_tag_on_the_floor():
    camera = walking_camera(duration=2.0, floor_tags=[FloorTag(tag_id=9, size=0.15, x=-0.3, y=0.3)])
    config = TrackerConfig(TAG.tag_id, TAG.size, TAG.height, floor_tag_id=9, floor_tag_size=0.15)
    result = track(camera, CALIBRATION, config)
    assert result.summary.detection_rate == 1.0
    # The floor's origin is under the reference tag.
    assert np.allclose(result.floor.origin, camera.mount.floor_to_camera(np.array([[-0.3, 0.3, 0.0]]))[0], atol=0.003)
    errors = [np.linalg.norm(tracked_centre(result, o, TAG.height) - g.centre_camera)
              for o, g in zip(result.observations, camera.truth)]
    assert max(errors) < 0.003
    assert result.summary.mean_speed == pytest.approx(SPEED, rel=0.01)


# ---------------------------------------------------------------------------------------------
# Region of interest


def test_the_window_finds_the_tag_on_every_frame_after_the_first(walk):
    _, result = walk
    assert result.search.roi_hits == len(result.observations) - 1
    assert result.search.full_frame_searches == 1


@pytest.fixture(scope="module")
def jump_video(tmp_path_factory):
    # A standing robot is lifted and put down 0.3 m away between two frames (filmed losslessly).
    folder = tmp_path_factory.mktemp("jump")
    path = Waypoints([(0.0, -0.2, 0.0, 0.0), (1.0, -0.2, 0.0, 0.0), (1.001, 0.1, 0.0, 0.0), (2.0, 0.1, 0.0, 0.0)])
    walking_camera(duration=2.0, pose_source=path).write_video(folder / "jump.avi")
    CALIBRATION.save(folder / "camera.yaml")
    return folder


@pytest.fixture(scope="module")
def jumped(jump_video):
    with open_source(str(jump_video / "jump.avi")) as source:
        return track(source, CALIBRATION, TrackerConfig(TAG.tag_id, TAG.size, TAG.height))


def test_full_frame_fallback_finds_a_tag_that_jumped_out_of_the_window(jumped):
    first_after = next(o for o in jumped.observations if o.t > 1.001)
    assert first_after.detected and first_after.searched_roi and first_after.fell_back
    assert jumped.summary.detection_rate == 1.0


def test_the_synthetic_camera_hides_the_robot_when_told_and_records_the_truth(tmp_path):
    camera = walking_camera(duration=1.0, hidden=[(0.3, 0.6)])
    image, truth = camera.render(0.4)
    assert TagDetector().detect(image) == [] and not truth.visible
    truth_file = camera.write_images(tmp_path / "frames")
    rows = read_truth(truth_file)
    assert len(rows) == 30 and [r["visible"] for r in rows].count(0.0) == 9
    assert rows[10]["x"] == pytest.approx(camera.pose_source.pose_at(rows[10]["t"]).x)
    with ImageFolderSource(tmp_path / "frames") as source:
        assert [f.timestamp for f in source] == pytest.approx([r["t"] for r in rows])


# ---------------------------------------------------------------------------------------------
# Velocity


def test_window_velocity_is_far_less_noisy_than_frame_differences():
    rng = np.random.default_rng(1)
    t = np.arange(300) / 30.0 + rng.normal(0, 0.002, 300)  # real capture times jitter
    x = 0.15 * t + rng.normal(0, 0.0005, t.size)
    y = -0.02 * t + rng.normal(0, 0.0005, t.size)
    vx, vy = window_velocities(t, x, y, np.ones(t.size, bool))
    ok = ~np.isnan(vx)
    assert ok.mean() > 0.9
    assert np.abs(vx[ok] - 0.15).max() < 0.006 and np.abs(vy[ok] + 0.02).max() < 0.006
    differences = np.diff(x) / np.diff(t)
    assert np.std(vx[ok]) < np.std(differences) / 10


def test_no_velocity_across_a_gap_and_none_from_too_short_a_run():
    t = np.arange(90) / 30.0
    x = 0.15 * t
    valid = np.ones(90, bool)
    valid[40:55] = False  # half a second unseen
    valid[70:73] = False  # three frames missed: one 0.13 s gap, then a short run of frames
    vx, _ = window_velocities(t, x, x * 0, valid, VelocityWindow(width=0.5))
    assert np.all(np.isnan(vx[40:55]))
    # A window never reaches across the gap: right after it, the run is too short at first.
    assert np.isnan(vx[55]) and np.isnan(vx[39])
    assert not np.isnan(vx[20]) and vx[20] == pytest.approx(0.15)


def test_gaps_count_the_frames_lost_including_the_trial_start_and_end():
    def obs(i, seen):
        o = Observation(i / 30.0, i, "ok" if seen else "not found")
        if seen:
            o.x = o.y = o.yaw = 0.0
        return o

    seen = [False] * 5 + [True] * 20 + [False] * 10 + [True] * 20 + [False] * 2
    gaps = find_gaps([obs(i, s) for i, s in enumerate(seen)], VelocityWindow(max_gap=0.1))
    assert [(g.frames, round(g.start * 30), round(g.end * 30)) for g in gaps] == [(5, 0, 5), (10, 24, 35)]


# ---------------------------------------------------------------------------------------------
# Honest summaries


def test_a_robot_that_leaves_the_view_and_comes_back_gets_a_gap_not_a_velocity():
    # Walk right out of the picture (its edge is ~0.45 m from the middle at the robot), wait, walk back in.
    path = Waypoints([(0.0, 0.0, 0.0, 0.0), (1.0, 0.6, 0.0, 0.0), (1.6, 0.6, 0.0, 0.0), (2.6, 0.0, 0.0, 0.0)])
    camera = walking_camera(duration=2.6, pose_source=path)
    result = track(camera, CALIBRATION, TrackerConfig(TAG.tag_id, TAG.size, TAG.height))
    s = result.summary
    invisible = [g.t for g in camera.truth if not g.visible]
    assert invisible, "the scripted path must leave the view"
    (gap,) = s.gaps
    assert gap.start <= invisible[0] and gap.end >= invisible[-1]
    assert s.detection_rate < 1.0 and s.detected == sum(r.detected for r in result.rows)
    for r in result.rows:
        if gap.start < r.t < gap.end:
            assert not r.detected and math.isnan(r.speed) and math.isnan(r.x)
    # While it was seen it walked at 0.6 m/s out and back: no window averages across the wait.
    speeds = [r.speed for r in result.rows if not math.isnan(r.speed)]
    assert speeds and min(speeds) > 0.5
    assert any("gap" in line for line in s.lines())


def test_a_standing_tag_whose_detection_jumps_gets_a_gap_not_a_speed(jumped):
    # Every frame has the tag, on one side of the jump or the other: standing still, both.
    speeds = np.array([r.speed for r in jumped.rows if not math.isnan(r.speed)])
    assert speeds.size > 0.75 * len(jumped.rows)
    assert speeds.max() < 0.01  # 0.90 m/s next to the jump when windows took it in, a mean of 0.16 m/s
    s = jumped.summary
    (gap,) = s.gaps
    assert gap.frames == 0 and gap.start == pytest.approx(1.0) and gap.end == pytest.approx(1.0 + 1 / 30)
    assert gap.jump == pytest.approx(0.3, abs=0.003)
    # Nor a walk: the robot was put there.
    assert s.distance < 0.002 and s.velocity < 0.002
    assert any("jumped 0.300 m" in line for line in s.lines())
    # A direction of a displacement within the noise would be the noise's.
    assert s.heading is None and any("no heading" in line for line in s.lines())


def test_heavy_motion_blur_is_reported_as_a_gap_not_a_made_up_speed():
    # Stand, dash at 2 m/s with a long exposure (the tag smears over ~35 px), stand again.
    path = Waypoints([(0.0, -0.15, 0.0, 0.0), (0.8, -0.15, 0.0, 0.0), (0.95, 0.15, 0.0, 0.0), (2.0, 0.15, 0.0, 0.0)])
    camera = walking_camera(duration=1.8, pose_source=path, imaging=Imaging(exposure=1 / 30, blur_samples=10))
    result = track(camera, CALIBRATION, TrackerConfig(TAG.tag_id, TAG.size, TAG.height))
    s = result.summary
    dash = [r for r in result.rows if 0.82 < r.t < 0.93]
    assert dash and not any(r.detected for r in dash)
    assert any(g.start <= 0.82 and g.end >= 0.93 for g in s.gaps)
    # Standing on both sides: every speed measured is ~0, none carries the dash.
    speeds = np.array([r.speed for r in result.rows if not math.isnan(r.speed)])
    assert speeds.size > 0 and speeds.max() < 0.01


# ---------------------------------------------------------------------------------------------
# The command


def _run_track(argv):
    parser = argparse.ArgumentParser()
    add_track_arguments(parser)
    args = parser.parse_args(argv)
    return args.handler(args)


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    folder = tmp_path_factory.mktemp("track")
    camera = walking_camera(duration=2.0)
    camera.write_video(folder / "walk.avi")
    CALIBRATION.save(folder / "camera.yaml")
    return folder


def test_track_command_writes_the_csv_the_plot_and_a_json_summary(video, capsys):
    pytest.importorskip("matplotlib")
    out, plot = video / "track.csv", video / "track.png"
    rc = _run_track(["--source", str(video / "walk.avi"), "--camera", str(video / "camera.yaml"), "--tag-id", "5",
                     "--tag-size", "0.08", "--tag-height", "0.12", "--json", "--out", str(out), "--plot", str(plot)])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["mode"] == "floor" and summary["detection_rate"] == 1.0
    assert summary["mean_speed"] == pytest.approx(SPEED, rel=0.01)
    lines = out.read_text().splitlines()
    assert lines[0] == ",".join(CSV_FIELDS) and len(lines) == 61
    first = dict(zip(CSV_FIELDS, lines[1].split(",")))
    assert first["t"] == "0.000000" and first["detected"] == "1" and first["speed"] == ""  # no window yet
    assert plot.stat().st_size > 10_000


def test_track_command_text_summary(video, capsys):
    rc = _run_track(["--source", str(video / "walk.avi"), "--camera", str(video / "camera.yaml"), "--tag-id", "5",
                     "--tag-size", "0.08"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "60/60 frames with the tag" in text and "pnp mode" in text and "speed 0.15" in text


def test_track_command_takes_the_robots_top_speed(jump_video, jumped, capsys):
    # The lifted robot's 0.3 m in a frame is 9 m/s: a gap by default (`jumped`), but a (made-up)
    # walk for a robot said to do 10 m/s.
    assert len(jumped.summary.gaps) == 1
    _run_track(["--source", str(jump_video / "jump.avi"), "--camera", str(jump_video / "camera.yaml"), "--tag-id", "5",
                "--tag-size", "0.08", "--tag-height", "0.12", "--json", "--max-speed", "10"])
    fast = json.loads(capsys.readouterr().out)
    assert fast["gaps"] == [] and fast["mean_speed"] > 0.1
    parser = argparse.ArgumentParser()
    add_track_arguments(parser)
    (option,) = [a for a in parser._actions if a.dest == "max_speed"]
    assert f"default: {DEFAULT_MAX_SPEED}," in option.help  # the help says what the tracker takes


@pytest.mark.parametrize("case, expected", [
    ("no calibration", "no camera calibration at"),
    ("unreadable video", "cannot read"),
    ("wrong tag", "tag 6 was seen in 0 frame(s)"),
    ("wrong resolution", "calibrated at 320x240"),
    ("no top speed", "--max-speed 0.0: must be positive"),
])
def test_track_command_errors_are_one_line(video, tmp_path, case, expected):
    source, camera, tag, more = video / "walk.avi", video / "camera.yaml", "5", []
    if case == "no calibration":
        camera = tmp_path / "missing.yaml"
    elif case == "unreadable video":
        source = tmp_path / "broken.avi"
        source.write_bytes(b"this is not a video")
    elif case == "wrong tag":
        tag = "6"
    elif case == "no top speed":
        more = ["--max-speed", "0"]
    else:
        camera = tmp_path / "small.yaml"
        CameraCalibration.ideal(320, 240, 400.0).save(camera)
    with pytest.raises(HexbotError) as e:
        _run_track(["--source", str(source), "--camera", str(camera), "--tag-id", tag, "--tag-size", "0.08", *more])
    assert expected in str(e.value) and "\n" not in str(e.value)


def test_plot_without_matplotlib_is_a_one_line_error(video, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # makes `import matplotlib` fail
    with pytest.raises(HexbotError, match="pip install") as e:
        _run_track(["--source", str(video / "walk.avi"), "--camera", str(video / "camera.yaml"), "--tag-id", "5",
                    "--tag-size", "0.08", "--plot", str(video / "p.png")])
    assert "\n" not in str(e.value)
