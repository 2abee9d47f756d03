"""The AX-12A driver end to end: Ax12Bus on dynamixel-sdk, talking to the servo emulator over a
real pseudo-terminal.

Each fault knob of the emulator has a test here, and so has each dynamixel-sdk pitfall the
driver guards against (listed atop hexbot/drivers/dynamixel.py, with their sources in
docs/facts.md): every such test fails if its guard is removed.
"""

from __future__ import annotations

import errno
import math
import os
import threading
import time
import tty
from contextlib import contextmanager

import dynamixel_sdk.port_handler
import pytest
import serial
from waiting import WAIT

from hexbot.drivers import ax12, dynamixel
from hexbot.drivers.dynamixel import Ax12Bus, Ax12Port, Feedback, ServoInfo
from hexbot.errors import BusError, HexbotError, ServoCorrupt, ServoError, ServoTimeout
from hexbot.fakes.plant import KinematicPlant
from hexbot.fakes.servos.faults import Faults
from hexbot.fakes.servos.server import ServoEmulator
from hexbot.robot import load_robot

ROBOT = load_robot()
IDS = ROBOT.servo_ids
NAMES = ROBOT.servo_names
SERVO = 7  # the servo the fault tests pick on: rear_left.coxa
PATIENT = 0.05  # s: a loaded test machine can stall the emulator's thread for milliseconds


@pytest.fixture
def emulator():
    with ServoEmulator(IDS) as emulator:
        yield emulator


@pytest.fixture
def bus(emulator):
    """A bus for tests that expect answers: a stalled emulator must not look like a timeout.
    (It is told there is no echo: finding out would wait a whole timeout at every open.)"""
    with Ax12Bus(emulator.device, timeout=PATIENT, names=NAMES, echo=False) as bus:
        yield bus


@pytest.fixture
def default_bus(emulator):
    """The bus as the CLI opens it (4 ms timeout), for tests where a servo stays silent."""
    with Ax12Bus(emulator.device, names=NAMES) as bus:
        yield bus


def one_line(error: Exception) -> str:
    message = str(error)
    assert "\n" not in message
    return message


# --- finding servos ---------------------------------------------------------------------------


def test_scan_finds_exactly_the_eighteen_ax12a_trying_each_id_once(bus):
    found = bus.scan(range(0, 24))
    assert [info.servo_id for info in found] == sorted(IDS)
    assert {info.model for info in found} == {ax12.MODEL_NUMBER}
    assert (bus.stats.transactions, bus.stats.retries) == (24, 0)  # no retries for absent ids


def test_a_scan_asks_a_silent_servo_of_the_robot_again_before_calling_it_absent(emulator, default_bus):
    emulator.faults.silent.add(SERVO)
    found = default_bus.scan(range(0, 24), expected=IDS)
    assert [info.servo_id for info in found] == sorted(set(IDS) - {SERVO})
    # One try for every id, and the bus's retries for the robot's silent servo alone.
    assert default_bus.stats.transactions == 24 + default_bus.retries


def test_a_scan_finds_a_servo_of_the_robot_whose_first_answers_are_lost(emulator, bus):
    emulator.faults.drop_rate = 0.5  # the emulator's drops are seeded: the same ones every run
    once = [info.servo_id for info in bus.scan(IDS)]
    emulator.faults.drop_rate = 0.0
    missed = sorted(set(IDS) - set(once))
    assert missed  # half the answers lost: a one-try scan misses servos
    emulator.faults.drop_rate = 0.5
    again = [info.servo_id for info in bus.scan(missed, expected=missed)]
    # Each is lost only if all three tries are (1 in 8): most of them answer now.
    assert len(again) > len(missed) / 2 and bus.stats.retries > 0, (missed, again)


def test_ping_reports_model_and_firmware(bus, emulator):
    assert bus.ping(SERVO) == ServoInfo(SERVO, ax12.MODEL_NUMBER, emulator.read_register(SERVO, "firmware_version"))


def test_a_bus_whose_port_is_gone_says_so_in_one_line_on_every_call():
    emulator = ServoEmulator(IDS)
    emulator.start()
    bus = Ax12Bus(emulator.device, timeout=PATIENT, echo=False)
    bus.open()
    bus.write_goals([SERVO], [0.0])  # a bus that has sent goals tries to switch torque off at close
    emulator.stop()  # the pty's other end closes, as when the USB adapter is unplugged
    for call in (lambda: bus.ping(SERVO), lambda: bus.write_goals([SERVO], [0.0]),
                 lambda: bus.read_feedback(SERVO), bus.disable_torque_all):
        with pytest.raises(BusError, match="lost the serial port .*Input/output error.*check the USB cable") as e:
            call()
        assert "\n" not in str(e.value)
    bus.close()  # quietly: the calls above told it, and nothing more can be sent


