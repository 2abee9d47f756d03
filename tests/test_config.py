"""The user's configuration (hexbot.config and `hexbot config`): where it is, read, written with its
comments kept, overridden by the command line, refused in one line when malformed; and the first
line of every command that loads a robot file, naming it and where it came from."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from process_helpers import after_robot_line

from hexbot import cli
from hexbot.config import Config, config_path, edit_config, load_config
from hexbot.errors import ConfigError
from hexbot.robot import default_robot_path, load_robot


def calibrated(folder: Path) -> Path:
    """A robot file of the user's own: the shipped one with the first offset changed."""
    path = folder / "mine.toml"
    path.write_text(default_robot_path().read_text().replace("offset_deg = 0.0", "offset_deg = 3.5", 1))
    return path


def test_the_file_is_hexbot_config_else_under_xdg_config_home_else_under_the_home(tmp_path, monkeypatch):
    monkeypatch.setenv("HEXBOT_CONFIG", str(tmp_path / "elsewhere.toml"))
    assert config_path() == tmp_path / "elsewhere.toml"
    monkeypatch.delenv("HEXBOT_CONFIG")
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    assert config_path() == tmp_path / "xdg" / "hexbot" / "config.toml"
    monkeypatch.setenv("XDG_CONFIG_HOME", "relative/dir")  # the XDG rule: a relative one is ignored
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert config_path() == tmp_path / "home" / ".config" / "hexbot" / "config.toml"


def test_no_file_is_the_empty_configuration():
    assert not config_path().exists()  # tests/conftest.py: never the developer's
    assert load_config() == Config()


def test_keys_written_are_read_back_and_the_rest_of_the_file_is_kept(tmp_path):
    path = config_path()
    path.parent.mkdir()
    path.write_text('# my robot\nport = "/dev/ttyACM0"  # the USB2AX\n')
    written = edit_config({"robot": str(tmp_path / "mine.toml"), "imu_port": "/dev/hexbot-imu"})
    assert written == load_config() == Config(robot=tmp_path / "mine.toml", port="/dev/ttyACM0",
                                              imu_port="/dev/hexbot-imu")
    text = path.read_text()
    assert text.startswith('# my robot\nport = "/dev/ttyACM0"  # the USB2AX\n')
    edit_config({"port": None})
    assert load_config() == Config(robot=tmp_path / "mine.toml", imu_port="/dev/hexbot-imu")
    assert "# my robot" in path.read_text()


def test_a_new_file_and_its_folder_are_made_with_a_header_saying_what_it_is():
    edit_config({"port": "/dev/ttyUSB0"})
    text = config_path().read_text()
    assert text.startswith("# hexbot's configuration") and text.endswith('port = "/dev/ttyUSB0"\n')


def test_a_relative_path_in_the_file_is_taken_from_the_file_s_folder():
    path = config_path()
    path.parent.mkdir()
    path.write_text('robot = "robots/mine.toml"\ncamera = "/abs/camera.yaml"\nport = "ttyUSB0"\n')
    assert load_config() == Config(robot=path.parent / "robots" / "mine.toml", camera=Path("/abs/camera.yaml"),
                                   port="ttyUSB0")  # a port is a name, never a path to rebase


@pytest.mark.parametrize("text, says", [
    ('robot = "a.toml\n', "not valid TOML"),
    ('robots = "a.toml"\n', "robots: unknown key; the configuration has robot, port, imu_port, camera_source, camera"),
    ("camera_source = 0\n", 'camera_source: must be a non-empty string in quotes, e.g. camera_source = "...", got 0'),
    ('port = ""\n', "port: must be a non-empty string"),
    ("[port]\ndevice = 'x'\n", "port: must be a non-empty string"),
])
def test_a_malformed_file_is_one_line_naming_the_file_and_the_key(capsys, text, says):
    path = config_path()
    path.parent.mkdir()
    path.write_text(text)
    with pytest.raises(ConfigError, match="^" + str(path) + ": "):
        load_config()
    assert cli.main(["scan", "--port", "/dev/hexbot-none"]) == 2  # every command reads it, and stops
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"hexbot: {path}: ") and says in err, err


