"""Driving from the keyboard (`hexbot drive`): keys step the walking command up and down.

| keys | what they do |
|---|---|
| w, up arrow / s, down arrow | forward speed up / down (negative: backwards) |
| a / d | sideways speed to the left / to the right |
| q, left arrow / e, right arrow | turn rate to the left / to the right |
| space | stop walking (stand still) |
| x, Ctrl-C | stop the run: the robot sits down and torque goes off |

Each press moves one axis by a tenth of the gait's top speed (or top turn rate) on the spot: ten
presses reach it. A press that would take the command beyond the gait's limits (`CommandLimits.clip`
would change it) does nothing, so the command is always one the gait follows as asked. A key
sets a speed that holds until the next key: there is no need to hold it down.

The terminal is put in raw input (no echo, no line editing, Ctrl-C a key like any other) while the
keyboard is entered, and given back exactly as it was on every way out: the context manager's
exit, which runs after a normal end, an exception and a second Ctrl-C alike. SIGTERM and SIGHUP
(the terminal closed) become the same stop request as Ctrl-C while it is entered, so they too
unwind through that exit instead of killing the process with the terminal raw and the torque on.
"""

from __future__ import annotations

import os
import select
import signal
import termios
import threading
from dataclasses import replace
from typing import Callable

from hexbot.command import Command, CommandLimits

STEPS = 10
"""Presses from standing to the gait's top speed on an axis."""

LETTERS = {"w": "forward", "s": "back", "a": "left", "d": "right", "q": "turn_left", "e": "turn_right",
           " ": "stop", "x": "quit", "\x03": "quit"}
ARROWS = {"A": "forward", "B": "back", "D": "turn_left", "C": "turn_right"}  # the final byte of ESC [ A...

KEYS_HELP = ("keys: w/s (or up/down) forward/back, a/d sideways, q/e (or left/right) turn, space stop, "
             "x or Ctrl-C sit down and quit")


def interrupt() -> None:
    """The stop request a Ctrl-C at a cooked terminal would make: SIGINT to this process.

    The run's own handler (hexbot.runtime.stop_on_signals) takes it as a safe stop, and a second
    one as a stop at once; before and after the run, Python's default turns it into
    KeyboardInterrupt, which unwinds through the keyboard's exit.
    """
    os.kill(os.getpid(), signal.SIGINT)


