"""The servo emulator, checked with dynamixel-sdk's own calls over a real pseudo-terminal.

None of this uses hexbot's driver: the emulator must stand on its own as a copy of the bus.
Time for the plant and for scheduled faults comes from a fake clock; only the wire-time test
measures wall time, and then only as a lower bound.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from dataclasses import dataclass

import dynamixel_sdk
import pytest
from dynamixel_sdk import COMM_RX_CORRUPT, COMM_RX_TIMEOUT, COMM_SUCCESS, GroupSyncWrite, PacketHandler, PortHandler
from waiting import WAIT, read_line

from hexbot.drivers import ax12
from hexbot.errors import HexbotError
from hexbot.fakes.plant import KinematicPlant
from hexbot.fakes.process import EmulatorProcess
from hexbot.cli.emulate import parse_ids
from hexbot.fakes.servos.faults import FAULT_FORMS, FaultKind, ScheduledFault, parse_fault
from hexbot.fakes.servos.server import ServoEmulator
from hexbot.fakes.servos.timing import LatencyTimer, Outgoing
from hexbot.robot import load_robot

ROBOT_IDS = load_robot().servo_ids
A = {name: register.address for name, register in ax12.REGISTERS.items()}  # addresses by name
SPEED_UNIT = ax12.RAD_S_PER_SPEED_UNIT

# Hand-made packets, so a checksum bug in the emulator cannot hide behind a shared encoder.
PING_1 = bytes([0xFF, 0xFF, 0x01, 0x02, 0x01, 0xFB])
PING_1_BAD_CHECKSUM = bytes([0xFF, 0xFF, 0x01, 0x02, 0x01, 0xFA])
READ_1_POSITION = bytes([0xFF, 0xFF, 0x01, 0x04, 0x02, 0x24, 0x02, 0xD2])
STATUS_1_OK = bytes([0xFF, 0xFF, 0x01, 0x02, 0x00, 0xFC])
STATUS_1_CHECKSUM_ERROR = bytes([0xFF, 0xFF, 0x01, 0x02, 0x10, 0xEC])


class FakeClock:
    """A clock the test moves by hand."""

    def __init__(self):
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@dataclass
class Bus:
    """An emulator and a dynamixel-sdk port opened on its pty."""

    emulator: ServoEmulator
    port: PortHandler
    sdk: PacketHandler
    clock: FakeClock

    def ping(self, servo_id: int) -> tuple[int, int]:
        """A bare PING (the SDK's ping() also READs the model number): (result, error)."""
        _, result, error = self.sdk.txRxPacket(self.port, [0, 0, servo_id, 2, ax12.PING, 0])
        return result, error

    def raw(self, packet: bytes, expected: int) -> bytes:
        """Write bytes as they are and collect `expected` bytes of answer (fewer on timeout)."""
        self.port.clearPort()
        self.port.writePort(packet)
        received = b""
        deadline = time.monotonic() + 1.0
        while len(received) < expected and time.monotonic() < deadline:
            received += self.port.readPort(expected - len(received))
        return received

    def sync_write(self, name: str, values: dict[int, int]) -> None:
        group = GroupSyncWrite(self.port, self.sdk, A[name], 2)
        for servo_id, value in values.items():
            assert group.addParam(servo_id, [value & 0xFF, value >> 8])
        assert group.txPacket() == COMM_SUCCESS


@pytest.fixture(autouse=True)
def fast_sdk_timeouts(monkeypatch):
    # The SDK waits 2 * LATENCY_TIMER + 2 ms for an answer: 52 ms instead of 34 ms, as patient as
    # the driver tests. A 2-core machine running other jobs can leave the emulator's thread
    # unscheduled for tens of milliseconds (18 ms was seen to time out answers there).
    monkeypatch.setattr(dynamixel_sdk.port_handler, "LATENCY_TIMER", 25)


@pytest.fixture
def make_bus():
    """make_bus(ids=ROBOT_IDS, **ServoEmulator options) -> a Bus, closed after the test."""
    opened = []

    def make(ids=ROBOT_IDS, **options) -> Bus:
        clock = FakeClock()
        emulator = ServoEmulator(ids, clock=clock, **options)
        emulator.start()
        port = PortHandler(emulator.device)
        assert port.openPort() and port.setBaudRate(1_000_000)
        opened.append((emulator, port))
        return Bus(emulator, port, PacketHandler(1.0), clock)

    yield make
    for emulator, port in opened:
        port.closePort()
        emulator.stop()


@pytest.fixture
def bus(make_bus) -> Bus:
    return make_bus()


def ticks_after(start: int, goal: int, speed: float, seconds: float) -> int:
    """Where a servo moving at `speed` rad/s from `start` toward `goal` is after `seconds`."""
    travel = speed * seconds / ax12.RAD_PER_TICK
    return round(min(goal, start + travel)) if goal > start else round(max(goal, start - travel))


# --- PING, READ, WRITE ------------------------------------------------------------------------


def test_every_robot_servo_answers_ping_with_the_ax12a_model(bus):
    for servo_id in ROBOT_IDS:
        assert bus.sdk.ping(bus.port, servo_id) == (ax12.MODEL_NUMBER, COMM_SUCCESS, 0)


def test_ping_of_an_absent_servo_times_out(bus):
    assert bus.sdk.ping(bus.port, 30)[1] == COMM_RX_TIMEOUT


def test_a_written_goal_reads_back(bus):
    assert bus.sdk.write2ByteTxRx(bus.port, 5, A["goal_position"], 700) == (COMM_SUCCESS, 0)
    assert bus.sdk.read2ByteTxRx(bus.port, 5, A["goal_position"]) == (700, COMM_SUCCESS, 0)
    assert bus.emulator.read_register(5, "goal_position") == 700


def test_the_id_register_holds_each_servos_id(bus):
    assert bus.sdk.read1ByteTxRx(bus.port, 13, A["id"]) == (13, COMM_SUCCESS, 0)
    assert bus.emulator.table(13)[A["id"]] == 13


def test_voltage_temperature_and_load_read_as_an_idle_servo(bus):
    assert bus.sdk.read1ByteTxRx(bus.port, 1, A["present_voltage"])[0] == 120
    assert bus.sdk.read1ByteTxRx(bus.port, 1, A["present_temperature"])[0] == 35
    assert bus.sdk.read2ByteTxRx(bus.port, 1, A["present_load"])[0] == 0


def test_sync_written_goals_read_back_and_servos_move_there_at_their_moving_speed(bus):
    goals = {servo_id: 512 + (200 if servo_id % 2 else -200) for servo_id in ROBOT_IDS}
    bus.sync_write("moving_speed", {servo_id: 100 for servo_id in ROBOT_IDS})
    bus.sync_write("goal_position", goals)
    assert bus.sdk.write1ByteTxOnly(bus.port, ax12.BROADCAST_ID, A["torque_enable"], 1) == COMM_SUCCESS
    for servo_id, goal in goals.items():
        assert bus.sdk.read2ByteTxRx(bus.port, servo_id, A["goal_position"]) == (goal, COMM_SUCCESS, 0)

    bus.clock.now += 0.1
    for servo_id, goal in goals.items():
        position, result, _ = bus.sdk.read2ByteTxRx(bus.port, servo_id, A["present_position"])
        assert result == COMM_SUCCESS
        assert abs(position - ticks_after(512, goal, 100 * SPEED_UNIT, 0.1)) <= 1
        speed = bus.sdk.read2ByteTxRx(bus.port, servo_id, A["present_speed"])[0]
        assert ax12.signed_from_word(speed) == (100 if goal > 512 else -100)
        assert bus.sdk.read1ByteTxRx(bus.port, servo_id, A["moving"])[0] == 1

    bus.clock.now += 10.0
    for servo_id, goal in goals.items():
        assert bus.sdk.read2ByteTxRx(bus.port, servo_id, A["present_position"])[0] == goal
        assert bus.sdk.read2ByteTxRx(bus.port, servo_id, A["present_speed"])[0] == 0
        assert bus.sdk.read1ByteTxRx(bus.port, servo_id, A["moving"])[0] == 0


@pytest.mark.parametrize(
    "moving_speed, expected_speed",
    [(0, ax12.NO_LOAD_SPEED), (1023, ax12.NO_LOAD_SPEED), (300, 300 * SPEED_UNIT)],
    ids=["0 = as fast as it can", "capped at no-load speed", "at the moving speed"],
)
def test_speed_of_a_move(bus, moving_speed, expected_speed):
    bus.sdk.write2ByteTxRx(bus.port, 1, A["moving_speed"], moving_speed)
    bus.sdk.write1ByteTxRx(bus.port, 1, A["torque_enable"], 1)
    bus.sdk.write2ByteTxRx(bus.port, 1, A["goal_position"], 1000)
    bus.clock.now += 0.1
    position = bus.sdk.read2ByteTxRx(bus.port, 1, A["present_position"])[0]
    assert abs(position - ticks_after(512, 1000, expected_speed, 0.1)) <= 1


def test_a_servo_without_torque_stays_put(bus):
    bus.sdk.write2ByteTxRx(bus.port, 1, A["goal_position"], 900)
    bus.clock.now += 5.0
    assert bus.sdk.read2ByteTxRx(bus.port, 1, A["present_position"])[0] == 512
    assert bus.sdk.read1ByteTxRx(bus.port, 1, A["moving"])[0] == 0


def test_a_robot_lying_on_the_floor_holds_its_pose_when_torque_comes_on(make_bus):
    lying = {servo_id: -1.0 for servo_id in ROBOT_IDS}
    bus = make_bus(plant=KinematicPlant(ROBOT_IDS, initial=lying))
    here = ax12.angle_to_ticks(-1.0)
    assert bus.sdk.read2ByteTxRx(bus.port, 4, A["present_position"])[0] == here
    assert bus.sdk.read2ByteTxRx(bus.port, 4, A["goal_position"])[0] == here
    bus.sdk.write1ByteTxRx(bus.port, 4, A["torque_enable"], 1)
    bus.clock.now += 1.0
    assert bus.sdk.read2ByteTxRx(bus.port, 4, A["present_position"])[0] == here


def test_a_write_spanning_goal_and_moving_speed_sets_both(bus):
    assert bus.sdk.writeTxRx(bus.port, 2, A["goal_position"], 4, [0x00, 0x03, 0x40, 0x00]) == (COMM_SUCCESS, 0)
    assert bus.emulator.read_register(2, "goal_position") == 0x300
    assert bus.emulator.read_register(2, "moving_speed") == 0x40


@pytest.mark.parametrize(
    "name, value, size, error",
    [
        ("torque_enable", 2, 1, "range"),
        ("status_return_level", 3, 1, "range"),
        ("goal_position", 1024, 2, "range"),
        ("present_position", 100, 2, "range"),  # read-only
        ("goal_position", 5, 1, "range"),  # half of a 2-byte register
        ("model_number", 13, 2, "range"),  # read-only EEPROM
    ],
)
def test_a_write_the_servo_refuses_sets_an_error_bit_and_changes_nothing(bus, name, value, size, error):
    before = bus.emulator.table(1)
    result, got = bus.sdk.writeTxRx(bus.port, 1, A[name], size, list(value.to_bytes(size, "little")))
    assert (result, ax12.decode_errors(got)) == (COMM_SUCCESS, (error,))
    assert bus.emulator.table(1) == before


def test_a_goal_beyond_the_angle_limits_sets_the_angle_limit_bit(bus):
    bus.sdk.write2ByteTxRx(bus.port, 1, A["ccw_angle_limit"], 800)
    result, error = bus.sdk.write2ByteTxRx(bus.port, 1, A["goal_position"], 900)
    assert ax12.decode_errors(error) == ("angle_limit",)
    assert bus.emulator.read_register(1, "goal_position") == 512


def test_writing_the_id_register_readdresses_the_servo(bus):
    # The answer to the write comes under the new ID, which the SDK does not take for its reply.
    assert bus.sdk.write1ByteTxRx(bus.port, 3, A["id"], 40) == (COMM_RX_TIMEOUT, 0)
    assert bus.emulator.read_register(3, "id") == 40  # the accessor names servos as built
    assert bus.ping(40) == (COMM_SUCCESS, 0)
    assert bus.ping(3)[0] == COMM_RX_TIMEOUT


def test_two_servos_sharing_an_id_garble_their_answers(bus):
    bus.sdk.write1ByteTxRx(bus.port, 3, A["id"], 5)
    assert bus.ping(5)[0] == COMM_RX_CORRUPT


def test_reg_write_waits_for_action(bus):
    assert bus.sdk.regWriteTxRx(bus.port, 1, A["goal_position"], 2, [0x58, 0x02]) == (COMM_SUCCESS, 0)
    assert bus.emulator.read_register(1, "goal_position") == 512
    assert bus.emulator.read_register(1, "registered") == 1
    assert bus.sdk.action(bus.port, 1) == COMM_SUCCESS
    assert bus.emulator.read_register(1, "goal_position") == 0x258
    assert bus.emulator.read_register(1, "registered") == 0


def test_action_without_reg_write_is_an_instruction_error(bus):
    _, result, error = bus.sdk.txRxPacket(bus.port, [0, 0, 1, 2, ax12.ACTION, 0])
    assert (result, ax12.decode_errors(error)) == (COMM_SUCCESS, ("instruction",))


def test_an_unknown_instruction_is_an_instruction_error(bus):
    _, result, error = bus.sdk.txRxPacket(bus.port, [0, 0, 1, 2, 0x20, 0])
    assert (result, ax12.decode_errors(error)) == (COMM_SUCCESS, ("instruction",))


# --- Bus rules --------------------------------------------------------------------------------


def test_a_broadcast_write_applies_to_all_and_gets_no_answer(bus):
    broadcast_torque_on = bytes([0xFF, 0xFF, 0xFE, 0x04, 0x03, 0x18, 0x01, 0xE1])
    # Any answer to the broadcast would come before the ping's.
    assert bus.raw(broadcast_torque_on + PING_1, len(STATUS_1_OK)) == STATUS_1_OK
    assert all(bus.emulator.read_register(servo_id, "torque_enable") == 1 for servo_id in ROBOT_IDS)


def test_status_return_level_0_answers_ping_only(bus):
    # The write that sets the level is still answered: the level applies from the next packet.
    assert bus.sdk.write1ByteTxRx(bus.port, 1, A["status_return_level"], 0) == (COMM_SUCCESS, 0)
    assert bus.ping(1) == (COMM_SUCCESS, 0)
    assert bus.sdk.read2ByteTxRx(bus.port, 1, A["goal_position"])[1] == COMM_RX_TIMEOUT
    assert bus.sdk.write2ByteTxRx(bus.port, 1, A["goal_position"], 600)[0] == COMM_RX_TIMEOUT
    assert bus.emulator.read_register(1, "goal_position") == 600


def test_status_return_level_1_answers_ping_and_read(bus):
    bus.sdk.write1ByteTxRx(bus.port, 1, A["status_return_level"], 1)
    assert bus.ping(1) == (COMM_SUCCESS, 0)
    assert bus.sdk.read2ByteTxRx(bus.port, 1, A["goal_position"]) == (512, COMM_SUCCESS, 0)
    assert bus.sdk.write2ByteTxRx(bus.port, 1, A["goal_position"], 600)[0] == COMM_RX_TIMEOUT
    assert bus.emulator.read_register(1, "goal_position") == 600


def test_a_corrupted_instruction_gets_the_checksum_error_bit(bus):
    assert bus.raw(PING_1_BAD_CHECKSUM, 6) == STATUS_1_CHECKSUM_ERROR


def test_a_packet_after_garbage_is_still_found(bus):
    # A stray byte, a header with a length of 1, then FF FF FF FF: no servo has ID 0xFF, so
    # that cannot be a packet of 0xFF + 4 bytes swallowing the ping.
    garbage = bytes([0x42, 0xFF, 0xFF, 0x07, 0x01, 0xFF, 0xFF])
    assert bus.raw(garbage + PING_1, 6) == STATUS_1_OK


# --- Faults -----------------------------------------------------------------------------------


def test_a_silent_servo_times_out_and_ignores_writes(bus):
    bus.emulator.faults.silent.add(7)
    assert bus.ping(7)[0] == COMM_RX_TIMEOUT
    assert bus.sdk.write2ByteTxRx(bus.port, 7, A["goal_position"], 600)[0] == COMM_RX_TIMEOUT
    assert bus.emulator.read_register(7, "goal_position") == 512
    assert bus.ping(8) == (COMM_SUCCESS, 0)


def test_a_corrupt_servo_answers_with_a_bad_checksum(bus):
    bus.emulator.faults.corrupt.add(3)
    assert bus.ping(3)[0] == COMM_RX_CORRUPT
    assert bus.ping(4) == (COMM_SUCCESS, 0)


def test_an_overload_shuts_the_servo_down_like_the_real_one(bus):
    bus.sdk.write1ByteTxRx(bus.port, 5, A["torque_enable"], 1)
    bus.emulator.faults.errors[5] = {"overload"}
    assert bus.ping(5) == (COMM_SUCCESS, ax12.encode_errors({"overload"}))
    # Still overloaded: re-enabling torque does not stick.
    bus.sdk.write2ByteTxRx(bus.port, 5, A["torque_limit"], 1023)
    bus.sdk.write1ByteTxRx(bus.port, 5, A["torque_enable"], 1)
    assert bus.emulator.read_register(5, "torque_enable") == 0
    assert bus.emulator.read_register(5, "torque_limit") == 0


def test_every_change_of_torque_is_recorded_with_where_the_servo_stood(bus):
    heard = []
    bus.emulator.counts.on_torque = heard.append
    bus.sdk.write2ByteTxRx(bus.port, 5, A["goal_position"], 600)
    bus.sdk.write1ByteTxRx(bus.port, 5, A["torque_enable"], 1)
    bus.sdk.write1ByteTxRx(bus.port, 5, A["torque_enable"], 1)  # no change: nothing recorded
    bus.sdk.write1ByteTxOnly(bus.port, ax12.BROADCAST_ID, A["torque_enable"], 0)  # only 5 held torque
    bus.sdk.write1ByteTxRx(bus.port, 5, A["torque_enable"], 1)
    bus.emulator.faults.errors[5] = {"overload"}
    bus.ping(5)  # the alarm shutdown cuts it
    changes = bus.emulator.counts.torque_changes
    assert heard == changes
    assert [(c.servo, c.torque, c.cause, c.goal) for c in changes] == [
        (5, True, "write", 600), (5, False, "write", 600), (5, True, "write", 600), (5, False, "alarm", 600)]


def test_an_error_outside_the_alarm_shutdown_mask_leaves_torque_on(bus):
    bus.sdk.write1ByteTxRx(bus.port, 5, A["torque_enable"], 1)
    bus.emulator.faults.errors[5] = {"input_voltage"}
    assert bus.ping(5) == (COMM_SUCCESS, ax12.encode_errors({"input_voltage"}))
    assert bus.emulator.read_register(5, "torque_enable") == 1


def test_an_echoing_adapter_hands_back_the_instruction_before_the_answer(bus):
    bus.emulator.faults.echo = True
    assert bus.raw(PING_1, 12) == PING_1 + STATUS_1_OK


def test_a_short_status_answers_read_with_no_data(bus):
    bus.emulator.faults.short_status.add(1)
    reply = bus.raw(READ_1_POSITION, 6)
    assert reply == STATUS_1_OK  # LEN = 2: error byte only, where 2 data bytes were asked for


def ping_outcomes(bus: Bus, count: int) -> list[int]:
    return [bus.ping(1)[0] for _ in range(count)]


def test_dropped_answers_time_out_reproducibly_with_a_seed(make_bus, monkeypatch):
    # 100 ms for an answer: an answer later than the 52 ms above (seen on a loaded machine) would
    # pass for a drop in one run and not in the other, though both emulators dropped the same.
    monkeypatch.setattr(dynamixel_sdk.port_handler, "LATENCY_TIMER", 49)
    first, second = make_bus(seed=7), make_bus(seed=7)
    first.emulator.faults.drop_rate = second.emulator.faults.drop_rate = 0.5
    outcomes = ping_outcomes(first, 24)
    assert set(outcomes) == {COMM_SUCCESS, COMM_RX_TIMEOUT}
    assert ping_outcomes(second, 24) == outcomes


def test_scheduled_faults_switch_on_at_their_time(make_bus):
    schedule = [parse_fault("silent:7@10"), parse_fault("error:3=overheating@5")]
    bus = make_bus(schedule=schedule)
    assert bus.ping(7) == (COMM_SUCCESS, 0)
    assert bus.ping(3) == (COMM_SUCCESS, 0)
    bus.clock.now += 5.0
    assert bus.ping(3) == (COMM_SUCCESS, ax12.encode_errors({"overheating"}))
    assert bus.ping(7) == (COMM_SUCCESS, 0)
    bus.clock.now += 5.0
    assert bus.ping(7)[0] == COMM_RX_TIMEOUT


@pytest.mark.parametrize(
    "spec, expected",
    [
        ("silent:7@10", ScheduledFault(FaultKind.SILENT, 10.0, 7)),
        ("corrupt:3", ScheduledFault(FaultKind.CORRUPT, 0.0, 3)),
        ("short:12@0.5", ScheduledFault(FaultKind.SHORT, 0.5, 12)),
        ("error:5=overload", ScheduledFault(FaultKind.ERROR, 0.0, 5, errors=frozenset({"overload"}))),
        (
            "error:5=overload+overheating@2",
            ScheduledFault(FaultKind.ERROR, 2.0, 5, errors=frozenset({"overload", "overheating"})),
        ),
        ("drop:0.1", ScheduledFault(FaultKind.DROP, 0.0, drop_rate=0.1)),
        ("drop:1@3", ScheduledFault(FaultKind.DROP, 3.0, drop_rate=1.0)),
        ("echo", ScheduledFault(FaultKind.ECHO)),
    ],
)
def test_parse_fault(spec, expected):
    assert parse_fault(spec) == expected


@pytest.mark.parametrize(
    "spec",
    ["", "bogus", "silent", "silent:x", "silent:300", "silent:7@", "silent:7@-1", "silent:7@soon",
     "error:3", "error:3=melting", "error:=overload", "drop:1.5", "drop:x", "echo:1"],
)
def test_a_bad_fault_spec_names_the_valid_forms(spec):
    with pytest.raises(HexbotError) as caught:
        parse_fault(spec)
    message = str(caught.value)
    assert FAULT_FORMS in message and "\n" not in message


# --- Wire time --------------------------------------------------------------------------------


def test_in_wire_time_a_read_takes_at_least_its_time_on_a_1_mbps_bus(make_bus):
    bus = make_bus(wire_time=True)
    byte = ax12.SECONDS_PER_BYTE_AT_1MBPS
    return_delay = ax12.REGISTERS["return_delay_time"].default * 2e-6
    read_time = (8 + 8) * byte + return_delay

    start = time.perf_counter()
    assert bus.sdk.read2ByteTxRx(bus.port, 1, A["present_position"]) == (512, COMM_SUCCESS, 0)
    assert time.perf_counter() - start >= read_time

    sync_write_time = (8 + 18 * 3) * byte  # 62 bytes: the bus is busy before the read can start
    start = time.perf_counter()
    bus.sync_write("goal_position", {servo_id: 600 for servo_id in ROBOT_IDS})
    assert bus.sdk.read2ByteTxRx(bus.port, 1, A["goal_position"]) == (600, COMM_SUCCESS, 0)
    assert time.perf_counter() - start >= sync_write_time + read_time


# --- A USB-serial adapter's latency timer ------------------------------------------------------


def test_an_adapter_holds_a_short_reply_until_its_latency_timer_next_runs_out():
    byte = ax12.SECONDS_PER_BYTE_AT_1MBPS
    timer = LatencyTimer(0.016, start=0.0)
    # The timer ticks every 16 ms from its last transfer, empty ones included: a reply whose last
    # byte arrives at 20 ms goes at 32 ms, the next one (at 40 ms) at 48 ms.
    assert timer.deliver(STATUS_1_OK, last_byte_at=0.020) == [Outgoing(pytest.approx(0.032), STATUS_1_OK)]
    assert timer.deliver(STATUS_1_OK, last_byte_at=0.040)[0].due == pytest.approx(0.048)
    # A byte that arrives just as the timer runs out goes with that transfer.
    assert timer.deliver(b"\x01", last_byte_at=0.064)[0].due == pytest.approx(0.064)
    # Whole by the latency after its last byte, however the phase falls (a reply the timer cuts
    # in two, as at 80 ms here, comes in two transfers).
    for last_byte_at in (0.0641, 0.07, 0.0799, 0.08 + 5 * byte):
        packets = LatencyTimer(0.016, start=0.064).deliver(STATUS_1_OK, last_byte_at)
        assert b"".join(p.data for p in packets) == STATUS_1_OK
        assert last_byte_at <= packets[-1].due <= last_byte_at + 0.016 + 1e-12


def test_an_adapter_sends_a_full_62_byte_buffer_at_once_and_holds_the_rest():
    byte = ax12.SECONDS_PER_BYTE_AT_1MBPS
    data = bytes(range(100))
    last_byte_at = 0.010 + 99 * byte  # the first byte at 10 ms
    packets = LatencyTimer(0.016, start=0.0).deliver(data, last_byte_at)
    assert [p.data for p in packets] == [data[:62], data[62:]]
    assert packets[0].due == pytest.approx(0.010 + 61 * byte)  # as its 62nd byte arrived
    assert packets[1].due == pytest.approx(packets[0].due + 0.016)  # the timer restarted then


def test_behind_an_adapter_the_emulator_answers_the_same_values(make_bus):
    bus = make_bus(adapter_latency=0.004)
    assert bus.sdk.read2ByteTxRx(bus.port, 1, A["present_position"]) == (512, COMM_SUCCESS, 0)
    bus.sync_write("goal_position", {servo_id: 600 for servo_id in ROBOT_IDS})
    assert [bus.sdk.read2ByteTxRx(bus.port, i, A["goal_position"]) for i in (1, 18)] == [(600, COMM_SUCCESS, 0)] * 2
    assert bus.ping(7) == (COMM_SUCCESS, 0)


def test_a_negative_adapter_latency_is_refused():
    with pytest.raises(ValueError, match="adapter_latency"):
        ServoEmulator([1], adapter_latency=-0.001)


# --- Plant ------------------------------------------------------------------------------------


def test_the_kinematic_plant_moves_at_speed_and_stops_at_the_goal():
    plant = KinematicPlant([1])
    plant.command(1, goal=-1.0, speed=2.0, torque_on=True, now=10.0)
    assert plant.state(1, 10.25)[:2] == pytest.approx((-0.5, -2.0))
    assert plant.state(1, 11.0)[:2] == (-1.0, 0.0)


def test_the_kinematic_plant_starts_where_told_and_rejects_unknown_servos():
    assert KinematicPlant([1, 2], initial={2: 0.3}).state(2, 0.0)[:2] == (0.3, 0.0)
    with pytest.raises(ValueError):
        KinematicPlant([1], initial={9: 0.3})


# --- Command line -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, ids",
    [("1-18", tuple(range(1, 19))), ("1,2,5", (1, 2, 5)), (" 1-3, 7", (1, 2, 3, 7)), ("0", (0,))],
)
def test_parse_ids(text, ids):
    assert parse_ids(text) == ids


