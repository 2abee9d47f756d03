"""A bus of emulated Dynamixel AX-12A servos on a pseudo-terminal.

The real driver opens the pty's device path exactly as it opens /dev/ttyUSB0 and talks
Protocol 1.0 to it: `FF FF ID LEN INST PARAMS CHK` in, `FF FF ID LEN ERR PARAMS CHK` out.
Each servo keeps a 50-byte control table (hexbot.drivers.ax12 holds the facts); goal position,
moving speed and torque go to a plant (hexbot.fakes.plant) that owns the joint positions, and
READs of the present position, speed and `moving` come back from it.

What is emulated: PING, READ, WRITE, REG_WRITE + ACTION, SYNC_WRITE, broadcast (applied, never
answered), the status return level, checksum/range/angle-limit/instruction error bits, alarm
shutdown, and, in wire-time mode, the delays of a 1 Mbps half-duplex bus. Not emulated:
FACTORY_RESET (answered with the instruction error, so a stray reset cannot wipe a test's
setup), wheel mode and the EEPROM lock. Writing a servo's ID register re-addresses it: it answers
the write under its new ID (as an AX-12A may, so the host's SDK sees a timeout) and from then
on only to the new ID; two servos sharing an ID garble each other's answers.

The servos sit on the fake robot as a `Mounting` (hexbot.fakes.mounting) says: horn offsets and
mirrored servos make the physical joint angles differ from what the robot file assumes.
`physical_joint_angles()` and `move_by_hand()` speak those angles. `counts` tallies EEPROM and
RAM writes and torque-driven commands per servo, so a test can prove that nothing was written
and nothing moved.

Faults can be switched on at run time (`Faults`) or scheduled from the command line
(`parse_fault`). `hexbot emulate servos` serves until SIGINT/SIGTERM and prints the device path
first; `hexbot.fakes.process.EmulatorProcess("servos")` runs it in a child process.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import select
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from enum import Enum

from hexbot.drivers import ax12
from hexbot.drivers.ax12 import ACTION, BROADCAST_ID, PING, READ, REG_WRITE, SYNC_WRITE, WRITE
from hexbot.errors import HexbotError
from hexbot.fakes.mounting import MOUNTING_FORMS, Mounting, parse_mounting
from hexbot.fakes.plant import KinematicPlant, Plant
from hexbot.fakes.process import wait_for_stop
from hexbot.fakes.pty import PtyServer
from hexbot.robot import load_robot

# ---------------------------------------------------------------------------------------------
# Faults


@dataclass
class Faults:
    """Fault knobs, read on every packet: change them at any time, even while serving."""

    silent: set[int] = field(default_factory=set)  # servos that hear nothing, answer nothing
    corrupt: set[int] = field(default_factory=set)  # their status packets carry a wrong checksum
    errors: dict[int, set[str]] = field(default_factory=dict)  # ax12.ERROR_BITS names added to status
    drop_rate: float = 0.0  # probability that a status packet is lost
    echo: bool = False  # the adapter sends every byte it transmits back to the host
    short_status: set[int] = field(default_factory=set)  # they answer READ with no data (LEN=2)


class FaultKind(Enum):
    """The kinds of fault a --fault spec can switch on."""

    SILENT = "silent"
    CORRUPT = "corrupt"
    SHORT = "short"
    ERROR = "error"
    DROP = "drop"
    ECHO = "echo"


@dataclass(frozen=True)
class ScheduledFault:
    """A fault to switch on `at` seconds after the emulator starts; it then stays on."""

    kind: FaultKind
    at: float = 0.0
    servo_id: int | None = None  # for SILENT, CORRUPT, SHORT and ERROR
    errors: frozenset[str] = frozenset()  # for ERROR
    drop_rate: float = 0.0  # for DROP

    def apply(self, faults: Faults) -> None:
        """Switch this fault on in `faults`."""
        match self.kind:
            case FaultKind.SILENT:
                faults.silent.add(self.servo_id)
            case FaultKind.CORRUPT:
                faults.corrupt.add(self.servo_id)
            case FaultKind.SHORT:
                faults.short_status.add(self.servo_id)
            case FaultKind.ERROR:
                faults.errors.setdefault(self.servo_id, set()).update(self.errors)
            case FaultKind.DROP:
                faults.drop_rate = self.drop_rate
            case FaultKind.ECHO:
                faults.echo = True


FAULT_FORMS = "silent:ID[@T], corrupt:ID[@T], short:ID[@T], error:ID=NAME[+NAME...][@T], drop:P[@T], echo[@T]"
_ERROR_NAMES = tuple(name for _, name in ax12.ERROR_BITS)


def parse_fault(spec: str) -> ScheduledFault:
    """A --fault spec -> the fault, e.g. 'silent:7@10' = servo 7 goes silent 10 s after start.

    Raises HexbotError naming the valid forms when the spec is not one of them.
    """
    try:
        return _parse_fault(spec)
    except ValueError as e:
        raise HexbotError(
            f"bad fault {spec!r}: {e}; valid forms: {FAULT_FORMS} "
            f"(ID a servo id, T seconds after start, P a probability 0..1, NAME one of {', '.join(_ERROR_NAMES)})"
        ) from None


def _parse_fault(spec: str) -> ScheduledFault:
    body, has_time, when = spec.partition("@")
    at = _parse_seconds(when) if has_time else 0.0
    kind_name, has_arg, arg = body.partition(":")
    try:
        kind = FaultKind(kind_name)
    except ValueError:
        raise ValueError(f"unknown fault {kind_name!r}") from None
    if kind is FaultKind.ECHO:
        if has_arg:
            raise ValueError("echo takes no argument")
        return ScheduledFault(kind, at)
    if kind is FaultKind.DROP:
        return ScheduledFault(kind, at, drop_rate=_parse_probability(arg))
    if kind is FaultKind.ERROR:
        id_text, _, names = arg.partition("=")
        return ScheduledFault(kind, at, _parse_servo_id(id_text), errors=_parse_error_names(names))
    return ScheduledFault(kind, at, _parse_servo_id(arg))


def _parse_seconds(text: str) -> float:
    try:
        seconds = float(text)
    except ValueError:
        raise ValueError(f"time {text!r} is not a number of seconds") from None
    if not (math.isfinite(seconds) and seconds >= 0):
        raise ValueError(f"time {text!r} must be seconds >= 0")
    return seconds


def _parse_probability(text: str) -> float:
    try:
        p = float(text)
    except ValueError:
        raise ValueError(f"drop probability {text!r} is not a number") from None
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"drop probability {text!r} must be within 0..1")
    return p


def _parse_servo_id(text: str) -> int:
    if not text.isdigit() or int(text) > ax12.MAX_ID:
        raise ValueError(f"servo id {text!r} must be an integer 0..{ax12.MAX_ID}")
    return int(text)


def _parse_error_names(text: str) -> frozenset[str]:
    names = frozenset(text.split("+"))
    unknown = sorted(names - set(_ERROR_NAMES))
    if unknown:
        raise ValueError(f"unknown error bit {unknown[0]!r}")
    return names


# ---------------------------------------------------------------------------------------------
# Packets


@dataclass(frozen=True)
class Packet:
    """One instruction packet as the servos received it."""

    servo_id: int
    instruction: int
    params: bytes
    checksum_ok: bool

    @property
    def size(self) -> int:
        """Bytes on the wire: header (2), ID, LEN, INST, params, checksum."""
        return len(self.params) + 6


def checksum(body: bytes) -> int:
    """Protocol 1.0 checksum of ID, LEN, INST/ERR and the params."""
    return ~sum(body) & 0xFF


def encode_packet(servo_id: int, code: int, params: bytes = b"") -> bytes:
    """An instruction (code = INST) or status (code = error byte) packet, checksum included."""
    body = bytes([servo_id, len(params) + 2, code]) + params
    return b"\xff\xff" + body + bytes([checksum(body)])


class PacketParser:
    """Cuts a byte stream into instruction packets, resynchronising after garbage.

    A bad header (not FF FF, or ID 0xFF) or an impossible length drops one byte and the scan
    starts again, so a good packet right after noise is still found. A packet with a bad
    checksum is consumed whole and reported, because the servo answers it with the checksum
    error bit.
    """

    def __init__(self):
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[Packet]:
        """Add received bytes; return the packets completed by them."""
        self._buffer += data
        packets = []
        while (packet := self._next_packet()) is not None:
            packets.append(packet)
        return packets

    def _next_packet(self) -> Packet | None:
        buffer = self._buffer
        while len(buffer) >= 4:
            if buffer[0] != 0xFF or buffer[1] != 0xFF or buffer[2] == 0xFF or buffer[3] < 2:
                del buffer[0]
                continue
            size = buffer[3] + 4
            if len(buffer) < size:
                return None
            raw = bytes(buffer[:size])
            del buffer[:size]
            return Packet(raw[2], raw[4], raw[5:-1], raw[-1] == checksum(raw[2:-1]))
        return None


# ---------------------------------------------------------------------------------------------
# One servo


@dataclass
class Counts:
    """What the servos were made to do, per servo id as built: writes that landed in EEPROM or RAM
    registers, and commands that left the motor driving (torque on)."""

    eeprom_writes: Counter = field(default_factory=Counter)
    ram_writes: Counter = field(default_factory=Counter)
    driven: Counter = field(default_factory=Counter)


_CHECKSUM_ERROR = ax12.encode_errors({"checksum"})
_RANGE_ERROR = ax12.encode_errors({"range"})
_ANGLE_LIMIT_ERROR = ax12.encode_errors({"angle_limit"})
_INSTRUCTION_ERROR = ax12.encode_errors({"instruction"})

_REGISTER_AT = {register.address: register for register in ax12.REGISTERS.values()}



@dataclass(frozen=True)
class Status:
    """What a servo answers to an instruction: error bits and, for a READ, the data."""

    error: int = 0
    data: bytes = b""


class _Rejected(Exception):
    """A write the servo refuses as a whole; `error` holds the status error bits."""

    def __init__(self, error: int):
        super().__init__(error)
        self.error = error


class _Servo:
    """One AX-12A: its control table and what it does with an instruction packet."""

    def __init__(self, servo_id: int, plant: Plant, now: float, counts: Counts):
        self.key = servo_id  # the id it was built with: its place in the plant, the mounting, `counts`
        self._plant = plant
        self._counts = counts
        self.table = bytearray(ax12.CONTROL_TABLE_SIZE)
        for register in ax12.REGISTERS.values():
            self.set(register.name, register.default)
        self.set("id", servo_id)
        # At power-up an AX-12A takes the position it stands at as its goal, so enabling torque
        # holds the pose instead of jumping to the centre.
        self.set("goal_position", ax12.angle_to_ticks(plant.state(servo_id, now).position))
        self._registered: list[tuple[ax12.Register, int]] | None = None  # a REG_WRITE awaiting ACTION
        self.refresh_feedback(now)

    @property
    def id(self) -> int:
        """The ID it answers to now (its ID register)."""
        return self.get("id")

    def get(self, name: str) -> int:
        register = ax12.REGISTERS[name]
        return int.from_bytes(self.table[register.address : register.address + register.size], "little")

    def set(self, name: str, value: int) -> None:
        register = ax12.REGISTERS[name]
        self.table[register.address : register.address + register.size] = value.to_bytes(register.size, "little")

    def replies_to(self, instruction: int) -> bool:
        """Whether the status return level lets the servo answer this instruction."""
        level = self.get("status_return_level")
        if instruction == PING:
            return True
        if instruction == READ:
            return level >= 1
        return level >= 2

    def return_delay(self) -> float:
        """Seconds between the end of an instruction and the start of the servo's answer."""
        return self.get("return_delay_time") * ax12.SECONDS_PER_RETURN_DELAY_UNIT

    def execute(self, packet: Packet, now: float) -> Status:
        """Carry out an instruction addressed to this servo (or broadcast)."""
        if not packet.checksum_ok:
            return Status(_CHECKSUM_ERROR)
        if packet.instruction == PING:
            return Status()
        if packet.instruction == READ:
            return self._read(packet.params, now)
        try:
            if packet.instruction == WRITE:
                self._apply(self._decode_write(packet.params), now)
            elif packet.instruction == REG_WRITE:
                self._register(self._decode_write(packet.params))
            elif packet.instruction == ACTION:
                self._action(now)
            else:
                return Status(_INSTRUCTION_ERROR)
        except _Rejected as rejected:
            return Status(rejected.error)
        return Status()

    def refresh_feedback(self, now: float) -> None:
        """Copy the plant's state into the present position, present speed and moving registers."""
        state = self._plant.state(self.key, now)
        self.set("present_position", ax12.angle_to_ticks(state.position))
        self.set("present_speed", ax12.word_from_signed(round(state.velocity / ax12.RAD_S_PER_SPEED_UNIT)))
        self.set("moving", int(state.velocity != 0.0))

    def enforce_alarms(self, active_errors: set[str], now: float) -> None:
        """Like the real servo, an error condition in the alarm_shutdown mask cuts the torque
        and zeroes the torque limit (the driver must rewrite it to recover)."""
        if ax12.encode_errors(active_errors) & self.get("alarm_shutdown"):
            self.set("torque_enable", 0)
            self.set("torque_limit", 0)
            self._command_plant(now)

    def _read(self, params: bytes, now: float) -> Status:
        if len(params) != 2:
            return Status(_INSTRUCTION_ERROR)
        address, length = params
        if address + length > ax12.CONTROL_TABLE_SIZE:
            return Status(_RANGE_ERROR)
        self.refresh_feedback(now)
        return Status(0, bytes(self.table[address : address + length]))

    def _decode_write(self, params: bytes) -> list[tuple[ax12.Register, int]]:
        """WRITE/REG_WRITE params -> (register, value) pairs, all checked before any is applied."""
        if len(params) < 2:
            raise _Rejected(_INSTRUCTION_ERROR)
        address, data = params[0], params[1:]
        values, offset = [], 0
        while offset < len(data):
            register = _REGISTER_AT.get(address + offset)
            # Gaps in the table, read-only registers and half-written 2-byte registers are refused.
            if register is None or not register.writable or offset + register.size > len(data):
                raise _Rejected(_RANGE_ERROR)
            value = int.from_bytes(data[offset : offset + register.size], "little")
            self._check_value(register, value)
            values.append((register, value))
            offset += register.size
        return values

    def _check_value(self, register: ax12.Register, value: int) -> None:
        if value > register.max_value:
            raise _Rejected(_RANGE_ERROR)
        if register.name == "goal_position" and not self.get("cw_angle_limit") <= value <= self.get("ccw_angle_limit"):
            raise _Rejected(_ANGLE_LIMIT_ERROR)

    def _apply(self, values: list[tuple[ax12.Register, int]], now: float) -> None:
        for register, value in values:
            self.set(register.name, value)
            (self._counts.eeprom_writes if register.eeprom else self._counts.ram_writes)[self.key] += 1
        self._command_plant(now)

    def _register(self, values: list[tuple[ax12.Register, int]]) -> None:
        self._registered = values
        self.set("registered", 1)

    def _action(self, now: float) -> None:
        if self._registered is None:
            raise _Rejected(_INSTRUCTION_ERROR)  # the manual: ACTION without a REG_WRITE
        self._apply(self._registered, now)
        self._registered = None
        self.set("registered", 0)

    def _command_plant(self, now: float) -> None:
        # A torque limit of 0 leaves the motor no torque to move with, whatever torque_enable says.
        torque_on = self.get("torque_enable") == 1 and self.get("torque_limit") > 0
        goal = ax12.ticks_to_angle(self.get("goal_position"))
        speed = self.get("moving_speed") * ax12.RAD_S_PER_SPEED_UNIT
        if torque_on:
            self._counts.driven[self.key] += 1
        self._plant.command(self.key, goal, speed, torque_on, now)