def test_an_adapter_without_echo_is_detected_as_such(default_bus):
    assert default_bus.echo is False


# --- goals, feedback, registers, torque -------------------------------------------------------


def test_write_goals_sends_all_goals_in_one_sync_write(bus, emulator):
    angles = [0.02 * i - 0.2 for i in range(len(IDS))]
    bus.write_goals(IDS, angles)
    assert bus.stats.transactions == 1
    for servo_id, angle in zip(IDS, angles):
        assert bus.read_register(servo_id, "goal_position") == ax12.angle_to_ticks(angle)
        assert emulator.read_register(servo_id, "goal_position") == ax12.angle_to_ticks(angle)


@pytest.mark.parametrize(
    "ids, angles, complaint",
    [
        ((1, 2), (0.0,), "2 servo ids but 1 goal angles"),
        ((1, 2), (0.0, math.nan), "is nan"),
        ((1, 2), (0.0, math.radians(170)), "outside its 0..300 deg travel"),
        ((1, 1), (0.0, 0.1), "servo ids repeat"),
        (tuple(range(100)), (0.0,) * 100, "do not fit in one SYNC_WRITE"),
    ],
)
def test_bad_goals_are_refused_before_anything_is_sent(bus, ids, angles, complaint):
    # dynamixel-sdk's GroupSyncWrite accepts short data and wedges the port later; the driver
    # checks every goal first, sends nothing on bad input, and the bus stays usable.
    with pytest.raises(ValueError, match=complaint):
        bus.write_goals(ids, angles)
    assert bus.stats.transactions == 0
    bus.write_goals(IDS, [0.0] * len(IDS))


def test_read_feedback_converts_to_si_units():
    plant = KinematicPlant(IDS, initial={SERVO: 0.5})
    with ServoEmulator(IDS, plant=plant) as emulator:
        with Ax12Bus(emulator.device, timeout=PATIENT, echo=False) as bus:
            feedback = bus.read_feedback(SERVO)
        ticks = emulator.read_register(SERVO, "present_position")
    assert ticks == ax12.angle_to_ticks(0.5)
    assert feedback == Feedback(
        servo_id=SERVO,
        position=ax12.ticks_to_angle(ticks),
        speed=0.0,
        load=0.0,
        voltage=pytest.approx(12.0),
        temperature=35.0,
        errors=(),
    )


def test_read_feedback_gives_a_signed_speed(bus):
    # 100 speed units take the servo ~0.9 s to turn 1 rad: it is still moving when read.
    bus.write_register(SERVO, "moving_speed", 100)
    bus.write_goals([SERVO], [-1.0])
    bus.set_torque([SERVO], True)
    assert bus.read_feedback(SERVO).speed == pytest.approx(-100 * ax12.RAD_S_PER_SPEED_UNIT)


def test_registers_are_read_and_written_in_raw_units(bus, emulator):
    bus.write_register(SERVO, "moving_speed", 300)
    assert emulator.read_register(SERVO, "moving_speed") == 300
    assert bus.read_register(SERVO, "moving_speed") == 300
    assert bus.read_register(SERVO, "model_number") == ax12.MODEL_NUMBER


@pytest.mark.parametrize(
    "servo_id, name, value, complaint",
    [
        (SERVO, "speed", 1, "no register 'speed'"),
        (SERVO, "present_position", 512, "read-only"),
        (SERVO, "goal_position", 1024, r"0\.\.1023"),
        (SERVO, "torque_enable", 2, r"0\.\.1"),
        (SERVO, "led", -1, r"0\.\.1"),
        (SERVO, "punch", 0.5, r"0\.\.1023"),
        (254, "led", 1, r"servo id must be an integer in 0\.\.253"),
    ],
)
def test_bad_register_writes_are_refused_with_a_message(bus, servo_id, name, value, complaint):
    with pytest.raises(HexbotError, match=complaint) as error:
        bus.write_register(servo_id, name, value)
    one_line(error.value)
    assert bus.stats.transactions == 0


