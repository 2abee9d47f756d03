"""The exported CPG file: its step contract, bit-identical reloading, refusals, and the gait."""

from __future__ import annotations

import dataclasses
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
from hexbot.gaits.cpg_model import DEFAULT_MODEL, CpgGait, CpgPolicy, Version2, command_limits, export_cpg, load_cpg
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
VERSION_3 = Path(__file__).with_name("data") / "cpg_v3.pt"  # the one it shipped before version 4 (gains at zero)
WALK = torch.tensor([[0.1, -0.05, 0.2]])


def policy(joint_names=ROBOT.joint_names, units=18, warmup=470, steerable=True):
    net = random_init(1, units, torch.Generator().manual_seed(3), n_out=len(joint_names),
                      target_omega=TARGET_OMEGA)
    if steerable:
        pathway = CommandPathway.of_body(net, 2, torch.full((len(joint_names),), 0.5), lift_degree=1)
        pathway.w_out.normal_(0.0, 0.3, generator=torch.Generator().manual_seed(5))
        step, command = pathway.freeze(), {"command_scale": SCALE, "command_limits": LIMITS}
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
    assert model.format == "hexbot-cpg" and model.version == 5 and model.lifts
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


def test_a_file_is_saved_without_the_readout_its_step_kept(tmp_path):
    walked = policy()
    with torch.no_grad():
        state = walked.initial_state()
        for _ in range(60):  # 600 Euler steps: the drive and the gate settle in 470
            state, _ = walked(state, WALK, 10)
    assert torch.equal(walked.step.settled_held, state[:, -4:])
    export_cpg(walked, tmp_path / "walked.pt")
    saved = torch.jit.load(str(tmp_path / "walked.pt")).step
    assert torch.isnan(saved.settled_held).all() and torch.isnan(saved.settled_command).all()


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
    gait = CpgGait(model, ROBOT, Command(vx=0.15))
    assert gait.limits == LIMITS
    assert gait.default_command == Command(vx=0.15) and gait.cadence == 1.0  # within the stride limit
    assert CpgGait(model, ROBOT, Command(vx=1.0)).default_command == LIMITS.clip(Command(vx=1.0))[0]
    default = torch.tensor([[0.15, 0.0, 0.0]])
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
        # Beyond the limits: scaled down to them, then, beyond the stride limit, given to the
        # network on the stride limit, at a cadence that rises toward the one the twist needs.
        far = Command(vx=-1.0)
        clipped = LIMITS.clip(far)[0]
        k = LIMITS.cadence(clipped)
        assert k > 1.2 and LIMITS.one_cadence().load(Command(vx=clipped.vx / k)) == pytest.approx(1.0)
        cadence = 1.0 + 0.02 / 0.47  # after one tick: still 10 steps, the swings lifted 1 / cadence
        for _ in range(10):
            state, angles = model(state, torch.tensor([[clipped.vx / k, 0.0, 0.0, 1.0 / cadence]]))
        np.testing.assert_array_equal(gait.step(0.02, far), angles[0].double().numpy())
        assert gait.cadence == pytest.approx(cadence)
    assert gait.joint_names == ROBOT.joint_names and gait.period == pytest.approx(0.94 / gait.cadence)


def test_beyond_the_stride_limit_the_network_runs_faster_on_the_stride_limit(model_file):
    """At cadence k the network walks the stride limit with its swings lifted 1/k as high, k times
    as fast: the angles of the network under that command, k times as many Euler steps a second."""
    model = load_cpg(model_file, ROBOT)
    fast = CpgGait(model, ROBOT, Command(vx=0.1))
    top = LIMITS.clip(Command(vx=1.0))[0]
    k = LIMITS.cadence(top)
    assert k > 1.5
    for _ in range(50):  # the cadence reaches k within a stance
        fast.step(0.02, top)
    assert fast.cadence == k and fast.period == pytest.approx(0.94 / k)
    state, fast._time, fast._steps_done = fast._state.clone(), 0.0, 0
    on_the_stride_limit = torch.tensor([[top.vx / k, 0.0, 0.0, 1.0 / k]])
    # k is not a whole number of steps per tick: the network runs the steps k times the time holds.
    done, seconds = 0, 0.0
    with torch.no_grad():
        for _ in range(40):
            seconds += 0.01 * k
            steps = int(round(seconds * fast.steps_per_second)) - done
            state, angles = model(state, on_the_stride_limit, steps)
            done += steps
            np.testing.assert_array_equal(fast.step(0.01, top), angles[0].double().numpy())
    assert fast._steps_done == done == round(0.4 * k * fast.steps_per_second)
    # The lift share is what moves the swings: at the own one the network walks otherwise.
    _, own_lift = model(fast._state, on_the_stride_limit[:, :3], 0)
    assert float((own_lift[0].double() - torch.as_tensor(fast._angles)).abs().max()) > 1e-3


