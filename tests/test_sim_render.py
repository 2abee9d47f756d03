"""The simulated robot filmed: MuJoCo's frames of the real model tracked by the project's tracker give the
speed the robot moved at, the camera file is the camera that rendered them, and without OpenGL the
synthetic camera films the same walk and says so.

The walks here are scripted (qpos set directly, no physics): the robot carried at a known speed.
640x480 and a camera closer than the default keep the rendering to a few seconds; the default
placement (1280x720, the whole 10 s walk) is checked on a handful of frames.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest

from hexbot.errors import HexbotError
from hexbot.robot import load_robot
from hexbot.vision.detection import TagDetector
from hexbot.vision.intrinsics import load_calibration
from hexbot.vision.sources import open_source
from hexbot.vision.synthetic import read_truth
from hexbot.vision.tracker import TrackerConfig, track

import hexbot.sim  # noqa: E402,F401  (before mujoco: it sets MUJOCO_GL=egl, which mujoco reads on import)

pytest.importorskip("mujoco")

from hexbot.sim.model import TAG_ABOVE_BODY, TAG_ID, TAG_SIZE, build_model  # noqa: E402
from hexbot.sim.render import CameraPlacement, SimTag, render_walk, tag_states  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MODEL = build_model(load_robot(ROOT / "calibration" / "phantomx.toml"))
FPS = 25.0
SPEED = 0.15  # m/s along +x
TRUNK_Z = 0.10  # m, the body origin's height while carried
# 640x480, 1.2 m from the walk's middle: the tag ~35 px across over the 0.5 m walked.
SMALL = CameraPlacement(position=(0.3, -0.6, 1.1), look_at=(0.3, 0.0, 0.1), fovy=math.radians(50), width=640,
                        height=480)


def carried(duration: float = 3.5, start=(0.02, -0.03), yaw: float = 0.0) -> list[tuple[float, np.ndarray]]:
    """(t, qpos) every 1/FPS s: the robot carried at SPEED along +x, legs as in the model, facing `yaw`."""
    frames = []
    for i in range(int(round(duration * FPS))):
        q = MODEL.qpos0.copy()
        q[:3] = (start[0] + SPEED * i / FPS, start[1], TRUNK_Z)
        q[3:7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        frames.append((10.0 + i / FPS, q))  # a run's clock: the video's time starts at its first frame
    return frames


def tracked_speed(video, camera_file, tag_height: float) -> tuple[float, float]:
    """(mean speed, detection rate) from the project's tracker on a film's video, in floor mode."""
    config = TrackerConfig(TAG_ID, TAG_SIZE, tag_height=tag_height)
    with open_source(str(video)) as source:
        summary = track(source, load_calibration(camera_file), config).summary
    return summary.mean_speed, summary.detection_rate


@pytest.fixture(scope="module")
def film(tmp_path_factory):
    return render_walk(MODEL, carried(), tmp_path_factory.mktemp("film") / "walk.avi", SMALL, FPS)


def test_the_tracked_speed_of_a_rendered_walk_is_the_speed_it_was_carried_at(film):
    assert film.rendered_by == "MuJoCo offscreen (EGL)"
    assert film.frames == film.frames_in_view == len(carried())
    speed, detected = tracked_speed(film.video, film.camera_file, film.tag_height)
    assert detected == 1.0
    assert speed == pytest.approx(SPEED, rel=0.02)


def test_the_truth_is_the_tag_centre_in_synthetic_cameras_layout(film):
    rows = read_truth(film.truth_file)
    assert len(rows) == film.frames
    assert [r["t"] for r in rows] == pytest.approx([i / FPS for i in range(film.frames)])
    # The tag rides at the body origin's x, y, TAG_ABOVE_BODY above it, its top edge to the front (+x).
    assert [r["x"] for r in rows] == pytest.approx([0.02 + SPEED * i / FPS for i in range(film.frames)], abs=1e-9)
    assert all(r["y"] == pytest.approx(-0.03) and r["yaw"] == pytest.approx(0.0, abs=1e-9) for r in rows)
    assert all(r["height"] == pytest.approx(TRUNK_Z + TAG_ABOVE_BODY) and r["visible"] == 1 for r in rows)
    assert film.tag_height == pytest.approx(TRUNK_Z + TAG_ABOVE_BODY)
    assert (film.tag_id, film.tag_size) == (TAG_ID, TAG_SIZE)


def test_the_camera_file_is_the_camera_that_rendered_the_frames(film):
    calibration = load_calibration(film.camera_file)
    assert (calibration.width, calibration.height) == (640, 480)
    assert np.array_equal(calibration.camera_matrix, SMALL.calibration().camera_matrix)
    assert not calibration.has_distortion
    # Where the tag's corners project through that file is where they were rendered, to a tenth of a
    # pixel: a focal length off by 1 % or pixel centres half a pixel off (OpenGL's) would show.
    capture = cv2.VideoCapture(str(film.video))
    for state in tag_states(MODEL, carried()[::40], SimTag(), SMALL, FPS):
        ok, image = capture.read()
        assert ok
        for _ in range(39):
            capture.read()
        camera = SMALL.mount().floor_to_camera(state.corners)
        expected = (camera @ calibration.camera_matrix.T)[:, :2] / camera[:, 2:3]
        found = [d for d in TagDetector().detect(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)) if d.tag_id == TAG_ID]
        assert len(found) == 1
        offset = found[0].corners - expected
        assert np.all(np.abs(offset.mean(axis=0)) < 0.1), offset
        assert np.all(np.abs(offset) < 0.3), offset
        # Nor is the tag seen smaller than it is: a clipped white border would shrink it by ~1 %,
        # and every distance the tracker measures with it.
        sides = np.linalg.norm(found[0].corners - found[0].corners[[1, 2, 3, 0]], axis=1)
        assert np.mean(sides) == pytest.approx(np.mean(np.linalg.norm(expected - expected[[1, 2, 3, 0]], axis=1)),
                                               rel=0.004)
    capture.release()


def test_the_film_says_how_to_track_it(film):
    command = film.track_command()
    assert command.startswith(f"hexbot track --source {film.video} --camera {film.camera_file} --tag-id {TAG_ID} ")
    assert float(command.split("--tag-height ")[1]) == pytest.approx(film.tag_height, abs=1e-4)
    lines = film.lines()
    assert lines[-1] == f"track it: {command}" and len(lines) == 2
    assert f"{film.frames} frames" in lines[0] and "rendered by MuJoCo offscreen (EGL);" in lines[0]
    assert not film.caveat


def test_the_default_camera_sees_the_tag_over_the_whole_walk(tmp_path):
    # The walk's corners: 0.05 m behind the start to 2.25 m ahead, 0.05 m either side of the line,
    # turned by a few degrees as a real gait drifts.
    frames = []
    for x in (-0.05, 1.1, 2.25):
        for y, yaw in ((-0.05, -0.1), (0.05, 0.1)):
            q = MODEL.qpos0.copy()
            q[:7] = (x, y, TRUNK_Z, math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
            frames.append((len(frames) / FPS, q))
    film = render_walk(MODEL, frames, tmp_path / "ends.avi", fps=FPS)
    assert film.frames_in_view == len(frames)
    detector = TagDetector()
    with open_source(str(film.video)) as source:
        sides = [d.side_px for frame in source
                 for d in detector.detect(cv2.cvtColor(frame.image, cv2.COLOR_BGR2GRAY)) if d.tag_id == TAG_ID]
    assert len(sides) == len(frames) and min(sides) > 28  # px: the tracker's margin for a measured walk


def without_display() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}


@pytest.mark.parametrize("backend, reason", [
    # mujoco imports without any OpenGL backend.
    ("disable", "MuJoCo has no OpenGL backend (MUJOCO_GL=disable)"),
    # A backend that needs a display, without one: the Renderer raises (and GLFW warns, which must not show).
    ("glfw", "no OpenGL context with MuJoCo's glfw backend ("),
])
def test_without_opengl_the_synthetic_camera_films_the_walk_and_says_so(tmp_path, backend, reason):
    video = tmp_path / "walk.avi"
    script = textwrap.dedent(f"""
        import json, math, sys
        sys.path[:0] = [{str(ROOT)!r}, {str(Path(__file__).parent)!r}]
        from test_sim_render import MODEL, SMALL, FPS, carried
        from hexbot.sim.render import render_walk
        film = render_walk(MODEL, carried(), {str(video)!r}, SMALL, FPS)
        print(json.dumps(dict(lines=film.lines(), rendered_by=film.rendered_by, camera=str(film.camera_file),
                              height=film.tag_height, in_view=film.frames_in_view)))
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                            env={**without_display(), "MUJOCO_GL": backend})
    assert result.returncode == 0 and result.stderr == "", result.stderr
    out = json.loads(result.stdout)
    assert out["rendered_by"].startswith(f"synthetic camera: {reason}")
    assert [line for line in out["lines"] if line.startswith("no MuJoCo rendering here")]
    assert out["in_view"] == len(carried())
    speed, detected = tracked_speed(video, out["camera"], out["height"])
    assert detected == 1.0
    assert speed == pytest.approx(SPEED, rel=0.02)


