"""Frame sources: a live camera by index, a video file, a folder of images.

Every frame comes with the time it was captured, because velocity is distance over *capture*
time: frame counts or arrival times lie whenever a frame is late, dropped or duplicated.

- a video file: the stream's own presentation timestamp (CAP_PROP_POS_MSEC), so a variable
  frame rate or a recording with frames missing keeps its true times (frame number / fps only
  for a stream whose timestamps are all zero);
- a folder of images: the times in a `timestamps.csv` beside them (`file,t` rows, seconds) when
  there is one, else frame number / fps;
- a live camera: the monotonic clock read the moment grab() returns, i.e. when the driver hands
  the frame over (a constant latency after the exposure, which cancels out of a velocity).

Frames that never arrive are counted, not hidden: a timestamp gap of more than 1.5 frame periods
is reported as the frames that should have filled it (`SourceStats.dropped`), and `Frame.index`
counts them, so index jumps show where they were. An image that cannot be decoded is a dropped
frame too, with its file named in `SourceStats.unreadable`.

All sources are iterables of `Frame` and context managers; `open_source("0" | FILE | DIR)` picks one.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from hexbot.errors import HexbotError


class CameraError(HexbotError):
    """A frame source could not be opened or read."""


@dataclass(frozen=True)
class Frame:
    """One image and the time it was captured (s; the stream's clock or the monotonic clock)."""

    image: np.ndarray
    timestamp: float
    index: int  # position in the stream, dropped frames included


@dataclass
class SourceStats:
    """What a source delivered and what it lost."""

    frames: int = 0  # frames delivered
    dropped: int = 0  # frames that should have been there and were not
    gaps: list[tuple[float, float]] = field(default_factory=list)  # (last time before, first time after) each loss
    unreadable: list[str] = field(default_factory=list)  # image files that could not be decoded
    non_increasing: int = 0  # frames whose timestamp did not move forward (skipped: no velocity from them)


class DropCounter:
    """Notices dropped frames from the capture timestamps of the frames that did arrive.

    A gap of more than 1.5 nominal periods means frames are missing: round(gap / period) - 1 of
    them. Jitter below half a period is not a drop.
    """

    def __init__(self, period: float | None):
        self.period = period if period and period > 0 else None
        self._last: float | None = None

    def missing_before(self, timestamp: float) -> int:
        """How many frames are missing between the previous frame and one captured at `timestamp`."""
        last, self._last = self._last, timestamp
        if last is None or self.period is None:
            return 0
        gap = timestamp - last
        if gap <= 1.5 * self.period:
            return 0
        return max(0, round(gap / self.period) - 1)


class _Source:
    """What the three sources share: stats, drop accounting, context management."""

    is_live = False
    name = "source"

    def __init__(self, period: float | None):
        self.stats = SourceStats()
        self._drops = DropCounter(period)
        self._last_timestamp: float | None = None
        self._next_index = 0

    @property
    def fps(self) -> float | None:
        """Nominal frame rate, None when unknown."""
        return 1.0 / self._drops.period if self._drops.period else None

    def _make_frame(self, image: np.ndarray, timestamp: float) -> Frame | None:
        """Account for the frame and number it; None when its timestamp goes backwards."""
        if self._last_timestamp is not None and timestamp <= self._last_timestamp:
            self.stats.non_increasing += 1
            return None
        missing = self._drops.missing_before(timestamp)
        if missing:
            self.stats.dropped += missing
            self.stats.gaps.append((self._last_timestamp, timestamp))
            self._next_index += missing
        self._last_timestamp = timestamp
        frame = Frame(image, timestamp, self._next_index)
        self._next_index += 1
        self.stats.frames += 1
        return frame

    def _lose_frame(self, timestamp: float) -> None:
        """A frame that existed (its time is known) but cannot be used: count it where it was."""
        self._drops.missing_before(timestamp)  # so that the next frame does not count it again
        self._last_timestamp = timestamp
        self.stats.dropped += 1
        self._next_index += 1

    def close(self) -> None:
        """Release the device or file."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __iter__(self) -> Iterator[Frame]:
        raise NotImplementedError


class CameraSource(_Source):
    """A live camera (V4L2 on Linux) by index, timestamped with the monotonic clock at grab()."""

    is_live = True

    def __init__(self, index: int, width: int | None = None, height: int | None = None, fps: float | None = None):
        self.name = f"camera {index}"
        self._capture = cv2.VideoCapture(index)
        if not self._capture.isOpened():
            raise CameraError(f"cannot open camera {index}; is it plugged in and not used by another program "
                              "(see 'v4l2-ctl --list-devices')?")
        if width and height:
            self._capture.set(cv2.CAP_PROP_FRAME_WIDTH, width)
            self._capture.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        if fps:
            self._capture.set(cv2.CAP_PROP_FPS, fps)
        reported = self._capture.get(cv2.CAP_PROP_FPS)
        super().__init__(1.0 / reported if reported and reported > 0 else None)

    def __iter__(self) -> Iterator[Frame]:
        while True:
            # grab() then retrieve(): the timestamp is taken before the decode, which takes
            # a variable time and must not show up as jitter in the velocity.
            if not self._capture.grab():
                raise CameraError(f"{self.name} stopped delivering frames; check the cable")
            timestamp = time.monotonic()
            ok, image = self._capture.retrieve()
            if not ok:
                self.stats.dropped += 1
                continue
            frame = self._make_frame(image, timestamp)
            if frame is not None:
                yield frame

    def close(self) -> None:
        self._capture.release()


class VideoFileSource(_Source):
    """A video file, timestamped with the stream's own presentation times."""

    def __init__(self, path: Path | str):
        path = Path(path)
        self.name = str(path)
        if not path.is_file():
            raise CameraError(f"no video file {path}")
        self._capture = cv2.VideoCapture(str(path))
        if not self._capture.isOpened():
            raise CameraError(f"cannot read {path} as a video (not a video file, or a codec OpenCV lacks)")
        reported = self._capture.get(cv2.CAP_PROP_FPS)
        self.frame_count = int(self._capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.timestamps_from_fps = False  # set when the stream turns out to carry no timestamps
        super().__init__(1.0 / reported if reported and reported > 0 else None)

    def __iter__(self) -> Iterator[Frame]:
        delivered = 0
        while True:
            ok, image = self._capture.read()
            if not ok:
                break
            # POS_MSEC after read() is the presentation time of the frame just decoded.
            timestamp = self._capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            if delivered == 1 and timestamp <= 0.0 and self.fps:
                self.timestamps_from_fps = True  # a stream without timestamps: all zero
            if self.timestamps_from_fps:
                timestamp = delivered / self.fps
            delivered += 1
            frame = self._make_frame(image, timestamp)
            if frame is not None:
                yield frame
        if delivered == 0:
            raise CameraError(f"{self.name} holds no decodable frame")
        # A stream that ends well before the frame count in its header lost its tail: count it.
        if self.frame_count > delivered and self.fps and self.frame_count - delivered > 1:
            self.stats.dropped += self.frame_count - delivered

    def close(self) -> None:
        self._capture.release()


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


class ImageFolderSource(_Source):
    """The images of a folder in name order, timed by its timestamps.csv or by `fps`."""

    def __init__(self, folder: Path | str, fps: float = 30.0):
        folder = Path(folder)
        self.name = str(folder)
        if not folder.is_dir():
            raise CameraError(f"no folder {folder}")
        self.files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise CameraError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}")
        if not fps > 0:
            raise CameraError(f"frame rate {fps} for {folder} must be positive")
        listed = _read_timestamps(folder / "timestamps.csv", self.files)
        self.times = listed or [i / fps for i in range(len(self.files))]
        super().__init__(_median_period(self.times) or 1.0 / fps)

    def __iter__(self) -> Iterator[Frame]:
        for path, timestamp in zip(self.files, self.times):
            image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if image is None:
                self.stats.unreadable.append(path.name)
                self._lose_frame(timestamp)
                continue
            frame = self._make_frame(image, timestamp)
            if frame is not None:
                yield frame


def _read_timestamps(path: Path, files: list[Path]) -> list[float] | None:
    if not path.is_file():
        return None
    try:
        with path.open(newline="") as f:
            rows = {row["file"]: float(row["t"]) for row in csv.DictReader(f)}
    except (KeyError, ValueError, csv.Error, OSError):
        raise CameraError(f"{path}: expected 'file,t' rows (file name, capture time in seconds)") from None
    missing = [p.name for p in files if p.name not in rows]
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise CameraError(f"{path} has no time for {missing[0]}{more}")
    return [rows[p.name] for p in files]


def _median_period(times: list[float]) -> float | None:
    steps = np.diff(times)
    steps = steps[steps > 0]
    return float(np.median(steps)) if steps.size else None


def write_timestamps(folder: Path | str, files: list[str], times: list[float]) -> None:
    """Write the timestamps.csv that ImageFolderSource reads."""
    with (Path(folder) / "timestamps.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["file", "t"])
        writer.writerows((name, repr(float(t))) for name, t in zip(files, times))


def open_source(spec: str, fps: float = 30.0) -> _Source:
    """A camera index ("0"), a video file or a folder of images -> its frame source.

    `fps` is used only for a folder of images without a timestamps.csv.
    """
    text = str(spec).strip()
    if text.isdigit():
        return CameraSource(int(text))
    path = Path(text)
    if path.is_dir():
        return ImageFolderSource(path, fps)
    if not path.exists():
        raise CameraError(f"--source {text}: no such file or folder, and not a camera index (0, 1, ...)")
    return VideoFileSource(path)


def to_gray(image: np.ndarray) -> np.ndarray:
    """A colour or grey image as an 8-bit grey one (what the detectors want)."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if image.dtype == np.uint16:
        image = cv2.convertScaleAbs(image, alpha=255.0 / 65535.0)
    elif image.dtype != np.uint8:
        image = np.clip(np.asarray(image, dtype=np.float64) * 255.0, 0, 255).astype(np.uint8)  # floats in 0..1
    return image
