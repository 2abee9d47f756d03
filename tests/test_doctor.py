"""`hexbot doctor` against the emulators: the fake robot passes, each planted problem is named with
its fix and fails the command, and no check writes EEPROM or RAM or drives a servo."""

from __future__ import annotations

import copy
from dataclasses import replace
import gzip
import json
import os
import resource
import select
import shutil
import subprocess
import sys
import termios
import threading
import time
import tty
from pathlib import Path

import pytest

import hexbot
from hexbot.calibrate.eeprom import apply_setup, plan_setup
from hexbot.cli import main
from hexbot import realtime
from hexbot.doctor import realtime as rt
from hexbot.doctor.verdict import Status
from hexbot.drivers import dynamixel
from hexbot.drivers.dynamixel import Ax12Bus
from hexbot.drivers.serial_port import open_exclusive
from hexbot.errors import ServoTimeout
from hexbot.doctor import imu as doctor_imu
from hexbot.doctor import servos as doctor_servos
from hexbot.fakes.imu_emulator import Faults, ImuEmulator
from hexbot.imu.mount import ImuMount
from hexbot.imu.sample import DAY_TICKS, STANDARD_GRAVITY, ImuSample
from hexbot.fakes.process import EmulatorProcess
from hexbot.fakes.pty import PtyServer
from hexbot.fakes.servos.server import ServoEmulator
from hexbot.robot import load_robot
from hexbot.vision.intrinsics import CameraCalibration
from hexbot.vision.synthetic import SyntheticCamera, StraightLine

ROBOT = load_robot()
SHIPPED = Path(__file__).parents[1] / "calibration" / "phantomx.toml"  # this tree's, not the installed one
WIDTH, HEIGHT = 640, 480


def doctor(capsys, *args: str) -> tuple[int, dict[str, dict]]:
    """Run `hexbot doctor --json ARGS`: its exit code and its verdicts by check name."""
    code = main(["doctor", "--json", *args])
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] == (code == 0)
    return code, {v["check"]: v for v in report["verdicts"]}


def fails(verdicts: dict[str, dict]) -> list[str]:
    return [name for name, v in verdicts.items() if v["status"] == "fail"]


def set_up(emulator: ServoEmulator) -> None:
    """What a new robot gets from `hexbot servo setup`: the EEPROM settings the runtime expects."""
    with Ax12Bus(emulator.device) as bus:
        apply_setup(bus, plan_setup(bus, ROBOT))


def assert_nothing_written(emulator: ServoEmulator, before) -> None:
    """No EEPROM or RAM write landed and no servo was driven since `before` (a copy of the counts)."""
    assert emulator.counts.eeprom_writes == before.eeprom_writes
    assert emulator.counts.ram_writes == before.ram_writes
    assert emulator.counts.driven == before.driven


@pytest.fixture
def servos():
    """The fake robot's 18 servos, set up as the runtime expects."""
    with ServoEmulator(ROBOT.servo_ids) as emulator:
        set_up(emulator)
        yield emulator


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """A second of a 640x480 camera watching the robot's tag walk by."""
    folder = tmp_path_factory.mktemp("camera")
    path = folder / "walk.mkv"
    calibration = CameraCalibration.ideal(WIDTH, HEIGHT, 560.0)
    SyntheticCamera(calibration, StraightLine(start=(-0.1, 0.0)), duration=1.0).write_video(path)
    return path


def calibration_file(folder, width: int, height: int):
    path = folder / f"camera_{width}x{height}.yaml"
    CameraCalibration.ideal(width, height, 560.0 * width / WIDTH).save(path)
    return path


def test_the_fake_robot_passes_and_nothing_is_written(servos, video, tmp_path, capsys):
    before = copy.deepcopy(servos.counts)
    with ImuEmulator() as imu:
        camera = calibration_file(tmp_path, WIDTH, HEIGHT)
        code, verdicts = doctor(capsys, "--port", servos.device, "--imu-port", imu.device,
                                "--camera-source", str(video), "--camera", str(camera))
    assert code == 0, fails(verdicts)
    for check in ("servo ids", "return delay", "status return level", "angle limits", "supply voltage",
                  "temperatures", "imu baud rate", "imu identity", "imu sample rate", "camera calibration",
                  "tag seen"):
        assert verdicts[check]["status"] == "ok", verdicts[check]
    # The bus cycle is timed on this machine: a loaded one reads slower, and may warn, never fail.
    assert verdicts["bus cycle"]["status"] in ("ok", "warn"), verdicts["bus cycle"]
    assert "MTi-30" in verdicts["imu identity"]["found"]
    assert "tag 0" in verdicts["tag seen"]["found"]
    assert_nothing_written(servos, before)


