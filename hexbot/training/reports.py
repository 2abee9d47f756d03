"""What a training run tells: a progress line on stderr while it runs, and the reports of each
phase and of the whole run (the exported model carries its TrainingReport as metadata)."""

from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict, dataclass, field


class Stopwatch:
    """Wall-clock and CPU seconds since it was made. On a shared machine a phase's wall time grows
    with what else runs; its CPU time (this process's, all threads) far less."""

    def __init__(self):
        self._wall, self._cpu = time.monotonic(), time.process_time()

    @property
    def seconds(self) -> float:
        return time.monotonic() - self._wall

    @property
    def cpu_seconds(self) -> float:
        return time.process_time() - self._cpu


@dataclass
class PhaseReport:
    """What one phase did: its time (wall clock, and CPU as `cpu_seconds`), the training-window
    error before and after (a phase fitted by least squares alone, with no iterations, gives its
    fit's error as both), and the free-run evaluation of the member it kept (its index in the batch
    as `kept`)."""

    name: str
    seconds: float
    iterations: int
    inits: int
    window_rmse_start: float
    window_rmse_end: float
    kept: int
    evaluation: dict
    notes: dict = field(default_factory=dict)
    cpu_seconds: float = math.nan


@dataclass
class TrainingReport:
    """The whole pipeline: per-phase reports, the final evaluation, which targets are met, its
    time (wall clock, and CPU) and the arithmetic it ran with (pipeline.arithmetic)."""

    seed: int
    config: dict
    phases: list[PhaseReport]
    evaluation: dict
    targets: dict
    seconds: float
    cpu_seconds: float
    arithmetic: dict

    def to_dict(self) -> dict:
        return asdict(self)


class Progress:
    """A one-line progress display on stderr, redrawn at most once a second."""

    def __init__(self, enabled: bool = True, stream=None):
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stderr
        self._last = 0.0
        self._start = time.monotonic()

    def update(self, phase: str, done: int, total: int, rmse: float, force: bool = False) -> None:
        now = time.monotonic()
        if not self.enabled or (now - self._last < 1.0 and not force):
            return
        self._last = now
        width = 24
        filled = int(width * done / max(total, 1))
        line = (f"{phase:<5} [{'#' * filled}{'.' * (width - filled)}] {done}/{total}  "
                f"window rmse {rmse:.4f}  {now - self._start:5.0f} s")
        interactive = getattr(self.stream, "isatty", lambda: False)()
        self.stream.write(("\r" + line) if interactive else line + "\n")
        self.stream.flush()

    def done(self, message: str) -> None:
        if self.enabled:
            interactive = getattr(self.stream, "isatty", lambda: False)()
            self.stream.write(("\r" if interactive else "") + message + " " * 20 + "\n")
            self.stream.flush()