def test_set_torque_switches_each_servo_on_and_off(bus, emulator):
    bus.set_torque([1, 2, SERVO], True)
    assert [emulator.read_register(i, "torque_enable") for i in (1, 2, 3, SERVO)] == [1, 1, 0, 1]
    bus.set_torque([1, 2, SERVO], False)
    assert [emulator.read_register(i, "torque_enable") for i in (1, 2, 3, SERVO)] == [0, 0, 0, 0]


def test_disable_torque_all_works_with_a_silent_servo(bus, emulator):
    bus.set_torque(IDS, True)
    emulator.faults.silent.add(SERVO)
    bus.disable_torque_all()
    bus.ping(1)  # the emulator answers in order: the broadcast has been carried out
    torque = {i: emulator.read_register(i, "torque_enable") for i in IDS}
    assert torque.pop(SERVO) == 1  # it heard nothing
    assert set(torque.values()) == {0}


def test_close_switches_torque_off(emulator):
    bus = Ax12Bus(emulator.device, timeout=PATIENT, echo=False)
    bus.open()
    bus.set_torque(IDS, True)
    bus.close()
    with Ax12Bus(emulator.device, timeout=PATIENT, echo=False) as check:
        assert [check.read_register(i, "torque_enable") for i in IDS] == [0] * len(IDS)


def test_close_switches_torque_off_after_goals_were_sent(emulator):
    # The torque may have been left on by an earlier run: a bus that sent goals cleans up.
    with Ax12Bus(emulator.device) as bus:
        bus.write_goals(IDS, [0.0] * len(IDS))
    assert bus.stats.transactions == 2  # the goals, then the broadcast torque off


def test_close_sends_nothing_if_torque_was_never_enabled(emulator):
    with Ax12Bus(emulator.device, timeout=PATIENT, echo=False) as bus:
        bus.read_feedback(SERVO)
    assert bus.stats.transactions == 1


def test_a_closed_bus_says_so(emulator):
    bus = Ax12Bus(emulator.device)
    with pytest.raises(BusError, match="not open"):
        bus.read_feedback(SERVO)


# --- faults -----------------------------------------------------------------------------------


def test_a_silent_servo_times_out_after_retries_plus_one_attempts(default_bus, emulator):
    bus = default_bus
    emulator.faults.silent.add(SERVO)
    with pytest.raises(ServoTimeout) as error:
        bus.read_feedback(SERVO)
    assert one_line(error.value) == (
        f"servo 7 (rear_left.coxa) did not answer on {emulator.device} within 4, 8 and 16 ms (3 tries); "
        "check power and wiring"
    )
    assert error.value.servo_id == SERVO
    assert (bus.stats.transactions, bus.stats.retries, bus.stats.timeouts) == (3, 2, 3)


def test_each_retry_waits_twice_as_long_for_its_reply(default_bus, emulator, monkeypatch):
    waits = []
    set_timeout = Ax12Port.setPacketTimeout

    def recording(port, packet_length):
        waits.append(port.reply_timeout_ms)
        set_timeout(port, packet_length)

    monkeypatch.setattr(Ax12Port, "setPacketTimeout", recording)
    emulator.faults.silent.add(SERVO)
    with pytest.raises(ServoTimeout):
        default_bus.read_feedback(SERVO)
    assert waits == [4.0, 8.0, 16.0]
    waits.clear()
    default_bus.read_feedback(SERVO - 1, retries=0)  # the next transaction starts from 4 ms again
    assert waits == [4.0]


def test_retries_can_be_overridden_per_read(default_bus, emulator):
    emulator.faults.silent.add(SERVO)
    with pytest.raises(ServoTimeout):
        default_bus.read_feedback(SERVO, retries=0)
    assert (default_bus.stats.transactions, default_bus.stats.retries) == (1, 0)


def test_corrupt_status_packets_raise_servo_corrupt_after_retries(bus, emulator):
    emulator.faults.corrupt.add(SERVO)
    with pytest.raises(ServoCorrupt, match="servo 7 .* broken status packets") as error:
        bus.read_feedback(SERVO)
    one_line(error.value)
    assert (bus.stats.transactions, bus.stats.corrupt) == (3, 3)


def test_error_bits_in_a_reply_are_reported_in_feedback(bus, emulator):
    emulator.faults.errors[SERVO] = {"overload", "overheating"}
    assert bus.read_feedback(SERVO).errors == ("overheating", "overload")
    assert bus.stats.transactions == 1