def test_the_fake_robot_of_hexbot_emulate_passes_once_set_up(capsys):
    # The user's own path: `hexbot emulate servos` serves servos fresh from the factory.
    with EmulatorProcess("servos") as servos, EmulatorProcess("imu") as imu:
        code, verdicts = doctor(capsys, "--port", servos.device, "--imu-port", imu.device, "--no-strangers")
        assert code == 1 and fails(verdicts) == ["return delay"]
        assert main(["servo", "setup", "--port", servos.device, "--yes"]) == 0
        capsys.readouterr()
        code, verdicts = doctor(capsys, "--port", servos.device, "--imu-port", imu.device, "--no-strangers")
    assert code == 0, fails(verdicts)
    assert verdicts["angle limits"]["status"] == "ok"


def test_the_text_report_gives_each_fix_under_its_verdict(capsys):
    with ServoEmulator(ROBOT.servo_ids) as emulator:  # fresh from the factory: return delay 250
        code = main(["doctor", "--port", emulator.device, "--no-strangers"])
    lines = capsys.readouterr().out.splitlines()
    assert code == 1
    failed = next(i for i, line in enumerate(lines) if line.startswith("fail  return delay:"))
    assert "250 (500 us) on all 18 servos" in lines[failed]
    assert lines[failed + 1] == f"      fix: hexbot servo setup --port {emulator.device}"
    assert lines[-1] == "1 check failed"


def test_a_servo_with_the_factory_return_delay_is_named(servos, capsys):
    with Ax12Bus(servos.device) as bus:
        bus.write_register(3, "return_delay_time", 250)
    before = copy.deepcopy(servos.counts)
    code, verdicts = doctor(capsys, "--port", servos.device, "--no-strangers")
    assert code == 1 and fails(verdicts) == ["return delay"]
    assert "250 (500 us) on servo 3 (front_left.femur)" in verdicts["return delay"]["found"]
    assert verdicts["return delay"]["fix"] == f"hexbot servo setup --port {servos.device}"
    assert_nothing_written(servos, before)


def test_a_missing_servo_is_named(servos, capsys):
    servos.faults.silent.add(7)
    before = copy.deepcopy(servos.counts)
    code, verdicts = doctor(capsys, "--port", servos.device, "--no-strangers")
    assert code == 1 and fails(verdicts) == ["servo ids"]
    assert "no answer from servo 7 (rear_left.coxa)" in verdicts["servo ids"]["found"]
    assert "check the power and the cable of servo 7" in verdicts["servo ids"]["fix"]
    assert "17 AX-12A" in verdicts["servo models"]["found"]  # the others are still checked
    assert_nothing_written(servos, before)


def test_two_servos_on_one_id_are_named(servos, capsys):
    with Ax12Bus(servos.device) as bus:
        try:
            bus.write_register(4, "id", 3)  # servo 4 now answers to 3 as well
        except ServoTimeout:
            pass  # it answers the write under its new ID, which the driver does not take for the reply
    before = copy.deepcopy(servos.counts)
    code, verdicts = doctor(capsys, "--port", servos.device, "--no-strangers")
    assert code == 1 and "servo ids" in fails(verdicts)
    found = verdicts["servo ids"]["found"]
    assert "garbled answers (two servos on one ID) from servo 3 (front_left.femur)" in found
    assert "no answer from servo 4" in found
    assert verdicts["servo ids"]["fix"] == (f"connect only one of the servos answering to ID 3 and give it its own "
                                            f"ID: hexbot servo set-id --port {servos.device} 3 NEW")
    assert_nothing_written(servos, before)


def test_a_servo_with_a_wrong_id_is_found_and_its_renumbering_given(servos, capsys):
    with Ax12Bus(servos.device) as bus:
        try:
            bus.write_register(7, "id", 30)
        except ServoTimeout:
            pass
    code, verdicts = doctor(capsys, "--port", servos.device)
    assert code == 1
    assert "answer at ID 30" in verdicts["servo ids"]["found"]
    assert verdicts["servo ids"]["fix"] == f"hexbot servo set-id --port {servos.device} 30 7"


class Relay(PtyServer):
    """A pseudo-terminal in front of an emulator's, passing bytes both ways through `to_device`
    and `to_host`: what a cable or an adapter between them does to the bytes."""

    label = "relay"

    def __init__(self, device: str):
        super().__init__()
        self.target = device

    def to_device(self, data: bytes) -> bytes:
        return data

    def to_host(self, data: bytes) -> tuple[bytes, float]:
        """The bytes the host gets, and how long the adapter holds them (s)."""
        return data, 0.0

    def _on_start(self) -> None:
        self._device = os.open(self.target, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self._device)

    def _serve(self) -> None:
        held: list[tuple[float, bytes]] = []  # (due, bytes) on their way to the host, in order
        while True:
            wait = max(0.0, held[0][0] - time.monotonic()) if held else None
            ready, _, _ = select.select([self._master, self._device, self._wake_read], [], [], wait)
            if self._wake_read in ready:
                os.close(self._device)
                return
            if self._master in ready:
                _write(self._device, self.to_device(_read(self._master)))
            if self._device in ready:
                data, hold = self.to_host(_read(self._device))
                held.append((time.monotonic() + hold, data))
            while held and held[0][0] <= time.monotonic():
                _write(self._master, held.pop(0)[1])


