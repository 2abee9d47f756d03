"""How long one bus cycle takes through Ax12Bus, against a bare dynamixel-sdk loop.

One cycle is 18 READs of present position (2 bytes) and one SYNC_WRITE of 18 goal positions:
at 1 Mbps (10 us a byte) with return delay 0, 18 x (8-byte instruction + 8-byte status) and a
62-byte SYNC_WRITE are 350 bytes, 3.5 ms of wire time (docs/facts.md), the floor the driver's
cost is measured against. Loops run against the same servo emulator, in a child process so that it has a core of
its own:

- driver: Ax12Bus.read_register(id, "present_position") x 18 + Ax12Bus.write_goals, waiting
  for replies asleep in select() (the default);
- driver, spin: the same with spin=0.3 ms (poll briefly before sleeping);
- bare SDK: PacketHandler.readTxRx of the same 2 bytes x 18 + GroupSyncWrite;
- driver, feedback: the runtime's read, read_feedback (8 bytes: position to temperature) x 18
  + write_goals, for scale.

first with instant answers, then with the emulator in wire-time mode (answers delayed as a
1 Mbps bus would deliver them, return delay time set to 0 on every servo first).

    python tools/bus_cycle.py [--cycles 2000]

Prints p50/p99/mean wall time and process CPU time per cycle, the driver/bare ratios and, in
wire-time mode, the cycle against its wire time. Run by hand; not a test.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass

from dynamixel_sdk import COMM_SUCCESS, GroupSyncWrite, PacketHandler, PortHandler

from hexbot.drivers import ax12
from hexbot.drivers.dynamixel import Ax12Bus
from hexbot.fakes.process import EmulatorProcess
from hexbot.robot import load_robot

WARMUP_CYCLES = 50
POSITION = ax12.REGISTERS["present_position"]


@dataclass(frozen=True)
class Timing:
    """Wall and CPU time per cycle of one loop, in seconds."""

    name: str
    p50: float
    p99: float
    mean: float
    cpu: float

    def row(self) -> str:
        ms = [1e3 * t for t in (self.p50, self.p99, self.mean, self.cpu)]
        return f"  {self.name:<16} " + "  ".join(f"{t:8.3f}" for t in ms)


def time_cycles(name: str, cycle: Callable[[], None], cycles: int) -> Timing:
    """Run `cycle` `cycles` times (after a warm-up) and time each run."""
    for _ in range(WARMUP_CYCLES):
        cycle()
    durations = []
    cpu_start = time.process_time()
    for _ in range(cycles):
        start = time.perf_counter()
        cycle()
        durations.append(time.perf_counter() - start)
    cpu = (time.process_time() - cpu_start) / cycles
    durations.sort()
    p50, p99 = durations[len(durations) // 2], durations[int(0.99 * len(durations))]
    return Timing(name, p50, p99, statistics.fmean(durations), cpu)


def goal_angles(count: int) -> list[float]:
    """A spread of goal angles, fixed so every loop sends the same packets."""
    return [0.3 * math.sin(i) for i in range(count)]


def time_driver(device: str, ids: tuple[int, ...], cycles: int, spin: float = 0.0,
                feedback: bool = False) -> Timing:
    angles = goal_angles(len(ids))
    with Ax12Bus(device, spin=spin) as bus:
        read = bus.read_feedback if feedback else lambda i: bus.read_register(i, "present_position")

        def cycle() -> None:
            for servo_id in ids:
                read(servo_id)
            bus.write_goals(ids, angles)

        name = "driver, feedback" if feedback else "driver, spin" if spin else "driver"
        return time_cycles(name, cycle, cycles)


def time_bare_sdk(device: str, ids: tuple[int, ...], cycles: int) -> Timing:
    goal = ax12.REGISTERS["goal_position"]
    goals = [list(ax12.angle_to_ticks(a).to_bytes(2, "little")) for a in goal_angles(len(ids))]
    port, packets = PortHandler(device), PacketHandler(1.0)
    if not port.openPort():
        raise SystemExit(f"{device}: dynamixel-sdk could not open the port")
    sync_write = GroupSyncWrite(port, packets, goal.address, goal.size)
    failures = 0

    def cycle() -> None:
        nonlocal failures
        for servo_id in ids:
            _, result, _ = packets.readTxRx(port, servo_id, POSITION.address, POSITION.size)
            failures += result != COMM_SUCCESS
        sync_write.clearParam()
        for servo_id, data in zip(ids, goals):
            sync_write.addParam(servo_id, data)
        failures += sync_write.txPacket() != COMM_SUCCESS

    try:
        timing = time_cycles("bare SDK", cycle, cycles)
    finally:
        port.closePort()
    if failures:
        print(f"  (bare SDK: {failures} failed transactions)")
    return timing


def cycle_wire_time(servos: int, data: int) -> float:
    """Seconds the packets of one cycle take on a 1 Mbps wire, return delay 0."""
    read = 8 + 6 + data  # READ instruction + status packet with `data` bytes
    sync_write = 8 + 3 * servos  # header, address, length, then id + 2 bytes a servo
    return (servos * read + sync_write) * ax12.SECONDS_PER_BYTE_AT_1MBPS


def run_mode(title: str, emulator_args: list[str], ids: tuple[int, ...], cycles: int) -> list[Timing]:
    print(f"\n{title}: {cycles} cycles of {len(ids)} reads + 1 write_goals")
    print(f"  {'':<16} {'p50 ms':>8}  {'p99 ms':>8}  {'mean ms':>8}  {'CPU ms':>8}")
    with EmulatorProcess("servos", emulator_args) as emulator:
        if "--wire-time" in emulator_args:
            with Ax12Bus(emulator.device) as bus:
                for servo_id in ids:
                    bus.write_register(servo_id, "return_delay_time", 0)
        timings = [
            time_driver(emulator.device, ids, cycles),
            time_driver(emulator.device, ids, cycles, spin=0.0003),
            time_bare_sdk(emulator.device, ids, cycles),
            time_driver(emulator.device, ids, cycles, feedback=True),
        ]
    for timing in timings:
        print(timing.row())
    driver, spin, bare, _ = timings
    for mine in (driver, spin):
        print(f"  {mine.name} / bare SDK: {mine.p50 / bare.p50:.2f}x p50, {mine.mean / bare.mean:.2f}x mean, "
              f"{mine.cpu / bare.cpu:.2f}x CPU")
    return timings


def pty_round_trip(trips: int = 5000) -> float:
    """p50 seconds for 8 bytes to go over a pseudo-terminal and back, both ends polling.

    The floor under every transaction here, before any Python of the SDK's or the driver's
    runs: a real UART has no such cost, so the wire-time figures carry it on top of the wire.
    """
    master, slave = os.openpty()
    tty.setraw(slave)
    for fd in (master, slave):
        os.set_blocking(fd, False)
    child = os.fork()
    if child == 0:  # the far end: send back whatever arrives, until a lone b"q"
        while True:
            try:
                data = os.read(master, 64)
            except BlockingIOError:
                continue
            if data == b"q":
                os._exit(0)
            os.write(master, data)
    durations = []
    for _ in range(trips):
        start = time.perf_counter()
        os.write(slave, b"\xff\xff\x01\x04\x02\x24\x02\xd2")
        received = b""
        while len(received) < 8:
            try:
                received += os.read(slave, 64)
            except BlockingIOError:
                pass
        durations.append(time.perf_counter() - start)
    os.write(slave, b"q")
    os.waitpid(child, 0)
    os.close(master)
    os.close(slave)
    return statistics.median(durations)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=2000, help="timed cycles per loop (default 2000)")
    args = parser.parse_args(argv)
    ids = load_robot().servo_ids

    run_mode("instant answers", [], ids, args.cycles)
    timings = run_mode("wire time, return delay 0", ["--wire-time"], ids, args.cycles)
    for timing in timings:
        wire = cycle_wire_time(len(ids), ax12.FEEDBACK_SIZE if "feedback" in timing.name else POSITION.size)
        print(f"  {timing.name}: mean {1e3 * timing.mean:.3f} ms = {timing.mean / wire:.2f}x "
              f"the {1e3 * wire:.2f} ms its packets take on the wire")
    trip = pty_round_trip()
    floor = cycle_wire_time(len(ids), POSITION.size) + len(ids) * trip
    print(f"\npseudo-terminal round trip (both ends polling): {1e6 * trip:.1f} us p50; with one per READ, "
          f"the floor of a cycle here is {1e3 * floor:.2f} ms = "
          f"{floor / cycle_wire_time(len(ids), POSITION.size):.2f}x the wire time, before any packet handling")


if __name__ == "__main__":
    main()
