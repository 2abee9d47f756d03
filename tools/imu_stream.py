"""The MTi driver against the emulator in a child process: a long stream, then the baud refusal.

The emulator streams 400 Hz over 921600 baud (serial pacing at 10 bits a byte); the driver
records for --duration seconds. Printed: samples, dropped samples (PacketCounter gaps), whether
device timestamps are strictly monotonic, the sample rate on the device clock and on the host
clock against 400 Hz, parser counters, CPU time of this process. Then at 115200 baud a request
for 400 Hz, which must be refused naming the highest rate that fits.

    python tools/imu_stream.py [--duration 60] [--fault flip:0.01 ...]

The child is `hexbot emulate imu`, as `hexbot run --backend fake` starts it.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from hexbot.drivers.xsens import XsensMTi
from hexbot.errors import HexbotError
from hexbot.fakes.process import EmulatorProcess
from hexbot.imu.stability import stability

RATE = 400


def stream(duration: float, faults: list[str]) -> None:
    args = ["--baudrate", "921600", "--sway", "1.0", *(f"--fault={f}" for f in faults)]
    with EmulatorProcess("imu", args) as emulator, XsensMTi(emulator.device, 921_600) as imu:
        info = imu.connect(rate_hz=RATE)
        print(f"{info.product_code} emulated on {emulator.device}, 921600 baud, {RATE} Hz, {duration:g} s"
              + (f", faults {' '.join(faults)}" if faults else ""))
        samples, arrivals = [], []
        cpu0, end = time.process_time(), time.monotonic() + duration
        while time.monotonic() < end:
            sample = imu.read(timeout=1.0)
            if sample is not None:
                samples.append(sample)
                arrivals.append(time.monotonic())
        cpu = time.process_time() - cpu0
        stats = imu.stats
    summary = stability(samples)
    times = np.array([s.time for s in samples])
    host = np.array(arrivals)
    host_rate = (len(host) - 1) / (host[-1] - host[0])
    gaps = np.diff(host) * 1e3
    print(f"  samples {summary.samples}, dropped {summary.dropped_samples} (driver count {stats.dropped}), "
          f"device timestamps strictly monotonic: {bool(np.all(np.diff(times) > 0))}")
    print(f"  rate on the device clock {summary.sample_rate_hz:.3f} Hz ({_off(summary.sample_rate_hz)}), "
          f"on the host clock {host_rate:.3f} Hz ({_off(host_rate)})")
    print(f"  host inter-arrival p50 {np.percentile(gaps, 50):.2f} ms, p99 {np.percentile(gaps, 99):.2f} ms, "
          f"max {gaps.max():.2f} ms; parser {stats.parser}")
    print(f"  acc_z_var {summary.acc_z_var:.4g} m^2/s^4, pitch_var {summary.pitch_var:.3g} rad^2, "
          f"roll_var {summary.roll_var:.3g} rad^2; driver CPU {100 * cpu / duration:.1f} % of a core")


def refusal() -> None:
    with EmulatorProcess("imu", ["--baudrate", "115200"]) as emulator, \
            XsensMTi(emulator.device, 115_200) as imu:
        imu.go_to_config()
        try:
            imu.configure(rate_hz=RATE)
            print("  115200 baud: 400 Hz was NOT refused")
        except HexbotError as e:
            print(f"  115200 baud, 400 Hz refused: {e}")


def _off(rate: float) -> str:
    return f"{100 * (rate - RATE) / RATE:+.3f} % off {RATE} Hz"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--fault", action="append", default=[])
    args = parser.parse_args()
    stream(args.duration, args.fault)
    refusal()


if __name__ == "__main__":
    main()