@pytest.mark.parametrize("text", ["", "a", "5-3", "1-300", "1,1", "1-", "-3"])
def test_parse_ids_rejects_nonsense(text):
    with pytest.raises(HexbotError):
        parse_ids(text)


def test_the_module_prints_its_device_first_and_exits_0_on_sigterm():
    command = [sys.executable, "-m", "hexbot", "emulate", "servos", "--ids", "1-3"]
    child = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        device = read_line(child.stdout, "the emulator's device path").strip()
        port = PortHandler(device)
        assert port.openPort()
        assert PacketHandler(1.0).ping(port, 3) == (ax12.MODEL_NUMBER, COMM_SUCCESS, 0)
        assert PacketHandler(1.0).ping(port, 4)[1] == COMM_RX_TIMEOUT
        port.closePort()
        child.send_signal(signal.SIGTERM)
        _, stderr = child.communicate(timeout=WAIT)
    finally:
        child.kill()
    assert child.returncode == 0
    assert b"emulating 3 AX-12A servos" in stderr


def test_emulator_process_serves_the_robot_in_a_child_and_stops_it():
    with EmulatorProcess("servos", ["--fault", "silent:18"]) as emulator:
        port = PortHandler(emulator.device)
        assert port.openPort()
        sdk = PacketHandler(1.0)
        assert sdk.ping(port, 17) == (ax12.MODEL_NUMBER, COMM_SUCCESS, 0)
        assert sdk.ping(port, 18)[1] == COMM_RX_TIMEOUT
        port.closePort()
    assert emulator.returncode == 0


@pytest.mark.parametrize(
    "args, says",
    [(["--fault", "melt:3"], "bad fault 'melt:3'"), (["--robot", "{tmp}/missing.toml"], "no such robot description")],
)
def test_emulator_process_reports_why_the_child_died(args, says, tmp_path):
    with pytest.raises(HexbotError, match=says):
        with EmulatorProcess("servos", [arg.format(tmp=tmp_path) for arg in args]):
            pass