def test_hexbot_config_sets_shows_and_unsets_and_says_where_it_wrote(tmp_path, capsys):
    mine, camera = calibrated(tmp_path), tmp_path / "camera.yaml"
    camera.write_text("image_width: 640\n")
    path = config_path()
    assert cli.main(["config", "--robot", str(mine), "--port", "/dev/hexbot-servos", "--imu-port", "/dev/ttyUSB1",
                     "--camera-source", "0", "--camera", str(camera)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[:3] == [f"wrote {path}", f"configuration {path} (HEXBOT_CONFIG)", f"  robot          {mine}"]
    assert load_config() == Config(mine, "/dev/hexbot-servos", "/dev/ttyUSB1", "0", camera)
    assert cli.main(["config", "--unset", "imu_port", "--unset", "camera"]) == 0
    assert load_config() == Config(mine, "/dev/hexbot-servos", camera_source="0")
    assert cli.main(["config"]) == 0  # shows it, writes nothing
    shown = capsys.readouterr().out.splitlines()
    assert shown[-3] == "  imu_port       (not set: /dev/hexbot-imu where the udev rule made it)"
    assert not any(line.startswith("wrote") for line in shown[-6:])


def test_hexbot_config_keeps_a_file_s_absolute_path_and_a_port_as_given(tmp_path, monkeypatch, capsys):
    calibrated(tmp_path)
    monkeypatch.chdir(tmp_path)
    assert cli.main(["config", "--robot", "mine.toml", "--port", "ttyACM0"]) == 0
    assert 'robot = "' + str(tmp_path / "mine.toml") + '"' in config_path().read_text()
    assert load_config().port == "ttyACM0"


@pytest.mark.parametrize("argv, says", [
    (["--robot", "missing.toml"], "missing.toml: no such robot description file"),
    (["--robot", str(default_robot_path())], "is the shipped nominal description"),
    (["--camera", "missing.yaml"], "--camera missing.yaml: no such file"),
    (["--port", "/dev/x", "--unset", "port"], "--port and --unset port: set it or remove it, not both"),
])
def test_hexbot_config_refuses_what_no_command_could_use_and_writes_nothing(capsys, argv, says):
    assert cli.main(["config", *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and says in err, err
    assert not config_path().exists()


# The first line: the robot file loaded, and where it came from.

def test_every_command_that_loads_a_robot_file_names_it_and_its_source_first(tmp_path, capsys):
    mine, other = calibrated(tmp_path), tmp_path / "other.toml"
    other.write_text(mine.read_text())
    nominal = (f"hexbot: robot file {default_robot_path()}: the shipped nominal robot, not a calibration of yours "
               f"(no --robot given, and no robot in {config_path()}: 'hexbot config --robot FILE')")
    for argv in (["scan"], ["servo", "setup"], ["calibrate", "--check"],
                 ["run", "--backend", "hardware", "--realtime", "off"]):  # no word on the scheduler between
        for given, configured, first in (
                (None, None, nominal),
                (None, mine, f"hexbot: robot file {mine} (from the configuration {config_path()})"),
                (other, mine, f"hexbot: robot file {other} (--robot)")):  # the command line wins
            edit_config({"robot": str(configured) if configured else None})
            robot = ["--robot", str(given)] if given else []
            assert cli.main([*argv, *robot, "--port", "/dev/hexbot-none"]) == 2  # no such port: the line came first
            err = capsys.readouterr().err.splitlines()
            assert err[0] == first and "/dev/hexbot-none" in err[1], (argv, err)


def test_the_shipped_file_named_by_hand_is_still_said_to_be_the_nominal_one(capsys):
    assert cli.main(["scan", "--robot", str(default_robot_path()), "--port", "/dev/hexbot-none"]) == 2
    assert capsys.readouterr().err.splitlines()[0] == (
        f"hexbot: robot file {default_robot_path()} (--robot): the shipped nominal robot, not a calibration of yours")


def test_a_fake_run_walks_the_configured_robot_file_and_names_it_first(tmp_path):
    """`hexbot config --robot FILE`, then a run without --robot: FILE is loaded, and said first."""
    mine = calibrated(tmp_path)
    hexbot = [sys.executable, "-m", "hexbot"]
    assert subprocess.run([*hexbot, "config", "--robot", str(mine)], capture_output=True, timeout=60).returncode == 0
    report = tmp_path / "run.json"
    # At the default --realtime try: at normal priority a fake robot's servos miss replies on a loaded machine.
    result = subprocess.run([*hexbot, "run", "--backend", "fake", "--duration", "0.5", "--report", str(report)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stderr.splitlines()[0] == f"hexbot: robot file {mine} (from the configuration {config_path()})"
    assert json.loads(report.read_text())["robot"] == str(mine)
    assert load_robot(mine).joints[0].offset != load_robot().joints[0].offset  # a calibration, not the nominal file


# Ports: the command line's, else the configuration's, else the one found (tests/test_adapters.py).

def test_a_hardware_run_with_no_port_and_none_found_says_why_in_one_line(capsys):
    assert cli.main(["run", "--backend", "hardware"]) == 2
    [line] = after_robot_line(capsys.readouterr().err)
    assert line.startswith("hexbot: no servo adapter found: no ") and "give --port" in line


def test_the_configured_ports_are_used_and_said_and_the_command_line_wins(capsys):
    edit_config({"port": "/dev/hexbot-configured", "imu_port": "/dev/hexbot-configured-imu"})
    assert cli.main(["scan"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[1] == f"hexbot: servo port /dev/hexbot-configured (from the configuration {config_path()})"
    assert "/dev/hexbot-configured" in err[2]  # what then failed to open
    assert cli.main(["scan", "--port", "/dev/hexbot-given"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and "/dev/hexbot-given" in err[1]  # the command line's port: nothing to tell
    assert cli.main(["imu", "--duration", "0"]) == 2
    err = capsys.readouterr().err.splitlines()  # hexbot imu loads the robot file for the MTi's mounting
    assert err[0].startswith("hexbot: robot file ")
    assert err[1] == f"hexbot: imu port /dev/hexbot-configured-imu (from the configuration {config_path()})"


def test_an_emulated_backend_never_takes_the_configured_ports(tmp_path, capsys, monkeypatch):
    """A fake run with ports configured walks the emulators, not the robot's devices."""
    edit_config({"port": "/dev/hexbot-configured", "imu_port": "/dev/hexbot-configured-imu"})
    seen = {}

    def run(spec, **kwargs):
        seen["spec"] = spec
        raise ConfigError("stopped here")

    monkeypatch.setattr("hexbot.assembly.run", run)
    assert cli.main(["run", "--backend", "fake"]) == 2
    assert seen["spec"].port is None and seen["spec"].imu_port is None
    assert "configured" not in capsys.readouterr().err


def test_the_doctor_shows_the_configuration_and_checks_a_broken_one_as_a_failure(tmp_path, capsys):
    mine = calibrated(tmp_path)
    edit_config({"robot": str(mine)})
    assert cli.main(["doctor", "--json"]) == 0
    first = json.loads(capsys.readouterr().out)["verdicts"][0]
    assert first == {"check": "configuration", "status": "ok", "found": f"{config_path()}: robot {mine}", "fix": None}
    config_path().write_text("robot = 3\n")
    assert cli.main(["doctor", "--json"]) == 1  # the rest is still checked, as if nothing were configured
    out, err = capsys.readouterr()
    first = json.loads(out)["verdicts"][0]
    assert first["status"] == "fail" and first["found"].startswith(f"{config_path()}: robot: must be a non-empty")
    assert err.startswith(f"hexbot: robot file {default_robot_path()}: the shipped nominal robot")
