"""Driver for a bus of Dynamixel AX-12A servos (Protocol 1.0) on dynamixel-sdk.

`Ax12Bus` speaks SI units to the layers above (servo angle in rad from the servo centre, rad/s,
load as a signed fraction of max torque, volts, degrees Celsius) and AX-12A units on the wire;
all the AX-12A facts (control table, instruction codes, error bits, unit conversions) come from
`hexbot.drivers.ax12`.

dynamixel-sdk does the packet framing, but as shipped it has pitfalls that matter on a robot,
each read in the dynamixel-sdk 4.1.0 source (port_handler.py, protocol1_packet_handler.py,
group_sync_write.py) and listed in docs/facts.md (dynamixel-sdk pitfalls). This module guards
each of them:

- its reply timeout is 34 ms whatever the bus needs (PortHandler.setPacketTimeout adds twice
  LATENCY_TIMER = 16 ms, plus 2 ms, to the wire time) and runs on the wall clock: `Ax12Port`
  times replies from this bus's own timeout, on the monotonic clock;
- it leaves `port.is_using` set after an exception, so every later call fails "port in use":
  every transaction runs under our lock and clears the flag in a `finally`;
- it takes a status packet without data for a reply (and `read2ByteTxRx` raises IndexError):
  reads check the status packet's length and treat a short one as corrupt;
- `GroupSyncWrite` with short data wedges the port: goals are validated and the SYNC_WRITE
  parameters built here;
- it takes an adapter's echo of the instruction for the servo's reply: the echo is detected at
  open and discarded after every write;
- its receive loop spins a CPU core on a non-blocking port: `Ax12Port` waits in select();
- a port another program holds is opened anyway: the port is opened exclusively.
"""

from __future__ import annotations

import math
import numbers
import os
import select
import struct
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

from dynamixel_sdk import COMM_RX_CORRUPT, COMM_RX_TIMEOUT, COMM_SUCCESS, COMM_TX_FAIL, PacketHandler, PortHandler
from dynamixel_sdk.protocol1_packet_handler import PKT_ERROR, PKT_ID, PKT_LENGTH, PKT_PARAMETER0

from hexbot.drivers import ax12
from hexbot.drivers.serial_port import LOST_PORT_ERRORS, lost_port, open_exclusive
from hexbot.errors import BusError, HexbotError, ServoCorrupt, ServoError, ServoTimeout

USB_SERIAL_DEVICES = Path("/sys/bus/usb-serial/devices")
"""Where Linux lists USB-serial adapters; each has a latency_timer file (ms)."""


_FEEDBACK_REGISTERS = tuple(
    ax12.REGISTERS[name]
    for name in ("present_position", "present_speed", "present_load", "present_voltage", "present_temperature")
)
# These five registers lie back to back from FEEDBACK_ADDRESS, so one READ gets them all.
_FEEDBACK_LAYOUT = struct.Struct("<" + "".join({1: "B", 2: "H"}[r.size] for r in _FEEDBACK_REGISTERS))

# Model number then firmware version, back to back from address 0: what ping() reads.
_INFO_ADDRESS = ax12.REGISTERS["model_number"].address
_INFO_SIZE = ax12.REGISTERS["model_number"].size + ax12.REGISTERS["firmware_version"].size

_MAX_PACKET = 250  # dynamixel-sdk refuses longer instruction packets
_SYNC_WRITE_OVERHEAD = 8  # FF FF ID LEN INST ADDR DATA_LEN ... CHK

T = TypeVar("T")


@dataclass(frozen=True)
class ServoInfo:
    """What a servo says it is: its id, model number (12 for an AX-12A) and firmware version."""

    servo_id: int
    model: int
    firmware: int


@dataclass(frozen=True)
class Feedback:
    """One servo's state in SI units, and the error bits its status packet carried."""

    servo_id: int
    position: float  # rad from the servo centre (tick 512)
    speed: float  # rad/s, positive toward increasing position
    load: float  # signed fraction of max torque, -1..1
    voltage: float  # V
    temperature: float  # degrees C
    errors: tuple[str, ...]  # ax12.ERROR_BITS names, e.g. ("overload",)


@dataclass
class BusStats:
    """Counters of instruction packets sent; the runtime reports them.

    `transactions` counts every instruction packet (retries and broadcasts included), `retries`
    those that repeated a failed one, `timeouts` and `corrupt` the attempts that got no reply
    or a broken one.
    """

    transactions: int = 0
    retries: int = 0
    timeouts: int = 0
    corrupt: int = 0