class LineAtBaudrate(Relay):
    """A serial line to a device that runs at `baudrate`: bytes pass when the host has set its
    port to that rate; at any other rate the device hears nothing it can decode and the host
    reads garbage, as two UARTs at different rates do. (A pseudo-terminal alone carries bytes at
    any rate; its far end sees the rate the host set, in its termios.)"""

    def __init__(self, device: str, baudrate: int):
        super().__init__(device)
        self.speed = getattr(termios, f"B{baudrate}")

    def _matched(self) -> bool:
        return termios.tcgetattr(self._master)[4] == self.speed  # the host side's output speed

    def to_device(self, data: bytes) -> bytes:
        return data if self._matched() else b""

    def to_host(self, data: bytes) -> tuple[bytes, float]:
        return (data if self._matched() else bytes(b ^ 0x5A for b in data)), 0.0


class HoldingAdapter(Relay):
    """A USB-serial adapter whose latency timer holds every reply `hold` seconds (an FTDI chip
    sends a few bytes only when its timer runs out)."""

    def __init__(self, device: str, hold: float):
        super().__init__(device)
        self.hold = hold

    def to_host(self, data: bytes) -> tuple[bytes, float]:
        return data, self.hold


def _read(fd: int) -> bytes:
    try:
        return os.read(fd, 4096)
    except BlockingIOError:
        return b""


def _write(fd: int, data: bytes) -> None:
    if not data:
        return
    try:
        os.write(fd, data)
    except BlockingIOError:
        pass  # nobody reads: lost, as on a wire


HELD = 0.016  # s: an FTDI adapter's factory latency timer


@pytest.fixture
def patient_doctor(monkeypatch):
    """The doctor's bus waiting longer than its own 40 ms behind the test's held replies. That wait
    has room for a real adapter's 16 ms; here a held reply comes through two threads of this process
    (the emulator's, the adapter's), which a loaded machine stalls for longer than that room, and
    what a test checks is how the doctor tells held replies, not how busy the machine is."""
    assert doctor_servos.REPLY_TIMEOUT >= 2 * HELD  # a reply held 16 ms comes in time, with room
    monkeypatch.setattr(doctor_servos, "REPLY_TIMEOUT", 0.25)


def test_an_adapter_that_holds_replies_16_ms_is_slow_not_missing_servos(servos, patient_doctor, capsys):
    before = copy.deepcopy(servos.counts)
    with HoldingAdapter(servos.device, hold=HELD) as adapter:
        code, verdicts = doctor(capsys, "--port", adapter.device, "--no-strangers")
    assert code == 0, fails(verdicts)  # every servo found, every setting read right
    cycle = verdicts["bus cycle"]
    assert cycle["status"] == "warn" and "the adapter holds each reply" in cycle["found"]
    assert cycle["fix"].startswith("sudo tools/install_udev_rule.sh")
    assert_nothing_written(servos, before)


def test_reads_held_16_ms_are_put_down_to_the_adapter_even_with_the_factory_return_delay(patient_doctor, capsys):
    # 500 us of return delay cannot make a read take 16 ms: the fix is the adapter's timer.
    with ServoEmulator(ROBOT.servo_ids, adapter_latency=HELD) as factory_fresh:
        code, verdicts = doctor(capsys, "--port", factory_fresh.device, "--no-strangers")
    assert code == 1 and fails(verdicts) == ["return delay"]
    cycle = verdicts["bus cycle"]
    assert cycle["status"] == "warn" and "the adapter holds each reply" in cycle["found"]
    assert cycle["fix"].startswith("sudo tools/install_udev_rule.sh")


def test_an_imu_at_another_baud_rate_is_found_and_its_rate_given(capsys):
    with ImuEmulator(baudrate=921_600) as imu, LineAtBaudrate(imu.device, 921_600) as line:
        code, verdicts = doctor(capsys, "--imu-port", line.device)
        assert code == 1 and fails(verdicts) == ["imu baud rate"]
        assert "no answer at 115200 baud; the MTi answers at 921600 baud" in verdicts["imu baud rate"]["found"]
        assert verdicts["imu baud rate"]["fix"].startswith("pass --imu-baudrate 921600")
        assert verdicts["imu identity"]["status"] == "ok"  # found at its rate, it is checked all the same

        code, verdicts = doctor(capsys, "--imu-port", line.device, "--imu-baudrate", "921600")
        assert code == 0, fails(verdicts)