def test_alarm_bits_do_not_fail_a_write(bus, emulator):
    emulator.faults.errors[SERVO] = {"overheating"}
    bus.write_register(SERVO, "led", 1)
    assert emulator.read_register(SERVO, "led") == 1


def test_a_write_the_servo_rejects_raises_servo_error_naming_register_and_bit(bus):
    bus.write_register(SERVO, "ccw_angle_limit", 600)
    with pytest.raises(ServoError) as error:
        bus.write_register(SERVO, "goal_position", 700)
    assert one_line(error.value) == "servo 7 (rear_left.coxa) rejected writing 700 to goal_position: angle_limit error"


def test_an_injected_instruction_error_bit_rejects_a_write(bus, emulator):
    emulator.faults.errors[SERVO] = {"range"}
    with pytest.raises(ServoError, match="rejected writing 1 to led: range error"):
        bus.write_register(SERVO, "led", 1)


def test_dropped_replies_are_retried_and_counted(emulator):
    emulator.faults.drop_rate = 0.3
    with Ax12Bus(emulator.device, retries=10) as bus:
        for servo_id in IDS:
            assert bus.read_feedback(servo_id).voltage == pytest.approx(12.0)
    assert bus.stats.retries > 0
    assert bus.stats.retries == bus.stats.timeouts
    assert bus.stats.transactions == len(IDS) + bus.stats.retries


@pytest.mark.parametrize("echo", [None, True], ids=["detected", "told"])
def test_an_echoing_adapter_is_handled(echo):
    # Without the guard the SDK takes the echo of a READ for the servo's reply.
    plant = KinematicPlant(IDS, initial={SERVO: 0.5})
    with ServoEmulator(IDS, plant=plant, faults=Faults(echo=True)) as emulator:
        with Ax12Bus(emulator.device, timeout=PATIENT, echo=echo) as bus:
            assert bus.echo is True
            assert bus.ping(SERVO).model == ax12.MODEL_NUMBER
            assert bus.read_feedback(SERVO).position == ax12.ticks_to_angle(ax12.angle_to_ticks(0.5))
            bus.write_goals(IDS, [0.25] * len(IDS))
            bus.write_register(SERVO, "led", 1)
            assert bus.read_register(1, "goal_position") == ax12.angle_to_ticks(0.25)
            assert bus.read_register(SERVO, "led") == 1
    assert bus.stats.corrupt == bus.stats.timeouts == 0


def test_an_adapter_wrongly_said_to_echo_gives_a_clear_error(emulator):
    with Ax12Bus(emulator.device, names=NAMES, echo=True) as bus:
        with pytest.raises(ServoCorrupt, match="did not echo the instruction to servo 7") as error:
            bus.read_feedback(SERVO)
        one_line(error.value)
        assert bus.stats.corrupt == 3
        with pytest.raises(BusError, match="did not echo the torque off broadcast"):
            bus.disable_torque_all()


@pytest.mark.parametrize(
    "read",
    [
        lambda bus: bus.read_feedback(SERVO),
        lambda bus: bus.read_register(SERVO, "goal_position"),  # read2ByteTxRx raises IndexError here
        lambda bus: bus.read_register(SERVO, "led"),  # readTxRx returns the checksum as the data
        lambda bus: bus.ping(SERVO),
    ],
    ids=["feedback", "2-byte register", "1-byte register", "ping"],
)
def test_a_status_packet_without_data_is_corrupt(bus, emulator, read):
    emulator.faults.short_status.add(SERVO)
    with pytest.raises(ServoCorrupt):
        read(bus)
    assert bus.stats.corrupt == 3
    emulator.faults.short_status.clear()
    read(bus)


@contextmanager
def replying_with(reply: bytes):
    """A pty whose far end answers every instruction with `reply`: for packets the emulator
    never sends. Yields the device path."""
    master, slave = os.openpty()
    tty.setraw(slave)

    def answer() -> None:
        try:
            while os.read(master, 64):
                os.write(master, reply)
        except OSError:
            pass  # the test closed the pty

    device = os.ttyname(slave)
    thread = threading.Thread(target=answer, daemon=True)
    thread.start()
    try:
        yield device
    finally:
        os.close(slave)  # the last slave fd: the responder's read fails and it returns
        thread.join(timeout=WAIT)
        os.close(master)
    # Still reading once this slave fd is closed: another one is open, a bus that did not close its port.
    assert not thread.is_alive(), f"{device} is still open after the test closed its bus"


