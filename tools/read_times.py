"""How long one feedback read takes, read by read, as the runtime makes them: a few a tick, 50 Hz.

Against `hexbot emulate servos` in a child process (optionally behind an emulated FTDI adapter,
`--adapter-latency MS`), times every `Ax12Bus.read_feedback` with no retry and prints p50, p90,
p99, p99.9 and the longest, with the reads that got no reply. It is the figure the runtime's
start plans by (the median of a round of reads, hexbot.hardware.ax12_joints) and the one
`HELD_READ` in hexbot.drivers.dynamixel is set against: how long a read over a pseudo-terminal
takes on this machine, however loaded, against one held by a latency timer.

    python tools/read_times.py [--adapter-latency 0] [--reads 8] [--ticks 1000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from hexbot.drivers.dynamixel import REPLY_TIMEOUT, Ax12Bus
from hexbot.errors import ServoError
from hexbot.fakes.process import EmulatorProcess
from hexbot.robot import load_robot


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--adapter-latency", type=float, default=0.0, metavar="MS",
                        help="the emulated adapter's latency timer, ms (default 0: none)")
    parser.add_argument("--reads", type=int, default=8, help="reads a tick, round robin (default 8)")
    parser.add_argument("--ticks", type=int, default=1000, help="ticks at 50 Hz (default 1000)")
    args = parser.parse_args()
    ids = load_robot().servo_ids
    emulator_args = [f"--adapter-latency={args.adapter_latency:g}"] if args.adapter_latency else []
    times, lost = [], 0
    with EmulatorProcess("servos", emulator_args) as emulator:
        # A pty shows Linux no latency timer: the bus is told the emulated one, as the fake backend does.
        with Ax12Bus(emulator.device, timeout=REPLY_TIMEOUT + args.adapter_latency / 1000, echo=False) as bus:
            start, k = time.perf_counter(), 0
            for tick in range(args.ticks):
                time.sleep(max(0.0, start + tick * 0.02 - time.perf_counter()))
                for _ in range(args.reads):
                    servo_id, k = ids[k % len(ids)], k + 1
                    begin = time.perf_counter()
                    try:
                        bus.read_feedback(servo_id, retries=0)
                        times.append(time.perf_counter() - begin)
                    except ServoError:
                        lost += 1
    ms = 1e3 * np.array(times)
    p50, p90, p99, p999 = np.percentile(ms, [50, 90, 99, 99.9])
    adapter = f"behind a {args.adapter_latency:g} ms latency timer" if args.adapter_latency else "no adapter"
    print(f"{len(times) + lost} reads ({adapter}), {lost} with no reply; ms a read: p50 {p50:.2f}, p90 {p90:.2f}, "
          f"p99 {p99:.2f}, p99.9 {p999:.2f}, longest {ms.max():.2f}")


if __name__ == "__main__":
    main()