def test_an_imu_that_never_answers_is_told_which_rates_were_tried(capsys):
    with ServoEmulator([1]) as silent:  # a serial port with no MTi behind it
        silent.faults.silent.add(1)
        code, verdicts = doctor(capsys, "--imu-port", silent.device)
    assert code == 1
    assert "nor at 921600, 460800" in verdicts["imu baud rate"]["found"]
    assert verdicts["imu identity, imu configuration, imu sample rate, imu mounting"]["status"] == "skip"


@pytest.fixture
def short_window(monkeypatch):
    """A third of a second of stream is plenty for the rate and for gravity, and keeps these fast."""
    monkeypatch.setattr(doctor_imu, "SAMPLE_WINDOW", 0.3)


def test_the_sample_rate_is_measured_across_the_device_clocks_daily_wrap(capsys, short_window):
    # SampleTimeFine wraps at 864,000,000 ticks (a day), not at 2^32: a span taken modulo 2^32
    # read 0.0 Hz here and blamed the baud rate. The clock starts 0.1 s before the wrap.
    with ImuEmulator(measuring=False, start_ticks=DAY_TICKS - 1000) as imu:
        code, verdicts = doctor(capsys, "--imu-port", imu.device)
        assert imu.stats.samples > 10  # the window ran past the wrap
    rate = verdicts["imu sample rate"]
    assert code == 0 and rate["status"] == "ok", rate
    assert rate["found"].startswith("100.0 Hz measured")


def test_samples_lost_to_corrupted_frames_are_put_down_to_the_wiring_not_the_baud_rate(capsys, short_window):
    with ImuEmulator(faults=Faults(bit_flip=0.3), seed=3) as imu:
        code, verdicts = doctor(capsys, "--imu-port", imu.device)
    rate = verdicts["imu sample rate"]
    assert rate["status"] == "warn" and "corrupted frames thrown away" in rate["found"], rate
    assert rate["found"].startswith("100.0 Hz")  # the lost ones were sent: the rate is the device's
    assert "cable" in rate["fix"] and "baud" not in rate["fix"]


def test_samples_lost_with_every_frame_intact_are_put_down_to_the_rate_and_the_baud_rate(capsys, short_window):
    with ImuEmulator(faults=Faults(drop=0.3), seed=3) as imu:
        code, verdicts = doctor(capsys, "--imu-port", imu.device)
    rate = verdicts["imu sample rate"]
    assert rate["status"] == "warn" and "with every frame that arrived intact" in rate["found"], rate
    assert "--imu-baudrate" in rate["fix"]


def robot_with_imu(tmp_path, rpy: str):
    path = tmp_path / "robot.toml"
    path.write_text(SHIPPED.read_text().replace("rotation_rpy_deg = [0, 0, 0]", f"rotation_rpy_deg = {rpy}", 1))
    return path


@pytest.mark.parametrize("mounted, named, rpy", [
    ((180, 0, 90), "upside down (sensor x forward, z down)", "[180, 0, 0]"),  # the turn about z: unseen
    ((-90, 0, 0), "on its side (sensor x forward, z left)", "[-90, 0, 0]"),
])
def test_an_mti_mounted_otherwise_than_the_robot_file_says_is_named(capsys, short_window, mounted, named, rpy):
    with ImuEmulator(mount=ImuMount.from_rpy_deg(mounted)) as imu:
        code, verdicts = doctor(capsys, "--imu-port", imu.device)
    mounting = verdicts["imu mounting"]
    assert code == 1 and fails(verdicts) == ["imu mounting"]
    assert mounting["found"].endswith(f"the MTi looks mounted {named}")
    assert f"set [imu] rotation_rpy_deg = {rpy}" in mounting["fix"]


def test_an_mti_mounted_as_the_robot_file_says_passes_and_a_turn_about_the_vertical_is_said_unseen(
        capsys, short_window, tmp_path):
    with ImuEmulator(mount=ImuMount.from_rpy_deg((180, 0, 90))) as imu:
        code, verdicts = doctor(capsys, "--imu-port", imu.device, "--robot", str(robot_with_imu(tmp_path, "[180, 0, 90]")))
    mounting = verdicts["imu mounting"]
    assert code == 0 and mounting["status"] == "ok", mounting
    assert "0.0 deg from its -z axis" in mounting["found"] and "not seen by gravity" in mounting["found"]


