"""`hexbot drive`: keys to commands, the terminal given back on every way out, and a drive on a pseudo-terminal."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import termios

import pytest
from robot_helpers import Terminal
from waiting import read_line, wait_until

from hexbot.command import STAND, Command, CommandLimits, EndOfCommands
from hexbot.command.keyboard import SILENT_AFTER, STAND_TIME, Keyboard
from hexbot.errors import HexbotError

HEXBOT = [sys.executable, "-m", "hexbot"]
FEET = tuple((0.2 * math.cos(a), 0.2 * math.sin(a)) for a in [math.pi / 6 + k * math.pi / 3 for k in range(6)])
LIMITS = CommandLimits.uniform(0.15, FEET, height=(-0.02, 0.02), tilt=0.14)


def keyboard(**kwargs) -> tuple[Keyboard, list[str]]:
    said: list[str] = []
    quits: list[str] = []
    keys = Keyboard(LIMITS, on_change=said.append, quit=lambda: quits.append("quit"), **kwargs)
    keys.quits = quits
    return keys, said


def test_keys_step_each_axis_by_a_tenth_of_the_limit():
    keys, said = keyboard()
    keys.feed(b"ww")
    assert keys.command(0.0) == Command(vx=2 * LIMITS.max_speed / 10)
    keys.feed(b"sssa")
    assert keys.command(0.0) == Command(vx=-LIMITS.max_speed / 10, vy=LIMITS.max_sideways / 10)
    keys.feed(b"qq")
    assert keys.command(0.0).wz == pytest.approx(2 * LIMITS.max_turn / 10)
    keys.feed(b" ")  # space: stand
    assert keys.command(0.0) == Command()
    assert len(said) == 9 and said[-1] == Command().line()  # every press told


def test_arrow_keys_drive_too_even_split_across_reads():
    keys, _ = keyboard()
    keys.feed(b"\x1b[A\x1b")  # up, then the start of another sequence
    assert keys.command(0.0) == Command(vx=LIMITS.max_speed / 10)
    keys.feed(b"[D\x1bOB")  # left (turn left), then down in the terminal's application mode
    assert keys.command(0.0).vx == 0.0 and keys.command(0.0).wz == pytest.approx(LIMITS.max_turn / 10)
    keys.feed(b"\x1b[1;5C\x1bz")  # a modified arrow and a lone Escape: ignored, and nothing else lost
    assert keys.command(0.0).wz == pytest.approx(LIMITS.max_turn / 10)


def test_a_key_that_would_pass_the_limits_does_nothing():
    keys, said = keyboard()
    keys.feed(b"w" * 15)
    assert keys.command(0.0).vx == pytest.approx(LIMITS.max_speed)
    assert said[-1].endswith("(at the gait's limit)")
    keys.feed(b"q")  # turning on top of the top speed would make the outer feet too fast
    assert keys.command(0.0).wz == 0.0
    command = keys.command(0.0)
    assert LIMITS.clip(command) == (command, [])


def test_ctrl_c_interrupts_and_x_ends_the_walk_as_itself():
    keys, _ = keyboard()
    keys.feed(b"\x03")
    assert keys.quits == ["quit"]  # as a Ctrl-C at a cooked terminal: SIGINT, a second one stops at once
    keys.feed(b"wX")
    with pytest.raises(EndOfCommands, match=r"^quit \(the x key\)$"):
        keys.command(0.0)


class Clock:
    """Time that moves only when a test says so."""

    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def terminal():
    session = Terminal()
    yield session
    session.close()


def test_the_terminal_is_given_back_after_an_exception(terminal):
    before = termios.tcgetattr(terminal.terminal)
    keys, _ = keyboard(fd=terminal.terminal)
    with pytest.raises(RuntimeError):
        with keys:
            raw = termios.tcgetattr(terminal.terminal)
            assert not raw[3] & (termios.ICANON | termios.ECHO | termios.ISIG)
            terminal.type(b"w")
            wait_until(lambda: keys.command(0.0).vx > 0, "the key read from the terminal")
            raise RuntimeError("mid-drive")
    assert termios.tcgetattr(terminal.terminal) == before


def test_a_terminal_that_stops_answering_stands_the_robot_then_ends_the_walk(terminal):
    clock = Clock()
    keys, said = keyboard(fd=terminal.terminal, clock=clock)
    with keys:
        terminal.type(b"ww")
        wait_until(lambda: keys.command(0.0).vx > 0, "the keys read from the terminal")
        terminal.answering = False  # a frozen SSH session: no key, no answer
        clock.t += SILENT_AFTER / 2
        assert keys.command(0.0).vx > 0  # a pause is not a loss
        clock.t += SILENT_AFTER
        wait_until(lambda: keys.command(0.0) == STAND, "the robot told to stand")
        terminal.answering = True
        terminal.type(b"w")  # a terminal given up for lost does not walk the robot again
        clock.t += STAND_TIME - 0.01
        assert keys.command(0.0) == STAND
        clock.t += 0.02
        with pytest.raises(EndOfCommands, match="^the terminal stopped answering: the robot stood, then sat down$"):
            keys.command(0.0)
    assert said[-1] == "the terminal stopped answering: standing still, then sitting down"


def test_a_terminal_that_goes_away_stands_the_robot_then_ends_the_walk(terminal):
    clock = Clock()
    keys, said = keyboard(fd=terminal.terminal, clock=clock)
    with keys:
        terminal.type(b"w")  # walking, so that standing is told from the command before any key
        wait_until(lambda: keys.command(0.0).vx > 0, "the key read from the terminal")
        terminal.hang_up()  # the other end gone: reads fail
        wait_until(lambda: keys.command(0.0) == STAND, "the robot told to stand")
        assert said[-1] == "the terminal went away: standing still, then sitting down"
        clock.t += STAND_TIME
        with pytest.raises(EndOfCommands, match="^the terminal went away"):
            keys.command(0.0)


def test_a_terminal_that_never_answers_a_status_request_is_refused(terminal):
    terminal.answering = False
    keys, _ = keyboard(fd=terminal.terminal)
    before = termios.tcgetattr(terminal.terminal)
    with pytest.raises(HexbotError, match=r"did not answer a status request \(ESC \[5n\)"):
        keys.__enter__()
    assert termios.tcgetattr(terminal.terminal) == before  # given back on the way out


class Drive:
    """`hexbot drive` on the fake robot, its stdin a pseudo-terminal this test types on (and whose
    status requests it answers, as a terminal emulator does)."""

    def __init__(self):
        self.session = Terminal()
        self.controller, self.terminal = self.session.controller, self.session.terminal
        self.before = termios.tcgetattr(self.terminal)
        self.process = subprocess.Popen([*HEXBOT, "drive", "--backend", "fake"], stdin=self.terminal,
                                        stdout=subprocess.PIPE, stderr=subprocess.PIPE)

    def wait_for(self, text: str) -> list[str]:
        lines: list[str] = []
        while not lines or text not in lines[-1]:
            lines.append(read_line(self.process.stderr, f"{text!r} on stderr (so far: {lines})"))
        return lines

    def finish(self) -> tuple[str, str]:
        out, err = self.process.communicate(timeout=60)
        return out.decode(), err.decode()

    def close(self):
        self.process.kill()
        self.process.wait()
        self.session.close()


@pytest.fixture
def drive():
    session = Drive()
    yield session
    session.close()


def test_drive_walks_the_keys_and_ctrl_c_sits_down_with_the_terminal_as_it_was(drive):
    told = drive.wait_for("walking")
    assert any("forward up to" in line for line in told) and any("keys:" in line for line in told)
    os.write(drive.controller, b"ww")
    drive.wait_for("command: vx +0.0")
    drive.wait_for("command: vx +0.0")
    os.write(drive.controller, b"\x03")
    out, err = drive.finish()
    assert drive.process.returncode == 0, err
    summary = out.strip().splitlines()[-1]
    assert summary.startswith("interrupted (Ctrl-C)") and summary.endswith("torque off")
    assert "Traceback" not in err
    assert termios.tcgetattr(drive.terminal) == drive.before


def test_drive_stopped_by_sigterm_sits_down_with_the_terminal_as_it_was(drive):
    drive.wait_for("walking")
    drive.process.send_signal(signal.SIGTERM)
    out, err = drive.finish()
    assert drive.process.returncode == 0, err
    assert out.strip().splitlines()[-1].startswith("terminated (SIGTERM)")
    assert out.strip().endswith("torque off")
    assert termios.tcgetattr(drive.terminal) == drive.before


def test_drive_needs_a_terminal():
    result = subprocess.run([*HEXBOT, "drive"], stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert result.stderr.strip() == ("hexbot: hexbot drive reads keys from a terminal, and stdin is not one; a program "
                                     "drives with 'hexbot run --stdin' or '--listen PATH'")
