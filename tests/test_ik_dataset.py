"""The CPG training set recorded from the IK gait: size, normalization, smoothing, undoing it."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from hexbot.errors import HexbotError
from hexbot.gaits import play
from hexbot.gaits.ik import TRIPODS, IkGait
from hexbot.robot import load_robot
from hexbot.training.ik_dataset import IkDataset, Recording, record_ik

ROBOT = load_robot()


def test_five_cycles_at_2350_points_downsampled_by_three(dataset):
    assert dataset.signals.shape == (784, 18)  # samples 0, 3, ..., 2349
    assert dataset.sample_dt == pytest.approx(3 * 4.7 / 2350)
    assert dataset.samples_per_period == pytest.approx(0.94 / 0.006)
    assert dataset.joint_names == ROBOT.joint_names


def test_signals_are_normalized_per_joint(dataset):
    assert dataset.signals.min() >= 0.0 and dataset.signals.max() <= 1.0
    # Smoothing rounds the extremes off only a little: every joint still spans most of [0, 1].
    spans = dataset.signals.max(axis=0) - dataset.signals.min(axis=0)
    assert np.all(spans > 0.9)


def test_undoing_the_normalization_gives_the_gait_angles(dataset):
    gait = IkGait(ROBOT)
    expected = play(gait, gait.default_command, dataset.sample_dt, dataset.signals.shape[0])
    recovered = dataset.to_angles(dataset.signals)
    error = np.abs(recovered - expected)
    # The Gaussian (12 ms) only rounds the corners of the gait: a small error on average.
    assert np.mean(error) < 0.01
    assert np.max(error) < 0.05
    np.testing.assert_allclose(dataset.lower, expected.min(axis=0), atol=1e-9)


def test_smoothing_wraps_around_because_the_recording_is_periodic(dataset):
    raw, smooth = record_ik(ROBOT, recording=Recording(sigma=0.0)), dataset
    # Wrap-around smoothing treats the first sample like any other: no edge artefact there.
    start_error = np.abs(smooth.signals[0] - raw.signals[0]).max()
    middle_error = np.abs(smooth.signals[392] - raw.signals[392]).max()
    assert start_error < 3 * middle_error + 0.01


def test_the_two_tripods_are_in_antiphase(dataset):
    names = [leg.name for leg in ROBOT.legs]
    coxa = {name: dataset.signals[:, 3 * names.index(name)] for name in names}
    half = int(round(dataset.samples_per_period / 2))
    a, b = TRIPODS[0][0], TRIPODS[1][1]  # front_left vs middle_left
    # Half a period later, a leg of one tripod does what the other tripod did (mirrored legs
    # differ in sign conventions, so compare legs on the same side).
    shifted = np.roll(coxa[a], half)
    assert np.corrcoef(shifted[half:], coxa[b][half:])[0, 1] > 0.95


def test_save_and_load_round_trip(dataset, tmp_path):
    path = tmp_path / "ik.npz"
    dataset.save(path)
    loaded = IkDataset.load(path)
    np.testing.assert_array_equal(loaded.signals, dataset.signals)
    assert loaded.joint_names == dataset.joint_names
    assert loaded.gait == dataset.gait and loaded.recording == dataset.recording


def test_a_file_that_is_not_a_dataset_is_refused(tmp_path):
    with pytest.raises(HexbotError, match="no such dataset file"):
        IkDataset.load(tmp_path / "absent.npz")
    bad = tmp_path / "bad.npz"
    np.savez(bad, something=np.zeros(3))
    with pytest.raises(HexbotError, match="not a hexbot IK dataset"):
        IkDataset.load(bad)


def test_record_ik_command_writes_the_file_without_torch(tmp_path):
    out = tmp_path / "ik.npz"
    code = ("import sys; from hexbot.cli import main; rc = main(sys.argv[1:]); "
            "assert 'torch' not in sys.modules; sys.exit(rc)")
    result = subprocess.run([sys.executable, "-c", code, "record-ik", "--out", str(out)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "784 samples of 18 joints" in result.stdout
    assert IkDataset.load(out).signals.shape == (784, 18)