def test_a_robot_with_other_legs_is_refused_and_another_stride_gain_followed(model_file):
    model = load_cpg(model_file, ROBOT)
    slipping = dataclasses.replace(ROBOT, stride_gain=ROBOT.stride_gain * 1.1)
    gait = CpgGait(model, slipping, Command(vx=0.1))
    # Its stances are the same for a command 1.1 times slower: the network is given 1.1 times the twist.
    assert gait.limits.max_speed == pytest.approx(LIMITS.max_speed / 1.1, rel=1e-9)
    assert gait.cadence == 1.0 and gait._stride_command(Command(vx=0.1))[0, 0] == pytest.approx(0.11)
    shorter = dataclasses.replace(ROBOT, geometry=dataclasses.replace(ROBOT.geometry, tibia=ROBOT.geometry.tibia * 0.8))
    with pytest.raises(HexbotError, match="trained on legs that walk .* train a model for this robot"):
        CpgGait(model, shorter, Command(vx=0.1))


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


def test_a_version_3_file_still_loads_and_walks_with_the_step_it_was_saved_with():
    model = load_cpg(VERSION_3, ROBOT)
    assert model.version == 3 and model.step.tonic_gain.shape == (4, 36)  # its tonic pathway, in its own code
    raw = torch.jit.load(str(VERSION_3))
    gait = CpgGait(model, ROBOT, Command(vx=0.1))
    assert gait.limits == command_limits(raw)  # the robot's tripod's stride limit: it cannot lower its swings
    state = raw.initial_state()
    with torch.no_grad():
        state, angles = raw(state, torch.tensor([[0.1, 0.0, 0.0]]), int(raw.warmup_steps))
        np.testing.assert_array_equal(gait.start(Command(vx=0.1)), angles[0].double().numpy())
        state, angles = raw(state, torch.tensor([[0.05, 0.0, 0.3]]), 10)
    np.testing.assert_array_equal(gait.step(0.02, Command(vx=0.05, wz=0.3)), angles[0].double().numpy())


def test_the_shipped_model_walks_as_the_version_3_file_it_was_exported_from():
    """The shipped file is the trained network of tests/data/cpg_v3.pt written as version 4, then
    as version 5 with its lift terms, then re-saved with the step that keeps its settled readout
    (tools/cpg_upgrade.py): at its own lift the same joints but
    for rounding, under a command on the drive's grid (the fastest forward walk at the own
    cadence, five periods), and both on the standing pose after a stop."""
    old, new = torch.jit.load(str(VERSION_3)), torch.jit.load(str(DEFAULT_MODEL))
    assert new.version == 5 and new.lifts and torch.equal(new.lower, old.lower) and torch.equal(new.span, old.span)
    walk = torch.tensor([[float(old.command_scale[0, 0]), 0.0, 0.0]])
    states = [old.initial_state(), new.initial_state()]
    worst = 0.0
    with torch.no_grad():
        for _ in range(235):  # 50 Hz ticks
            (s_old, a_old), (s_new, a_new) = old(states[0], walk, 10), new(states[1], walk, 10)
            states, worst = [s_old, s_new], max(worst, float((a_old - a_new).abs().max()))
        (_, a_old), (_, a_new) = old(states[0], torch.zeros(1, 3), 1000), new(states[1], torch.zeros(1, 3), 1000)
    assert worst < 1e-4  # rad: the rounding of another order of sums, over 2350 Euler steps
    standing = new.lower + new.step.stand * new.span
    torch.testing.assert_close(a_new, standing, rtol=0, atol=1e-6)
    torch.testing.assert_close(a_old, standing, rtol=0, atol=1e-6)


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


def test_the_shipped_model_follows_the_command_through_its_readout_and_gate_alone_as_the_readme_says():
    # The README and docs/cpg.md say the command never reaches the shipped model's units, that the
    # version 4 file lost nothing of the version 3 one (its training kept the gains at zero), and
    # that the version 5 file lowers its swings through terms of its readout in the lift deficit.
    import json

    model = torch.jit.load(str(DEFAULT_MODEL))
    assert model.version == 5 and not hasattr(model.step, "tonic_gain")
    command = next(p for p in json.loads(model.training_report)["phases"] if p["name"] == "command")
    assert command["notes"]["kept"] == "least_squares" and command["notes"]["tonic_gain_largest"] == 0.0
    powers = model.step.powers
    assert model.lifts and powers.shape == (30, 4) and powers[:, 3].max() == 2  # degree 2 in the drive and the deficit
    assert model.step.w_out[powers[:, 3] > 0].abs().max() > 0.01  # the lift terms are used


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
