"""`hexbot run --backend sim`: the simulated robot behind the real drivers, in real time and stepped."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hexbot.assembly import SIM_IMU_BODY, FAKE_IMU_BODY
from hexbot.robot import default_robot_path
from process_helpers import after_robot_line, command_line, descendants

HEXBOT = [sys.executable, "-m", "hexbot"]


def hexbot(*args, env=None, timeout=300):
    return subprocess.run([*HEXBOT, *args], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


def run_sim(tmp_path: Path, name: str, *args: str) -> dict:
    report = tmp_path / f"{name}.json"
    result = hexbot("run", "--backend", "sim", "--report", str(report), *args)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("completed:"), result.stdout
    return json.loads(report.read_text())


@pytest.fixture(scope="module")
def fast_ik(tmp_path_factory):
    return run_sim(tmp_path_factory.mktemp("fast"), "ik", "--fast", "--gait", "ik", "--duration", "4", "--seed", "3")


def test_a_fast_ik_run_walks_the_simulated_robot_forward_without_falling(fast_ik):
    truth = fast_ik["sim"]["truth"]
    assert truth["falls"] == 0
    assert truth["walk_s"] == pytest.approx(4.0, abs=0.05)
    assert truth["velocity_mps"] > 0.05  # it walks (the figures for 10 s runs are in docs/simulation.md)
    assert abs(truth["heading_deg"]) < 15
    assert fast_ik["sim"]["seed"] == 3 and "simulated" in fast_ik["sim"]["clock"]


def test_the_sim_imu_feels_the_simulated_trunk_not_the_fake_robot_sway(fast_ik):
    imu = fast_ik["imu"]
    assert imu["body"] == SIM_IMU_BODY != FAKE_IMU_BODY
    assert imu["samples"] >= 380  # 100 Hz over the 4 s walk
    assert imu["acc_z_var"] > 0 and imu["pitch_var"] > 0 and imu["roll_var"] > 0


def test_a_fast_run_is_the_same_for_the_same_seed(tmp_path, fast_ik):
    again = run_sim(tmp_path, "again", "--fast", "--gait", "ik", "--duration", "4", "--seed", "3")
    assert again["sim"]["truth"] == fast_ik["sim"]["truth"]
    assert again["sim"]["params"] == fast_ik["sim"]["params"]


def test_another_seed_draws_another_world(tmp_path, fast_ik):
    other = run_sim(tmp_path, "other", "--fast", "--gait", "ik", "--duration", "1", "--seed", "4")
    assert other["sim"]["params"] != fast_ik["sim"]["params"]


def test_a_real_time_run_walks_too(tmp_path):
    report = run_sim(tmp_path, "rt", "--gait", "ik", "--duration", "2")
    assert report["sim"]["clock"] == "real time"
    assert report["sim"]["truth"]["falls"] == 0 and report["sim"]["truth"]["distance_m"] > 0.05


def test_the_standalone_simulator_stops_on_sigterm_with_its_records_and_its_servo_process(tmp_path):
    from hexbot.fakes.process import EmulatorProcess

    with EmulatorProcess("sim", ["--record", str(tmp_path)], start_timeout=60.0, devices=2) as simulator:
        assert Path(simulator.devices[0]).exists()
        (servos,) = [pid for pid in descendants(simulator.pid) if "hexbot.sim.shared" in command_line(pid)]
    # Stopped by SIGTERM (the run's way, and kill's): cleanly, the states to render saved, the
    # servo bus's own process gone. (Not judged by its pty's path: another test's pty may take
    # the freed number at once.)
    assert simulator.returncode == 0
    assert (tmp_path / "frames.npz").is_file() and (tmp_path / "truth.csv").is_file()
    assert command_line(servos) == ""


def test_a_robot_file_without_masses_is_one_line(tmp_path):
    text = default_robot_path().read_text()
    start = text.index("[mass]")
    end = text.index("\n[", start + 1)
    robot = tmp_path / "nomass.toml"
    robot.write_text(text[:start] + text[end + 1:])
    result = hexbot("run", "--backend", "sim", "--robot", str(robot), "--duration", "1")
    assert result.returncode == 2, result.stderr
    assert "[mass]" in result.stderr and "Traceback" not in result.stderr
    assert len(after_robot_line(result.stderr)) == 1


def test_a_missing_sim_extra_is_one_line(tmp_path):
    # A mujoco that cannot be imported, as on a machine without the sim extra.
    (tmp_path / "mujoco.py").write_text("raise ImportError('No module named mujoco')\n")
    result = hexbot("run", "--backend", "sim", "--duration", "1", env={"PYTHONPATH": str(tmp_path)})
    assert result.returncode == 2, result.stderr
    assert "sim extra" in result.stderr and "Traceback" not in result.stderr
    assert len(after_robot_line(result.stderr)) == 1


def test_fast_and_seed_need_the_sim_backend():
    for args in (["--fast"], ["--seed", "2"]):
        result = hexbot("run", "--backend", "fake", *args)
        assert result.returncode == 2 and "need --backend sim" in result.stderr


def test_a_filmed_sim_walk_is_tracked_within_2_percent_of_the_simulators_truth(tmp_path):
    import math

    from hexbot.vision.intrinsics import CameraCalibration

    # The default view at a smaller size (the same vertical field of view: 40 deg), to keep the test short.
    camera = tmp_path / "small.yaml"
    CameraCalibration.ideal(960, 540, 270 / math.tan(math.radians(20)), "small").save(camera)
    video = tmp_path / "walk.avi"
    report = run_sim(tmp_path, "filmed", "--fast", "--duration", "3", "--video", str(video), "--camera", str(camera))
    assert (tmp_path / "walk.avi.sim" / "truth.csv").is_file()  # the simulator's records, beside the video
    track = subprocess.run([*HEXBOT, "track", "--source", str(video), "--camera", f"{video}.camera.yaml",
                            "--tag-id", "0", "--tag-size", "0.08", "--tag-height",
                            str(report_tag_height(video)), "--json"], capture_output=True, text=True, timeout=120)
    assert track.returncode == 0, track.stderr
    tracked = json.loads(track.stdout)
    assert tracked["detection_rate"] == 1.0
    truth = report["sim"]["truth"]
    # The tag rides on the trunk, so over the walk it travels as far as the trunk's origin does.
    assert tracked["distance"] == pytest.approx(truth["distance_m"], rel=0.02)


def report_tag_height(video: Path) -> float:
    from hexbot.vision.synthetic import read_truth

    return float(np.median([row["height"] for row in read_truth(f"{video}.truth.csv")]))


@pytest.fixture(scope="module")
def logged(tmp_path_factory) -> tuple[dict, Path]:
    """A fast 2 s walk of the nominal world (seed 0) with its log: its report and the log's path."""
    folder = tmp_path_factory.mktemp("logged")
    log = folder / "run.mcap"
    return run_sim(folder, "logged", "--fast", "--duration", "2", "--log", str(log)), log