class Keyboard:
    """A CommandSource that keys drive; a context manager that holds the terminal in raw input.

    `fd` is the terminal (default stdin). `on_change` hears each change as a line for the user
    (called from the reader thread: it must return at once); `quit` is what x and Ctrl-C do
    (default: `interrupt`).
    """

    def __init__(self, limits: CommandLimits, fd: int = 0, on_change: Callable[[str], None] | None = None,
                 quit: Callable[[], None] = interrupt):
        self.limits = limits
        self.fd = fd
        self.on_change = on_change
        self.quit = quit
        self.speed_step = limits.max_speed / STEPS  # m/s a press, forward and back
        self.side_step = limits.max_sideways / STEPS  # m/s a press, to either side
        self.turn_step = limits.max_turn / STEPS  # rad/s a press
        self._presses = (0, 0, 0)  # forward, left, turn-left presses: the command is a whole number of steps
        self._command = Command()
        self._lock = threading.Lock()
        self._pending = b""  # the start of an escape sequence split across two reads
        self._saved: list | None = None
        self._previous_handlers: dict = {}

    def command(self, t: float) -> Command:
        with self._lock:
            return self._command

    def press(self, action: str) -> None:
        """Do what a key does: one of the values of LETTERS and ARROWS."""
        if action == "quit":
            self.quit()
            return
        forward, left, turn = self._presses
        moves = {"forward": (1, 0, 0), "back": (-1, 0, 0), "left": (0, 1, 0), "right": (0, -1, 0),
                 "turn_left": (0, 0, 1), "turn_right": (0, 0, -1)}
        if action == "stop":
            presses = (0, 0, 0)
        else:
            dx, dy, dz = moves[action]
            presses = (forward + dx, left + dy, turn + dz)
        with self._lock:
            command = replace(self._command, vx=presses[0] * self.speed_step, vy=presses[1] * self.side_step,
                              wz=presses[2] * self.turn_step)
            within = not self.limits.clip(command)[1]
            if within:
                self._presses, self._command = presses, command
        if self.on_change is not None:
            self.on_change(command.line() if within else f"{self._command.line()} (at the gait's limit)")

    def feed(self, data: bytes) -> None:
        """Act on the keys in bytes read from the terminal (letters, arrows, Ctrl-C); others are ignored."""
        buffer, i = self._pending + data, 0
        while i < len(buffer):
            if buffer[i] != 0x1B:  # a key of its own
                action = LETTERS.get(chr(buffer[i]).lower())
                i += 1
                if action:
                    self.press(action)
                continue
            if i + 1 == len(buffer):
                break  # ESC alone so far: the rest of the sequence may be in the next read
            if buffer[i + 1] not in b"[O":  # a lone Escape press
                i += 1
                continue
            end = i + 2  # a control sequence: parameters, then a final byte in @..~
            while end < len(buffer) and not 0x40 <= buffer[end] <= 0x7E:
                end += 1
            if end == len(buffer):
                break
            action = ARROWS.get(chr(buffer[end])) if end == i + 2 else None
            i = end + 1
            if action:
                self.press(action)
        self._pending = buffer[i:][-16:]  # a sequence never needs more; a stuck one cannot grow

    def __enter__(self) -> Keyboard:
        self._saved = termios.tcgetattr(self.fd)
        raw = termios.tcgetattr(self.fd)
        # Input raw; output processing (newline to CR LF) left on, so warnings still print as lines.
        raw[0] &= ~(termios.IXON | termios.ICRNL | termios.INLCR | termios.IGNCR)
        raw[3] &= ~(termios.ICANON | termios.ECHO | termios.ISIG | termios.IEXTEN)
        raw[6][termios.VMIN], raw[6][termios.VTIME] = 1, 0
        try:
            self._catch_signals()
            termios.tcsetattr(self.fd, termios.TCSANOW, raw)
            self._wake_read, self._wake_write = os.pipe()
            self._thread = threading.Thread(target=self._read_keys, name="keyboard", daemon=True)
            self._thread.start()
        except BaseException:
            self._give_back()
            raise
        return self

    def __exit__(self, *exc) -> None:
        if hasattr(self, "_thread"):
            os.write(self._wake_write, b"x")
            self._thread.join(timeout=5.0)
            os.close(self._wake_read)
            os.close(self._wake_write)
        self._give_back()

    def _give_back(self) -> None:
        """The terminal as it was (keys typed but not read are dropped, not left to the shell), the signals too."""
        if self._saved is not None:
            try:
                termios.tcsetattr(self.fd, termios.TCSAFLUSH, self._saved)
            except termios.error:  # the terminal has hung up: there is none left to give back
                pass
            self._saved = None
        for signum, handler in self._previous_handlers.items():
            signal.signal(signum, handler)
        self._previous_handlers = {}

    def _catch_signals(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return  # only the main thread may set handlers; a caller elsewhere keeps its own
        for signum in (signal.SIGTERM, signal.SIGHUP):
            self._previous_handlers[signum] = signal.signal(signum, lambda *_: self.quit())

    def _read_keys(self) -> None:
        while True:
            ready = select.select([self.fd, self._wake_read], [], [])[0]
            if self._wake_read in ready:
                return
            try:
                data = os.read(self.fd, 64)
            except OSError:  # the terminal hung up
                data = b""
            if not data:  # no terminal, no driver: sit down
                self.quit()
                return
            self.feed(data)