def test_a_tilted_mounting_warns_and_gives_the_angles_that_say_it():
    robot = load_robot(SHIPPED)
    truth = ImuMount.from_rpy_deg((12, 0, 0))
    at_rest = [ImuSample(time=k / 100, acceleration=tuple(STANDARD_GRAVITY * c for c in truth.up_in_sensor()))
               for k in range(10)]
    verdict = doctor_imu.check_mounting(doctor_imu.Stream(at_rest, 0, 0, {}), robot)
    assert verdict.status is Status.WARN and "12.0 deg from its +z axis" in verdict.found
    assert "rotation_rpy_deg = [12, 0, 0]" in verdict.fix
    shaken = [replace(s, acceleration=(0.0, 3.0 * (k % 2), STANDARD_GRAVITY)) for k, s in enumerate(at_rest)]
    verdict = doctor_imu.check_mounting(doctor_imu.Stream(shaken, 0, 0, {}), robot)
    assert verdict.status is Status.WARN and "the reading moved" in verdict.found


def test_a_camera_file_for_another_resolution_is_named(video, tmp_path, capsys):
    wrong = calibration_file(tmp_path, 1280, 720)
    code, verdicts = doctor(capsys, "--camera-source", str(video), "--camera", str(wrong))
    assert code == 1 and fails(verdicts) == ["camera calibration"]
    assert "is for 1280x720 frames, the camera gives 640x480" in verdicts["camera calibration"]["found"]
    assert f"hexbot calibrate-camera --source {video} --out {wrong}" in verdicts["camera calibration"]["fix"]


def test_a_slow_latency_timer_is_a_warning_with_the_udev_rule_as_fix(servos, tmp_path, monkeypatch, capsys):
    adapter = tmp_path / os.path.basename(os.path.realpath(servos.device))
    adapter.mkdir()
    (adapter / "latency_timer").write_text("16\n")
    monkeypatch.setattr(dynamixel, "USB_SERIAL_DEVICES", tmp_path)  # where Linux lists USB-serial adapters
    code, verdicts = doctor(capsys, "--port", servos.device, "--no-strangers")
    assert code == 0
    latency = verdicts["adapter latency timer"]
    assert latency["status"] == "warn" and latency["found"].startswith("16 ms")
    assert latency["fix"].startswith("sudo tools/install_udev_rule.sh")


def test_a_port_in_use_fails_and_skips_what_needs_it(servos, capsys):
    before = copy.deepcopy(servos.counts)
    held = open_exclusive(servos.device, 1_000_000)
    try:
        code, verdicts = doctor(capsys, "--port", servos.device)
    finally:
        held.close()
    assert code == 1 and fails(verdicts) == ["servo port free"]
    assert verdicts["servo port free"]["fix"] == f"close it (find it with: fuser -v {servos.device})"
    assert "servo ids" in next(name for name, v in verdicts.items() if v["status"] == "skip")
    assert_nothing_written(servos, before)


def test_a_port_that_does_not_exist_fails(capsys, tmp_path):
    code, verdicts = doctor(capsys, "--port", str(tmp_path / "ttyUSB9"))
    assert code == 1 and fails(verdicts) == ["servo port"]
    assert "ls -l /dev/serial/by-id/" in verdicts["servo port"]["fix"]


