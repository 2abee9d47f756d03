"""`hexbot experiment`: the paper's Table 1 from one command, on the fake robot and on emulated "hardware"."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hexbot.experiment.protocol import FAILED, FELL, OK, ExperimentSpec, TrialResult, plan_trials
from hexbot.experiment.runner import ExperimentResult
from hexbot.experiment.table import PAPER, ExperimentTable, GaitRow, Spread
from hexbot.vision.intrinsics import CameraCalibration
from process_helpers import after_robot_line
from robot_helpers import BESIDE_A_RUN

HEXBOT = [sys.executable, "-m", "hexbot"]


def hexbot(*args, input=None, timeout=240):
    return subprocess.run([*HEXBOT, *args], capture_output=True, text=True, timeout=timeout, input=input)


def assert_one_line_error(result, text):
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert "Traceback" not in result.stderr
    lines = after_robot_line(result.stderr)
    assert len(lines) == 1 and text in lines[0], result.stderr


@pytest.fixture(scope="module")
def small_camera(tmp_path_factory) -> Path:
    # The fake run's default view at 960x540 (f scaled): seconds a trial, not tens (see test_run_video.py).
    path = tmp_path_factory.mktemp("camera") / "small.yaml"
    CameraCalibration.ideal(960, 540, 750.0, "small").save(path)
    return path


# ---------------------------------------------------------------------------------------------
# The table's maths


def test_the_spread_over_trials_is_the_mean_and_the_sample_std():
    s = Spread.over([0.15, 0.17, 0.19])
    assert s.mean == pytest.approx(0.17) and s.n == 3
    # Sample std (n - 1): 0.02. The population formula (n) would give 0.0163, too small an estimate
    # of the spread of the trials the robot could walk.
    assert s.std == pytest.approx(0.02)
    assert Spread.over([0.2]) == Spread(0.2, None, 1)  # one trial: no spread to speak of
    assert Spread.over([None, math.nan]) == Spread(None, None, 0)


def trial(gait, k, status=OK, velocity=0.16, truth=0.16, acc=2.0, reason=""):
    return TrialResult(gait, k, None, status=status, reason=reason, velocity=velocity, truth_velocity=truth,
                       acc_z_var=acc, pitch_var=1e-4, roll_var=2e-4)


def test_a_gait_row_counts_every_trial_and_averages_the_measured_ones_only():
    trials = [trial("ik", 1, velocity=0.16, acc=2.0), trial("ik", 2, velocity=0.18, acc=4.0),
              trial("ik", 3, FELL, velocity=0.05, acc=90.0), trial("ik", 4, FAILED, velocity=None, acc=None)]
    row = GaitRow.of("ik", 5, trials)
    assert (row.planned, row.ran, row.fell, row.failed) == (5, 4, 1, 1)
    assert row.velocity.mean == pytest.approx(0.17) and row.velocity.n == 2
    assert row.velocity.std == pytest.approx(math.sqrt(2) * 0.01)
    assert row.acc_z_var.mean == pytest.approx(3.0)  # the fall's 90 is not in it
    assert row.paper == PAPER["ik"]


def test_the_table_has_a_line_per_gait_the_papers_below_it_and_says_why_a_trial_failed(tmp_path):
    spec = ExperimentSpec(gaits=("ik", "cpg"), trials=2, duration=2, backend="fake", out=tmp_path)
    result = ExperimentResult(spec, [trial("ik", 1), trial("cpg", 1, velocity=0.15, truth=0.15),
                                     trial("ik", 2), trial("cpg", 2, FAILED, velocity=None, reason="servo 7 silent")], 4)
    text = ExperimentTable.from_result(result).text()
    lines = text.splitlines()
    ik = next(i for i, line in enumerate(lines) if line.startswith("ik "))
    cpg = next(i for i, line in enumerate(lines) if line.startswith("cpg "))
    assert "2/0/0" in lines[ik] and "0.160 +- 0.000" in lines[ik]
    assert lines[ik + 1].lstrip().startswith("paper") and "0.18 +- 0.03" in lines[ik + 1] and "18.31" in lines[ik + 1]
    assert "2/0/1" in lines[cpg] and "0.150" in lines[cpg] and "0.230e-3" in lines[cpg + 1]
    assert "cpg 2: failed: servo 7 silent" in text
    d = ExperimentTable.from_result(result).to_dict()
    assert [r["gait"] for r in d["rows"]] == ["ik", "cpg"] and d["rows"][1]["ok"] == 1


def test_trials_interleave_the_gaits_and_only_the_simulator_gets_seeds(tmp_path):
    sim = plan_trials(ExperimentSpec(gaits=("ik", "cpg"), trials=2, backend="sim", out=tmp_path))
    assert [(p.gait, p.trial, p.seed) for p in sim] == [("ik", 1, 1), ("cpg", 1, 1), ("ik", 2, 2), ("cpg", 2, 2)]
    assert sim[0].files.video == tmp_path / "ik-1.avi" and sim[3].files.log == tmp_path / "cpg-2.mcap"
    fake = plan_trials(ExperimentSpec(gaits=("ik",), trials=1, backend="fake", out=tmp_path))
    assert fake[0].seed is None
    assert ExperimentSpec(backend="sim", fast=True, gaits=("ik", "cpg"), trials=10).workers() == min(os.cpu_count() or 1, 20)
    assert ExperimentSpec(backend="fake", trials=10).workers() == 1  # real time: one run at a time
    assert ExperimentSpec(backend="sim", fast=True, jobs=8, gaits=("ik",), trials=3).workers() == 3


def test_a_trial_reads_back_from_the_json(tmp_path):
    result = trial("ik", 1)
    result.files = plan_trials(ExperimentSpec(gaits=("ik",), trials=1, backend="fake", out=tmp_path))[0].files
    result.walk = (1.0, 3.0)
    again = TrialResult.from_dict(json.loads(json.dumps(result.to_dict())))
    assert again == result


# ---------------------------------------------------------------------------------------------
# On the fake robot


def test_two_gaits_on_the_fake_robot_give_the_table_the_json_and_the_figures(tmp_path, small_camera):
    out = tmp_path / "exp"
    # --jobs 2: the parallel path the simulator takes (spawned workers, each run in its main thread).
    result = hexbot("experiment", "--backend", "fake", "--gaits", "ik,cpg", "--trials", "2", "--duration", "2",
                    "--camera", str(small_camera), "--out", str(out), "--jobs", "2")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0].startswith("Table 1 on the fake backend: 2 trials of 2 s per gait")
    for gait in ("ik", "cpg"):
        row = next(line for line in lines if line.startswith(f"{gait} "))
        assert "2/0/0" in row
    assert sum(line.lstrip().startswith("paper") for line in lines) == 2
    assert len([line for line in result.stderr.splitlines() if line.startswith("[")]) == 4  # a line per trial

    report = json.loads((out / "experiment.json").read_text())
    assert sorted((t["gait"], t["trial"]) for t in report["trials"]) == [("cpg", 1), ("cpg", 2), ("ik", 1), ("ik", 2)]
    for t in report["trials"]:
        assert t["status"] == "ok", t
        assert t["velocity"] == pytest.approx(t["truth_velocity"], rel=0.02)  # the camera agrees with the truth
        assert t["velocity"] > 0.05 and t["detection_rate"] > 0.9
        assert t["acc_z_var"] > 0 and t["pitch_var"] > 0 and t["roll_var"] > 0
        for kind in ("log", "report", "track", "video", "truth"):
            assert Path(t["files"][kind]).is_file(), kind
    assert {r["gait"] for r in report["table"]["rows"]} == {"ik", "cpg"}
    assert report["spec"]["trials"] == 2 and report["stopped"] is None
    for figure in ("paths.png", "speed.png", "imu.png"):
        assert (out / figure).stat().st_size > 10_000
        assert f"figure: {out / figure}" in result.stdout


def test_a_trial_that_ends_on_a_fault_shows_in_the_table(tmp_path, small_camera):
    # Servo 7 goes silent 4 s after its emulator started: in the walk (it starts ~2 s in). Not sooner: on a
    # loaded machine the run may take seconds to read its first pose, and a servo silent by then refuses the
    # run before it starts, which stops the experiment with a one-line error instead (exit code 2).
    result = hexbot("experiment", "--backend", "fake", "--gaits", "ik", "--trials", "1", "--duration", "4",
                    "--camera", str(small_camera), "--out", str(tmp_path / "exp"), "--fault", "silent:7@4",
                    "--no-plots")
    assert result.returncode == 1, result.stderr  # a trial failed: the experiment says so to a script
    assert "Traceback" not in result.stderr
    row = next(line for line in result.stdout.splitlines() if line.startswith("ik "))
    assert "1/0/1" in row and " - " in row  # the failed trial gives the table no figure
    assert "ik 1: failed:" in result.stdout and "servo 7" in result.stdout
    assert "[1/1] ik 1: failed" in result.stderr


@pytest.mark.parametrize("args, text", [
    (("--gaits", "ik,walk"), "unknown gait 'walk'"),
    (("--trials", "0"), "--trials 0: at least 1"),
    (("--backend", "fake", "--port", "/dev/null"), "--port and --imu-port name the real robot's devices"),
    (("--backend", "fake", "--tag-id", "3"), "need --backend hardware"),
    (("--backend", "hardware", "--port", "/dev/null"), "--backend hardware needs the camera"),
    (("--backend", "hardware", "--port", "/dev/null", "--camera-source", "0", "--tag-id", "0"), "needs --camera, --tag-size"),
    (("--backend", "hardware", "--port", "/dev/null", "--jobs", "2", "--camera-source", "0", "--camera", "c.yaml",
      "--tag-id", "0", "--tag-size", "0.08"), "its trials run one at a time"),
])
def test_bad_options_are_one_line_errors(tmp_path, args, text):
    assert_one_line_error(hexbot("experiment", "--out", str(tmp_path / "exp"), "--trials", "1", "--duration", "1",
                                 "--no-plots", *args), text)


# ---------------------------------------------------------------------------------------------
# On the "hardware": the emulators on ptys, a video file as the camera, the operator's answers on stdin


def test_the_walks_frames_are_those_between_its_start_and_end_however_late_the_end_is_told():
    import queue
    import types

    from hexbot.experiment.hardware import WalkFrames

    control = queue.Queue()
    frames = [types.SimpleNamespace(index=i, timestamp=0.1 * i) for i in range(40)]

    def source():
        for frame in frames:
            if frame.index == 5:
                control.put(("walk", 0.45))
            if frame.index == 30:  # the end, noted at 2.05 s, reaches the camera's process 0.9 s late
                control.put(("end", 2.05))
            yield frame

    walk = WalkFrames(source(), control, on_first_frame=lambda: None, hold=1.0)
    taken = [f.index for f in walk]
    assert taken == list(range(5, 21))  # 0.5 .. 2.0 s, nothing after the end
    assert walk.stats.frames == 16 and walk.stats.dropped == 0


def test_a_hardware_experiment_tracks_the_camera_live_over_the_walk_and_asks_the_operator(tmp_path):
    from hexbot.fakes.process import EmulatorProcess
    from hexbot.vision.synthetic import StraightLine, SyntheticCamera, TagOnRobot

    calibration = CameraCalibration.ideal(800, 450, 625.0, "rehearsal")
    camera = tmp_path / "camera.yaml"
    calibration.save(camera)
    video = tmp_path / "walk.avi"
    # A tag moving at 0.1 m/s for the whole recording: whatever part of it the walk covers, 0.1 m/s.
    SyntheticCamera(calibration, StraightLine(start=(-0.5, 0.0), speed=0.1), fps=30, duration=9,
                    tag=TagOnRobot(height=0.12)).write_video(video, "FFV1")
    out = tmp_path / "exp"
    with EmulatorProcess("servos", BESIDE_A_RUN) as servos, EmulatorProcess("imu", BESIDE_A_RUN) as imu:
        result = hexbot("experiment", "--backend", "hardware", "--port", servos.device, "--imu-port", imu.device,
                        "--gaits", "ik", "--trials", "2", "--duration", "2", "--camera-source", str(video),
                        "--camera", str(camera), "--tag-id", "0", "--tag-size", "0.08", "--tag-height", "0.12",
                        "--out", str(out), "--no-plots", input="\nq\n")  # go for trial 1, then end it
    assert result.returncode == 0, result.stderr
    assert result.stderr.count("put the robot at the start for ik trial") == 2
    assert "ended early: the operator ended the experiment before ik 2 (1 of 2 trials ran)" in result.stdout
    row = next(line for line in result.stdout.splitlines() if line.startswith("ik "))
    assert "1/0/0" in row

    (t,) = json.loads((out / "experiment.json").read_text())["trials"]
    assert t["status"] == "ok" and t["velocity"] == pytest.approx(0.1, rel=0.02)
    assert t["acc_z_var"] is not None  # the IMU on --imu-port
    # The tracker saw the walk phase only: its frames lie between the walk's start and end
    # (CLOCK_MONOTONIC, both), and cover it.
    start, end = t["walk"]
    assert end - start == pytest.approx(2.0, abs=0.2)
    with open(t["files"]["track"]) as f:
        times = [float(line.split(",")[0]) for line in f.readlines()[1:]]
    assert start <= times[0] < start + 0.1 and end - 0.1 < times[-1] <= end


# ---------------------------------------------------------------------------------------------
# On the simulated robot


def test_the_simulated_robot_runs_the_protocol_against_the_simulators_truth(tmp_path):
    camera = tmp_path / "sim_small.yaml"  # the simulator's default view (40 deg vertical), smaller
    CameraCalibration.ideal(960, 540, 270 / math.tan(math.radians(20)), "small").save(camera)
    out = tmp_path / "exp"
    result = hexbot("experiment", "--backend", "sim", "--fast", "--gaits", "ik,cpg", "--trials", "1", "--duration", "2",
                    "--camera", str(camera), "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("Table 1 on the sim backend, simulated clock")
    assert "the MuJoCo trunk's own motion" in result.stdout
    report = json.loads((out / "experiment.json").read_text())
    for t in report["trials"]:
        assert t["status"] == "ok", t
        truth = t["sim"]["truth"]
        assert t["truth_velocity"] == truth["velocity_mps"] and truth["falls"] == 0
        assert t["velocity"] == pytest.approx(truth["velocity_mps"], rel=0.02)
        assert t["imu_samples"] >= 200
    for figure in ("paths.png", "speed.png", "imu.png"):
        assert (out / figure).stat().st_size > 10_000
