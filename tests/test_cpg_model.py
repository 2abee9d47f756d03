"""The exported CPG file: its step contract, bit-identical reloading, refusals, and the gait."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from hexbot.command import STAND, Command, CommandLimits
from hexbot.errors import HexbotError
from hexbot.gaits import make_gait
from hexbot.gaits.cpg import TARGET_OMEGA, random_init
from hexbot.gaits.cpg_command import SteerableStep
from hexbot.gaits.cpg_model import CpgPolicy, CpgGait, Version2, export_cpg, load_cpg
from hexbot.gaits.ik import IkGait
from hexbot.robot import load_robot
from hexbot.training.steering import CommandPathway
from process_helpers import after_robot_line

ROBOT = load_robot()
LOWER = np.linspace(-1.0, 0.0, 18)
UPPER = LOWER + 0.5
LIMITS = IkGait(ROBOT).limits.nominal()
SCALE = LIMITS.twist_scale
VERSION_2 = Path(__file__).with_name("data") / "cpg_v2.pt"  # the model hexbot shipped before steering
WALK = torch.tensor([[0.1, -0.05, 0.2]])


def policy(joint_names=ROBOT.joint_names, units=18, warmup=470, steerable=True):
    net = random_init(1, units, torch.Generator().manual_seed(3), n_out=len(joint_names),
                      target_omega=TARGET_OMEGA)
    if steerable:
        pathway = CommandPathway(net, 2, torch.full((len(joint_names),), 0.5))
        pathway.w_out.normal_(0.0, 0.3, generator=torch.Generator().manual_seed(5))
        step, command = pathway.freeze(), {"command_scale": SCALE, "command_limits": LIMITS}
        step.tonic_gain.normal_(0.0, 0.3, generator=torch.Generator().manual_seed(4))  # a file may carry gains
    else:
        step, command = SteerableStep.fixed(net), {}
    return CpgPolicy(step, list(joint_names), LOWER[:len(joint_names)], UPPER[:len(joint_names)],
                     period=0.94, warmup_steps=warmup, training_report={"note": "random, untrained"}, **command)


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cpg") / "cpg.pt"
    export_cpg(policy(), path)
    return path


def test_exported_file_keeps_the_step_contract(model_file):
    model = torch.jit.load(str(model_file))  # torch alone, no hexbot code needed
    assert model.format == "hexbot-cpg" and model.version == 3
    assert list(model.joint_names) == list(ROBOT.joint_names)
    assert list(model.command_axes) == ["vx", "vy", "wz"]
    assert CommandLimits.from_json(model.command_limits) == LIMITS
    assert model.steps_per_second == pytest.approx(500.0)  # 470 steps per 0.94 s period
    state = model.initial_state()
    assert state.shape == (1, 76)  # 18 units of 4 variables, the drive (3) and the gate
    next_state, angles = model(state, WALK)
    assert next_state.shape == (1, 76) and angles.shape == (1, 18)
    assert "random, untrained" in model.training_report
    with torch.no_grad():  # one call of ten steps (a 50 Hz tick) = ten calls of one, bit for bit
        tick_state, tick_angles = model(state, WALK, 10)
        for _ in range(10):
            state, angles = model(state, WALK)
    assert torch.equal(tick_state, state) and torch.equal(tick_angles, angles)


def test_angles_undo_the_normalization_and_the_command_scale(model_file):
    model = load_cpg(model_file, ROBOT)
    original = policy()
    state = original.initial_state()
    _, y = original.step(state, WALK / torch.tensor([SCALE]), 600)
    _, angles = model(state, WALK, 600)
    np.testing.assert_allclose(angles[0].numpy(), LOWER + y[0].detach().numpy() * (UPPER - LOWER), rtol=1e-6)


def test_a_fresh_process_gives_bit_identical_outputs(model_file, tmp_path):
    model = torch.jit.load(str(model_file))
    state = model.initial_state()
    outputs = []
    with torch.no_grad():
        for _ in range(1000):
            state, angles = model(state, WALK)
            outputs.append(angles)
    here = torch.cat(outputs).numpy()
    out = tmp_path / "angles.npy"
    code = (
        "import sys, numpy as np, torch\n"
        "m = torch.jit.load(sys.argv[1]); s = m.initial_state(); a = []\n"
        "c = torch.tensor([[0.1, -0.05, 0.2]])\n"
        "with torch.no_grad():\n"
        "    for _ in range(1000):\n"
        "        s, y = m(s, c); a.append(y)\n"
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


def test_the_gait_steps_the_model_in_real_time_under_the_command_clipped_to_its_limits(model_file):
    model = load_cpg(model_file, ROBOT)
    gait = CpgGait(model, ROBOT, Command(vx=0.17))
    assert gait.limits == LIMITS
    assert gait.default_command == LIMITS.clip(Command(vx=0.17))[0]  # beyond the range: clipped
    default = torch.tensor([[gait.default_command.vx, 0.0, 0.0]])
    # Reference: the warm-up at the default command, then one Euler step per 2 ms of gait time.
    state = model.initial_state()
    with torch.no_grad():
        for _ in range(470):
            state, angles = model(state, default)
        np.testing.assert_array_equal(gait.start(gait.default_command), angles[0].double().numpy())
        np.testing.assert_array_equal(gait.step(0.0, gait.default_command), angles[0].double().numpy())
        turn = Command(vx=0.05, wz=0.3, height=0.01)  # the pose is held at the nominal one
        for _ in range(10):  # one 50 Hz tick
            state, angles = model(state, torch.tensor([[0.05, 0.0, 0.3]]))
        np.testing.assert_array_equal(gait.step(0.02, turn), angles[0].double().numpy())
        far = Command(vx=-1.0)  # beyond the limits: scaled down to them
        clipped = LIMITS.clip(far)[0]
        for _ in range(10):
            state, angles = model(state, torch.tensor([[clipped.vx, 0.0, 0.0]]))
        np.testing.assert_array_equal(gait.step(0.02, far), angles[0].double().numpy())
    assert gait.joint_names == ROBOT.joint_names and gait.period == pytest.approx(0.94)


def test_a_stop_command_settles_the_robot_on_the_standing_pose_with_the_network_running(model_file):
    model = load_cpg(model_file, ROBOT)
    gait = CpgGait(model, ROBOT, Command(vx=0.1))
    stand = LOWER + 0.5 * (UPPER - LOWER)  # the policy's standing pose, 0.5 on every joint
    walking = [gait.step(0.02, Command(vx=0.1)) for _ in range(50)]
    assert np.ptp(walking, axis=0).max() > 0.01
    poses = [gait.step(0.02, STAND) for _ in range(100)]  # 2 s: the drive and the gate run down
    np.testing.assert_allclose(poses[-1], stand, rtol=0, atol=1e-6)
    state = gait._state[0]
    assert float(state[-1]) == 0.0 and np.ptp([p for p in poses[-10:]], axis=0).max() < 1e-6


def test_a_version_2_file_still_loads_and_walks_the_gait_it_learned():
    model = load_cpg(VERSION_2, ROBOT)
    assert isinstance(model, Version2) and model.version == 2
    raw = torch.jit.load(str(VERSION_2))
    gait = CpgGait(model, ROBOT, Command(vx=0.15))
    assert gait.limits is None
    state = raw.initial_state()
    with torch.no_grad():
        state, angles = raw(state, 470 * 5)  # its warm-up
        np.testing.assert_array_equal(gait.start(Command(vy=0.1)), angles[0].double().numpy())
        state, angles = raw(state, 10)
    np.testing.assert_array_equal(gait.step(0.02, Command(vx=-0.1, wz=0.3)), angles[0].double().numpy())


def test_a_model_that_takes_no_command_walks_its_gait_whatever_it_is_given(tmp_path):
    path = tmp_path / "fixed.pt"
    export_cpg(policy(steerable=False), path)
    model = load_cpg(path, ROBOT)
    assert model.command_limits == ""
    one, two = CpgGait(model, ROBOT, Command(vx=0.15)), CpgGait(model, ROBOT, Command(vx=0.15))
    assert one.limits is None
    for _ in range(20):
        np.testing.assert_array_equal(one.step(0.02, STAND), two.step(0.02, Command(vx=-0.1, wz=0.5)))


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
    assert after_robot_line(result.stderr) == [f"hexbot: {path}: not a hexbot CPG model (it has no hexbot-cpg metadata)"]


def test_the_cpg_gait_runs_the_shipped_model_without_model():
    gait = make_gait("cpg", ROBOT)  # no model: the one that ships (hexbot/gaits/cpg_default.pt)
    gait.start(gait.default_command)
    angles = gait.step(0.02, gait.default_command)
    assert angles.shape == (18,) and np.isfinite(angles).all()
    assert gait.period == pytest.approx(0.94)


def test_the_shipped_model_follows_the_command_through_its_readout_alone_as_the_readme_says():
    # The README and docs/cpg.md say the tonic pathway is unused by the shipped model (its training
    # kept the least-squares readout, the gains at zero): retrain, and this says what to update.
    import json

    model = torch.jit.load(str(Path(__file__).parents[1] / "hexbot" / "gaits" / "cpg_default.pt"))
    assert not model.step.tonic_gain.any()
    command = next(p for p in json.loads(model.training_report)["phases"] if p["name"] == "command")
    assert command["notes"]["kept"] == "least_squares"
    assert model.step.w_out.shape[0] > 1  # a readout polynomial in the command (degree 2), not one matrix


def test_hexbot_run_steers_a_cpg_model_by_a_script_and_says_what_of_it_the_model_cannot_follow(model_file, tmp_path):
    script = tmp_path / "walk.toml"
    script.write_text("[[step]]\nvx = 0.05\nheight = 0.01\nseconds = 0.5\n[[step]]\nwz = 0.3\nseconds = 0.5\n")
    report_path = tmp_path / "r.json"
    result = subprocess.run([sys.executable, "-m", "hexbot", "run", "--gait", "cpg", "--model", str(model_file),
                             "--backend", "fake", "--script", str(script), "--report", str(report_path)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "height +10 mm is outside [+0, +0] mm" in result.stderr  # the CPG walks at its own pose only
    import json

    report = json.loads(report_path.read_text())
    assert report["gait"] == "cpg" and report["ended"] == "completed" and report["torque_off"] is True
