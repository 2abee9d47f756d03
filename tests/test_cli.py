"""The `hexbot` command end to end, in subprocesses, on the fake robot (emulator on a pty)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from process_helpers import ROBOT_LINE, after_robot_line, assert_one_line_error, command_line, descendants
from waiting import read_line, wait_until

from hexbot.robot import load_robot

HEXBOT = [sys.executable, "-m", "hexbot"]
ROBOT_IDS = load_robot().servo_ids


def hexbot(*args, timeout=120):
    return subprocess.run([*HEXBOT, *args], capture_output=True, text=True, timeout=timeout)


def test_help_lists_the_commands():
    result = hexbot("--help")
    assert result.returncode == 0
    for command in ("run", "scan", "emulate", "record-ik", "track", "calibrate-camera"):
        assert command in result.stdout


def test_the_whole_command_line_is_built_without_a_heavy_import():
    # `hexbot --help` must answer at once on the robot's small computer.
    code = ("import sys; from hexbot.cli import build_parser; build_parser(); "
            "print([m for m in ('numpy', 'torch', 'cv2', 'serial', 'dynamixel_sdk', 'mcap') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "[]", out.stderr


def test_run_offers_every_backend_the_assembly_knows():
    from hexbot.assembly import BACKENDS
    from hexbot.cli.run import BACKEND_NAMES

    assert set(BACKEND_NAMES) == set(BACKENDS)


def test_run_offers_every_pattern_the_ik_gait_knows():
    from hexbot.cli.run import PATTERN_NAMES
    from hexbot.gaits.ik import PATTERNS

    assert PATTERN_NAMES == tuple(PATTERNS)


def test_a_ripple_walks_a_command_on_the_fake_robot_and_a_pattern_is_for_the_ik_gait_only(tmp_path):
    report_path = tmp_path / "r.json"
    result = subprocess.run([sys.executable, "-m", "hexbot", "run", "--backend", "fake", "--pattern", "ripple",
                             "--cmd", "0.03,0.01,0.1", "--duration", "1.5", "--report", str(report_path)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    report = json.loads(report_path.read_text())
    # (Not clamped_ticks == 0: on a loaded machine a missed deadline makes the gait step two ticks'
    # worth, which the speed cap then spreads, as it should. tests/test_steering.py holds the gait
    # to the cap on a clock that misses nothing.)
    assert report["ended"] == "completed" and report["torque_off"] and report["ticks"] > 0
    result = subprocess.run([sys.executable, "-m", "hexbot", "run", "--gait", "cpg", "--pattern", "wave"],
                            capture_output=True, text=True, timeout=120)
    assert_one_line_error(result, "--pattern applies to --gait ik only")


def test_ik_run_on_the_fake_robot_walks_and_ends_with_torque_off(tmp_path):
    report_path = tmp_path / "r.json"
    # Run in-process in a child so we can also see which modules the run imported.
    code = (
        "import sys; from hexbot.cli import main; rc = main(sys.argv[1:]); "
        "heavy = [m for m in ('torch', 'cv2') if m in sys.modules]; "
        "print('heavy:', heavy); sys.exit(rc)"
    )
    result = subprocess.run(
        [sys.executable, "-c", code, "run", "--gait", "ik", "--backend", "fake", "--duration", "2",
         "--report", str(report_path)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "heavy: []" in result.stdout
    assert result.stdout.startswith("completed: ")
    report = json.loads(report_path.read_text())
    assert report["ended"] == "completed"
    # 2 s at 50 Hz: 100 ticks, less any deadline a loaded machine skipped.
    assert report["ticks"] <= 100 and report["ticks"] + report["missed_deadlines"] >= 100
    # Ramps of at least 1 s: 50 ticks, less any deadline a loaded machine skipped.
    assert report["start_ticks"] + report["stop_ticks"] + report["missed_deadlines"] >= 100
    assert report["torque_off"] is True and report["torque_unconfirmed"] == []
    for key in ("p50", "p99", "max"):
        assert report["tick_jitter_ms"][key] >= 0
    assert {"p50", "p99"} <= set(report["bus_cycle_ms"])
    assert isinstance(report["missed_deadlines"], int)
    assert report["backend"] == "fake" and report["port"].startswith("/dev/")
    assert report["min_voltage_v"] == 12.0 and report["max_temperature_c"] == 35.0
    # The fake backend emulates the IMU too: the paper's indicators over the 2 s walk.
    imu = report["imu"]
    assert imu["sample_rate_hz"] == pytest.approx(100, rel=0.01)
    assert 1.8 <= imu["duration_s"] <= 2.2 and imu["dropped_samples"] == 0
    assert imu["acc_z_var"] > 0 and imu["pitch_var"] > 0 and imu["roll_var"] > 0
    assert imu["body"].startswith("emulated: a scripted sway")  # not to be read as the gait's figures
    assert report["bus"]["transactions"] > 200 * 6


def test_silent_servo_mid_run_stops_safely_and_names_the_joint(tmp_path):
    report_path = tmp_path / "r.json"
    result = hexbot("run", "--backend", "fake", "--duration", "30", "--fault", "silent:7@3",
                    "--report", str(report_path))
    assert result.returncode == 1, result.stderr
    report = json.loads(report_path.read_text())
    assert report["ended"].startswith("fault: servo 7 (rear_left.coxa) silent for more than 0.5 s")
    assert report["ticks"] < 30 * 50
    silent = [f for f in report["faults"] if f["servo"] == 7 and f["kind"] == "silent"]
    assert silent and silent[0]["joint"] == "rear_left.coxa"
    assert report["stop_ticks"] + report["missed_deadlines"] >= 50  # it still sat down, for >= 1 s
    assert report["torque_unconfirmed"] == [7]  # torque off was broadcast; 7 cannot confirm
    assert "TORQUE NOT CONFIRMED OFF on servos [7]" in result.stdout


def wait_until_ticking(log_path, timeout: float = 60.0) -> None:
    """Until a run's log has had its first flushes, its loop is ticking: a fixed sleep is not
    enough on a loaded machine, where starting the run and its emulators can take seconds."""
    wait_until(lambda: log_path.exists() and log_path.stat().st_size > 20_000,
               f"the run's first flushes to {log_path.name} (its loop never ticked)", timeout, poll=0.05)


def test_sigterm_mid_run_sits_down_and_disables_torque(tmp_path):
    report_path, log_path = tmp_path / "r.json", tmp_path / "r.mcap"
    process = subprocess.Popen([*HEXBOT, "run", "--backend", "fake", "--duration", "60",
                                "--report", str(report_path), "--log", str(log_path)], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        wait_until_ticking(log_path)
        process.send_signal(signal.SIGTERM)
        stdout, stderr = process.communicate(timeout=30)
    finally:
        process.kill()  # only if it outlived a failed wait: a test must not leave a robot walking
    assert process.returncode == 0, stderr
    report = json.loads(report_path.read_text())
    assert report["ended"] == "terminated (SIGTERM)"
    assert report["ticks"] < 60 * 50
    assert report["stop_ticks"] + report["missed_deadlines"] >= 50
    assert report["torque_off"] is True


def test_a_servo_bus_lost_mid_run_is_reported_not_a_traceback(tmp_path):
    report_path, log_path = tmp_path / "r.json", tmp_path / "r.mcap"
    process = subprocess.Popen([*HEXBOT, "run", "--backend", "fake", "--duration", "60",
                                "--report", str(report_path), "--log", str(log_path)], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        wait_until_ticking(log_path)  # a port lost before the start is another test
        # The servo emulator dies: its pseudo-terminal closes, as a USB adapter unplugged mid-run.
        (servos,) = [pid for pid in descendants(process.pid) if "emulate servos" in command_line(pid)]
        os.kill(servos, signal.SIGKILL)
        stdout, stderr = process.communicate(timeout=30)
    finally:
        process.kill()
    assert process.returncode == 1, stderr
    assert "Traceback" not in stderr
    line = stdout.splitlines()[0]
    assert line.startswith("error: ") and "lost the serial port" in line and "check the USB cable" in line
    assert "TORQUE NOT CONFIRMED OFF" in line  # nothing can reach the servos: say so, never claim it
    report = json.loads(report_path.read_text())
    assert report["failed"] is True and report["torque_off"] is False
    assert sorted(report["torque_unconfirmed"]) == sorted(ROBOT_IDS)


def test_a_second_ctrl_c_stops_at_once(tmp_path):
    log_path = tmp_path / "r.mcap"
    process = subprocess.Popen([*HEXBOT, "run", "--backend", "fake", "--duration", "60", "--log", str(log_path)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_until_ticking(log_path)
        process.send_signal(signal.SIGINT)
        time.sleep(0.2)  # within the stop ramp
        process.send_signal(signal.SIGINT)
        _, stderr = process.communicate(timeout=30)
    finally:
        process.kill()
    assert process.returncode == 130
    # On a loaded machine the start may first warn that the servo reads are slow: warnings only.
    *before, last = after_robot_line(stderr)
    assert last == "hexbot: stopped at once (SIGINT); torque disabled"
    assert all(line.startswith("hexbot: warning: ") for line in before), stderr


def test_scan_lists_the_emulated_servos():
    emulator = subprocess.Popen([*HEXBOT, "emulate", "servos"], stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL, text=True)
    try:
        device = read_line(emulator.stdout, "the emulator's device path").strip()
        result = hexbot("scan", "--port", device, "--json")
    finally:
        emulator.terminate()
        emulator.wait(10)
    assert result.returncode == 0, result.stderr
    found = json.loads(result.stdout)
    assert sorted(s["id"] for s in found) == list(range(1, 19))
    assert all(s["model"] == 12 for s in found)
    assert {s["id"]: s["joint"] for s in found}[7] == "rear_left.coxa"
    assert emulator.returncode == 0


def test_output_into_a_closed_pipe_ends_quietly(tmp_path):
    """`hexbot ... | head` closes the pipe early: no traceback for the user to read."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        result = subprocess.run([*HEXBOT, "record-ik", "--out", str(tmp_path / "ik.npz")],
                                stdout=write_end, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write_end)
    assert result.returncode == 1
    assert result.stderr.startswith(ROBOT_LINE) and after_robot_line(result.stderr) == []  # no traceback
    assert (tmp_path / "ik.npz").exists()


