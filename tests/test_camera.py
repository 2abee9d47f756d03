"""Frame sources: capture timestamps, dropped frames counted, one-line errors for sources that cannot be read."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from hexbot.vision.sources import (CameraError, DropCounter, ImageFolderSource, VideoFileSource, open_source,
                                   to_gray, write_timestamps)
from hexbot.errors import HexbotError


def write_video(path, count=10, fps=25.0, fourcc="FFV1"):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (64, 48), True)
    assert writer.isOpened()
    for i in range(count):
        writer.write(np.full((48, 64, 3), 10 * i, np.uint8))
    writer.release()


def write_images(folder, times, unreadable=()):
    names = []
    for i, _ in enumerate(times):
        names.append(f"img_{i:03d}.png")
        if i in unreadable:
            (folder / names[-1]).write_bytes(b"not a png")
        else:
            cv2.imwrite(str(folder / names[-1]), np.full((48, 64), 10 * i, np.uint8))
    write_timestamps(folder, names, times)


def test_video_frames_carry_the_stream_timestamps(tmp_path):
    write_video(tmp_path / "v.avi", count=10, fps=25.0)
    with open_source(str(tmp_path / "v.avi")) as source:
        assert isinstance(source, VideoFileSource) and not source.is_live
        frames = list(source)
    assert [f.index for f in frames] == list(range(10))
    assert np.allclose([f.timestamp for f in frames], np.arange(10) / 25.0)
    assert [int(f.image[0, 0, 0]) for f in frames] == [10 * i for i in range(10)]  # the right frame at each time
    assert source.stats.frames == 10 and source.stats.dropped == 0 and source.fps == pytest.approx(25.0)


def test_a_folder_of_images_uses_its_timestamps_and_counts_the_frames_missing(tmp_path):
    times = [0.0, 0.04, 0.08, 0.20, 0.24]  # two frames of a 25 Hz stream missing after 0.08
    write_images(tmp_path, times)
    with open_source(str(tmp_path)) as source:
        assert isinstance(source, ImageFolderSource)
        frames = list(source)
    assert [f.timestamp for f in frames] == times
    assert [f.index for f in frames] == [0, 1, 2, 5, 6]  # the indices show where the loss was
    assert source.stats.dropped == 2 and source.stats.gaps == [(0.08, 0.20)]


def test_an_unreadable_image_is_a_dropped_frame_named_not_hidden(tmp_path):
    write_images(tmp_path, [0.0, 0.04, 0.08, 0.12], unreadable={2})
    source = ImageFolderSource(tmp_path)
    frames = list(source)
    assert [f.index for f in frames] == [0, 1, 3]
    assert source.stats.dropped == 1 and source.stats.unreadable == ["img_002.png"]


def test_a_folder_without_timestamps_is_timed_by_the_frame_rate(tmp_path):
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i}.png"), np.zeros((8, 8), np.uint8))
    frames = list(ImageFolderSource(tmp_path, fps=10.0))
    assert [f.timestamp for f in frames] == pytest.approx([0.0, 0.1, 0.2])


def test_drop_counter_tolerates_jitter_and_counts_whole_missing_frames():
    counter = DropCounter(period=1 / 30)
    times = [0.0, 0.034, 0.066, 0.101, 0.200, 0.233]  # jitter, then two frames missing
    assert [counter.missing_before(t) for t in times] == [0, 0, 0, 0, 2, 0]
    assert DropCounter(None).missing_before(5.0) == 0


@pytest.mark.parametrize("case, expected", [
    ("missing", "no such file or folder"),
    ("not a video", "cannot read"),
    ("empty folder", "no images"),
    ("bad timestamps", "expected 'file,t' rows"),
])
def test_sources_that_cannot_be_read_give_one_line_errors(tmp_path, case, expected):
    target = tmp_path / "x"
    if case == "not a video":
        target = tmp_path / "x.mp4"
        target.write_text("hello\n")
    elif case == "empty folder":
        target.mkdir()
    elif case == "bad timestamps":
        target.mkdir()
        cv2.imwrite(str(target / "a.png"), np.zeros((4, 4), np.uint8))
        (target / "timestamps.csv").write_text("name,time\na.png,zero\n")
    with pytest.raises(HexbotError) as e:
        with open_source(str(target)) as source:
            list(source)
    assert isinstance(e.value, CameraError)
    assert expected in str(e.value) and "\n" not in str(e.value)


def test_a_camera_that_is_not_there_is_a_one_line_error():
    with pytest.raises(CameraError) as e:
        open_source("63")
    assert "cannot open camera 63" in str(e.value) and "\n" not in str(e.value)


def test_to_gray_accepts_colour_and_16_bit_images():
    assert to_gray(np.full((2, 2, 3), 200, np.uint8)).shape == (2, 2)
    assert to_gray(np.full((2, 2), 65535, np.uint16)).max() == 255
