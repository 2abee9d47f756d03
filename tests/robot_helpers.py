"""A servo emulator that keeps its own record of torque, and a terminal that answers like one.

Tests of how a run ends (tests/test_exit_paths.py) judge it by what the servos were told, not by
what the run says of itself: `Servos` is `hexbot emulate servos --torque-log` in a process of its
own, which a run reaches as it would reach the robot (`--backend hardware --port`), and which
outlives a run that dies. `Terminal` is a pseudo-terminal whose far end answers the status
requests a terminal emulator answers (or stops answering, or hangs up), as `hexbot drive` expects.
"""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import threading
from pathlib import Path

from waiting import read_line, wait_until

from hexbot.drivers import ax12
from hexbot.hardware.joint_map import JointMap
from hexbot.kinematics import rest_pose
from hexbot.robot import load_robot

HEXBOT = [sys.executable, "-m", "hexbot"]
ROBOT = load_robot()

BESIDE_A_RUN = ("--realtime", "try")
"""The scheduling an emulator asks for beside a run on the hardware backend: SCHED_FIFO where the
machine grants it, as the run's loop asks (--realtime try, a run's default) and as a fake run
gives its own emulators. Beside a run on SCHED_FIFO, an emulator at normal priority is starved on
a loaded machine and its servos miss their replies; a robot's servos are never starved."""


class Servos:
    """`hexbot emulate servos --torque-log` (BESIDE_A_RUN) for the length of a `with` block; `device` is its port.
    `options` are more of the emulator's (e.g. --pose reference)."""

    def __init__(self, folder: Path, *options: str):
        self.log = folder / "torque.jsonl"
        self.process = subprocess.Popen([*HEXBOT, "emulate", "servos", *BESIDE_A_RUN, "--torque-log", str(self.log),
                                         *options],
                                        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        self.device = read_line(self.process.stdout, "the servo emulator's device path").strip()

    def __enter__(self) -> Servos:
        return self

    def __exit__(self, *exc) -> None:
        self.process.terminate()
        self.process.wait(20)

    def changes(self) -> list[dict]:
        """Every torque change the servos saw, in order (TorqueChange as JSON)."""
        return [json.loads(line) for line in self.log.read_text().splitlines()]

    def assert_sat_down_then_torque_off(self) -> None:
        """Every servo had torque on, then off, once each; when it went off, its goal was the
        rest pose (the stop ramp ran to its end) and it stood there."""
        rest = JointMap.from_robot(ROBOT).to_servo(rest_pose(ROBOT))
        by_servo: dict[int, list[dict]] = {}
        for change in self.changes():
            by_servo.setdefault(change["servo"], []).append(change)
        assert sorted(by_servo) == sorted(ROBOT.servo_ids), by_servo.keys()
        for i, servo_id in enumerate(ROBOT.servo_ids):
            on, off = by_servo[servo_id]
            assert on["torque"] and not off["torque"] and off["cause"] == "write", by_servo[servo_id]
            assert abs(off["goal"] - ax12.angle_to_ticks(rest[i])) <= 1, (servo_id, off, rest[i])
            assert abs(off["present"] - off["goal"]) <= 2, (servo_id, off)

    def assert_torque_off(self) -> None:
        """Every servo's last change switched its torque off, whatever pose it was in."""
        last = {change["servo"]: change for change in self.changes()}
        assert sorted(last) == sorted(ROBOT.servo_ids)
        assert not any(change["torque"] for change in last.values()), last


STATUS_REQUEST, STATUS_OK = b"\x1b[5n", b"\x1b[0n"


class Terminal:
    """A pseudo-terminal whose far end this test holds: it keeps what the program writes, answers
    its status requests while `answering`, types keys, and can hang up (close its end)."""

    def __init__(self):
        self.controller, self.terminal = os.openpty()
        self.answering = True
        self.output = b""
        self._lock = threading.Lock()
        self._wake_read, self._wake_write = os.pipe()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def type(self, keys: bytes) -> None:
        os.write(self.controller, keys)

    def text(self) -> str:
        with self._lock:
            return self.output.decode(errors="replace")

    def wait_for(self, text: str) -> None:
        wait_until(lambda: text in self.text(), lambda: f"{text!r} on the terminal (so far: {self.text()[-300:]!r})")

    def hang_up(self) -> None:
        """Close this end: the kernel hangs the terminal up (SIGHUP to its session), reads fail."""
        os.write(self._wake_write, b"x")
        self._closed.wait(10)

    def close(self) -> None:
        self.hang_up()
        self._thread.join(10)
        for fd in (self.terminal, self._wake_read, self._wake_write):
            os.close(fd)

    def _serve(self) -> None:
        try:
            while True:
                ready = select.select([self.controller, self._wake_read], [], [])[0]
                if self._wake_read in ready:
                    return
                try:
                    data = os.read(self.controller, 4096)
                except OSError:  # every program on the terminal's side has closed it
                    return
                with self._lock:
                    self.output += data
                if self.answering and STATUS_REQUEST in data:
                    os.write(self.controller, STATUS_OK * data.count(STATUS_REQUEST))
        finally:
            os.close(self.controller)
            self._closed.set()


def controlling_terminal() -> None:
    """preexec_fn: make the child's stdin (a pty, in the new session start_new_session made) its
    controlling terminal, so that the terminal's hang-up sends it SIGHUP as a shell's job gets it."""
    import fcntl
    import termios

    fcntl.ioctl(0, termios.TIOCSCTTY, 0)