@pytest.mark.parametrize("args, text", [
    (["run", "--backend", "hardware", "--port", "/dev/hexbot-no-such-port"], "/dev/hexbot-no-such-port"),
    (["run", "--gait", "moonwalk"], "unknown gait 'moonwalk'; choose one of: ik, cpg"),
    (["run", "--duration", "-3"], "must be positive"),
    (["run", "--fault", "melt:3"], "melt:3"),
    (["run", "--report", "/hexbot-no-such-dir/r.json"], "no such directory"),
    (["run", "--port", "/dev/ttyUSB0"], "need --backend hardware"),  # the default backend is the fake one
    (["run", "--backend", "hardware", "--port", "/dev/ttyUSB0", "--video", "walk.mp4"], "films the fake or simulated robot"),
    (["run", "--backend", "hardware", "--port", "/dev/ttyUSB0", "--fault", "silent:7"], "--backend fake only"),
    (["scan", "--port", "/dev/hexbot-no-such-port"], "/dev/hexbot-no-such-port"),
    (["dance"], "invalid choice"),
])
def test_bad_input_gives_one_line_and_exit_code_2(args, text):
    assert_one_line_error(hexbot(*args), text)


@pytest.mark.parametrize("args, text", [
    (["--video", "walk.gif"], "use a .mp4, .avi or .mkv file"),
    (["--backend", "hardware", "--port", "/dev/null", "--fault", "silent:7"], "--backend fake only"),
    (["--seed", "3"], "they need --backend sim"),
])
def test_a_backend_option_is_refused_before_the_gait_is_made(monkeypatch, capsys, args, text):
    from hexbot import assembly
    from hexbot.cli import main

    def gait_made(*_, **__):
        raise AssertionError("the gait was made before the backend's options were checked")

    monkeypatch.setattr(assembly, "make_gait", gait_made)
    assert main(["run", *args]) == 2
    assert text in capsys.readouterr().err


