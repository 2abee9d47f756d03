"""The exported CPG file: its step contract, bit-identical reloading, refusals, and the gait."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from hexbot.command import STAND, Command
from hexbot.errors import HexbotError
from hexbot.gaits import make_gait
from hexbot.gaits.cpg import TARGET_OMEGA, random_init
from hexbot.gaits.cpg_model import CpgPolicy, CpgGait, export_cpg, load_cpg
from hexbot.robot import load_robot

ROBOT = load_robot()
LOWER = np.linspace(-1.0, 0.0, 18)
UPPER = LOWER + 0.5


def policy(joint_names=ROBOT.joint_names, units=18, warmup=470):
    net = random_init(1, units, torch.Generator().manual_seed(3), n_out=len(joint_names),
                      target_omega=TARGET_OMEGA)
    return CpgPolicy(net.freeze(0), list(joint_names), LOWER[:len(joint_names)], UPPER[:len(joint_names)],
                     period=0.94, warmup_steps=warmup, training_report={"note": "random, untrained"})


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cpg") / "cpg.pt"
    export_cpg(policy(), path)
    return path


def test_exported_file_keeps_the_step_contract(model_file):
    model = torch.jit.load(str(model_file))  # torch alone, no hexbot code needed
    assert model.format == "hexbot-cpg" and model.version == 2
    assert list(model.joint_names) == list(ROBOT.joint_names)
    assert model.steps_per_second == pytest.approx(500.0)  # 470 steps per 0.94 s period
    state = model.initial_state()
    assert state.shape == (1, 72)
    next_state, angles = model(state)
    assert next_state.shape == (1, 72) and angles.shape == (1, 18)
    assert "random, untrained" in model.training_report
    with torch.no_grad():  # one call of ten steps (a 50 Hz tick) = ten calls of one, bit for bit
        tick_state, tick_angles = model(state, 10)
        for _ in range(10):
            state, angles = model(state)
    assert torch.equal(tick_state, state) and torch.equal(tick_angles, angles)


def test_angles_undo_the_normalization(model_file):
    model = load_cpg(model_file, ROBOT)
    original = policy()
    state = original.initial_state()
    _, y = original.step(state)
    _, angles = model(state)
    np.testing.assert_allclose(angles[0].numpy(), LOWER + y[0].detach().numpy() * (UPPER - LOWER), rtol=1e-6)


def test_a_fresh_process_gives_bit_identical_outputs(model_file, tmp_path):
    model = torch.jit.load(str(model_file))
    state = model.initial_state()
    outputs = []
    with torch.no_grad():
        for _ in range(1000):
            state, angles = model(state)
            outputs.append(angles)
    here = torch.cat(outputs).numpy()
    out = tmp_path / "angles.npy"
    code = (
        "import sys, numpy as np, torch\n"
        "m = torch.jit.load(sys.argv[1]); s = m.initial_state(); a = []\n"
        "with torch.no_grad():\n"
        "    for _ in range(1000):\n"
        "        s, y = m(s); a.append(y)\n"
        "np.save(sys.argv[2], torch.cat(a).numpy())\n"
    )
    subprocess.run([sys.executable, "-c", code, str(model_file), str(out)], check=True, timeout=120)
    assert np.array_equal(np.load(out), here)


def test_a_random_torchscript_module_is_refused(tmp_path):
    path = tmp_path / "other.pt"
    torch.jit.script(torch.nn.Linear(4, 18)).save(str(path))
    with pytest.raises(HexbotError, match=r"not a hexbot CPG model \(it has no hexbot-cpg metadata\)"):
        load_cpg(path, ROBOT)


def test_a_truncated_file_is_refused(model_file, tmp_path):
    path = tmp_path / "truncated.pt"
    path.write_bytes(model_file.read_bytes()[:2000])
    with pytest.raises(HexbotError, match=r"not a TorchScript file") as error:
        load_cpg(path, ROBOT)
    assert "\n" not in str(error.value)


def test_a_model_for_other_joints_is_refused(tmp_path):
    path = tmp_path / "twelve.pt"
    export_cpg(policy(joint_names=ROBOT.joint_names[:12], units=12), path)
    with pytest.raises(HexbotError, match=r"drives 12 joints .* has 18"):
        load_cpg(path, ROBOT)
    swapped = list(ROBOT.joint_names)
    swapped[0], swapped[1] = swapped[1], swapped[0]
    export_cpg(policy(joint_names=swapped), path)
    with pytest.raises(HexbotError, match=r"in another order or naming"):
        load_cpg(path, ROBOT)


def test_a_missing_file_is_refused(tmp_path):
    with pytest.raises(HexbotError, match=r"no such CPG model file"):
        make_gait("cpg", ROBOT, model=tmp_path / "absent.pt")


def test_the_gait_steps_the_model_in_real_time(model_file):
    model = load_cpg(model_file, ROBOT)
    gait = CpgGait(model, ROBOT, Command(vx=0.17))
    # Reference: the warm-up, then one Euler step per 2 ms of gait time.
    state = model.initial_state()
    with torch.no_grad():
        for _ in range(470):
            state, angles = model(state)
        np.testing.assert_array_equal(gait.start(STAND), angles[0].double().numpy())
        np.testing.assert_array_equal(gait.step(0.0, STAND), angles[0].double().numpy())  # no time passes
        for _ in range(10):  # one 50 Hz tick
            state, angles = model(state)
    # The command is not followed: the network walks what it learned.
    np.testing.assert_array_equal(gait.step(0.02, Command(vx=-0.1, wz=0.3)), angles[0].double().numpy())
    assert gait.limits is None
    assert gait.joint_names == ROBOT.joint_names and gait.period == pytest.approx(0.94)


def test_hexbot_run_drives_the_fake_robot_with_a_cpg_model(model_file, tmp_path):
    report_path = tmp_path / "r.json"
    result = subprocess.run([sys.executable, "-m", "hexbot", "run", "--gait", "cpg", "--model", str(model_file),
                             "--backend", "fake", "--duration", "2", "--report", str(report_path)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    import json

    report = json.loads(report_path.read_text())
    assert report["gait"] == "cpg" and report["ended"] == "completed" and report["torque_off"] is True
    # 2 s at 50 Hz: 100 ticks, less any deadline a loaded machine skipped.
    assert report["ticks"] <= 100 and report["ticks"] + report["missed_deadlines"] >= 100


def test_a_model_that_is_not_a_cpg_is_refused_before_torque(tmp_path):
    path = tmp_path / "other.pt"
    torch.jit.script(torch.nn.Linear(4, 18)).save(str(path))
    result = subprocess.run([sys.executable, "-m", "hexbot", "run", "--gait", "cpg", "--model", str(path),
                             "--backend", "fake"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [f"hexbot: {path}: not a hexbot CPG model (it has no hexbot-cpg metadata)"]


def test_the_cpg_gait_runs_the_shipped_model_without_model():
    gait = make_gait("cpg", ROBOT)  # no model: the one that ships (hexbot/gaits/cpg_default.pt)
    gait.start(gait.default_command)
    angles = gait.step(0.02, gait.default_command)
    assert angles.shape == (18,) and np.isfinite(angles).all()
    assert gait.period == pytest.approx(0.94)
