"""Every way out of a walk ends with the stop ramp and torque off, by the servos' own record.

A `hexbot run` or `hexbot drive` reaches a servo emulator in a process of its own as it would
reach the robot (`--backend hardware --port`); the emulator writes down every change of torque,
with the goal and the position each servo had then (robot_helpers.Servos). So a run that dies
without a word, or says it stopped safely when it did not, fails here.
"""

from __future__ import annotations

import json
import signal
import subprocess

import pytest
from robot_helpers import HEXBOT, ROBOT, Servos, Terminal, controlling_terminal
from waiting import wait_until

from hexbot.errors import STOP_SIGNALS


@pytest.fixture
def servos(tmp_path):
    with Servos(tmp_path) as emulator:
        yield emulator


def walk(servos: Servos, tmp_path, *extra, command="run", **popen):
    """`hexbot COMMAND --backend hardware` on the emulator for up to 60 s, its report in report.json."""
    report = tmp_path / "report.json"
    args = [*HEXBOT, command, "--backend", "hardware", "--port", servos.device, "--duration", "60",
            "--report", str(report), "--log", str(tmp_path / "run.mcap"), *extra]
    popen.setdefault("stdout", subprocess.PIPE)
    popen.setdefault("stderr", subprocess.PIPE)
    return subprocess.Popen(args, **popen), report


def wait_until_walking(tmp_path) -> None:
    """Until the run's log has its first flushes (a second or so into the walk)."""
    log = tmp_path / "run.mcap"
    wait_until(lambda: log.exists() and log.stat().st_size > 20_000, "the run's first flushes", timeout=60, poll=0.05)


def finish(process: subprocess.Popen) -> tuple[str, str]:
    try:
        out, err = process.communicate(timeout=60)
    finally:
        process.kill()  # only if it outlived a failed wait: a test must not leave a robot walking
    return (out or b"").decode() if isinstance(out, bytes) else out or "", (err or b"").decode() if isinstance(err, bytes) else err or ""


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT],
                         ids=lambda s: signal.Signals(s).name)
def test_a_stop_signal_mid_walk_sits_the_robot_down_then_disables_torque(servos, tmp_path, signum):
    process, report_path = walk(servos, tmp_path, text=True)
    wait_until_walking(tmp_path)
    process.send_signal(signum)
    out, err = finish(process)
    assert process.returncode == 0, err
    report = json.loads(report_path.read_text())
    assert report["ended"] == STOP_SIGNALS[signum]
    assert report["sat_down"] and report["torque_off"]
    assert out.startswith(STOP_SIGNALS[signum]) and out.strip().endswith("torque off")
    servos.assert_sat_down_then_torque_off()


def test_a_terminal_that_hangs_up_under_a_run_stops_it_the_same_way(servos, tmp_path):
    # The run in a session of its own, on a terminal as a shell's job is: the terminal's end closes
    # (an SSH session dropped), the kernel sends SIGHUP, and writes to the terminal fail from then on.
    terminal = Terminal()
    try:
        process, report_path = walk(servos, tmp_path, stdin=terminal.terminal, stdout=terminal.terminal,
                                    stderr=terminal.terminal, start_new_session=True, preexec_fn=controlling_terminal)
        wait_until_walking(tmp_path)
        terminal.hang_up()
        finish(process)
    finally:
        terminal.close()
    assert process.returncode == 0
    report = json.loads(report_path.read_text())
    assert report["ended"] == STOP_SIGNALS[signal.SIGHUP] and report["sat_down"] and report["torque_off"]
    servos.assert_sat_down_then_torque_off()


# A gait that fails mid-walk: not a HexbotError but a bug, as torch or numpy might raise one.
FAILING_GAIT = """
import sys
from hexbot.gaits.ik import IkGait
from hexbot.cli import main

step = IkGait.step
calls = 0

def failing(self, dt, command):
    global calls
    calls += 1
    if calls == 75:
        raise ZeroDivisionError("a bug in the gait")
    return step(self, dt, command)

IkGait.step = failing
sys.exit(main(sys.argv[1:]))
"""