def test_a_fast_runs_log_puts_the_imu_and_the_ticks_on_one_simulated_timeline(logged):
    from hexbot.telemetry.reader import read_log
    from hexbot.telemetry.summary import walk_imu_samples

    report, log = logged
    walk = walk_imu_samples(read_log(log))
    # The ticks are stamped on the world's clock and so are the MTi's samples: the walk's 2 s hold
    # its 100 Hz samples, as the run's own recorder counted them.
    assert abs(len(walk) - report["imu"]["samples"]) <= 2


def test_a_servo_fault_stops_a_sim_run_safely_and_names_the_servo(tmp_path):
    report = tmp_path / "fault.json"
    result = hexbot("run", "--backend", "sim", "--fast", "--duration", "4", "--fault", "silent:7@3",
                    "--report", str(report))
    assert result.returncode == 1, result.stderr
    summary = json.loads(report.read_text())
    assert summary["failed"] and "servo 7" in summary["ended"]
    # The silent servo cannot confirm its torque is off, and the report says so; the others did.
    assert summary["torque_unconfirmed"] == [7]
    assert "TORQUE NOT CONFIRMED OFF on servos [7]" in result.stdout


def test_a_sim_robot_mounted_off_its_description_is_driven_through_that_mounting(tmp_path, logged):
    # Servo 15 (middle_left.femur) 40 ticks off and servo 5 mirrored: the runtime, believing the
    # file, drives those joints wrongly, and the simulated robot walks (or not) accordingly. Against
    # the walk mounted as the file says: the logged one, the same command but for its log.
    straight, _ = logged
    mounted = run_sim(tmp_path, "mounted", "--fast", "--duration", "2", "--mounting", "15:+40,5:mirrored")
    assert mounted["sim"]["truth"] != straight["sim"]["truth"]