def test_what_a_caller_can_get_wrong_is_one_line(tmp_path):
    with pytest.raises(HexbotError, match="use a .mp4, .avi or .mkv"):
        render_walk(MODEL, carried(0.2), tmp_path / "walk.gif", SMALL, FPS)
    with pytest.raises(HexbotError, match="sampled every 1/30 s"):
        render_walk(MODEL, carried(0.2), tmp_path / "walk.avi", SMALL, 30.0)
    with pytest.raises(HexbotError, match="no geom named 'card'"):
        render_walk(MODEL, carried(0.2), tmp_path / "walk.avi", SMALL, FPS, tag=SimTag(geom="card"))
    with pytest.raises(HexbotError, match="straight up or down"):
        CameraPlacement(position=(0.0, 0.0, 2.0), look_at=(0.0, 0.0, 0.0))


def test_a_turned_robots_truth_is_its_heading_and_where_the_rendered_tag_is(tmp_path):
    # Turned by 0.3 rad: a yaw of the wrong sign, or corners that do not turn with the body, would show.
    frames = carried(duration=0.4, yaw=0.3)
    film = render_walk(MODEL, frames, tmp_path / "turned.avi", SMALL, fps=FPS)
    assert all(r["yaw"] == pytest.approx(0.3, abs=1e-9) for r in read_truth(film.truth_file))
    capture = cv2.VideoCapture(str(film.video))
    calibration = load_calibration(film.camera_file)
    for state in tag_states(MODEL, frames, SimTag(), SMALL, FPS):
        ok, image = capture.read()
        assert ok
        camera = SMALL.mount().floor_to_camera(state.corners)
        expected = (camera @ calibration.camera_matrix.T)[:, :2] / camera[:, 2:3]
        found = [d for d in TagDetector().detect(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)) if d.tag_id == TAG_ID]
        assert len(found) == 1 and np.all(np.abs(found[0].corners - expected) < 0.5)
    capture.release()