def test_a_status_packet_with_an_impossible_length_is_corrupt():
    # LEN = 1 makes the SDK ask readPort for -1 bytes, which os.read refuses.
    reply = bytes([0xFF, 0xFF, SERVO, 1, 0, 0xF7]) + bytes(3)  # then noise: bytes are waiting
    with replying_with(reply) as device, Ax12Bus(device, timeout=PATIENT, echo=False) as bus:
        with pytest.raises(ServoCorrupt):
            bus.read_feedback(SERVO)
    assert bus.stats.corrupt == 3


# --- dynamixel-sdk pitfalls -------------------------------------------------------------------


def test_a_keyboard_interrupt_inside_a_transaction_leaves_the_bus_usable(bus, monkeypatch):
    # The SDK leaves port.is_using set after an exception: every later call would be refused
    # with "Port is in use".
    def interrupted(length):
        raise KeyboardInterrupt

    monkeypatch.setattr(bus._port, "readPort", interrupted)
    with pytest.raises(KeyboardInterrupt):
        bus.read_feedback(SERVO)
    monkeypatch.undo()
    assert bus.read_feedback(SERVO).servo_id == SERVO


def test_the_reply_timeout_is_the_bus_timeout_not_the_sdk_latency_timer(emulator, monkeypatch):
    # The SDK waits 2 * LATENCY_TIMER + 2 ms (34 ms) for each reply, whatever the bus needs.
    monkeypatch.setattr(dynamixel_sdk.port_handler, "LATENCY_TIMER", 1000)
    port = Ax12Port(emulator.device, baudrate=1_000_000, timeout=0.004)
    port.openPort()
    try:
        port.setPacketTimeout(14)
    finally:
        port.closePort()
    assert port.packet_timeout == pytest.approx(4.0 + 14 * 0.01)  # ms: the bus timeout + 14 bytes


def test_the_driver_leaves_the_sdk_module_constants_alone(bus):
    bus.read_feedback(SERVO)
    assert dynamixel_sdk.port_handler.LATENCY_TIMER == 16


def test_a_wall_clock_step_does_not_time_out_a_transaction(monkeypatch):
    # The SDK times packets with time.time(); a clock step (NTP) mid-read would end the read
    # at once. Wire time makes sure the reply is not already waiting when the read starts.
    with ServoEmulator(IDS, wire_time=True) as emulator:
        with Ax12Bus(emulator.device, timeout=PATIENT, echo=False) as bus:
            wall = iter(range(0, 10**9, 3600))
            monkeypatch.setattr(time, "time", lambda: float(next(wall)))
            assert bus.read_feedback(SERVO).servo_id == SERVO


def test_waiting_for_a_reply_sleeps_instead_of_polling(default_bus, emulator, monkeypatch):
    # The SDK's receive loop polls a non-blocking port: thousands of reads during a 4 ms timeout.
    bus = default_bus
    calls = []
    read_port = bus._port.readPort
    monkeypatch.setattr(bus._port, "readPort", lambda length: calls.append(length) or read_port(length))
    emulator.faults.silent.add(SERVO)
    with pytest.raises(ServoTimeout):
        bus.read_feedback(SERVO, retries=0)
    assert 1 <= len(calls) <= 5


# --- opening the port -------------------------------------------------------------------------


def test_a_missing_port_is_a_one_line_bus_error(tmp_path):
    missing = str(tmp_path / "ttyUSB9")
    with pytest.raises(BusError) as error:
        Ax12Bus(missing).open()
    assert one_line(error.value) == (
        f"{missing}: no such serial port; check the cable and the name (ls /dev/serial/by-id)"
    )


def test_a_port_without_permission_suggests_the_dialout_group(monkeypatch):
    # Tests may run as root, for whom permissions do not apply: fail the open as the OS would.
    def refused(**settings):
        raise serial.SerialException(errno.EACCES, "could not open port /dev/ttyUSB0: [Errno 13] Permission denied")

    monkeypatch.setattr(serial, "Serial", refused)
    with pytest.raises(BusError, match="permission denied; add yourself to the dialout group") as error:
        Ax12Bus("/dev/ttyUSB0").open()
    one_line(error.value)


def test_a_port_in_use_by_another_bus_is_refused(bus, emulator):
    with pytest.raises(BusError, match="in use by another program") as error:
        Ax12Bus(emulator.device).open()
    one_line(error.value)
    assert bus.read_feedback(SERVO).servo_id == SERVO