def _split_sync_write(packet: Packet) -> list[Packet]:
    """A SYNC_WRITE is one WRITE per listed servo: `addr len (id data[len])...`."""
    if not packet.checksum_ok or len(packet.params) < 2:
        return []
    address, length, entries = packet.params[0], packet.params[1], packet.params[2:]
    step = length + 1
    if length == 0 or len(entries) % step:
        return []  # malformed: a broadcast cannot be answered, so nobody applies it
    return [
        Packet(entries[i], WRITE, bytes([address]) + entries[i + 1 : i + step], True)
        for i in range(0, len(entries), step)
    ]


# ---------------------------------------------------------------------------------------------
# Bus timing

_SPIN_BEFORE = 0.3e-3  # time.sleep overshoots by up to ~0.1 ms; spin the rest for ~us accuracy


class _BusTimeline:
    """When the half-duplex bus is free: each byte takes 10 us at 1 Mbps, one talker at a time."""

    def __init__(self):
        self.busy_until = 0.0

    def instruction(self, arrival: float, size: int) -> None:
        """An instruction goes on the wire once it has arrived and the bus is free."""
        self.busy_until = max(arrival, self.busy_until) + size * ax12.SECONDS_PER_BYTE_AT_1MBPS

    def reply(self, return_delay: float, size: int) -> float:
        """A status packet follows after the return delay; returns when it has fully arrived."""
        self.busy_until += return_delay + size * ax12.SECONDS_PER_BYTE_AT_1MBPS
        return self.busy_until


