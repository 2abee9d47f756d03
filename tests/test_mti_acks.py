"""The MTi session against the ways a device may acknowledge its output configuration, and the
config-state requests a client may send on opening.

The emulator's `ack` modes stand for firmware that answers SetOutputConfiguration with what it
applied (the MTi-30: every-message outputs at 0xFFFF), with the request byte for byte, or with 0
for the every-message outputs; `max_output_rate` for a device that lowers a rate. The driver must
start against each and say what was applied.
"""

from __future__ import annotations

import json
import struct

import pytest

from hexbot.drivers import xbus
from hexbot.drivers.xbus import Mid
from hexbot.drivers.xsens import XsensMTi, read_acknowledgement
from hexbot.errors import HexbotError
from hexbot.fakes.process import EmulatorProcess
from hexbot.fakes.imu_emulator import DEVICE_ID, PRODUCT_CODE, ImuEmulator, adjust_rate

from robot_helpers import BESIDE_A_RUN
from test_imu_emulator import Wire  # the raw Xbus wire of the emulator tests
from test_imu_emulator import idle as wire  # noqa: F401  (the fixture: an emulator in config mode, its wire)

FAST = 921_600
STATUS_WORD = 0xE020


def connect_and_read(emulator: ImuEmulator, rate: int = 100, n: int = 5):
    """Connect the driver as `hexbot imu` does and read n samples."""
    with XsensMTi(emulator.device, FAST) as imu:
        imu.connect(rate_hz=rate)
        samples = [imu.read(timeout=5.0) for _ in range(n)]
        return imu.config, imu.info, samples


def asked(emulator: ImuEmulator) -> dict[int, int]:
    """What the driver's last SetOutputConfiguration asked for: data id -> frequency."""
    return dict(struct.iter_unpack(">HH", emulator.requests[-1]))


@pytest.mark.parametrize("ack", ["device", "echo", "zero"])
def test_the_driver_starts_in_every_acknowledgement_mode_asking_status_with_every_sample(ack):
    with ImuEmulator(baudrate=FAST, ack=ack) as emulator:
        config, info, samples = connect_and_read(emulator)
    # Xsens's own examples ask for the every-message outputs at 0xFFFF, never at a rate.
    assert asked(emulator)[STATUS_WORD] == 0xFFFF
    assert asked(emulator)[0x1020] == 0xFFFF and asked(emulator)[0x1060] == 0xFFFF
    assert config.rate_hz == 100 and config.warnings == ()
    status = next(o for o in config.outputs if o.name == "status_word")
    assert status.every_sample
    assert info.output == config  # the applied configuration stays on the device info
    assert all(s is not None and s.status_word is not None for s in samples)


def test_a_rate_the_device_lowers_is_reported_and_used():
    with ImuEmulator(baudrate=FAST, max_output_rate=50) as emulator:
        config, _, samples = connect_and_read(emulator, rate=100)
    assert config.rate_hz == 50 and config.requested_hz == 100
    assert config.warnings == ("the MTi lowered quaternion, rate_of_turn, acceleration, free_acceleration "
                               "from 100 Hz to 50 Hz",)
    steps = [b.time - a.time for a, b in zip(samples, samples[1:])]
    assert steps == pytest.approx([0.02] * len(steps))  # the stream runs at what was applied


WANTED = (("packet_counter", 0x1020, 0xFFFF), ("quaternion", 0x2010, 100), ("free_acceleration", 0x4030, 100))


def test_an_output_missing_from_the_acknowledgement_is_a_one_line_error_naming_it():
    ack = struct.pack(">HHHH", 0x1020, 0xFFFF, 0x2010, 100)
    with pytest.raises(HexbotError, match=r"did not apply free_acceleration \(0x4030\)") as error:
        read_acknowledgement(WANTED, ack, "/dev/ttyUSB1")
    assert "\n" not in str(error.value)


def test_zero_and_0xffff_both_mean_every_sample_and_extra_outputs_are_kept_with_a_warning():
    ack = struct.pack(">HHHHHHHH", 0x1020, 0, 0x2010, 100, 0x4030, 100, 0x0810, 1)
    outputs, warnings = read_acknowledgement(WANTED, ack, "port")
    assert outputs[0].every_sample
    assert [o.name for o in outputs] == ["packet_counter", "quaternion", "free_acceleration", "unknown"]
    assert warnings == ("the MTi also sends unknown 0x0810 @ 1 Hz, not asked for (skipped when decoding)",)


def test_hexbot_imu_prints_the_applied_configuration_and_the_lowered_rate(capsys):
    from hexbot.cli import main

    with ImuEmulator(baudrate=FAST, max_output_rate=50) as emulator:
        assert main(["imu", "--port", emulator.device, "--baudrate", str(FAST), "--duration", "0.2"]) == 0
        text = capsys.readouterr().out
        assert main(["imu", "--port", emulator.device, "--baudrate", str(FAST), "--duration", "0.2", "--json"]) == 0
        result = json.loads(capsys.readouterr().out)
    assert "applied output configuration: 50 Hz (100 Hz asked)" in text
    assert "status_word 0xE020 @ every sample" in text
    assert "warning: the MTi lowered quaternion, rate_of_turn, acceleration, free_acceleration from 100 Hz to 50 Hz" \
        in text
    assert result["output"]["rate_hz"] == 50


# --- the device's rate rule ---------------------------------------------------------------------