class Ax12Port(PortHandler):
    """A dynamixel-sdk PortHandler that waits for replies the way a robot's bus needs: the
    port opened exclusively, replies timed from `timeout` on the monotonic clock, waits spent
    asleep in select(), and, when `echo` is set, the adapter's echo of each packet discarded.

    POSIX only (it waits in select() on the port's file descriptor).
    """

    def __init__(self, port_name: str, baudrate: int, timeout: float, spin: float = 0.0):
        super().__init__(port_name)
        self.baudrate = baudrate
        self.reply_timeout_ms = timeout * 1000.0
        self.spin = spin
        self.echo = False
        self._fd = -1
        self._last_written = 0

    def setupPort(self, cflag_baud):
        # Exclusive: two programs sharing the bus would read each other's replies and fight
        # over the servos. The lock makes the second one fail at open instead, with a one-line
        # BusError (the SDK's openPort lets it through).
        self.ser = open_exclusive(self.port_name, self.baudrate)
        self.is_open = True
        self._fd = self.ser.fileno()
        self.tx_time_per_byte = 10_000.0 / self.baudrate  # ms a byte: 10 bits a byte (8N1)
        return True

    def getCurrentTime(self):
        # The SDK times packets on the wall clock, which NTP can step mid-transaction.
        return time.monotonic() * 1000.0

    def setPacketTimeout(self, packet_length):
        # The SDK adds twice its LATENCY_TIMER module constant (16 ms), recomputed on every
        # call, so a silent servo costs 34 ms. Allow the bytes on the wire (the instruction
        # just written and the expected reply) plus this bus's own timeout instead.
        self.packet_start_time = self.getCurrentTime()
        wire_ms = self.tx_time_per_byte * (self._last_written + packet_length)
        self.packet_timeout = wire_ms + self.reply_timeout_ms

    def readPort(self, length):
        # The SDK polls this on a non-blocking port until the packet deadline, spinning a core
        # while it waits. Sleep in select() until a byte arrives or the deadline passes, after
        # polling for at most `spin` seconds: waking from select() costs ~0.05 ms a reply on a
        # small computer, which a short poll saves at the price of CPU time
        # (tools/bus_cycle.py measures both).
        if length <= 0:
            return b""  # the SDK asks for a negative count after a status packet with LEN < 2
        remaining_ms = self.packet_timeout - self.getTimeSinceStart()
        return self._read_some(length, max(0.0, remaining_ms) / 1000.0)

    def writePort(self, packet):
        written = self.ser.write(packet)
        self._last_written = written
        # An echoing adapter hands our own packet back before the servo's reply, and the SDK
        # would take it for the reply: read it back right here.
        if self.echo and self._read_echo(len(packet)) != bytes(packet):
            # Something else was on the wire (a late reply, noise): report a failed
            # transmission (the SDK's COMM_TX_FAIL) so the transaction is retried.
            return 0
        return written

    def detect_echo(self) -> bool:
        """Whether the adapter echoes what it sends: send a broadcast PING (no AX-12A answers
        a broadcast) and see whether the same bytes come back within the reply timeout."""
        probe = [0xFF, 0xFF, ax12.BROADCAST_ID, 2, ax12.PING]
        probe.append(~sum(probe[2:]) & 0xFF)
        self.clearPort()
        self.ser.write(probe)
        return self._read_echo(len(probe)) == bytes(probe)

    def _read_echo(self, length: int) -> bytes:
        """Read up to `length` bytes: the echo of what was just written, if it comes in time."""
        deadline = time.monotonic() + (self.tx_time_per_byte * length + self.reply_timeout_ms) / 1000.0
        echo = b""
        while len(echo) < length:
            chunk = self._read_some(length - len(echo), max(0.0, deadline - time.monotonic()))
            if not chunk:
                break
            echo += chunk
        return echo

    def _read_some(self, length: int, wait: float) -> bytes:
        if self.spin > 0:
            end = time.perf_counter() + min(wait, self.spin)
            while time.perf_counter() < end:
                try:
                    return os.read(self._fd, length)  # pyserial opens the port non-blocking
                except BlockingIOError:
                    pass
            wait = max(0.0, wait - self.spin)
        ready, _, _ = select.select([self._fd], [], [], wait)
        return os.read(self._fd, length) if ready else b""


