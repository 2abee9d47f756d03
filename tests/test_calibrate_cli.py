"""A user's calibration journey with the `hexbot` command, in subprocesses, on an emulated robot
whose horns are off: calibrate, check, servo setup, check again, then walk it."""

from __future__ import annotations

import json
import subprocess
import sys

from hexbot.drivers import ax12
from hexbot.robot import load_robot
from robot_helpers import BESIDE_A_RUN
from waiting import read_line

HEXBOT = [sys.executable, "-m", "hexbot"]
MOUNTING = "1:+12,5:-7,16:+30"  # horns off by these ticks; directions as the file says


def hexbot(*args, timeout=120):
    return subprocess.run([*HEXBOT, *args], capture_output=True, text=True, timeout=timeout)


def test_help_lists_the_calibration_commands():
    result = hexbot("--help")
    assert "calibrate" in result.stdout and "servo" in result.stdout
    assert "set-id" in hexbot("servo", "--help").stdout


def test_calibrate_check_setup_check_then_walk(tmp_path):
    emulator = subprocess.Popen([*HEXBOT, "emulate", "servos", *BESIDE_A_RUN, "--mounting", MOUNTING, "--pose", "reference"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    mine = tmp_path / "mine.toml"
    try:
        port = read_line(emulator.stdout, "the emulator's port").strip()
        calibrated = hexbot("calibrate", "--port", port, "--out", str(mine), "--yes")
        assert calibrated.returncode == 0, calibrated.stderr
        assert calibrated.stdout.count("unchanged") == 15
        first = hexbot("calibrate", "--check", "--reference", "--port", port, "--robot", str(mine))
        setup = hexbot("servo", "setup", "--port", port, "--robot", str(mine), "--yes")
        second = hexbot("calibrate", "--check", "--reference", "--port", port, "--robot", str(mine))
    finally:
        emulator.terminate()
        emulator.wait(10)
    assert "mounting: horn offsets 1:+12 5:-7 16:+30, mirrored none" in emulator.stderr.read()
    offsets = {j.servo_id: j.offset for j in load_robot(mine).joints}
    shipped = {j.servo_id: j.offset for j in load_robot().joints}
    for servo_id, ticks in {1: 12, 5: -7, 16: 30, 7: 0}.items():
        assert abs(offsets[servo_id] - shipped[servo_id] - ticks * ax12.RAD_PER_TICK) < 0.5 * ax12.RAD_PER_TICK
    assert first.returncode == 1 and first.stdout.strip().endswith("18 of 18 joints do not match")
    assert setup.returncode == 0 and setup.stdout.strip().endswith("wrote 54 EEPROM registers")
    assert second.returncode == 0, second.stdout
    assert second.stdout.strip().endswith("robot matches the file")

    report = tmp_path / "run.json"
    run = hexbot("run", "--gait", "ik", "--backend", "fake", "--mounting", MOUNTING, "--robot", str(mine),
                 "--duration", "1", "--report", str(report))
    assert run.returncode == 0, run.stderr
    summary = json.loads(report.read_text())
    assert summary["ended"] == "completed" and summary["torque_off"] is True


def test_mounting_is_for_the_fake_backend_only():
    result = hexbot("run", "--backend", "hardware", "--port", "/dev/null", "--mounting", "random:1")
    assert result.returncode == 2 and "apply to --backend fake only" in result.stderr
