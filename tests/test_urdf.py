"""The robot as URDF: read back by an independent parser (yourdfpy), its feet are where
hexbot.kinematics puts them, its joints are the robot file's, its links weigh what the
simulator's bodies weigh, and the servos' calibration does not change it."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pytest

from hexbot.cli import main
from hexbot.kinematics import body_fk
from hexbot.links import TRUNK, foot_mark
from hexbot.robot import load_robot, parse_robot
from hexbot.urdf import robot_urdf

ROBOT_FILE = Path(__file__).resolve().parents[1] / "calibration" / "phantomx.toml"
ROBOT = load_robot(ROBOT_FILE)
POSES = 1000
FK_TOLERANCE = 1e-6  # m


def parsed(robot=ROBOT):
    return read_urdf(robot_urdf(robot))


def read_urdf(text: str):
    """The URDF as yourdfpy reads it. Imported here, not with the module: it brings trimesh, a
    second of the collection of every pytest-xdist worker, which collects every file."""
    yourdfpy = pytest.importorskip("yourdfpy")
    return yourdfpy.URDF.load(io.StringIO(text), load_meshes=False, build_collision_scene_graph=False,
                              load_collision_meshes=False)


def test_every_foot_is_where_the_kinematics_put_it_in_random_poses():
    urdf = parsed()
    rng = np.random.default_rng(26)
    lower = np.array([j.lower for j in ROBOT.joints])
    upper = np.array([j.upper for j in ROBOT.joints])
    worst = 0.0
    for _ in range(POSES):
        angles = rng.uniform(lower, upper)
        urdf.update_cfg(dict(zip(ROBOT.joint_names, angles)))
        feet = body_fk(ROBOT, angles)
        for leg, foot in zip(ROBOT.legs, feet):
            tip = urdf.get_transform(frame_to=foot_mark(leg.name), frame_from=TRUNK)[:3, 3]
            worst = max(worst, float(np.linalg.norm(tip - foot)))
    print(f"worst foot error over {POSES} poses: {worst:.3g} m")
    assert worst < FK_TOLERANCE


def test_joints_are_the_robot_files_with_its_limits():
    urdf = parsed()
    assert urdf.actuated_joint_names == list(ROBOT.joint_names)
    for joint in ROBOT.joints:
        parsed_joint = urdf.joint_map[joint.name]
        assert parsed_joint.type == "revolute"
        assert parsed_joint.child == joint.name
        assert (parsed_joint.limit.lower, parsed_joint.limit.upper) == (joint.lower, joint.upper)
        assert parsed_joint.limit.velocity == ROBOT.max_joint_speed
    assert {foot_mark(leg.name) for leg in ROBOT.legs} | {"imu", TRUNK} <= set(urdf.link_map)


def test_links_weigh_what_the_simulators_bodies_weigh():
    mujoco = pytest.importorskip("mujoco")
    from hexbot.sim.model import build_model

    model = build_model(ROBOT)
    urdf = parsed()
    total = 0.0
    for name, link in urdf.link_map.items():
        if link.inertial is None:
            continue  # a mark: the IMU, a foot tip
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        assert body >= 0, name
        rotation = np.zeros(9)
        mujoco.mju_quat2Mat(rotation, model.body_iquat[body])
        rotation = rotation.reshape(3, 3)
        expected = rotation @ np.diag(model.body_inertia[body]) @ rotation.T
        assert link.inertial.mass == pytest.approx(model.body_mass[body], abs=1e-12)
        assert link.inertial.origin[:3, 3] == pytest.approx(model.body_ipos[body], abs=1e-12)
        assert link.inertial.inertia == pytest.approx(expected, abs=1e-12)
        total += link.inertial.mass
    assert total == pytest.approx(ROBOT.mass.total(len(ROBOT.legs)))


def test_the_servos_calibration_does_not_change_the_urdf():
    """A URDF joint angle is hexbot's joint angle: mirrored servos and horn offsets live between it
    and the servo, not in the robot's shape."""
    import tomllib

    data = tomllib.loads(ROBOT_FILE.read_text())
    for leg in data["joints"].values():
        for joint in leg.values():
            joint["direction"] = -joint["direction"]
            joint["offset_deg"] = math.copysign(10.0, -joint["offset_deg"] or 1.0)
    recalibrated = parse_robot(data, ROBOT.source)
    assert recalibrated.joints != ROBOT.joints
    assert robot_urdf(recalibrated) == robot_urdf(ROBOT)


def test_a_robot_without_masses_has_a_urdf_without_inertias(tmp_path, capsys):
    text = ROBOT_FILE.read_text()
    start = text.index("[mass]")
    path = tmp_path / "light.toml"
    path.write_text(text[:start] + text[text.index("[[legs]]", start):])
    assert main(["urdf", "--robot", str(path)]) == 0
    out, err = capsys.readouterr()
    assert "no [mass] section" in err
    urdf = read_urdf(out)
    assert all(link.inertial is None for link in urdf.link_map.values())
    assert urdf.actuated_joint_names == list(ROBOT.joint_names)


def test_urdf_command_writes_the_file(tmp_path, capsys):
    out = tmp_path / "robot.urdf"
    assert main(["urdf", "--robot", str(ROBOT_FILE), "--out", str(out)]) == 0
    assert out.read_text() == robot_urdf(ROBOT)
    assert str(out) in capsys.readouterr().out