REPLY_TIMEOUT = 0.004
"""s a transaction's first attempt waits for its reply beyond the wire time, by default: an AX-12A
answers within its return delay (0.5 ms at most as the runtime sets it, 0.5 ms from the factory);
the rest is for a busy computer. A USB adapter's latency timer, when Linux shows one, comes on top."""


HELD_READ = 0.002
"""s: feedback reads whose median is this long or longer wait on their way back. At 1 Mbps a
read is 0.16 ms on the wire (0.66 ms with the factory return delay of 0.5 ms); through a USB
adapter whose latency timer is 1 ms, about 1 ms; over a pseudo-terminal about 0.2 ms, however
loaded the machine, though single reads then take a few ms (docs/facts.md, section 2). What
holds replies for 2 ms or more is, as a rule, an FTDI adapter's latency timer (16 ms as shipped)."""


class Ax12Bus:
    """A serial bus of AX-12A servos, Protocol 1.0.

    Every call is one or a few transactions on the bus, each bounded: at most `retries` + 1
    attempts, the first waiting `reply_timeout` seconds for its reply (plus wire time) and each
    retry twice as long as the one before, then ServoTimeout or ServoCorrupt. `reply_timeout` is
    `timeout` plus the adapter's latency timer where Linux shows it (an FTDI adapter holds every
    reply up to that long: at the chip's factory 16 ms, a 4 ms wait alone would lose them all).
    Transactions never interleave: each runs under the bus's lock. Use the bus as a context
    manager, or open() and close(); close() switches the torque of every servo off if this bus
    ever switched it on or sent goals.

    `names` maps servo ids to joint names for messages, e.g. {7: "rear_left.coxa"}. `echo`
    says whether the adapter echoes its transmissions (None: find out at open). `spin` is how
    long to poll for a reply before sleeping until it comes: 0 (the default) keeps the CPU free;
    0.0003 makes each transaction ~0.05 ms faster for ~0.3 ms of CPU time.
    """

    def __init__(
        self,
        port: str,
        baudrate: int = 1_000_000,
        timeout: float = REPLY_TIMEOUT,
        retries: int = 2,
        names: Mapping[int, str] | None = None,
        echo: bool | None = None,
        spin: float = 0.0,
    ):
        if not timeout > 0:
            raise ValueError(f"timeout must be positive, got {timeout!r}")
        if retries < 0:
            raise ValueError(f"retries must be 0 or more, got {retries!r}")
        self.port = port
        self.baudrate = baudrate
        self.timeout = timeout
        self._held = 0.0  # s the adapter may hold a reply: its latency timer, known once open
        self.retries = retries
        self.names = dict(names or {})
        self.stats = BusStats()
        self._echo = echo
        self.spin = spin
        self._packets = PacketHandler(1.0)
        self._lock = threading.Lock()
        self._port: Ax12Port | None = None
        self._torque_ever_enabled = False
        self._port_lost = False  # a call found the port gone (adapter unplugged): nothing reaches the servos
        self._requested: int | None = None  # the servo whose feedback READ was sent, its reply not yet taken

    # --- connection ---------------------------------------------------------------------------

    def open(self) -> None:
        """Open the serial port (exclusively) and find out whether the adapter echoes."""
        if self._port is not None:
            return
        self._held = (self.latency_timer_ms or 0) / 1000.0
        port = Ax12Port(self.port, self.baudrate, self.reply_timeout, self.spin)
        if not port.openPort():
            raise BusError(
                f"{self.port}: dynamixel-sdk cannot set {self.baudrate} baud; use 1000000, the AX-12A default"
            )
        try:
            port.echo = port.detect_echo() if self._echo is None else self._echo
        except BaseException:
            port.closePort()
            raise
        self._port = port

    def close(self) -> None:
        """Switch torque off (if this bus ever switched it on or sent goals), then close the port.

        A port already found gone is closed without trying: the call that found it raised
        BusError then, and whoever ran the servos (the runtime) reports their torque unconfirmed.
        """
        if self._port is None:
            return
        try:
            if self._torque_ever_enabled and not self._port_lost:
                self.disable_torque_all()  # the last safety net: no servo left holding a pose
        finally:
            self._port.closePort()
            self._port = None

    def __enter__(self) -> Ax12Bus:
        self.open()
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    @property
    def reply_timeout(self) -> float:
        """s a first attempt waits for its reply beyond the wire time: `timeout`, which a caller
        may change between calls, plus the adapter's latency timer where Linux shows it."""
        return self.timeout + self._held

    @property
    def echo(self) -> bool | None:
        """Whether the adapter echoes its transmissions (None until the bus is open)."""
        return self._port.echo if self._port is not None else self._echo

    @property
    def latency_timer_ms(self) -> int | None:
        """The USB-serial adapter's latency timer in ms (Linux), None if not a USB-serial port.

        Every reply waits up to this long in the adapter; above 1 ms a 50 Hz cycle cannot read
        many servos.
        """
        tty = os.path.basename(os.path.realpath(self.port))
        try:
            return int((USB_SERIAL_DEVICES / tty / "latency_timer").read_text())
        except (OSError, ValueError):
            return None

    # --- servos -------------------------------------------------------------------------------

    def ping(self, servo_id: int) -> ServoInfo:
        """Ask a servo what it is (one READ of its model number and firmware version)."""
        return self._ping(servo_id, retries=None)

    def scan(self, ids: Iterable[int] = range(0, ax12.MAX_ID + 1), expected: Iterable[int] = ()) -> list[ServoInfo]:
        """The servos that answer among `ids`, in order. An absent id costs one timeout.

        An `expected` id (a servo of the robot) that does not answer at once is asked again with
        the bus's retries before it counts as absent: a reply that came a little late (a busy
        computer, a noisy cable) must not make a servo of the robot look missing.
        Raises ServoCorrupt for a servo that answers, but only with broken packets.
        """
        expected = set(expected)
        found = []
        for servo_id in ids:
            try:
                found.append(self._ping(servo_id, retries=0 if servo_id not in expected else None))
            except ServoTimeout:
                continue  # nobody there; retrying an id nobody expects would only make the scan slow
            except ServoCorrupt:
                found.append(self.ping(servo_id))  # something is there: give it its retries
        return found

    def write_goals(self, ids: Sequence[int], angles: Sequence[float]) -> None:
        """Send goal positions (rad from each servo's centre) to servos in one SYNC_WRITE.

        Raises ValueError for a goal that is not finite or outside the servo's 0..300 deg travel.
        """
        if len(ids) != len(angles):
            raise ValueError(f"{len(ids)} servo ids but {len(angles)} goal angles")
        goal = ax12.REGISTERS["goal_position"]
        # The SYNC_WRITE parameters (id, then the goal's bytes, for each servo) are built and
        # checked here: GroupSyncWrite accepts short data, then wedges the port when sending.
        params = []
        for servo_id, angle in zip(ids, angles):
            params.append(_check_id(servo_id))
            params.extend(self._goal_ticks(servo_id, angle).to_bytes(goal.size, "little"))
        if len(set(ids)) != len(ids):
            raise ValueError(f"servo ids repeat in {list(ids)}")
        if _SYNC_WRITE_OVERHEAD + len(params) > _MAX_PACKET:
            raise ValueError(f"{len(ids)} servos do not fit in one SYNC_WRITE packet")
        # A bus that moves servos must switch them off at close, even if it never enabled
        # torque itself: an earlier run or another tool may have left the torque on.
        self._torque_ever_enabled = True
        self._broadcast(
            "goal positions",
            lambda port: self._packets.syncWriteTxOnly(port, goal.address, goal.size, params, len(params)),
        )

    def read_feedback(self, servo_id: int, retries: int | None = None) -> Feedback:
        """One READ of a servo's present position, speed, load, voltage and temperature.

        Error bits in the reply (e.g. "overload") do not fail the read: they are in `errors`.
        `retries` overrides the bus's retry count for this read.
        """
        data, error = self._read(servo_id, ax12.FEEDBACK_ADDRESS, ax12.FEEDBACK_SIZE, retries)
        return _feedback(servo_id, data, error)

    def request_feedback(self, servo_id: int) -> None:
        """Send read_feedback's READ and return at once: `collect_feedback` takes the reply later.

        Through a USB adapter that holds every reply until its latency timer runs out (an FTDI
        chip, 16 ms as shipped), the wait then passes while the caller does something else: the
        runtime asks at the end of a tick and collects at the start of the next, so one read
        costs the tick no waiting. The bus itself is free again as soon as the servo has answered
        on the wire (0.2 ms); the reply waits in the adapter. Any other call before the collection
        drops the request (its reply, if it comes, is flushed or skipped as another's).
        """
        servo_id = _check_id(servo_id)
        instruction = [0xFF, 0xFF, servo_id, 4, ax12.READ, ax12.FEEDBACK_ADDRESS, ax12.FEEDBACK_SIZE, 0]

        def send(port: Ax12Port) -> int:
            result = self._packets.txPacket(port, instruction)
            port.setPacketTimeout(ax12.FEEDBACK_SIZE + 6)  # the reply's deadline counts from now
            return result

        self.stats.transactions += 1
        result = self._exchange(send, self.reply_timeout * 1000.0)
        if result != COMM_SUCCESS:
            self.stats.corrupt += 1
            raise self._failure(servo_id, result, 1)
        self._requested = servo_id

    @property
    def requested(self) -> int | None:
        """The servo whose request_feedback awaits its collect_feedback, if any."""
        return self._requested

    def collect_feedback(self) -> Feedback:
        """The reply to the last request_feedback, waited for until the reply timeout counted from
        the request (no longer, however late it is collected); ServoTimeout or ServoCorrupt."""
        servo_id = self._requested
        if servo_id is None:
            raise ValueError("collect_feedback without a request_feedback before it")

        def receive(port: Ax12Port) -> tuple[list[int], int, int]:
            while True:  # a late reply of another servo may come first: the SDK's rule, skip it
                status, result = self._packets.rxPacket(port)
                if result != COMM_SUCCESS or status[PKT_ID] == servo_id:
                    break
            if result != COMM_SUCCESS:
                return [], result, 0
            if status[PKT_LENGTH] != ax12.FEEDBACK_SIZE + 2:
                return [], COMM_RX_CORRUPT, status[PKT_ERROR]
            return status[PKT_PARAMETER0 : PKT_PARAMETER0 + ax12.FEEDBACK_SIZE], result, status[PKT_ERROR]

        data, result, error = self._exchange(receive, self.reply_timeout * 1000.0)
        if result != COMM_SUCCESS:
            self.stats.timeouts += result == COMM_RX_TIMEOUT
            self.stats.corrupt += result != COMM_RX_TIMEOUT
            raise self._failure(servo_id, result, 1)
        return _feedback(servo_id, data, error)

    def read_register(self, servo_id: int, name: str) -> int:
        """Read a control-table register by its ax12.REGISTERS name, in raw servo units.

        Error bits in the reply do not fail the read (read_feedback reports them).
        """
        register = _register(name)
        data, _ = self._read(servo_id, register.address, register.size, retries=None)
        return int.from_bytes(bytes(data), "little")

    def write_register(self, servo_id: int, name: str, value: int) -> None:
        """Write a control-table register by name, in raw servo units, and check the reply.

        Raises HexbotError for an unknown or read-only register or a value that does not fit,
        ServoError if the servo rejects the write (e.g. a range error).
        """
        servo_id, register = _check_id(servo_id), _register(name)
        if not register.writable:
            raise HexbotError(f"register {name} is read-only")
        if not _is_integer(value) or not 0 <= value <= register.max_value:
            raise HexbotError(f"register {name} takes an integer in 0..{register.max_value}, got {value!r}")
        value = int(value)
        if name == "torque_enable" and value:
            self._torque_ever_enabled = True
        data = list(value.to_bytes(register.size, "little"))

        def exchange(port: Ax12Port) -> tuple[None, int, int]:
            result, error = self._packets.writeTxRx(port, servo_id, register.address, register.size, data)
            return None, result, error

        _, error = self._transaction(servo_id, exchange, retries=None)
        rejected = [bit for bit in ax12.decode_errors(error) if bit not in ax12.ALARMS]
        if rejected:
            raise ServoError(
                servo_id, f"{self._describe(servo_id)} rejected writing {value} to {name}: {', '.join(rejected)} error"
            )

    def set_torque(self, ids: Iterable[int], enabled: bool) -> None:
        """Switch the torque of each servo on or off, one checked WRITE per servo."""
        for servo_id in ids:
            self.write_register(servo_id, "torque_enable", int(enabled))

    def disable_torque_all(self) -> None:
        """Switch every servo's torque off with one broadcast WRITE.

        No servo answers a broadcast, so this works even when some servo is silent; use it on
        every exit path.
        """
        torque = ax12.REGISTERS["torque_enable"]
        self._broadcast(
            "torque off",
            lambda port: self._packets.writeTxOnly(port, ax12.BROADCAST_ID, torque.address, torque.size, [0]),
        )

    # --- transactions -------------------------------------------------------------------------

    def _ping(self, servo_id: int, retries: int | None) -> ServoInfo:
        data, _ = self._read(servo_id, _INFO_ADDRESS, _INFO_SIZE, retries)
        return ServoInfo(servo_id, model=data[0] | data[1] << 8, firmware=data[2])

    def _read(self, servo_id: int, address: int, length: int, retries: int | None) -> tuple[list[int], int]:
        """READ `length` bytes from `address`: (data, status error byte)."""
        servo_id = _check_id(servo_id)

        def exchange(port: Ax12Port) -> tuple[list[int], int, int]:
            # The SDK's readTxRx accepts a status packet without data and returns what follows
            # the error byte (the checksum) as data, so a 1-byte read would return garbage and
            # read2ByteTxRx raises IndexError. Send the READ ourselves and check LEN.
            # FF FF ID LEN INST ADDR COUNT CHK, LEN = 2 params + 2; the SDK fills in the checksum.
            instruction = [0xFF, 0xFF, servo_id, 4, ax12.READ, address, length, 0]
            status, result, error = self._packets.txRxPacket(port, instruction)
            if result != COMM_SUCCESS:
                return [], result, error
            if status[PKT_LENGTH] != length + 2:
                return [], COMM_RX_CORRUPT, error
            return status[PKT_PARAMETER0 : PKT_PARAMETER0 + length], result, error

        return self._transaction(servo_id, exchange, retries)

    def _transaction(
        self, servo_id: int, exchange: Callable[[Ax12Port], tuple[T, int, int]], retries: int | None
    ) -> tuple[T, int]:
        """Run `exchange` (one instruction and its reply) until it succeeds: (its payload, the
        status error byte); ServoTimeout or ServoCorrupt after retries + 1 failed attempts."""
        attempts = 1 + (self.retries if retries is None else retries)
        payload, result, error = self._attempt(exchange, attempts)
        if result != COMM_SUCCESS:
            raise self._failure(servo_id, result, attempts)
        return payload, error

    def _broadcast(self, what: str, send: Callable[[Ax12Port], int]) -> None:
        """Send an instruction to the broadcast id, which no servo answers. It can still fail
        when the adapter echoes: the echo may come back mixed with a servo's late reply."""
        attempts = 1 + self.retries
        _, result, _ = self._attempt(lambda port: (None, send(port), 0), attempts)
        if result != COMM_SUCCESS:
            raise BusError(
                f"the adapter on {self.port} did not echo the {what} broadcast ({_tries(attempts)}); "
                "check the wiring and whether the adapter really echoes"
            )

    def _attempt(self, exchange: Callable[[Ax12Port], tuple[T, int, int]], attempts: int) -> tuple[T, int, int]:
        """Run `exchange` until it succeeds, at most `attempts` times, counting every attempt
        in `stats`: its last (payload, SDK result, status error byte).

        Each retry waits twice as long for its reply as the attempt before (4, 8, 16 ms by
        default): a reply late because the computer was busy, or a USB adapter slow to pass it
        on, gets a second chance that a retry as short as the first would not give it. A servo
        that is really gone costs 28 ms instead of 12; the 50 Hz loop's reads never retry.
        """
        for attempt in range(attempts):
            self.stats.transactions += 1
            if attempt:
                self.stats.retries += 1
            payload, result, error = self._exchange(exchange, self.reply_timeout * 1000.0 * 2 ** attempt)
            if result == COMM_SUCCESS:
                break
            if result == COMM_RX_TIMEOUT:
                self.stats.timeouts += 1
            elif result in (COMM_RX_CORRUPT, COMM_TX_FAIL):
                self.stats.corrupt += 1
            else:  # the SDK itself refused the call: retrying would not change that
                raise BusError(f"{self.port}: dynamixel-sdk: {self._packets.getTxRxResult(result)}")
        return payload, result, error

    def _exchange(self, call: Callable[[Ax12Port], T], reply_timeout_ms: float) -> T:
        """Run one SDK call on the port, under the bus lock, waiting up to `reply_timeout_ms` for a reply.

        It ends a pending request_feedback: a collection takes it, any other call drops it."""
        port = self._port
        if port is None:
            raise BusError(f"{self.port}: the bus is not open; call open() or use it in a with block")
        with self._lock:
            self._requested = None  # a collection takes it; any other call drops it
            port.reply_timeout_ms = reply_timeout_ms  # under the lock: another thread's retry may wait longer
            try:
                return call(port)
            except LOST_PORT_ERRORS as e:  # the adapter unplugged mid-run: termios.error included
                self._port_lost = True
                raise lost_port(self.port, e) from None
            finally:
                # The SDK sets is_using when it sends and clears it only on its own paths; after
                # an exception here (a KeyboardInterrupt included) every later call would fail
                # with "port is in use".
                port.is_using = False

    def _failure(self, servo_id: int, result: int, attempts: int) -> ServoError:
        who, tries = self._describe(servo_id), _tries(attempts)
        if result == COMM_RX_TIMEOUT:
            return ServoTimeout(
                servo_id,
                f"{who} did not answer on {self.port} within {_waits(self.reply_timeout, attempts)} ({tries}); "
                "check power and wiring",
            )
        if result == COMM_TX_FAIL:
            return ServoCorrupt(
                servo_id,
                f"the adapter on {self.port} did not echo the instruction to {who} ({tries}); "
                "check the wiring and whether the adapter really echoes",
            )
        return ServoCorrupt(
            servo_id,
            f"{who} sent broken status packets on {self.port} ({tries}); "
            f"check the wiring and that no other servo has id {servo_id}",
        )

    def _goal_ticks(self, servo_id: int, angle: float) -> int:
        if not math.isfinite(angle):
            raise ValueError(f"goal for {self._describe(servo_id)} is {angle}")
        ticks = ax12.angle_to_ticks(angle)
        if abs(ax12.ticks_to_angle(ticks) - angle) > ax12.RAD_PER_TICK:  # clamped: out of travel
            raise ValueError(
                f"goal {math.degrees(angle):.1f} deg for {self._describe(servo_id)} is outside its 0..300 deg travel"
            )
        return ticks

    def _describe(self, servo_id: int) -> str:
        name = self.names.get(servo_id)
        return f"servo {servo_id} ({name})" if name else f"servo {servo_id}"


