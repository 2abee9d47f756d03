"""Camera calibration: ROS camera_info YAML round trip, one-line file errors, undistortion, ChArUco calibration."""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import pytest

from hexbot.vision.charuco import CalibrationFailed, CharucoBoardSpec, calibrate_from_frames
from hexbot.vision.intrinsics import (CalibrationFileError, CameraCalibration, Undistorter, load_calibration,
                                      undistort_points)
from hexbot.cli.camera import add_calibrate_camera_arguments
from hexbot.vision.synthetic import board_poses, board_texture, render_board

TRUE = CameraCalibration(640, 480, [[610.0, 0, 323.5], [0, 612.0, 236.0], [0, 0, 1]], [-0.12, 0.05, 0.0, 0.0, 0.0],
                         "true")
BOARD = CharucoBoardSpec(squares_x=7, squares_y=5, square_length=0.04, marker_length=0.03, dictionary="5x5_100")


def test_camera_info_yaml_round_trip(tmp_path):
    c = CameraCalibration(1280, 720, [[1001.5, 0, 640.25], [0, 999.75, 359.5], [0, 0, 1]],
                          [-0.1, 0.02, 0.001, -0.002, 0.003], "usb_cam", reprojection_error=0.1234)
    c.save(tmp_path / "cam.yaml")
    back = load_calibration(tmp_path / "cam.yaml")
    assert (back.width, back.height, back.camera_name) == (1280, 720, "usb_cam")
    assert np.array_equal(back.camera_matrix, c.camera_matrix) and np.array_equal(back.dist_coeffs, c.dist_coeffs)
    assert back.reprojection_error == pytest.approx(0.1234)
    import yaml

    doc = yaml.safe_load((tmp_path / "cam.yaml").read_text())
    assert set(doc) == {"image_width", "image_height", "camera_name", "camera_matrix", "distortion_model",
                        "distortion_coefficients", "rectification_matrix", "projection_matrix"}
    assert doc["distortion_model"] == "plumb_bob" and doc["projection_matrix"]["cols"] == 4


def test_a_file_written_by_ros_loads(tmp_path):
    # As ROS camera_calibration writes it: block style, data lists wrapped over lines.
    (tmp_path / "ros.yaml").write_text(
        "image_width: 640\nimage_height: 480\ncamera_name: narrow_stereo\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
        "  data: [ 600.1, 0.    , 320.2,\n           0.    , 601.3, 240.4,\n           0.    , 0.    , 1.  ]\n"
        "distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n"
        "  data: [-0.1, 0.01, 0.0, 0.0, 0.0]\nrectification_matrix:\n  rows: 3\n  cols: 3\n"
        "  data: [1., 0., 0., 0., 1., 0., 0., 0., 1.]\nprojection_matrix:\n  rows: 3\n  cols: 4\n"
        "  data: [600.1, 0., 320.2, 0., 0., 601.3, 240.4, 0., 0., 0., 1., 0.]\n")
    c = load_calibration(tmp_path / "ros.yaml")
    assert (c.fx, c.fy, c.cx, c.cy) == (600.1, 601.3, 320.2, 240.4) and c.reprojection_error is None


@pytest.mark.parametrize("content, expected", [
    (None, "no camera calibration at"),
    ("image_width: [1, 2\n", "is not valid YAML at line"),
    ("just text\n", "is not a ROS camera_info file"),
    ("image_width: 640\nimage_height: 480\n", "missing field camera_matrix"),
    ("image_width: 640\nimage_height: 480\ncamera_matrix: {rows: 3, cols: 3, data: [1, 2, 3]}\n", "3 values for 3x3"),
])
def test_a_missing_or_broken_calibration_is_a_one_line_error(tmp_path, content, expected):
    path = tmp_path / "cam.yaml"
    if content is not None:
        path.write_text(content)
    with pytest.raises(CalibrationFileError) as e:
        load_calibration(path)
    assert expected in str(e.value) and "\n" not in str(e.value)


def test_undistortion_inverts_the_lens_model():
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-0.4, 0.4, 50), rng.uniform(-0.3, 0.3, 50), np.ones(50)])
    pixels, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), TRUE.camera_matrix, TRUE.dist_coeffs)
    assert np.allclose(undistort_points(pixels.reshape(-1, 2), TRUE), points[:, :2], atol=1e-6)
    ideal = undistort_points(pixels.reshape(-1, 2), TRUE, pixels=True)
    assert np.allclose(ideal, (points @ TRUE.camera_matrix.T)[:, :2], atol=1e-3)
    # Whole images: a straight line bent by the lens comes out straight.
    image = np.zeros((480, 640), np.uint8)
    line = np.column_stack([np.linspace(-0.45, 0.45, 400), np.full(400, -0.3), np.ones(400)])
    bent, _ = cv2.projectPoints(line, np.zeros(3), np.zeros(3), TRUE.camera_matrix, TRUE.dist_coeffs)
    for u, v in bent.reshape(-1, 2):
        image[int(round(v)), int(round(u))] = 255
    rows = np.nonzero(Undistorter(TRUE)(image))[0]
    assert rows.max() - rows.min() <= 3  # ~20 px of bow before


@pytest.fixture(scope="module")
def board_frames():
    texture = board_texture(BOARD)
    rng = np.random.default_rng(3)
    return [render_board(TRUE, BOARD, pose, rng=rng, texture=texture) for pose in board_poses(TRUE, BOARD, 14, seed=2)]


def test_charuco_calibration_recovers_the_focal_length(board_frames):
    result = calibrate_from_frames(board_frames, BOARD)
    c = result.calibration
    assert result.views_used >= 12
    # Measured over three sets of 14 views: focal lengths within 0.27 %, principal point within 1.6 px,
    # k1 within 0.022 (the distortion trades off against the principal point on so few views).
    assert c.fx == pytest.approx(TRUE.fx, rel=0.01) and c.fy == pytest.approx(TRUE.fy, rel=0.01)
    assert abs(c.cx - TRUE.cx) < 4 and abs(c.cy - TRUE.cy) < 4
    assert c.dist_coeffs[0] == pytest.approx(TRUE.dist_coeffs[0], abs=0.03)
    assert c.reprojection_error < 0.3
    assert "reprojection error" in result.summary_line()


def test_too_few_views_is_a_one_line_error():
    blank = [np.full((480, 640), 128, np.uint8)] * 3
    with pytest.raises(CalibrationFailed) as e:
        calibrate_from_frames(blank, BOARD)
    assert "found in 0 frame(s)" in str(e.value) and "\n" not in str(e.value)


def test_calibrate_camera_command_on_a_folder_of_images(board_frames, tmp_path, capsys):
    images = tmp_path / "views"
    images.mkdir()
    for i, image in enumerate(board_frames):
        cv2.imwrite(str(images / f"view_{i:02d}.png"), image)
    parser = argparse.ArgumentParser()
    add_calibrate_camera_arguments(parser)
    args = parser.parse_args(["--source", str(images), "--out", str(tmp_path / "cam.yaml"), "--squares", "7x5",
                              "--square-length", "0.04", "--marker-length", "0.03", "--every", "1"])
    assert args.handler(args) == 0
    out = capsys.readouterr().out
    assert "reprojection error" in out and "wrote" in out
    assert load_calibration(tmp_path / "cam.yaml").fx == pytest.approx(TRUE.fx, rel=0.01)