def test_with_no_device_the_computer_is_checked_and_the_devices_skipped(capsys):
    code, verdicts = doctor(capsys)
    assert code == 0  # the computer's checks warn at worst: a run walks without what they look for
    assert list(verdicts)[:5] == ["configuration", *rt.CHECKS]  # what the configuration names, then the computer
    assert [verdicts[name]["status"] for name in ("servo bus", "imu", "camera")] == ["skip"] * 3
    assert verdicts["servo bus"]["found"].startswith("no servo adapter found")  # none plugged in (tests/conftest.py)
    assert main(["doctor"]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == (
        "nothing failed: no device was checked (give --port, --imu-port or --camera-source, or name them once with "
        "'hexbot config')")


# The computer's checks (hexbot.doctor.realtime), fed the values of machines other than this one.

MiB = 1 << 20
UNLIMITED = resource.RLIM_INFINITY
ROOT_CAPS = 1 << realtime.CAP_SYS_NICE | 1 << realtime.CAP_IPC_LOCK


def privileges(uid=1000, caps=0, rtprio=(0, 0), memlock=(8 * MiB, 8 * MiB)) -> rt.Privileges:
    return realtime.Privileges(uid, caps, rtprio, memlock)


def test_the_effective_capabilities_are_read_from_the_status_file():
    status = "Name:\tpython\nCapInh:\t0000000000000000\nCapEff:\t0000000000804000\nCapBnd:\t000001ffffffffff\n"
    caps = realtime.effective_capabilities(status)
    assert privileges(caps=caps).has(realtime.CAP_SYS_NICE) and privileges(caps=caps).has(realtime.CAP_IPC_LOCK)
    assert realtime.effective_capabilities("Name:\tpython\n") == 0


def test_root_is_granted_the_priority_by_cap_sys_nice():
    verdict = rt.check_realtime_priority(privileges(uid=0, caps=ROOT_CAPS), refused=None)
    assert verdict.status is Status.OK
    assert verdict.found == ("SCHED_FIFO priority 50 granted on a test thread, allowed by CAP_SYS_NICE (root has it); "
                             "RLIMIT_RTPRIO 0 (hard 0)")


def test_a_user_in_the_realtime_group_is_granted_the_priority_by_the_limit():
    verdict = rt.check_realtime_priority(privileges(rtprio=(98, 98)), refused=None)
    assert verdict.status is Status.OK and verdict.found.endswith("allowed by RLIMIT_RTPRIO 98 (hard 98)")


def test_an_ordinary_user_is_warned_with_the_realtime_group_as_fix():
    verdict = rt.check_realtime_priority(privileges(), refused="Operation not permitted")
    assert verdict.status is Status.WARN  # --realtime try walks without it
    assert verdict.found.startswith("SCHED_FIFO priority 50 refused (Operation not permitted): this user has no "
                                    "CAP_SYS_NICE and RLIMIT_RTPRIO 0 (hard 0);")
    assert "walks at normal priority" in verdict.found and "--realtime require refuses to start" in verdict.found
    assert verdict.fix == rt.GRANT_FIX
    for step in ("sudo groupadd realtime", "sudo usermod -aG realtime $USER", "@realtime - rtprio 98",
                 "@realtime - memlock unlimited", "/etc/security/limits.d/99-realtime.conf", "log out and in again"):
        assert step in verdict.fix


def test_a_limit_below_the_priority_names_the_priority_it_allows():
    verdict = rt.check_realtime_priority(privileges(rtprio=(20, 20)), refused="Operation not permitted")
    assert verdict.status is Status.WARN and "--rt-priority 20 would be granted" in verdict.found


def test_a_soft_limit_below_a_hard_one_that_allows_it_is_raised_in_the_shell():
    verdict = rt.check_realtime_priority(privileges(rtprio=(0, 98)), refused="Operation not permitted")
    assert verdict.status is Status.WARN and verdict.fix == "ulimit -r 98 in the shell that starts hexbot"


def test_root_without_cap_sys_nice_is_told_the_container_flags():
    verdict = rt.check_realtime_priority(privileges(uid=0), refused="Operation not permitted")
    assert "root without CAP_SYS_NICE" in verdict.found
    assert verdict.fix.startswith("start the container with --cap-add=sys_nice --ulimit rtprio=99 --ulimit memlock=-1")


def test_a_refusal_the_privileges_do_not_explain_is_put_down_to_something_else():
    verdict = rt.check_realtime_priority(privileges(rtprio=(98, 98)), refused="Operation not permitted")
    assert verdict.status is Status.WARN
    assert "although RLIMIT_RTPRIO 98 (hard 98) allows it" in verdict.found and "control group" in verdict.found


@pytest.mark.parametrize("given, status, found, fix", [
    (privileges(memlock=(UNLIMITED, UNLIMITED)), Status.OK, "RLIMIT_MEMLOCK unlimited (hard unlimited): a run may "
     "lock all its memory", None),
    (privileges(uid=0, caps=ROOT_CAPS), Status.OK, "CAP_IPC_LOCK (root has it), beyond RLIMIT_MEMLOCK 8 MiB (hard 8 "
     "MiB): a run may lock all its memory", None),
    (privileges(), Status.WARN, "RLIMIT_MEMLOCK 8 MiB (hard 8 MiB): a run of the IK gait locked up to 370 MiB, of the "
     "CPG 818 MiB (measured: docs/hardware.md), and a locked run that grew past a finite limit would fail mid-walk, "
     "so a run's memory stays unlocked", rt.GRANT_FIX),
    (privileges(memlock=(8 * MiB, UNLIMITED)), Status.WARN, "RLIMIT_MEMLOCK 8 MiB (hard unlimited)",
     "ulimit -l unlimited in the shell that starts hexbot"),
    (privileges(memlock=(4096 * MiB, 4096 * MiB)), Status.WARN, "RLIMIT_MEMLOCK 4096 MiB (hard 4096 MiB): a run of",
     rt.GRANT_FIX),  # room for a run's memory as it starts, not for what it may grow to
    (privileges(uid=0, memlock=(64 * 1024, 64 * 1024)), Status.WARN, "RLIMIT_MEMLOCK 64 KiB (hard 64 KiB)",
     rt.CONTAINER_FIX),
])
def test_locked_memory(given, status, found, fix):
    verdict = rt.check_locked_memory(given)
    assert verdict.status is status and verdict.found.startswith(found), verdict.found
    assert verdict.fix == fix


def kernel(version="#1 SMP PREEMPT_DYNAMIC Tue Jan  1 00:00:00 UTC 2025", realtime=None, modes=None,
           command_line="root=/dev/sda1 ro quiet", built=None) -> rt.Kernel:
    return rt.Kernel(version, realtime, modes, command_line, built, "/boot/config-6.8.0" if built else None)


@pytest.mark.parametrize("given, status, found", [
    (kernel("#1 SMP PREEMPT_RT Debian 6.1.0", realtime="1"), Status.OK,
     "a PREEMPT_RT kernel (/sys/kernel/realtime is 1)"),
    (kernel("#1 SMP PREEMPT_RT Debian 6.1.0"), Status.OK, "a PREEMPT_RT kernel (uname -v: #1 SMP PREEMPT_RT"),
    (kernel(modes="none voluntary (full) lazy"), Status.OK, "PREEMPT_DYNAMIC kernel in preemption mode full "
     "(/sys/kernel/debug/sched/preempt: none voluntary (full) lazy)"),
    (kernel(modes="none voluntary full (lazy)"), Status.OK, "PREEMPT_DYNAMIC kernel in preemption mode lazy, which "
     "preempts for a real-time thread at once"),
    (kernel(modes="none (voluntary) full"), Status.WARN, "PREEMPT_DYNAMIC kernel in preemption mode voluntary"),
    (kernel(modes="(none) voluntary full"), Status.WARN, "PREEMPT_DYNAMIC kernel in preemption mode none"),
    (kernel(command_line="quiet preempt=none"), Status.WARN, "PREEMPT_DYNAMIC kernel in preemption mode none "
     "(preempt=none on the kernel command line)"),
    (kernel(command_line="quiet preempt=full"), Status.OK, "PREEMPT_DYNAMIC kernel in preemption mode full "
     "(preempt=full on the kernel command line)"),
    (kernel(built="voluntary"), Status.WARN, "PREEMPT_DYNAMIC kernel in preemption mode voluntary (its build default, "
     "in /boot/config-6.8.0)"),
    (kernel(), Status.WARN, "PREEMPT_DYNAMIC kernel, its preemption mode not known"),
    (kernel("#1 SMP PREEMPT Fri Mar 1 2024"), Status.OK, "kernel in preemption mode full"),
    (kernel("#1 SMP Debian 6.1.0", built="voluntary"), Status.WARN, "kernel in preemption mode voluntary"),
    (kernel("#1 SMP Debian 6.1.0"), Status.WARN, "kernel in preemption mode voluntary or none"),
])
def test_kernel_preemption(given, status, found):
    verdict = rt.check_kernel_preemption(given)
    assert verdict.status is status and verdict.found.startswith(found), verdict.found
    if status is Status.WARN:
        dynamic = "PREEMPT_DYNAMIC" in given.version
        assert verdict.fix == (rt.PREEMPT_FULL_FIX if dynamic else rt.PREEMPT_RT_FIX)
        assert "wakes later under heavy I/O" in verdict.found


def test_the_kernel_files_are_read_from_the_paths_given(tmp_path):
    (tmp_path / "realtime").write_text("1\n")
    (tmp_path / "preempt").write_text("none voluntary (full) lazy\n")
    (tmp_path / "cmdline").write_text("BOOT_IMAGE=/vmlinuz preempt=full\n")
    (tmp_path / "config.gz").write_bytes(gzip.compress(b"CONFIG_PREEMPT_BUILD=y\n# CONFIG_PREEMPT_NONE is not set\n"
                                                       b"CONFIG_PREEMPT_VOLUNTARY=y\nCONFIG_PREEMPT_DYNAMIC=y\n"))
    (tmp_path / "config").write_text("CONFIG_PREEMPT=y\n")
    found = rt.read_kernel(tmp_path / "realtime", tmp_path / "preempt", tmp_path / "cmdline",
                           (tmp_path / "missing.gz", tmp_path / "config.gz", tmp_path / "config"))
    assert (found.realtime, found.modes, found.command_line) == ("1", "none voluntary (full) lazy",
                                                                  "BOOT_IMAGE=/vmlinuz preempt=full")
    assert (found.built, found.built_from) == ("voluntary", str(tmp_path / "config.gz"))  # the first readable one
    nothing = rt.read_kernel(tmp_path / "no", tmp_path / "no", tmp_path / "no", (tmp_path / "no",))
    assert (nothing.realtime, nothing.modes, nothing.command_line, nothing.built) == (None, None, "", None)


@pytest.mark.parametrize("throttling, release, status, found", [
    ((950_000, 1_000_000), "6.8.0-45-generic", Status.OK, "sched_rt_runtime_us 950000, sched_rt_period_us 1000000: a "
     "runaway real-time thread leaves 5 % of each CPU to everything else"),
    ((-1, 1_000_000), "6.8.0-45-generic", Status.WARN, "sched_rt_runtime_us -1, sched_rt_period_us 1000000: real-time "
     "throttling is off"),
    ((1_000_000, 1_000_000), "5.15.0-91-generic", Status.WARN, "sched_rt_runtime_us 1000000, sched_rt_period_us "
     "1000000: real-time throttling is off"),
    ((0, 1_000_000), "6.1.0-18-amd64", Status.WARN, "sched_rt_runtime_us 0, sched_rt_period_us 1000000: real-time "
     "threads get no CPU time at all"),
    ((1_000_000, 1_000_000), "7.3.0-fc-v793", Status.OK, "Linux 7.3.0-fc-v793 keeps normal threads a share of each "
     "CPU"),
    ((-1, 1_000_000), "6.12.0", Status.OK, "Linux 6.12.0 keeps normal threads a share of each CPU"),
    (None, "6.8.0", Status.SKIP, "/proc/sys/kernel/sched_rt_runtime_us and sched_rt_period_us are not readable"),
])
def test_real_time_throttling(throttling, release, status, found):
    verdict = rt.check_throttling(throttling, release)
    assert verdict.status is status and verdict.found.startswith(found), verdict.found
    assert verdict.fix == (rt.THROTTLING_FIX if status is Status.WARN else None)


def test_the_throttling_files_are_read_from_the_folder_given(tmp_path):
    (tmp_path / "sched_rt_runtime_us").write_text("-1\n")
    (tmp_path / "sched_rt_period_us").write_text("1000000\n")
    assert rt.read_throttling(tmp_path) == (-1, 1_000_000)
    assert rt.read_throttling(tmp_path / "missing") is None


def test_the_computer_checks_run_here_without_changing_this_thread():
    before = (os.sched_getscheduler(0), os.sched_getparam(0), threading.active_count())
    verdicts = list(rt.checks())
    assert (os.sched_getscheduler(0), os.sched_getparam(0), threading.active_count()) == before
    assert [v.check for v in verdicts] == list(rt.CHECKS)
    for verdict in verdicts:
        assert verdict.status in (Status.OK, Status.WARN, Status.SKIP), verdict
        assert verdict.found and (verdict.fix is not None) == (verdict.status is Status.WARN), verdict
    priority = verdicts[0]
    assert ("granted on a test thread" if priority.status is Status.OK else "refused (") in priority.found


def test_without_cap_sys_nice_and_cap_ipc_lock_the_priority_and_the_memory_are_refused_for_real():
    if shutil.which("setpriv") is None:
        pytest.skip("setpriv (util-linux) is not installed")
    if os.geteuid() != 0:
        pytest.skip("dropping capabilities with setpriv needs root; this user's own are checked by the test above")
    drop = "-sys_nice,-ipc_lock"
    result = subprocess.run(["setpriv", f"--bounding-set={drop}", f"--inh-caps={drop}", sys.executable, "-m", "hexbot",
                             "doctor", "--json"], capture_output=True, text=True, timeout=60,
                            env={**os.environ, "PYTHONPATH": str(Path(hexbot.__file__).parents[1])})
    assert result.returncode == 0, result.stderr
    verdicts = {v["check"]: v for v in json.loads(result.stdout)["verdicts"]}
    rtprio, memlock = resource.getrlimit(resource.RLIMIT_RTPRIO)[0], resource.getrlimit(resource.RLIMIT_MEMLOCK)[0]
    priority, memory = verdicts["realtime priority"], verdicts["locked memory"]
    if rtprio >= 50:  # the limit grants it without the capability
        assert priority["status"] == "ok" and "allowed by RLIMIT_RTPRIO" in priority["found"], priority
    else:
        assert priority["status"] == "warn" and priority["found"].startswith(
            "SCHED_FIFO priority 50 refused (Operation not permitted): root without CAP_SYS_NICE"), priority
    assert memory["status"] == ("ok" if memlock == resource.RLIM_INFINITY else "warn"), memory
    assert "CAP_IPC_LOCK" not in memory["found"], memory


def test_the_section_the_fixes_point_to_exists_and_states_the_figures_compared_with():
    guide = (Path(__file__).parents[1] / "docs" / "hardware.md").read_text()
    section = guide.split("\n## Real-time scheduling\n", 1)[1].split("\n## ", 1)[0]
    assert "docs/hardware.md, 'Real-time scheduling'" in rt.GRANT_FIX
    for gait, mib in rt.RUN_LOCKED_MIB.items():
        assert f"{mib} MiB" in section, gait