def _wait_until(deadline: float) -> None:
    """Sleep, then spin on perf_counter, until `deadline` (a perf_counter time)."""
    remaining = deadline - time.perf_counter()
    if remaining > _SPIN_BEFORE:
        time.sleep(remaining - _SPIN_BEFORE)
    while time.perf_counter() < deadline:
        pass


@dataclass(frozen=True)
class _Outgoing:
    """Bytes for the host, and the perf_counter time they would have fully arrived."""

    due: float
    data: bytes


# ---------------------------------------------------------------------------------------------
# The emulator


class ServoEmulator(PtyServer):
    """AX-12A servos answering Protocol 1.0 on a pseudo-terminal, as the robot's bus would.

    `start()` returns the device path to open at 1 Mbps; a daemon thread answers until
    `stop()`. `with ServoEmulator(ids) as emulator:` does both; the path is `emulator.device`.

    plant: owns joint positions (default: KinematicPlant of `ids`, all at their centre).
    wire_time: delay every answer until it would have arrived over a 1 Mbps bus; otherwise
        answer at once.
    faults: the fault knobs, also reachable as `emulator.faults` to change while serving.
    clock: time for the plant and for scheduled faults; inject a fake one in tests.
    schedule: faults to switch on later (see parse_fault), timed from `start()`.
    seed: seeds the random drops of `faults.drop_rate`, so a run can be repeated.
    poll: with wire_time, busy-poll the pty so replies are not late by a wake-up; only for an
        emulator in a process of its own (`hexbot emulate servos` sets it).
    mounting: how the servos sit on the robot (hexbot.fakes.mounting), for the physical joint
        angles; None for servos on no particular robot.
    """

    label = "servo emulator"

    def __init__(
        self,
        ids: Iterable[int],
        plant: Plant | None = None,
        wire_time: bool = False,
        faults: Faults | None = None,
        clock: Callable[[], float] = time.monotonic,
        *,
        schedule: Iterable[ScheduledFault] = (),
        seed: int = 0,
        poll: bool = False,
        mounting: Mounting | None = None,
    ):
        self.ids = tuple(ids)
        if not self.ids or len(set(self.ids)) != len(self.ids) or not all(0 <= i <= ax12.MAX_ID for i in self.ids):
            raise ValueError(f"servo ids must be distinct integers 0..{ax12.MAX_ID}, got {self.ids}")
        self.plant = plant if plant is not None else KinematicPlant(self.ids)
        self.wire_time = wire_time
        self.poll = poll and wire_time
        self.faults = faults if faults is not None else Faults()
        self.mounting = mounting
        self.counts = Counts()
        super().__init__()
        self._clock = clock
        self._pending = sorted(schedule, key=lambda fault: fault.at)
        self._rng = random.Random(seed)
        now = clock()
        self._servos = {servo_id: _Servo(servo_id, self.plant, now, self.counts) for servo_id in self.ids}
        self._addressed: dict[int, list[_Servo]] = {}  # current ID -> the servos answering to it
        self._readdress()
        self._parser = PacketParser()
        self._bus = _BusTimeline()
        self._lock = threading.Lock()  # the serving thread and the test accessors share the servos
        self._started_at = now

    def _on_start(self) -> None:
        self._started_at = self._clock()  # scheduled faults count from here

    def table(self, servo_id: int) -> bytes:
        """A copy of the servo's 50-byte control table, feedback as of now."""
        with self._lock:
            servo = self._servos[servo_id]
            servo.refresh_feedback(self._clock())
            return bytes(servo.table)

    def read_register(self, servo_id: int, name: str) -> int:
        """One register of the servo (by the id it was built with) by its ax12.REGISTERS name,
        feedback as of now."""
        with self._lock:
            servo = self._servos[servo_id]
            servo.refresh_feedback(self._clock())
            return servo.get(name)

    def sample_joints(self) -> tuple[float, tuple[float, ...]]:
        """The clock's now and where every joint physically is at that instant (rad, canonical
        order), through the mounting."""
        mounting = self._require_mounting()
        with self._lock:
            now = self._clock()
            return now, mounting.joint_angles({i: self.plant.state(i, now).position for i in self._servos})

    def physical_joint_angles(self) -> tuple[float, ...]:
        """Where every joint physically is now (rad, canonical order), through the mounting."""
        return self.sample_joints()[1]

    def move_by_hand(self, joint_angles: Mapping[str, float]) -> None:
        """Turn limp joints by hand to these physical angles (rad), by joint name.

        Raises ValueError for a joint whose servo holds torque: it would not give way.
        """
        mounting = self._require_mounting()
        now = self._clock()
        with self._lock:
            for joint, angle in joint_angles.items():
                servo_id = mounting.servo_for(joint)
                self.plant.move_by_hand(servo_id, mounting.servo_angle(servo_id, angle), now)

    def _require_mounting(self) -> Mounting:
        if self.mounting is None:
            raise ValueError("this emulator has no mounting: pass mounting=Mounting.build(robot)")
        return self.mounting

    def _readdress(self) -> None:
        self._addressed = {}
        for servo in self._servos.values():
            self._addressed.setdefault(servo.id, []).append(servo)

    def _serve(self) -> None:
        # Normally block in select until the driver writes or stop() pokes the wake-up pipe. With
        # `poll` (wire-time mode in a process of its own), poll instead: a sleeping emulator would
        # notice each instruction only a process wake-up (~0.05-0.1 ms here) after it was
        # written, and every reply would be late by that much on top of the wire time it models.
        # In a shared process the spinning thread would starve the others of the GIL.
        poll = 0.0 if self.poll else None
        while True:
            ready, _, _ = select.select([self._master, self._wake_read], [], [], poll)
            if self._wake_read in ready:
                return
            try:
                data = os.read(self._master, 4096)
            except BlockingIOError:
                continue
            self._receive(data, time.perf_counter())

    def _receive(self, data: bytes, arrival: float) -> None:
        with self._lock:
            now = self._clock()
            self._switch_on_due_faults(now)
            # An echoing adapter hands back what it sent, before any servo can answer.
            outgoing = [_Outgoing(arrival, data)] if self.faults.echo else []
            for packet in self._parser.feed(data):
                outgoing.extend(self._handle(packet, arrival, now))
        for item in outgoing:
            self._send(item)

    def _switch_on_due_faults(self, now: float) -> None:
        while self._pending and self._pending[0].at <= now - self._started_at:
            self._pending.pop(0).apply(self.faults)

    def _handle(self, packet: Packet, arrival: float, now: float) -> list[_Outgoing]:
        self._bus.instruction(arrival, packet.size)
        answer = self._answer(packet, now)
        if answer is None:
            return []
        servo, status = answer
        due = self._bus.reply(servo.return_delay(), len(status))
        if self._rng.random() < self.faults.drop_rate:
            return []  # lost on the way, though it kept the bus busy all the same
        return [_Outgoing(due, status)]

    def _answer(self, packet: Packet, now: float) -> tuple[_Servo, bytes] | None:
        """Run the packet on the servos it addresses; the answering servo and its status packet."""
        if packet.servo_id == BROADCAST_ID:
            self._broadcast(packet, now)
            return None
        servos = self._listening(packet.servo_id)
        if not servos:
            return None
        # Decided before executing: a WRITE that lowers the status return level is still answered.
        replies = [servo.replies_to(packet.instruction) for servo in servos]
        statuses = [self._execute(servo, packet, now) for servo in servos]
        if not any(replies):
            return None
        servo = servos[0]
        raw = self._status_packet(servo, packet, statuses[0])
        if len(servos) > 1:  # servos sharing an ID talk at once: the host gets a garbled answer
            raw = raw[:-1] + bytes([raw[-1] ^ 0xFF])
        return servo, raw

    def _broadcast(self, packet: Packet, now: float) -> None:
        """Every listening servo carries it out; none answers, or they would all talk at once."""
        if packet.instruction == SYNC_WRITE:
            for write in _split_sync_write(packet):
                for servo in self._listening(write.servo_id):
                    self._execute(servo, write, now)
            return
        for servo in list(self._servos.values()):
            if servo.id not in self.faults.silent:
                self._execute(servo, packet, now)

    def _listening(self, servo_id: int) -> list[_Servo]:
        """The servos answering to this id, unless it is silent (as if its cable were cut)."""
        if servo_id in self.faults.silent:
            return []
        return self._addressed.get(servo_id, [])

    def _execute(self, servo: _Servo, packet: Packet, now: float) -> Status:
        # The alarm condition holds all the time, so it also overrides what the packet just wrote.
        active = self.faults.errors.get(servo.id, set())
        servo.enforce_alarms(active, now)
        status = servo.execute(packet, now)
        servo.enforce_alarms(active, now)
        if servo not in self._addressed.get(servo.id, ()):  # its ID register was written
            self._readdress()
        return status

    def _status_packet(self, servo: _Servo, packet: Packet, status: Status) -> bytes:
        error = status.error | ax12.encode_errors(self.faults.errors.get(servo.id, set()))
        data = b"" if packet.instruction == READ and servo.id in self.faults.short_status else status.data
        raw = encode_packet(servo.id, error, data)
        if servo.id in self.faults.corrupt:
            raw = raw[:-1] + bytes([raw[-1] ^ 0xFF])
        return raw

    def _send(self, item: _Outgoing) -> None:
        if self.wire_time:
            _wait_until(item.due)
        try:
            os.write(self._master, item.data)
        except BlockingIOError:
            pass  # nobody reads the port and its buffer is full: the bytes are lost, as on a wire