def test_broken_robot_file_gives_one_line_and_exit_code_2(tmp_path):
    from hexbot.robot import default_robot_path

    broken = tmp_path / "robot.toml"
    broken.write_text(default_robot_path().read_text().replace("id = 7\n", "id = 700\n"))
    result = hexbot("run", "--robot", str(broken))
    assert_one_line_error(result, f"{broken}: joints.rear_left.coxa.id: must be an integer in 0..253")


def test_the_emulators_of_a_run_killed_with_sigkill_end_by_themselves():
    """`kill -9` of a fake run gives it no chance to stop its emulators: they see it gone."""
    # --realtime off: a run killed with SIGKILL cannot give back the kernel workers it lifted.
    run = subprocess.Popen([*HEXBOT, "run", "--duration", "30", "--realtime", "off"], stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)

    def children() -> list[int]:
        tasks = Path(f"/proc/{run.pid}/task").iterdir()
        return [int(c) for task in tasks for c in (task / "children").read_text().split()]

    try:
        # The servo and IMU emulators: the run's only children.
        wait_until(lambda: len(children()) >= 2, "the run's servo and IMU emulators to start", 60.0, poll=0.1)
        emulators = children()
        assert len(emulators) == 2, [command_line(pid) for pid in emulators]
    finally:
        run.kill()
        run.wait(timeout=10)
    try:
        wait_until(lambda: not any(Path(f"/proc/{pid}").exists() and "Z" not in _state(pid) for pid in emulators),
                   f"the emulators {emulators} to end after the run (they outlived it)", poll=0.1)
    finally:
        for pid in emulators:  # any that outlived it (the test has failed), and only them
            if "hexbot emulate" in command_line(pid):
                with contextlib.suppress(ProcessLookupError):  # it ended after all
                    os.kill(pid, signal.SIGKILL)


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return "gone"
