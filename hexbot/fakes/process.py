"""An emulator in a child process: `hexbot emulate DEVICE` with its device path on stdout.

`hexbot run --backend fake` uses it so that an emulator has a CPU core of its own (its timing
does not share the run's core), and so that a Ctrl-C at the terminal reaches only the run,
which still needs its emulators for the safe stop.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence

from hexbot.errors import HexbotError

PARENT_ENV = "HEXBOT_EMULATOR_PARENT"  # set for the child: the pid whose end ends the emulator

class EmulatorProcess:
    """`hexbot emulate DEVICE` (servos, imu, sim) in a child process in its own session.

    `with EmulatorProcess("servos", ["--wire-time"]) as emulator:` then open `emulator.device`.
    `args` are the options of that emulator's add_arguments; `command` replaces the default
    `python -m hexbot emulate DEVICE` (the options are appended to it). An emulator serving
    several devices (the simulator: the servo bus, then the IMU) prints a path a line: `devices`
    names how many to wait for, `devices` then holds them all. `pass_fds` are file descriptors
    the child inherits (the simulator's clock channel). Raises HexbotError, with the child's
    stderr, if the paths do not come within `start_timeout` seconds. After the block,
    `returncode` is the child's exit code (0 when it stopped on our SIGTERM).
    """

    def __init__(self, kind: str, args: Sequence[str] = (), start_timeout: float = 10.0,
                 stop_timeout: float = 2.0, command: Sequence[str] | None = None, *, devices: int = 1,
                 pass_fds: Sequence[int] = ()):
        self.kind = kind
        self.args = list(args)
        self.command = list(command) if command else [sys.executable, "-m", "hexbot", "emulate", kind]
        self.start_timeout = start_timeout
        self.stop_timeout = stop_timeout
        self.expected_devices = devices
        self.pass_fds = tuple(pass_fds)
        self.device: str | None = None
        self.devices: list[str] = []
        self.returncode: int | None = None
        self._process: subprocess.Popen | None = None

    def __enter__(self) -> EmulatorProcess:
        self._stderr = tempfile.TemporaryFile()  # a file, not a pipe: nobody drains it while serving
        # Its own session: a Ctrl-C at the terminal goes to the run, which still needs the
        # emulator until it has stopped; the run ends the emulator itself on the way out.
        # In its own session it gets no SIGHUP when the run dies (kill -9): it watches its parent.
        self._process = subprocess.Popen([*self.command, *self.args], stdout=subprocess.PIPE,
                                         stderr=self._stderr, start_new_session=True, pass_fds=self.pass_fds,
                                         env={**os.environ, PARENT_ENV: str(os.getpid())})
        try:
            self.devices = self._read_devices()
            self.device = self.devices[0]
        except BaseException:
            self._stop()
            raise
        return self

    def __exit__(self, *exc_info) -> None:
        self._stop()

    @property
    def pid(self) -> int | None:
        """The emulator's process id while it runs (None before it starts and once it stopped)."""
        return self._process.pid if self._process is not None else None

    def _read_devices(self) -> list[str]:
        stdout = self._process.stdout.fileno()
        deadline = time.monotonic() + self.start_timeout
        received = b""
        while received.count(b"\n") < self.expected_devices:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise HexbotError(f"the {self.kind} emulator gave no device path within {self.start_timeout:g} s"
                                  f"{self._stderr_text()}")
            if select.select([stdout], [], [], remaining)[0]:
                chunk = os.read(stdout, 1024)
                if not chunk:
                    raise HexbotError(f"the {self.kind} emulator exited with code {self._process.wait()} before "
                                      f"giving its device path{self._stderr_text()}")
                received += chunk
        return received.decode().split("\n")[: self.expected_devices]

    def _stderr_text(self) -> str:
        self._stderr.seek(0)
        text = " ".join(self._stderr.read().decode(errors="replace").split())
        return f": {text}" if text else ""

    def _stop(self) -> None:
        process = self._process
        if process is None:
            return
        if process.poll() is None:
            process.terminate()
            try:
                process.wait(self.stop_timeout)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        self.returncode = process.returncode
        process.stdout.close()
        self._stderr.close()
        self._process = None


def wait_for_stop(stop_signals: set[int], poll: float = 0.5) -> None:
    """In an emulator's main thread (the signals blocked): return on one of `stop_signals`, or
    once the process that started it with EmulatorProcess has ended, whatever way it ended."""
    parent = os.environ.get(PARENT_ENV)
    if parent is None:
        signal.sigwait(stop_signals)
        return
    while os.getppid() == int(parent):
        if signal.sigtimedwait(stop_signals, poll) is not None:
            return