# ---------------------------------------------------------------------------------------------
# Command line


def parse_ids(text: str) -> tuple[int, ...]:
    """'1-18', '1,2,5' or '1-6,13' -> servo ids; raises HexbotError on anything else."""
    ids: list[int] = []
    for part in text.split(","):
        first, is_range, last = part.strip().partition("-")
        if not first.isdigit() or (is_range and not last.isdigit()):
            raise HexbotError(f"bad servo ids {text!r}: use a list like 1-18 or 1,2,5")
        low, high = int(first), int(last) if is_range else int(first)
        if not low <= high <= ax12.MAX_ID:
            raise HexbotError(f"bad servo ids {text!r}: ranges go low-high within 0..{ax12.MAX_ID}")
        ids.extend(range(low, high + 1))
    if len(set(ids)) != len(ids):
        raise HexbotError(f"bad servo ids {text!r}: an id is listed twice")
    return tuple(ids)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `hexbot emulate servos`."""
    parser.add_argument("--ids", help="servo ids to emulate, e.g. 1-18 or 1,2,5 (default: the robot's)")
    parser.add_argument("--robot", metavar="PATH", help="robot description file (default: the shipped phantomx.toml)")
    parser.add_argument("--wire-time", action="store_true", help="delay every answer as a 1 Mbps bus would")
    parser.add_argument(
        "--fault", metavar="SPEC", action="append", default=[], help=f"inject a fault, repeatable: {FAULT_FORMS}"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed for dropped answers (default 0)")
    parser.add_argument("--trajectory", metavar="FILE.csv",
                        help="record the body's trajectory on the floor, from the legs' odometry, to this CSV")
    parser.add_argument("--mounting", metavar="SPEC",
                        help="servos mounted off the shipped robot description (the fake robot's design): "
                        "horn offsets in ticks and mirrored servos, "
                        f"{MOUNTING_FORMS}; e.g. 3:+25,5:mirrored, or random:7 for offsets up to "
                        "+-40 ticks on every servo and 3 mirrored (default: exactly as the file says)")
    parser.add_argument("--pose", choices=("centre", "reference"), default="centre",
                        help="where the limp joints start: every servo at its centre, or the robot in "
                        "the calibration reference pose (docs/calibration.md); default: centre")


def serve(args: argparse.Namespace) -> int:
    """Emulate the servos until SIGINT or SIGTERM; the device path is the first line on stdout."""
    ids = parse_ids(args.ids) if args.ids else load_robot(args.robot).servo_ids
    schedule = [parse_fault(spec) for spec in args.fault]
    # The fake robot is built as the shipped description says, whatever file a run believes
    # (--robot): a calibrated file must not move the joints of the robot it was measured on.
    design = load_robot()
    mounting = None
    if set(ids) == set(design.servo_ids):
        mounting = parse_mounting(args.mounting, design) if args.mounting else Mounting.build(design)
    elif args.mounting or args.pose != "centre" or args.trajectory:
        raise HexbotError(f"--mounting, --pose and --trajectory need the servos of {design.source} "
                          f"(ids {sorted(design.servo_ids)})")
    plant = KinematicPlant(ids, _initial_pose(args.pose, mounting) if mounting else None)
    stop_signals = {signal.SIGINT, signal.SIGTERM}
    # Block the signals before the serving thread starts (it inherits the mask) and wait for them
    # here: no handler can race with the start-up, and either signal ends the loop cleanly.
    previous_mask = signal.pthread_sigmask(signal.SIG_BLOCK, stop_signals)
    try:
        with ExitStack() as stack:
            emulator = stack.enter_context(ServoEmulator(ids, plant, wire_time=args.wire_time, schedule=schedule,
                                                         seed=args.seed, poll=True, mounting=mounting))
            if args.trajectory:
                stack.enter_context(_body_trajectory(emulator, design, args.trajectory))
            print(emulator.device, flush=True)
            print(_describe(emulator, args.fault), file=sys.stderr, flush=True)
            if args.mounting:
                print(f"mounting: {mounting.describe()}", file=sys.stderr, flush=True)
            wait_for_stop(stop_signals)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous_mask)
    return 0


def _body_trajectory(emulator: ServoEmulator, design, path: str):
    """Samples the plant into the body's odometry (hexbot.fakes.body), written to `path` as it goes."""
    import numpy as np  # numpy: only when asked

    from hexbot.fakes.body import LegOdometry, TrajectoryRecorder

    def sample():
        now, joint_angles = emulator.sample_joints()
        return now, np.asarray(joint_angles)

    return TrajectoryRecorder(sample, LegOdometry(design), path, clock=time.monotonic)


def _initial_pose(pose: str, mounting: Mounting) -> dict[int, float]:
    """Servo angles by id of the limp robot at start: {} for every servo at its centre."""
    if pose == "centre":
        return {}
    from hexbot.calibrate.reference import reference_angle

    return {servo_id: mounting.servo_angle(servo_id, reference_angle(servo.joint.rsplit(".", 1)[1]))
            for servo_id, servo in mounting.servos.items()}


def _describe(emulator: ServoEmulator, faults: Sequence[str]) -> str:
    timing = "wire time at 1 Mbps" if emulator.wire_time else "instant answers"
    fault_text = f", faults {' '.join(faults)}" if faults else ""
    ids = ",".join(map(str, emulator.ids))
    servos = f"{len(emulator.ids)} AX-12A servos (ids {ids})"
    return f"emulating {servos} on {emulator.device}, {timing}{fault_text}; Ctrl-C to stop"