def test_an_exception_inside_a_gait_sits_the_robot_down_then_disables_torque_then_tells_it(servos, tmp_path):
    report_path = tmp_path / "report.json"
    result = subprocess.run([HEXBOT[0], "-c", FAILING_GAIT, "run", "--backend", "hardware", "--port", servos.device,
                             "--duration", "60", "--report", str(report_path)], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 1, result.stderr
    report = json.loads(report_path.read_text())
    assert report["ended"].startswith("error: ZeroDivisionError: a bug in the gait (a bug in hexbot")
    assert report["failed"] and report["sat_down"] and report["torque_off"]
    assert "in failing" in report["traceback"] and "ZeroDivisionError: a bug in the gait" in report["traceback"]
    assert "Traceback" in result.stderr and "the robot sat down first" in result.stderr
    assert result.stdout.startswith("error: ZeroDivisionError") and result.stdout.strip().endswith("torque off")
    servos.assert_sat_down_then_torque_off()


class Driver:
    """`hexbot drive` on the emulator, on a terminal this test holds as its controlling terminal."""

    def __init__(self, servos: Servos, tmp_path):
        self.terminal = Terminal()
        self.process, self.report_path = walk(servos, tmp_path, command="drive", stdin=self.terminal.terminal,
                                              stdout=subprocess.PIPE, stderr=self.terminal.terminal,
                                              start_new_session=True, preexec_fn=controlling_terminal)

    def report(self) -> dict:
        out, err = finish(self.process)
        assert self.process.returncode == 0, (out, self.terminal.text())
        return json.loads(self.report_path.read_text())

    def close(self) -> None:
        self.process.kill()
        self.process.wait()
        self.terminal.close()


@pytest.fixture
def driver(servos, tmp_path):
    session = Driver(servos, tmp_path)
    yield session
    session.close()


STOOD = ": the robot stood, then sat down"


def hang_up(terminal: Terminal) -> None:
    terminal.hang_up()  # it reaches the keyboard twice, as SIGHUP and as the end of its input: one loss


def fall_silent(terminal: Terminal) -> None:
    terminal.answering = False  # a frozen SSH session: nothing comes back any more
    terminal.wait_for("the terminal stopped answering: standing still, then sitting down")


@pytest.mark.parametrize("end, ended", [
    (hang_up, "the terminal went away" + STOOD),
    (fall_silent, "the terminal stopped answering" + STOOD),
    (lambda terminal: terminal.type(b"x"), "quit (the x key)"),
], ids=["hang-up", "silence", "x key"])
def test_every_way_a_drive_ends_sits_the_robot_down_then_disables_torque(driver, servos, end, ended):
    driver.terminal.wait_for("walking: the keys drive now")
    driver.terminal.type(b"w")
    driver.terminal.wait_for("command: vx +0.0")
    end(driver.terminal)
    report = driver.report()
    assert report["ended"] == ended
    assert report["sat_down"] and report["torque_off"]
    servos.assert_sat_down_then_torque_off()


def test_a_stop_signal_during_a_calibration_by_motion_leaves_no_torque_on(tmp_path):
    # A nudge enables one servo's torque to turn it; a signal then must unwind, not kill the process.
    answers = tmp_path / "answers.toml"
    seen = "\n".join(f'"{joint.name}" = true' for joint in ROBOT.joints)
    answers.write_text(f'in_reference_pose = true\nrelease_torque = true\ndirections = "motion"\nmove = true\n'
                       f'[moved_positive]\n{seen}\n')
    with Servos(tmp_path, "--pose", "reference") as servos:
        process = subprocess.Popen([*HEXBOT, "calibrate", "--port", servos.device, "--out", str(tmp_path / "mine.toml"),
                                    "--answers", str(answers)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                   text=True)

        def first_nudge():
            if servos.log.exists() and servos.changes():
                return True
            if process.poll() is not None:  # ended before its first nudge: say why now, not after 60 s
                raise AssertionError(f"calibrate exited {process.returncode} before a nudge: {finish(process)[1]}")
            return False

        wait_until(first_nudge, "a nudge to enable a servo's torque", timeout=60)
        process.send_signal(signal.SIGHUP)
        _, err = finish(process)
        assert process.returncode == 128 + signal.SIGHUP, err
        assert err.strip().splitlines()[-1] == "hexbot: stopped at once (SIGHUP); torque disabled"
        nudged = servos.changes()
        assert nudged[0]["torque"] and not nudged[-1]["torque"] and nudged[0]["servo"] == nudged[-1]["servo"]
        assert not (tmp_path / "mine.toml").exists()  # nothing written by a calibration cut short
