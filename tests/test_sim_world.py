"""The simulated robot: its model matches the kinematics, its servos behave as AX-12As, it stands,
falls limp, feels gravity on its IMU, and repeats itself for the same seed and commands."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hexbot.errors import HexbotError, RobotFileError
from hexbot.kinematics import body_fk
from hexbot.robot import load_robot

mujoco = pytest.importorskip("mujoco")

from hexbot.sim.model import TAG_ABOVE_BODY, build_model  # noqa: E402

ROBOT_FILE = Path(__file__).resolve().parents[1] / "calibration" / "phantomx.toml"
ROBOT = load_robot(ROBOT_FILE)
TEXT = ROBOT_FILE.read_text()


def mass_section_removed() -> str:
    start = TEXT.index("[mass]")
    end = TEXT.index("[[legs]]", start)
    return TEXT[:start] + TEXT[end:]


# --- the robot file's [mass] section -----------------------------------------------------------


def test_shipped_robot_weighs_about_two_kilograms_with_its_servos():
    mass = ROBOT.mass
    assert mass.servo == pytest.approx(0.0546)
    assert 1.7 < mass.total(len(ROBOT.legs)) < 2.3
    # The model carries all of it: nothing lost or counted twice on the way to MuJoCo.
    assert build_model(ROBOT).body_subtreemass[1] == pytest.approx(mass.total(6))


def test_robot_file_without_mass_loads_but_cannot_be_simulated(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text(mass_section_removed())
    robot = load_robot(path)
    assert robot.mass is None and robot.joint_names == ROBOT.joint_names
    with pytest.raises(HexbotError) as err:
        build_model(robot)
    message = str(err.value)
    assert message.startswith(f"{path}:") and "[mass]" in message and "\n" not in message


@pytest.mark.parametrize("old, new, key", [
    ("tibia = 0.030", "tibia = -0.030", "mass.tibia"),
    ("servo = 0.0546", "servo = \"light\"", "mass.servo"),
    ("trunk = 0.60", "", "mass.trunk"),
    ("coxa = 0.015", "coxa = 0.015\nbattery = 0.2", "mass.battery"),
])
def test_broken_mass_field_is_named_with_file_and_key(tmp_path, old, new, key):
    start = TEXT.index("[mass]")
    path = tmp_path / "robot.toml"
    path.write_text(TEXT[:start] + TEXT[start:].replace(old, new, 1))
    with pytest.raises(RobotFileError) as err:
        load_robot(path)
    assert str(err.value).startswith(f"{path}: {key}:") and "\n" not in str(err.value)


# --- the model ----------------------------------------------------------------------------------


def test_model_feet_are_where_the_kinematics_put_them():
    model = build_model(ROBOT)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(1)
    lower, upper = (np.array([getattr(j, side) for j in ROBOT.joints]) for side in ("lower", "upper"))
    for _ in range(20):
        angles = rng.uniform(lower, upper)
        data.qpos[:7] = [0.3, -0.2, 0.5, 1.0, 0.0, 0.0, 0.0]
        for joint, angle in zip(ROBOT.joints, angles):
            data.qpos[model.jnt_qposadr[model.joint(joint.name).id]] = angle
        mujoco.mj_kinematics(model, data)
        feet = np.array([data.site(f"{leg.name}.foot").xpos for leg in ROBOT.legs]) - data.body("trunk").xpos
        np.testing.assert_allclose(feet, body_fk(ROBOT, angles), atol=1e-9)


def test_model_carries_the_tag_on_the_top_plate_and_renders_720p():
    model = build_model(ROBOT)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    tag = model.geom("tag")
    assert tag.bodyid[0] == model.body("trunk").id
    assert tag.pos[2] + tag.size[2] == pytest.approx(TAG_ABOVE_BODY)
    assert model.vis.global_.offwidth >= 1280 and model.vis.global_.offheight >= 720
    assert model.opt.timestep == pytest.approx(0.002)