def test_rates_are_adjusted_to_a_divisor_of_400_hz_at_or_below_the_request():
    assert [adjust_rate(f) for f in (400, 300, 150, 7, 0, 0xFFFF)] == [400, 200, 100, 5, 400, 400]
    assert adjust_rate(100, max_rate=60) == 50


# --- config-state requests of the protocol document ---------------------------------------------


def test_req_configuration_answers_118_bytes_in_the_documented_layout(wire):
    emulator, wire = wire
    wire.send(xbus.encode_frame(Mid.REQ_CONFIGURATION))
    data = wire.until(Mid.CONFIGURATION).data
    assert len(data) == 118
    master, period, skip, _, _, _, date, _, devices, device, length, mode, settings = struct.unpack(
        ">IHHHHI8s8s32x32xHIHHI8x", data)
    assert master == device == DEVICE_ID and devices == 1 and date.isdigit()
    assert 115_200 / period == pytest.approx(100)  # the stored stream's rate on the 115200 Hz legacy clock
    # The data length of one MTData2 message of the stored configuration (5 outputs, float32).
    assert length == 3 * 5 + 2 + 4 + 16 + 12 + 12


def test_identity_requests_answer_as_units_do(wire):
    emulator, wire = wire
    wire.send(xbus.encode_frame(Mid.REQ_PRODUCT_CODE))
    code = wire.until(Mid.PRODUCT_CODE).data
    assert len(code) == 20 and code.decode().rstrip(" ") == PRODUCT_CODE
    wire.send(xbus.encode_frame(Mid.REQ_HARDWARE_VERSION))
    assert len(wire.until(Mid.HARDWARE_VERSION).data) == 2
    wire.send(xbus.encode_frame(Mid.RUN_SELF_TEST))
    assert wire.until(Mid.SELF_TEST_ACK).data == bytes((0x01, 0xFF))  # all nine sensors passed


def test_baud_rate_is_read_and_a_new_one_used_from_the_next_reset(wire):
    emulator, wire = wire
    wire.send(xbus.encode_frame(Mid.SET_BAUDRATE))
    assert wire.until(Mid.BAUDRATE).data == bytes((0x02,))  # 115200
    wire.send(xbus.encode_frame(Mid.SET_BAUDRATE, bytes((0x80,))))
    assert wire.until(Mid.BAUDRATE).data == b""
    assert emulator.baudrate == 115_200
    wire.send(xbus.encode_frame(Mid.SET_BAUDRATE, bytes((0x77,))))
    assert wire.until(Mid.ERROR).data == bytes((32,))  # baudrate_invalid
    wire.send(xbus.encode_frame(Mid.RESET))
    assert wire.until(Mid.RESET_ACK) is not None
    assert emulator.baudrate == 921_600


def test_an_unsupported_rate_is_adjusted_and_acknowledged_as_applied(wire):
    emulator, wire = wire
    wire.send(xbus.encode_frame(Mid.SET_OUTPUT_CONFIGURATION, struct.pack(">HHHH", 0x1020, 0, 0x2010, 300)))
    assert struct.unpack(">HHHH", wire.until(Mid.OUTPUT_CONFIGURATION).data) == (0x1020, 0xFFFF, 0x2010, 200)


def test_hexbot_emulate_imu_ack_mode_and_lowered_rate_through_the_real_command():
    with EmulatorProcess("imu", ["--idle", "--ack", "zero", "--max-output-rate", "20"]) as child:
        wire = Wire(child.device)
        wire.send(xbus.encode_frame(Mid.GO_TO_CONFIG))
        assert wire.until(Mid.GO_TO_CONFIG_ACK) is not None
        wire.send(xbus.encode_frame(Mid.SET_OUTPUT_CONFIGURATION, struct.pack(">HHHH", 0xE020, 0xFFFF, 0x2010, 100)))
        ack = struct.unpack(">HHHH", wire.until(Mid.OUTPUT_CONFIGURATION).data)
        wire.close()
    assert ack == (0xE020, 0, 0x2010, 20)


def test_stored_settings_read_back_what_was_written(wire):
    emulator, wire = wire
    wire.send(xbus.encode_frame(0x84))  # SetLocationID without data: a request
    assert wire.until(0x85).data == bytes(2)
    wire.send(xbus.encode_frame(0x84, bytes((0, 7))))
    assert wire.until(0x85).data == b""
    wire.send(xbus.encode_frame(0x84))
    assert wire.until(0x85).data == bytes((0, 7))
    wire.send(xbus.encode_frame(0xEC, bytes((1,))))  # RotLocal
    assert struct.unpack(">Bffff", wire.until(0xED).data) == (1, 1.0, 0.0, 0.0, 0.0)
    wire.send(xbus.encode_frame(0x62))
    profiles = wire.until(0x63).data
    assert len(profiles) % 22 == 0 and b"general" in profiles


def test_a_run_says_at_start_that_the_mti_lowered_its_rate():
    import subprocess
    import sys

    with EmulatorProcess("servos", BESIDE_A_RUN) as servos, \
            EmulatorProcess("imu", [*BESIDE_A_RUN, "--max-output-rate", "50"]) as imu:
        result = subprocess.run([sys.executable, "-m", "hexbot", "run", "--backend", "hardware", "--port",
                                 servos.device, "--imu-port", imu.device, "--duration", "1"],
                                capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert f"{imu.device}: the MTi lowered" in result.stderr and "from 100 Hz to 50 Hz" in result.stderr