def test_latency_timer_is_read_from_sysfs(tmp_path, monkeypatch):
    (tmp_path / "ttyUSB0").mkdir()
    (tmp_path / "ttyUSB0" / "latency_timer").write_text("16\n")
    monkeypatch.setattr(dynamixel, "USB_SERIAL_DEVICES", tmp_path)
    assert Ax12Bus("/dev/ttyUSB0").latency_timer_ms == 16


def test_latency_timer_is_none_for_a_port_that_is_not_usb_serial(bus):
    assert bus.latency_timer_ms is None


def test_a_spinning_bus_reads_and_times_out_like_a_sleeping_one(emulator):
    with Ax12Bus(emulator.device, timeout=PATIENT, echo=False, spin=0.0003) as bus:
        bus.write_register(SERVO, "goal_position", 700)
        assert bus.read_register(SERVO, "goal_position") == 700
        assert bus.read_feedback(SERVO).voltage == pytest.approx(12.0)
        emulator.faults.silent.add(SERVO)
        with pytest.raises(ServoTimeout):
            bus.read_feedback(SERVO, retries=0)
        emulator.faults.silent.discard(SERVO)
        assert bus.read_register(SERVO, "id") == SERVO


def test_the_reply_timeout_waits_out_the_latency_timer_linux_shows(tmp_path, monkeypatch):
    # Behind a 16 ms latency timer every reply comes up to 16 ms late: 4 ms alone would lose it.
    with ServoEmulator(IDS, adapter_latency=0.016) as emulator:
        with Ax12Bus(emulator.device, echo=False) as bus:
            assert bus.reply_timeout == dynamixel.REPLY_TIMEOUT
            lost = 0
            for _ in range(5):  # a reply can come early, in the timer's phase: not all five
                try:
                    bus.read_feedback(SERVO, retries=0)
                except ServoTimeout:
                    lost += 1
            assert lost
        # The same bus, with Linux showing a 64 ms timer (one the chip allows): it waits that much
        # longer. More than the emulated adapter holds: at 16 ms the 4 ms left would be all a reply
        # had beyond the timer, and on a loaded machine the emulator's thread and the pty's kernel
        # worker were seen to take longer than that to pass a reply on.
        adapter = tmp_path / os.path.basename(os.path.realpath(emulator.device))
        adapter.mkdir()
        (adapter / "latency_timer").write_text("64\n")
        monkeypatch.setattr(dynamixel, "USB_SERIAL_DEVICES", tmp_path)
        with Ax12Bus(emulator.device, echo=False) as bus:
            assert bus.reply_timeout == pytest.approx(dynamixel.REPLY_TIMEOUT + 0.064)
            for _ in range(5):
                assert bus.read_feedback(SERVO, retries=0).servo_id == SERVO


def test_a_feedback_read_split_in_two_answers_as_one_behind_a_holding_adapter():
    with ServoEmulator(IDS, adapter_latency=0.016) as emulator:
        with Ax12Bus(emulator.device, timeout=PATIENT, echo=False) as bus:  # not 20 ms: 4 ms beyond the timer
            whole = bus.read_feedback(SERVO)
            bus.request_feedback(SERVO)
            assert bus.requested == SERVO
            time.sleep(0.020)  # what the runtime does meanwhile: the reply comes in the adapter's time
            assert bus.collect_feedback() == whole and bus.requested is None
            # Another call between the two drops the request: nothing stale is taken for it.
            bus.request_feedback(SERVO)
            bus.read_feedback(SERVO + 1)
            assert bus.requested is None
            with pytest.raises(ValueError):
                bus.collect_feedback()
            emulator.faults.silent.add(SERVO)
            bus.request_feedback(SERVO)
            with pytest.raises(ServoTimeout):
                bus.collect_feedback()


def test_a_timeout_changed_on_an_open_bus_is_the_one_its_next_transaction_waits(emulator):
    # The doctor's scan of unknown ids waits less than the robot's reads: set between calls.
    with Ax12Bus(emulator.device, echo=False) as bus:
        bus.timeout = 0.001
        assert bus.reply_timeout == pytest.approx(0.001)
        emulator.faults.silent.add(SERVO)
        with pytest.raises(ServoTimeout, match="within 1 ms"):
            bus.read_feedback(SERVO, retries=0)