def _tries(attempts: int) -> str:
    return f"{attempts} {'try' if attempts == 1 else 'tries'}"


def _feedback(servo_id: int, data: Sequence[int], error: int) -> Feedback:
    """A feedback READ's data bytes (ax12.FEEDBACK_ADDRESS on) and error byte, in SI units."""
    position, speed, load, voltage, temperature = _FEEDBACK_LAYOUT.unpack(bytes(data))
    return Feedback(
        servo_id=servo_id,
        position=ax12.ticks_to_angle(position),
        speed=ax12.signed_from_word(speed) * ax12.RAD_S_PER_SPEED_UNIT,
        load=ax12.signed_from_word(load) / ax12.LOAD_FULL_SCALE,
        voltage=voltage * ax12.VOLTS_PER_UNIT,
        temperature=float(temperature),
        errors=ax12.decode_errors(error),
    )


def _waits(timeout: float, attempts: int) -> str:
    """How long the attempts waited for a reply, e.g. "4 ms" or "4, 8 and 16 ms" (see _attempt)."""
    waits = [f"{timeout * 1000 * 2 ** k:g}" for k in range(attempts)]
    return f"{', '.join(waits[:-1])} and {waits[-1]} ms" if len(waits) > 1 else f"{waits[0]} ms"


def _is_integer(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _check_id(servo_id: int) -> int:
    """The id as a plain int (ids may come as numpy integers); HexbotError if not a servo id."""
    # The type test first: the ABC check alone costs a few us, on every read of every tick.
    if not (type(servo_id) is int or _is_integer(servo_id)) or not 0 <= servo_id <= ax12.MAX_ID:
        raise HexbotError(f"servo id must be an integer in 0..{ax12.MAX_ID}, got {servo_id!r}")
    return int(servo_id)


def _register(name: str) -> ax12.Register:
    try:
        return ax12.REGISTERS[name]
    except KeyError:
        raise HexbotError(f"no register {name!r} on an AX-12A; known: {', '.join(ax12.REGISTERS)}") from None