def _in_image(placement: CameraPlacement, xy: np.ndarray, height: float = 0.13) -> bool:
    """Whether floor points at the tag's height project inside the placement's image."""
    points = np.column_stack([xy, np.full(len(xy), height)])
    camera = placement.mount().floor_to_camera(points)
    f = placement.focal_px
    u = placement.width / 2 + f * camera[:, 0] / camera[:, 2]
    v = placement.height / 2 + f * camera[:, 1] / camera[:, 2]
    return bool(np.all((camera[:, 2] > 0) & (u > 0) & (u < placement.width) & (v > 0) & (v < placement.height)))


def test_the_camera_is_moved_to_hold_a_walk_that_leaves_its_view():
    default = CameraPlacement()
    straight = np.column_stack([np.linspace(0.0, 1.7, 50), np.linspace(0.0, 0.02, 50)])
    assert default.framing(straight) is default  # a straight walk is filmed as it always was
    t = np.linspace(0.0, 1.8, 60)
    walks = {"sideways": np.column_stack([np.zeros(20), np.linspace(0.0, 0.5, 20)]),
             "arc": np.column_stack([np.sin(t) / 3, (1 - np.cos(t)) / 3]),
             "back and to the right": np.column_stack([np.linspace(0.0, -0.8, 30), np.linspace(0.0, -0.9, 30)])}
    assert not _in_image(default, walks["back and to the right"])  # the default camera loses it
    for name, walk in walks.items():
        moved = default.framing(walk)
        assert moved is not default and np.hypot(*np.subtract(moved.look_at[:2], walk.mean(axis=0))) < 0.2, name
        assert _in_image(moved, walk), name
        # The same camera, turned and centred: as high above what it looks at, as steep.
        assert moved.position[2] - moved.look_at[2] == pytest.approx(default.position[2] - default.look_at[2])
